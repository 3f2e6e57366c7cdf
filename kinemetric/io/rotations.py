"""Rotation matrices built for all frames at once, shared by the BVH and ASF/AMC readers.

Conventions: column vectors, right-handed axes, angles in radians. A rotation "order" is a string
of axis letters such as ``"ZXY"``; :func:`euler_matrices` returns the product of the per-axis
matrices in that order, ``R = R_Z @ R_X @ R_Y``, which is how BVH applies its channels (the first
channel listed is the outermost rotation) and how an ASF ``XYZ`` axis order is applied once the
caller reverses it (see :mod:`kinemetric.io.asfamc`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["axis_rotation", "euler_matrices"]

_AXIS_INDEX = {"X": 0, "Y": 1, "Z": 2}


def axis_rotation(axis: str, angle_rad: np.ndarray) -> np.ndarray:
    """Rotation matrices about one coordinate axis.

    Parameters
    ----------
    axis : {"X", "Y", "Z"}
        The axis to rotate about (case-insensitive).
    angle_rad : ndarray of shape (n_frames,)
        Angles in radians, counter-clockwise when looking down the axis towards the origin.

    Returns
    -------
    ndarray of shape (n_frames, 3, 3)
        One rotation matrix per angle.

    Examples
    --------
    >>> import numpy as np
    >>> r = axis_rotation("Z", np.array([np.pi / 2]))
    >>> np.round(r[0] @ np.array([1.0, 0.0, 0.0]), 12).tolist()
    [0.0, 1.0, 0.0]
    """
    angle = np.asarray(angle_rad, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros((*angle.shape, 3, 3))
    i = _AXIS_INDEX[axis.upper()]
    j, k = (i + 1) % 3, (i + 2) % 3
    out[..., i, i] = 1.0
    out[..., j, j] = c
    out[..., k, k] = c
    out[..., j, k] = -s
    out[..., k, j] = s
    return out


def euler_matrices(angles_rad: np.ndarray, order: str) -> np.ndarray:
    """Compose per-axis rotations in the given order, for every frame at once.

    Parameters
    ----------
    angles_rad : ndarray of shape (n_frames, len(order))
        Angle about each axis of ``order``, in radians, column ``i`` for ``order[i]``.
    order : str
        Axis letters, e.g. ``"ZXY"``; repeated axes are allowed; ``""`` gives the identity.

    Returns
    -------
    ndarray of shape (n_frames, 3, 3)
        ``R = R(order[0]) @ R(order[1]) @ ...`` per frame.
    """
    angles = np.asarray(angles_rad, dtype=np.float64)
    n_frames = angles.shape[0]
    result = np.broadcast_to(np.eye(3), (n_frames, 3, 3)).copy()
    for column, axis in enumerate(order):
        result = result @ axis_rotation(axis, angles[:, column])
    return result
