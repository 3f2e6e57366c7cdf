"""Clip descriptors: one fixed-length vector per clip, built from named blocks.

The paper's VGPD (METHOD.md sec 4) is the variance over time of each GPD feature. By construction
it cannot see where the body travels relative to its own facing (GPD is translation- and
heading-invariant), the mean pose, nor time order: walking forward, backward, left and right give
nearly the same vector, and a motion and its time reversal give exactly the same one. A
:class:`Descriptor` is an ordered list of blocks, each a fixed number of per-clip values:

==============  =====  ====================================================================
block           size   values
==============  =====  ====================================================================
``vgpd``        1683   the paper's VGPD: variance over time of each raw GPD feature
``pose_mean``   1683   mean over time of each raw GPD feature (the mean pose)
``root_motion``   19   root trajectory in the body frame (:data:`ROOT_MOTION_FEATURES`), in body
                       sizes and radians per second: signed forward / lateral / vertical speed,
                       yaw rate, height, their spread, net displacement and turn, direction of
                       travel relative to the chest's facing
``joint_speed``   45   per joint, in the body frame: mean and spread of speed, mean acceleration
``order``        225   temporal pyramid: the mean of the 45 body-frame joint coordinates (GPD
                       ``J_c``) over each half and each third of the clip, minus the clip's mean
==============  =====  ====================================================================

Two descriptors are defined (:data:`DESCRIPTORS`):

- ``vgpd``: the ``vgpd`` block alone, normalised exactly as METHOD.md sec 3 says (the paper's mode,
  kept for comparison);
- ``motion`` (the default, :data:`DEFAULT_DESCRIPTOR`): all five blocks. The choice of blocks and
  weights is measured on the dev set (docs/RESULTS.md, "The clip descriptor").

Normalisation (:func:`fit_descriptor_scale`) is a per-feature multiplicative scale fitted on the
training clips, so a stored model stays ``components`` and ``feature_scale`` and the frames are
never needed again:

1. per feature, by the block's kind: ``variance`` blocks are scaled by ``1 / (M - m)^2`` and
   ``linear`` blocks (means of GPD features) by ``1 / (M - m)``, with ``m``, ``M`` the normalisation
   range of the underlying GPD feature fitted on the clips' sketches (``global_robust``:
   percentiles 0.1 and 99.9 over all training frames); ``robust`` blocks by the inverse of the
   10-90 % inter-quantile range of the feature over the training clips (or its standard deviation,
   when larger);
2. per block (every block with a ``weight``): the block is multiplied by
   ``sqrt(weight / total variance)``, so that its expected share of a squared Euclidean distance
   between two training clips is ``weight / sum(weights)``, whatever its number of features.

An offset per feature (the ``- m`` of the map to [0, 1]) does not change a Euclidean distance, so
only the scale is kept.

Examples
--------
>>> get_descriptor("vgpd").key, get_descriptor("vgpd").n_features
('vgpd@1', 1683)
>>> d = get_descriptor(DEFAULT_DESCRIPTOR)
>>> d.key, d.n_features
('motion@1', 3655)
>>> [b.name for b in d.blocks]
['vgpd', 'pose_mean', 'root_motion', 'joint_speed', 'order']
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from kinemetric.features.gpd import (
    _SHOULDERS_FIRST,
    N_GPD_FEATURES,
    N_JOINTS,
    _heading,
    block_slice,
)
from kinemetric.features.normalize import MIN_RANGE, NORM_MODES, fit_scale
from kinemetric.features.stats import PYRAMID_LEVELS, FrameStatistics

__all__ = [
    "BLOCK_KINDS",
    "DEFAULT_DESCRIPTOR",
    "DESCRIPTORS",
    "ROOT_MOTION_FEATURES",
    "Block",
    "Descriptor",
    "compute_descriptor",
    "fit_descriptor_scale",
    "get_descriptor",
    "joint_speed_block",
    "root_motion_block",
]

#: How a block's features are scaled (see the module docstring).
BLOCK_KINDS = ("variance", "linear", "robust")

#: Names of the ``root_motion`` values, in order. Speeds are in body sizes per second, angles in
#: radians (per second for rates); "forward" and "lateral" (positive to the body's left) are in
#: each frame's own body frame (the hip line's, as GPD's), "net" values in the body frame of the
#: first frame. ``travel_direction_cos`` / ``_sin`` are those of the mean velocity's angle to the
#: chest's facing (the shoulder line), faded to 0 below a walking speed.
ROOT_MOTION_FEATURES: tuple[str, ...] = (
    "forward_speed_mean",
    "lateral_speed_mean",
    "vertical_speed_mean",
    "yaw_rate_mean",
    "height_mean",
    "forward_speed_std",
    "lateral_speed_std",
    "vertical_speed_std",
    "yaw_rate_std",
    "height_std",
    "net_forward_per_s",
    "net_lateral_per_s",
    "net_turn_per_s",
    "horizontal_speed_mean",
    "abs_yaw_rate_mean",
    "height_range",
    "travel_direction_cos",
    "travel_direction_sin",
    "turn_per_body_size",
)

# The direction of travel fades in linearly between these mean horizontal speeds (body sizes / s,
# H ~ 1.5 m: 0.22 and 0.52 m/s): an in-place motion has none, and its sign would be noise. The dev
# set's in-place classes drift at most 0.13 (median over a class), its slowest walks go 0.45. A
# fade from 0 to 0.2 gave a shuffle at 0.1 half its noisy direction (leave-one-out Euclidean
# R-precision 0.676 -> 0.684 with this one on the hip line, docs/RESULTS.md; fades 0.1-0.3 to
# 0.2-0.4 all measure within 0.005).
_TRAVEL_FADE_SPEEDS = (0.15, 0.35)
# A path shorter than this (body sizes) counts as this long for the turn per distance.
_MIN_PATH = 0.5
# A block whose total variance over the training clips is below this carries no information.
_MIN_BLOCK_VARIANCE = 1e-24
# A robust feature whose 10-90 % range is below this is constant on the training clips.
_MIN_SPREAD = 1e-12

_J_C = block_slice("J_c")
_ROOT, _LANK, _RANK = 0, 11, 14


@dataclass(frozen=True)
class Block:
    """One named part of a descriptor.

    Attributes
    ----------
    name : str
        Block name (``vgpd``, ``pose_mean``, ``root_motion``, ``joint_speed``, ``order``).
    size : int
        Number of values.
    kind : {"variance", "linear", "robust"}
        How its features are scaled (module docstring).
    weight : float or None
        Its share of the squared distance before learning; None keeps the per-feature scale alone
        (the ``vgpd`` descriptor, METHOD.md's normalisation exactly).
    """

    name: str
    size: int
    kind: str
    weight: float | None

    def __post_init__(self) -> None:
        if self.kind not in BLOCK_KINDS:
            raise ValueError(f"block {self.name!r}: kind={self.kind!r} is not one of {BLOCK_KINDS}")
        if self.weight is not None and not (math.isfinite(self.weight) and self.weight > 0):
            raise ValueError(f"block {self.name!r}: weight={self.weight!r} must be positive")

    def gpd_columns(self) -> np.ndarray | None:
        """GPD feature behind each value of a ``variance`` or ``linear`` block (None otherwise)."""
        if self.name in ("vgpd", "pose_mean"):
            return np.arange(N_GPD_FEATURES)
        if self.name == "order":
            return np.tile(np.arange(_J_C.start, _J_C.stop), sum(PYRAMID_LEVELS))
        return None


_BLOCK_SIZES = {
    "vgpd": N_GPD_FEATURES,
    "pose_mean": N_GPD_FEATURES,
    "root_motion": len(ROOT_MOTION_FEATURES),
    "joint_speed": 3 * N_JOINTS,
    "order": (_J_C.stop - _J_C.start) * sum(PYRAMID_LEVELS),
}


@dataclass(frozen=True)
class Descriptor:
    """A named, versioned clip descriptor: an ordered tuple of blocks.

    Attributes
    ----------
    name : str
        Descriptor name.
    version : int
        Bumped whenever the values or their order change: vectors of two versions are not
        comparable.
    blocks : tuple of Block
        In vector order.
    """

    name: str
    version: int
    blocks: tuple[Block, ...]

    def __post_init__(self) -> None:
        for b in self.blocks:
            if _BLOCK_SIZES.get(b.name) != b.size:
                raise ValueError(
                    f"block {b.name!r} has {_BLOCK_SIZES.get(b.name)} values, not {b.size}"
                )

    @property
    def key(self) -> str:
        """``"name@version"``: what a stored vector and a model record."""
        return f"{self.name}@{self.version}"

    @property
    def n_features(self) -> int:
        """Length of the vector."""
        return sum(b.size for b in self.blocks)

    def block_slices(self) -> dict[str, slice]:
        """Block name -> its columns in the vector."""
        out, start = {}, 0
        for b in self.blocks:
            out[b.name] = slice(start, start + b.size)
            start += b.size
        return out

    def to_dict(self) -> dict[str, object]:
        """Plain, JSON-able description (recorded with every model)."""
        return {
            "name": self.name,
            "version": self.version,
            "key": self.key,
            "n_features": self.n_features,
            "blocks": [
                {"name": b.name, "size": b.size, "kind": b.kind, "weight": b.weight}
                for b in self.blocks
            ],
        }


#: Every descriptor, by name.
DESCRIPTORS: Mapping[str, Descriptor] = MappingProxyType(
    {
        "vgpd": Descriptor("vgpd", 1, (Block("vgpd", N_GPD_FEATURES, "variance", None),)),
        "motion": Descriptor(
            "motion",
            1,
            (
                Block("vgpd", N_GPD_FEATURES, "variance", 1.0),
                Block("pose_mean", N_GPD_FEATURES, "linear", 1.0),
                Block("root_motion", len(ROOT_MOTION_FEATURES), "robust", 2.0),
                Block("joint_speed", 3 * N_JOINTS, "robust", 0.6),
                Block("order", _BLOCK_SIZES["order"], "linear", 0.3),
            ),
        ),
    }
)

#: The descriptor the CLI, the evaluation and the service use unless told otherwise.
DEFAULT_DESCRIPTOR = "motion"


def get_descriptor(name: str | Descriptor) -> Descriptor:
    """Look a descriptor up by name or ``"name@version"``.

    Parameters
    ----------
    name : str or Descriptor
        ``"motion"``, ``"motion@1"``, ... (a Descriptor is returned as it is).

    Returns
    -------
    Descriptor

    Raises
    ------
    ValueError
        For an unknown name, or a version other than the current one (its vectors cannot be
        computed any more: reindex the clips).
    """
    if isinstance(name, Descriptor):
        return name
    if not isinstance(name, str):
        raise ValueError(f"descriptor={name!r} must be a name such as {DEFAULT_DESCRIPTOR!r}")
    base, _, version = name.partition("@")
    desc = DESCRIPTORS.get(base)
    if desc is None:
        raise ValueError(
            f"unknown descriptor {name!r}; known descriptors: {', '.join(sorted(DESCRIPTORS))}"
        )
    if version and version != str(desc.version):
        raise ValueError(
            f"descriptor {name!r}: this version computes {desc.key} only (reindex the clips)"
        )
    return desc


# Per frame the horizontal left axis (ax, az) and forward axis (fx, fz), each (n_frames,).
_Axes = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _body_axes(positions: np.ndarray, pairs: tuple[tuple[int, int], ...] | None = None) -> _Axes:
    """Per frame the horizontal left axis ``(ax, az)`` and forward axis ``(fx, fz)``.

    The hip line's (GPD's body frame), or that of the joint ``pairs`` tried in order.
    """
    ax, az = _heading(positions) if pairs is None else _heading(positions, pairs)
    return ax, az, -az, ax


def _travel_direction(v: np.ndarray, chest: _Axes) -> tuple[np.ndarray, np.ndarray]:
    """Cosine and sine of the mean horizontal velocity's angle to the chest's facing, faded.

    The chest (shoulder line) rather than the hips: a walk to one side with the chest kept to the
    front, as actors play it, travels 26 +- 3 degrees off the shoulder line's facing but only
    14 +- 4 off the hip line's (dev set, ``walk_left``; ``walk`` 1 +- 3 either way), since the hips
    turn with the legs. ``v`` is ``(..., n_frames, 3)``, ``chest`` the shoulder-line axes
    (:func:`_body_axes` with ``_SHOULDERS_FIRST``), each ``(..., n_frames)``; the results have the
    leading shape.
    """
    ax, az, fx, fz = chest
    mean_f = (v[..., 0] * fx + v[..., 2] * fz).mean(axis=-1)
    mean_l = (v[..., 0] * ax + v[..., 2] * az).mean(axis=-1)
    return _faded_direction(mean_f, mean_l)


def _faded_direction(mean_f: np.ndarray, mean_l: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cosine and sine of the mean velocity ``(mean_f, mean_l)``, faded in by its speed."""
    travel = np.hypot(mean_f, mean_l)
    lo, hi = _TRAVEL_FADE_SPEEDS
    fade = np.clip((travel - lo) / (hi - lo), 0.0, 1.0)
    moving = fade > 0.0
    ratio = np.where(moving, fade / np.where(moving, travel, 1.0), 0.0)
    return mean_f * ratio, mean_l * ratio


