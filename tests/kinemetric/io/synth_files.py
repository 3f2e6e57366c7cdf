"""Helpers that build small motion files in memory for the io tests (no files on disk)."""

from __future__ import annotations

import io
import warnings

import c3d
import numpy as np

# Standing pose, Y-up metres, facing +z, the subject's left on +x.
# The pelvis is level: PSIS at ASIS height, so the Harrington frame is the world frame.
STANDING_PIG = {
    "LASI": (0.12, 1.00, 0.08),
    "RASI": (-0.12, 1.00, 0.08),
    "LPSI": (0.045, 1.00, -0.10),
    "RPSI": (-0.045, 1.00, -0.10),
    "LTHI": (0.16, 0.75, 0.03),
    "RTHI": (-0.16, 0.75, 0.03),
    "LKNE": (0.15, 0.52, 0.0),
    "RKNE": (-0.15, 0.52, 0.0),
    "LTIB": (0.15, 0.30, 0.02),
    "RTIB": (-0.15, 0.30, 0.02),
    "LANK": (0.14, 0.08, -0.02),
    "RANK": (-0.14, 0.08, -0.02),
    "LHEE": (0.11, 0.04, -0.08),
    "RHEE": (-0.11, 0.04, -0.08),
    "LTOE": (0.11, 0.03, 0.14),
    "RTOE": (-0.11, 0.03, 0.14),
    "C7": (0.0, 1.50, -0.08),
    "T10": (0.0, 1.30, -0.12),
    "CLAV": (0.0, 1.45, 0.07),
    "STRN": (0.0, 1.30, 0.11),
    "RBAK": (-0.08, 1.35, -0.12),
    "LSHO": (0.19, 1.48, 0.0),
    "RSHO": (-0.19, 1.48, 0.0),
    "LUPA": (0.23, 1.32, -0.03),
    "RUPA": (-0.23, 1.32, -0.03),
    "LELB": (0.26, 1.18, -0.02),
    "RELB": (-0.26, 1.18, -0.02),
    "LFRM": (0.27, 1.05, 0.0),
    "RFRM": (-0.27, 1.05, 0.0),
    "LWRA": (0.27, 0.93, 0.03),
    "LWRB": (0.23, 0.93, 0.01),
    "RWRA": (-0.27, 0.93, 0.03),
    "RWRB": (-0.23, 0.93, 0.01),
    "LFIN": (0.26, 0.86, 0.03),
    "RFIN": (-0.26, 0.86, 0.03),
    "LFHD": (0.07, 1.70, 0.09),
    "RFHD": (-0.07, 1.70, 0.09),
    "LBHD": (0.07, 1.68, -0.10),
    "RBHD": (-0.07, 1.68, -0.10),
}

#: HDM05/CMU names for the four pelvis markers (the waist belt), in Plug-in Gait order.
HDM05_PELVIS = {"LASI": "LFWT", "RASI": "RFWT", "LPSI": "LBWT", "RPSI": "RBWT"}

CANONICAL_STANDING = {
    "root": (0.0, 0.95, 0.0),
    "neck": (0.0, 1.48, 0.0),
    "head": (0.0, 1.65, 0.0),
    "lsho": (0.18, 1.44, 0.0),
    "lelb": (0.24, 1.18, 0.0),
    "lwri": (0.25, 0.93, 0.0),
    "rsho": (-0.18, 1.44, 0.0),
    "relb": (-0.24, 1.18, 0.0),
    "rwri": (-0.25, 0.93, 0.0),
    "lhip": (0.09, 0.93, 0.0),
    "lknee": (0.10, 0.52, 0.0),
    "lank": (0.10, 0.09, 0.0),
    "rhip": (-0.09, 0.93, 0.0),
    "rknee": (-0.10, 0.52, 0.0),
    "rank": (-0.10, 0.09, 0.0),
}


def moving(
    standing: dict[str, tuple[float, float, float]],
    n_frames: int,
    *,
    velocity: tuple[float, float, float] = (0.0, 0.0, 1.2),
    fps: float = 100.0,
    bob_m: float = 0.0,
) -> dict[str, np.ndarray]:
    """Trajectories (n_frames, 3), Y-up metres: the pose translated at constant velocity.

    With ``bob_m = 0`` every trajectory is linear in time, so gap filling is exact.
    """
    t = np.arange(n_frames) / fps
    shift = t[:, None] * np.asarray(velocity)[None, :]
    shift[:, 1] += bob_m * np.sin(2 * np.pi * 1.5 * t)
    return {k: np.asarray(v, dtype=float)[None, :] + shift for k, v in standing.items()}


def y_up_to_z_up(xyz: np.ndarray) -> np.ndarray:
    """The inverse of the reader's Z-up -> Y-up rotation: (x, y, z) -> (x, -z, y)."""
    return np.stack([xyz[..., 0], -xyz[..., 2], xyz[..., 1]], axis=-1)


