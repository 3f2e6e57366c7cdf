"""Helpers that build small motion files in memory for the io tests (no files on disk)."""

from __future__ import annotations

import numpy as np

from kinemetric.io.c3d import write_c3d as c3d_writer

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
    z_up: bool = True,
    missing: dict[str, np.ndarray] | None = None,
    point_scale: float = -1.0,
    n_analog: int = 0,
) -> bytes:
    """:func:`kinemetric.io.c3d.write_c3d` with test defaults; any 4-letter ``units`` label.

    A label the writer does not know (``"furl"``) is written over ``mm`` in the parameter
    section, so the reader's unit check can be tested.
    """
    known = units if units in ("mm", "cm", "m") else "mm"
    data = c3d_writer(
        trajectories,
        fps=fps,
        units=known,
        up_axis="z" if z_up else "y",
        missing=missing,
        point_scale=point_scale,
        analog_channels=n_analog,
    )
    if known != units:
        data_start = 512 * (data[16] + 256 * data[17] - 1)  # header word 9: first data block
        at = data.find(b"mm  ", 512, data_start)
        data = data[:at] + units.ljust(4)[:4].encode() + data[at + 4 :]
    return data