def root_motion_block(positions: np.ndarray, body_size: float, fps: float) -> np.ndarray:
    """Root trajectory in the body frame (:data:`ROOT_MOTION_FEATURES`).

    Parameters
    ----------
    positions : ndarray of shape (n_frames, 15, 3)
        Canonical joints in metres, Y-up, ``n_frames >= 2``.
    body_size : float
        H in metres (lengths are divided by it).
    fps : float
        Frame rate of ``positions``.

    Returns
    -------
    ndarray of shape (19,)
        float64; mirror images flip the sign of the lateral and turning values, a time reversal
        that of every velocity.
    """
    p = np.asarray(positions, dtype=np.float64)
    return _root_motion(p, body_size, fps, _body_axes(p))


def _root_motion(
    p: np.ndarray, body_size: float, fps: float, axes: _Axes, chest: _Axes | None = None
) -> np.ndarray:
    """:func:`root_motion_block` of float64 ``p`` with its hip-line axes (:func:`_body_axes`).

    ``p`` may have leading batch axes, ``(..., n_frames, 15, 3)``, with ``axes`` and ``chest``
    (the shoulder-line axes, computed from ``p`` when None; a batch must pass them) each
    ``(..., n_frames)``: the result is then ``(..., 19)``, every clip of the batch computed on its
    own frames (the windows of :mod:`kinemetric.features.windows`).
    """
    n = p.shape[-3]
    ax, az, fx, fz = axes
    root = p[..., _ROOT, :]  # (..., n, 3)
    v = np.gradient(root, axis=-2) * (fps / body_size)  # (..., n, 3) body sizes / s
    forward = v[..., 0] * fx + v[..., 2] * fz
    lateral = v[..., 0] * ax + v[..., 2] * az
    vertical = v[..., 1]
    yaw = np.unwrap(np.arctan2(az, ax), axis=-1)
    yaw_rate = np.gradient(yaw, axis=-1) * fps
    feet = np.minimum(p[..., _LANK, 1], p[..., _RANK, 1])
    height = (root[..., 1] - feet) / body_size
    duration = n / fps
    d = root[..., -1, :] - root[..., 0, :]
    net_forward = (d[..., 0] * fx[..., 0] + d[..., 2] * fz[..., 0]) / body_size / duration
    net_lateral = (d[..., 0] * ax[..., 0] + d[..., 2] * az[..., 0]) / body_size / duration
    speed = np.hypot(forward, lateral)
    mean_f, mean_l = forward.mean(axis=-1), lateral.mean(axis=-1)
    cos_t, sin_t = _travel_direction(v, _body_axes(p, _SHOULDERS_FIRST) if chest is None else chest)
    path = speed.sum(axis=-1) / fps
    turn = yaw[..., -1] - yaw[..., 0]
    return np.stack(
        [
            mean_f,
            mean_l,
            vertical.mean(axis=-1),
            yaw_rate.mean(axis=-1),
            height.mean(axis=-1),
            forward.std(axis=-1),
            lateral.std(axis=-1),
            vertical.std(axis=-1),
            yaw_rate.std(axis=-1),
            height.std(axis=-1),
            net_forward,
            net_lateral,
            turn / duration,
            speed.mean(axis=-1),
            np.abs(yaw_rate).mean(axis=-1),
            height.max(axis=-1) - height.min(axis=-1),
            cos_t,
            sin_t,
            turn / np.maximum(path, _MIN_PATH),
        ],
        axis=-1,
    )