def write_c3d(
    trajectories: dict[str, np.ndarray],
    *,
    fps: float = 100.0,
    units: str = "mm",
    scale_to_units: float = 1000.0,
    z_up: bool = True,
    missing: dict[str, np.ndarray] | None = None,
    point_scale: float = -1.0,
    n_analog: int = 0,
) -> bytes:
    """Encode Y-up metre trajectories as a C3D file through py-c3d's writer.

    Parameters
    ----------
    trajectories : label -> (n_frames, 3) positions in metres, Y-up.
    units : the POINT:UNITS string written; ``scale_to_units`` converts metres to it.
    z_up : store the coordinates Z-up (as most C3D files are).
    missing : label -> boolean mask (n_frames,) of samples written as invalid (residual -1).
    point_scale : negative for float storage, positive for int16 storage with that scale.
    n_analog : analog channels per frame (filled with zeros), to exercise frame layouts.
    """
    labels = list(trajectories)
    n_frames = len(next(iter(trajectories.values())))
    xyz = np.stack([trajectories[k] for k in labels], axis=1) * scale_to_units
    if z_up:
        xyz = y_up_to_z_up(xyz)
    writer = c3d.Writer(
        point_rate=fps,
        analog_rate=fps if n_analog else 0.0,
        point_scale=point_scale,
        point_units=units.ljust(4),
    )
    writer.set_point_labels(labels)
    if n_analog:
        writer.set_analog_labels([f"A{i}" for i in range(n_analog)])
    frames = []
    for f in range(n_frames):
        points = np.zeros((len(labels), 5), dtype=np.float32)
        points[:, :3] = xyz[f]
        points[:, 3] = 0.0  # residual 0: a valid (modelled) sample
        for k, mask in (missing or {}).items():
            if mask[f]:
                points[labels.index(k), :3] = 0.0
                points[labels.index(k), 3] = -1.0
        analog = np.zeros((n_analog, 1), dtype=np.float32)
        frames.append((points, analog))
    writer.add_frames(frames)
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        writer.write(buf)
    return buf.getvalue()


def virtual_markers(motion, *, pelvis: str = "pig") -> dict[str, np.ndarray]:
    """Plug-in Gait style markers (Y-up metres) rigidly attached to a synthetic motion's segments.

    Markers sit where the reader's joint-centre rules invert exactly for the hips (Harrington),
    wrists, neck and head, and approximately (lateral offsets turned with the limb) for knees,
    ankles, elbows and shoulders. ``pelvis``: ``"pig"`` (ASIS/PSIS), ``"sacr"`` (ASIS + SACR) or
    ``"hdm05"`` (LFWT RFWT LBWT RBWT).
    """
    from kinemetric.synth import JOINT_NAMES

    j = {n: i for i, n in enumerate(JOINT_NAMES)}
    pos, rot = motion._fk  # world positions and orientations of every joint

    def attach(joint: str, frame_joint: str, offset) -> np.ndarray:
        return pos[:, j[joint]] + rot[:, j[frame_joint]] @ np.asarray(offset, dtype=float)

    skel = motion.skeleton
    hip = skel.offsets[j["LeftUpLeg"]]  # left hip centre in the pelvis (Hips) frame
    lateral = hip[0]
    width = (lateral - 0.0073) / 0.33
    depth = 0.16
    ap, vertical = -0.24 * depth - 0.0099, -0.30 * width - 0.0109
    origin = hip - np.array([lateral, vertical, ap])  # mid-ASIS in the Hips frame
    ex, ez = np.array([1.0, 0, 0]), np.array([0, 0, 1.0])
    pelvis_points = {
        "LASI": origin + 0.5 * width * ex,
        "RASI": origin - 0.5 * width * ex,
        "LPSI": origin - depth * ez + 0.045 * ex,
        "RPSI": origin - depth * ez - 0.045 * ex,
    }
    markers = {k: attach("Hips", "Hips", v) for k, v in pelvis_points.items()}
    if pelvis == "sacr":
        markers["SACR"] = 0.5 * (markers.pop("LPSI") + markers.pop("RPSI"))
    elif pelvis == "hdm05":
        markers = {HDM05_PELVIS[k]: v for k, v in markers.items()}
    for side, sign in (("L", 1.0), ("R", -1.0)):
        s = "Left" if side == "L" else "Right"
        markers[f"{side}KNE"] = attach(f"{s}Leg", f"{s}UpLeg", (sign * 0.057, 0, 0))
        markers[f"{side}ANK"] = attach(f"{s}Foot", f"{s}Leg", (sign * 0.042, 0, 0))
        markers[f"{side}ELB"] = attach(f"{s}ForeArm", f"{s}Arm", (sign * 0.042, 0, 0))
        markers[f"{side}WRA"] = attach(f"{s}Hand", f"{s}ForeArm", (0, 0, 0.02))
        markers[f"{side}WRB"] = attach(f"{s}Hand", f"{s}ForeArm", (0, 0, -0.02))
        markers[f"{side}SHO"] = attach(f"{s}Arm", f"{s}Shoulder", (0, 0.05, 0))
        markers[f"{side}FHD"] = attach("Head", "Head", (sign * 0.07, 0.0, 0.09))
        markers[f"{side}BHD"] = attach("Head", "Head", (sign * 0.07, 0.0, -0.09))
        markers[f"{side}TOE"] = attach(f"{s}ToeBase", f"{s}ToeBase", (0, 0, 0.03))
    markers["C7"] = attach("Neck", "Spine1", (0, 0, -0.08))
    markers["CLAV"] = attach("Neck", "Spine1", (0, 0, 0.08))
    markers["T10"] = attach("Spine1", "Spine", (0, 0, -0.12))
    return markers
