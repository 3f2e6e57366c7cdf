"""Rotation matrices for all frames at once, shared by the BVH and ASF/AMC readers and writers.

Conventions: column vectors, right-handed axes, angles in radians. A rotation "order" is a string
of axis letters such as ``"ZXY"``; :func:`euler_matrices` returns the product of the per-axis
matrices in that order, ``R = R_Z @ R_X @ R_Y``, which is how BVH applies its channels (the first
channel listed is the outermost rotation) and how an ASF ``XYZ`` axis order is applied once the
caller reverses it (see :mod:`kinemetric.io.asfamc`).
"""

from __future__ import annotations

import warnings

import numpy as np

__all__ = ["axis_rotation", "euler_angles", "euler_matrices"]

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
    angles_rad : ndarray of shape (..., len(order))
        Angle about each axis of ``order``, in radians, last-axis column ``i`` for ``order[i]``.
        The leading shape is typically (n_frames,) or (n_frames, n_joints).
    order : str
        Axis letters, e.g. ``"ZXY"``; repeated axes are allowed; ``""`` gives the identity.

    Returns
    -------
    ndarray of shape (..., 3, 3)
        ``R = R(order[0]) @ R(order[1]) @ ...`` for each leading index.

    Notes
    -----
    The product is formed entry by entry on whole arrays, skipping the zeros and ones of the
    axis rotations, which is several times faster than batched 3x3 ``matmul``.

    Examples
    --------
    >>> import numpy as np
    >>> r = euler_matrices(np.array([[np.pi / 2, np.pi / 2]]), "ZX")
    >>> np.round(r[0] @ np.array([0.0, 1.0, 0.0]), 12).tolist()
    [-0.0, 0.0, 1.0]
    """
    angles = np.asarray(angles_rad, dtype=np.float64)
    lead = angles.shape[:-1]
    if angles.shape[-1] != len(order):
        raise ValueError(f"angles have {angles.shape[-1]} columns for order {order!r}")
    product: list[list[np.ndarray | float]] = [
        [1.0 if i == j else 0.0 for j in range(3)] for i in range(3)
    ]
    for column, axis in enumerate(order):
        product = _times(product, _axis_entries(axis, angles[..., column]))
    out = np.empty((*lead, 3, 3))
    for i in range(3):
        for j in range(3):
            out[..., i, j] = product[i][j]
    return out


def euler_angles(matrices: np.ndarray, order: str) -> np.ndarray:
    """Decompose rotation matrices into angles about the axes of ``order``, for the writers.

    Parameters
    ----------
    matrices : ndarray of shape (n, 3, 3)
        Rotation matrices.
    order : str
        Three axis letters; upper case gives ``R = R(order[0]) @ R(order[1]) @ R(order[2])``
        (the inverse of :func:`euler_matrices`, BVH channels), lower case the extrinsic
        decomposition ``R = R(order[2]) @ R(order[1]) @ R(order[0])`` with the angles in the
        order of ``order`` (an ASF ``XYZ`` axis order is ``"xyz"``).

    Returns
    -------
    ndarray of shape (n, 3)
        Angles in radians, column ``i`` about ``order[i]``; at gimbal lock one of the valid
        decompositions.

    Examples
    --------
    >>> import numpy as np
    >>> r = euler_matrices(np.array([[0.1, 0.2, 0.3]]), "ZXY")
    >>> np.round(euler_angles(r, "ZXY"), 12).tolist()
    [[0.1, 0.2, 0.3]]
    """
    from scipy.spatial.transform import Rotation  # lazy: the readers never need it

    with warnings.catch_warnings():  # gimbal lock still gives an exact decomposition
        warnings.simplefilter("ignore", UserWarning)
        return Rotation.from_matrix(matrices).as_euler(order)


def _axis_entries(axis: str, angle: np.ndarray) -> list[list[np.ndarray | float]]:
    c, s = np.cos(angle), np.sin(angle)
    i = _AXIS_INDEX[axis.upper()]
    j, k = (i + 1) % 3, (i + 2) % 3
    m: list[list[np.ndarray | float]] = [[0.0] * 3 for _ in range(3)]
    m[i][i] = 1.0
    m[j][j] = c
    m[k][k] = c
    m[j][k] = -s
    m[k][j] = s
    return m


def _times(a: list[list], b: list[list]) -> list[list]:
    """3x3 product of matrices whose entries are arrays or the constants 0.0 and 1.0."""
    out: list[list] = [[0.0] * 3 for _ in range(3)]
    for i in range(3):
        for j in range(3):
            total: np.ndarray | float = 0.0
            for m in range(3):
                x, y = a[i][m], b[m][j]
                if isinstance(x, float) and x == 0.0 or isinstance(y, float) and y == 0.0:
                    continue
                if isinstance(x, float) and x == 1.0:
                    term = y
                elif isinstance(y, float) and y == 1.0:
                    term = x
                else:
                    term = x * y
                total = term if isinstance(total, float) and total == 0.0 else total + term
            out[i][j] = total
    return out