def joint_speed_block(positions: np.ndarray, body_size: float, fps: float) -> np.ndarray:
    """Per joint speed and acceleration in the body frame.

    Parameters
    ----------
    positions : ndarray of shape (n_frames, 15, 3)
        Canonical joints in metres, Y-up, ``n_frames >= 2``.
    body_size : float
        H in metres.
    fps : float
        Frame rate of ``positions``.

    Returns
    -------
    ndarray of shape (45,)
        Mean speed of the 15 joints (body sizes / s), then the standard deviation of their speed,
        then their mean acceleration magnitude (body sizes / s^2), each relative to the root in
        the frame's own body frame.
    """
    p = np.asarray(positions, dtype=np.float64)
    return _joint_speed(p, body_size, fps, _body_axes(p))


def _joint_speed(p: np.ndarray, body_size: float, fps: float, axes: _Axes) -> np.ndarray:
    """:func:`joint_speed_block` of float64 ``p`` with its hip-line axes (:func:`_body_axes`).

    As :func:`_root_motion`, ``p`` may have leading batch axes (result ``(..., 45)``).
    """
    return _joint_speed_of_body(_body_coordinates(p, axes), body_size, fps)


def _body_coordinates(p: np.ndarray, axes: _Axes) -> np.ndarray:
    """Joints relative to the root in each frame's own body frame, ``(..., n_frames, 15, 3)``."""
    ax, az, fx, fz = axes
    q = p - p[..., :1, :]
    return np.stack(
        [
            q[..., 0] * ax[..., None] + q[..., 2] * az[..., None],
            q[..., 1],
            q[..., 0] * fx[..., None] + q[..., 2] * fz[..., None],
        ],
        axis=-1,
    )  # (..., n, 15, 3) body-frame coordinates


