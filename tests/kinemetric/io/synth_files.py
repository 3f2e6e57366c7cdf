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