def _joint_speed_of_body(body: np.ndarray, body_size: float, fps: float) -> np.ndarray:
    """Compute the ``joint_speed`` values of body-frame joints ``(..., n_frames, 15, 3)``."""
    vel = np.gradient(body, axis=-3) * (fps / body_size)
    speed = np.linalg.norm(vel, axis=-1)  # (..., n, 15)
    acc = np.linalg.norm(np.gradient(vel, axis=-3) * fps, axis=-1)
    return np.concatenate([speed.mean(axis=-2), speed.std(axis=-2), acc.mean(axis=-2)], axis=-1)


def compute_descriptor(
    descriptor: str | Descriptor,
    stats: FrameStatistics,
    positions: np.ndarray,
    body_size: float,
    fps: float,
) -> np.ndarray:
    """Assemble a clip's raw descriptor vector from its frame statistics and joints.

    Parameters
    ----------
    descriptor : str or Descriptor
        Which descriptor.
    stats : FrameStatistics
        The clip's GPD summaries (:func:`~kinemetric.features.stats.frame_statistics`), on the same
        (resampled) frames as ``positions``.
    positions : ndarray of shape (n_frames, 15, 3)
        The canonical joints those statistics came from, metres, Y-up.
    body_size : float
        H in metres (the same scale as the statistics' lengths when body-size scaled).
    fps : float
        Frame rate of ``positions``.

    Returns
    -------
    ndarray of shape (descriptor.n_features,)
        float64 raw values (unnormalised), blocks in the descriptor's order.
    """
    desc = get_descriptor(descriptor)
    p = np.asarray(positions, dtype=np.float64)
    axes = None  # the hip-line axes, computed once for the two blocks that use them
    parts = []
    for block in desc.blocks:
        if block.name == "vgpd":
            parts.append(stats.variance)
        elif block.name == "pose_mean":
            parts.append(stats.mean)
        elif block.name in ("root_motion", "joint_speed"):
            axes = _body_axes(p) if axes is None else axes
            block_fn = _root_motion if block.name == "root_motion" else _joint_speed
            parts.append(block_fn(p, body_size, fps, axes))
        else:  # order
            parts.append((stats.segment_means[:, _J_C] - stats.mean[_J_C]).ravel())
    return np.concatenate(parts).astype(np.float64, copy=False)


def _robust_scale(values: np.ndarray) -> np.ndarray:
    # The 10-90 % range, but never below the standard deviation: a feature that is ~0 for most
    # clips and large for a few (the turn of an in-place turn) must not be blown up by a tiny
    # range and then dominate every distance.
    lo, hi = np.percentile(values, [10.0, 90.0], axis=0)
    spread = np.maximum(hi - lo, values.std(axis=0))
    ok = spread >= _MIN_SPREAD + 1e-12 * np.abs(values).max(axis=0, initial=0.0)
    return np.where(ok, 1.0 / np.where(ok, spread, 1.0), 0.0)


def fit_descriptor_scale(
    descriptor: str | Descriptor,
    X: np.ndarray,
    frame_sketches: np.ndarray | None,
    frame_counts: np.ndarray | None,
    norm: str = "global_robust",
) -> np.ndarray:
    """Fit the per-feature scale of a descriptor on training clips.

    Parameters
    ----------
    descriptor : str or Descriptor
        Which descriptor ``X`` holds.
    X : ndarray of shape (n_clips, n_features)
        Raw descriptor vectors of the training clips.
    frame_sketches : ndarray of shape (n_clips, n_levels, 1683) or None
        Their GPD sketches (``global_robust`` needs them; without them the GPD-based blocks are
        taken as normalised already, as the learners do).
    frame_counts : ndarray of shape (n_clips,) or None
        Frames behind each sketch.
    norm : {"global_robust", "theoretical", "none"}, default "global_robust"
        The GPD normalisation (METHOD.md sec 3); ``"none"`` gives a scale of ones for every block.

    Returns
    -------
    ndarray of shape (n_features,)
        float64, finite, ``>= 0``; the normalised vector is ``X * scale``. For ``vgpd`` it equals
        :func:`kinemetric.features.normalize.fit_scale`'s scale.

    Raises
    ------
    ValueError
        For an unknown descriptor or norm, or inputs of the wrong shapes.
    """
    desc = get_descriptor(descriptor)
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != desc.n_features:
        raise ValueError(
            f"X has shape {X.shape}, expected (n_clips, {desc.n_features}) for {desc.key}"
        )
    if norm not in NORM_MODES:
        raise ValueError(f"norm={norm!r} must be one of {NORM_MODES}")
    if norm == "none":
        return np.ones(desc.n_features)
    if norm == "global_robust" and frame_sketches is None:
        width = np.ones(N_GPD_FEATURES)  # already normalised: the GPD range is [0, 1]
    else:
        if frame_sketches is not None:
            sk = np.asarray(frame_sketches)
            if sk.ndim != 3 or sk.shape[0] != X.shape[0] or sk.shape[2] != N_GPD_FEATURES:
                raise ValueError(
                    f"frame_sketches has shape {sk.shape}, expected "
                    f"({X.shape[0]}, n_levels, {N_GPD_FEATURES})"
                )
        _, lo, hi = fit_scale(frame_sketches, frame_counts, norm)
        width = np.asarray(hi, dtype=np.float64) - np.asarray(lo, dtype=np.float64)
    ok = width >= MIN_RANGE
    safe = np.where(ok, width, 1.0)
    inv_width = np.where(ok, 1.0 / safe, 0.0)
    inv_width2 = np.where(ok, 1.0 / safe**2, 0.0)  # exactly normalize.scale_from_range
    scale = np.empty(desc.n_features)
    for block, cols in zip(desc.blocks, desc.block_slices().values(), strict=True):
        gpd_cols = block.gpd_columns()
        if block.kind == "variance":
            s = inv_width2[gpd_cols]
        elif block.kind == "linear":
            s = inv_width[gpd_cols]
        else:
            s = _robust_scale(X[:, cols])
        if block.weight is not None:
            Z = X[:, cols] * s
            total = float(((Z - Z.mean(axis=0)) ** 2).sum(axis=1).mean()) if len(Z) > 1 else 0.0
            # Relative to the block's size: identical clips leave only round-off variance.
            floor = _MIN_BLOCK_VARIANCE + 1e-20 * float((Z**2).sum(axis=1).mean())
            s = s * (math.sqrt(block.weight / total) if total > floor else 0.0)
        scale[cols] = s
    if not np.all(np.isfinite(scale)):
        raise ValueError(f"the {desc.key} scale has non-finite values: the training data overflow")
    return scale
