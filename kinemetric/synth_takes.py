"""Long takes made by chaining clips, with the ground truth of where each clip lies.

Segment search (:mod:`kinemetric.features.windows`) is evaluated on takes whose content is known:
:func:`chain_clips` joins clips (canonical joints, one frame rate) one after the other. Each next
clip is *root-aligned* to the take so far: turned about the vertical axis so that its hip line's
heading at its first frame equals the take's at the frame where the blend starts, and moved
horizontally so that its root lies on the take's root there (its height is kept). The two then
cross-fade over a blend of ``blend_s`` seconds (drawn per joint in ``[0.3, 0.5]`` by default),
the previous clip's weight going from 1 to 0: the root's height is mixed linearly and it travels
by the mixed steps of the two clips (the new clip going on from where the blend ends), and each bone
(joint minus parent, :data:`~kinemetric.io.skeleton.CANONICAL_PARENTS`) mixes its direction
(normalised) and its length, so limbs keep their length through the blend as a body's do. (Mixing
the joints' positions instead shrinks a limb that swings the other way: on the dev set's takes the
1st percentile of bone lengths in the blends was under half their median, a body no actor has.) A
:class:`TakePiece` gives each clip's range in the take, its frames including both blends.

:func:`synthetic_take` chains procedural motions of :mod:`kinemetric.synth` (every kind once,
in a seeded order), for tests that need no real data; ``bench/segments.py`` chains the dev set's
real clips.

Examples
--------
>>> take = synthetic_take(seed=0, kinds=("walk", "squat"), piece_s=(2.0, 2.0))
>>> [p.label for p in take.pieces]
['walk', 'squat']
>>> take.pieces[0].start_s, round(take.pieces[1].end_s, 3) == round(take.duration_s, 3)
(0.0, True)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from kinemetric.io.skeleton import CANONICAL_PARENTS
from kinemetric.synth import MOTION_KINDS, generate

__all__ = ["BLEND_S", "Take", "TakePiece", "blend_poses", "chain_clips", "synthetic_take"]

#: Range of a blend's length in seconds (drawn uniformly per joint between two clips).
BLEND_S: tuple[float, float] = (0.3, 0.5)

_ROOT, _LHIP, _RHIP = 0, 9, 12


@dataclass(frozen=True)
class TakePiece:
    """Where one chained clip lies in a take.

    Attributes
    ----------
    label : str
        The clip's class.
    start_s, end_s : float
        Its first frame's time and its last frame's end (``(last + 1) / fps``), seconds; a piece
        overlaps its neighbours by their blends.
    source : str
        What the clip was (a path, or a synthetic kind and seed).
    """

    label: str
    start_s: float
    end_s: float
    source: str


@dataclass(frozen=True, eq=False)
class Take:
    """A long take and its ground truth.

    Attributes
    ----------
    positions : ndarray of shape (n_frames, 15, 3)
        Canonical joints in metres, Y-up.
    fps : float
        Frame rate.
    pieces : tuple of TakePiece
        The chained clips, in time order.
    """

    positions: np.ndarray
    fps: float
    pieces: tuple[TakePiece, ...]

    @property
    def n_frames(self) -> int:
        """Frames in the take."""
        return int(self.positions.shape[0])

    @property
    def duration_s(self) -> float:
        """Length in seconds."""
        return self.n_frames / self.fps


def _yaw(frame: np.ndarray) -> float:
    """Heading angle about +Y of the hip line (left hip minus right hip) of one frame."""
    d = frame[_LHIP] - frame[_RHIP]
    return math.atan2(d[2], d[0])


def _aligned(clip: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``clip`` turned about +Y and moved horizontally so its first frame meets ``target``."""
    angle = _yaw(clip[0]) - _yaw(target)  # turn by -angle: the clip's heading becomes target's
    c, s = math.cos(angle), math.sin(angle)
    root0 = clip[0, _ROOT]
    rel = clip - root0
    out = np.empty_like(clip)
    # A rotation about +Y by -angle maps the hip direction (cos a, sin a) in (x, z) onto the
    # target's: x' = x c + z s, z' = -x s + z c.
    out[..., 0] = rel[..., 0] * c + rel[..., 2] * s
    out[..., 1] = clip[..., 1]
    out[..., 2] = -rel[..., 0] * s + rel[..., 2] * c
    out[..., 0] += target[_ROOT, 0]
    out[..., 2] += target[_ROOT, 2]
    return out


def blend_poses(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Mix two pose sequences bone by bone: ``b``'s weight is ``w`` at each frame.

    Parameters
    ----------
    a, b : ndarray of shape (n_frames, 15, 3)
        Canonical joints.
    w : ndarray of shape (n_frames,)
        Weight of ``b``, in [0, 1].

    Returns
    -------
    ndarray of shape (n_frames, 15, 3)
        The root mixed linearly; each bone's direction mixed and normalised, its length mixed
        linearly, joints placed from the root outwards. Where a bone points exactly the other
        way in ``b`` (no direction between), its mixed offset is used as it is.
    """
    wc = np.asarray(w, dtype=np.float64).reshape(-1, 1)
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), dtype=np.float64)
    out[:, 0] = (1.0 - wc) * a[:, 0] + wc * b[:, 0]
    for j, parent in enumerate(CANONICAL_PARENTS):
        if parent < 0:
            continue  # parents come before their children in the canonical order
        da, db = a[:, j] - a[:, parent], b[:, j] - b[:, parent]
        la = np.linalg.norm(da, axis=1, keepdims=True)
        lb = np.linalg.norm(db, axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            u = (1.0 - wc) * np.where(la > 0, da / la, 0.0) + wc * np.where(lb > 0, db / lb, 0.0)
        nu = np.linalg.norm(u, axis=1, keepdims=True)
        length = (1.0 - wc) * la + wc * lb
        mixed = (1.0 - wc) * da + wc * db
        ok = nu > 1e-9
        offset = np.where(ok, u / np.where(ok, nu, 1.0) * length, mixed)
        out[:, j] = out[:, parent] + offset
    return out


def chain_clips(
    clips: Sequence[np.ndarray],
    labels: Sequence[str],
    fps: float,
    *,
    seed: int = 0,
    blend_s: tuple[float, float] = BLEND_S,
    sources: Sequence[str] | None = None,
) -> Take:
    """Join clips into one take with root-aligned, cross-faded transitions.

    Parameters
    ----------
    clips : sequence of ndarray of shape (n_frames_i, 15, 3)
        Canonical joints of each clip, metres, Y-up, all at ``fps``.
    labels : sequence of str
        Class of each clip.
    fps : float
        Their frame rate.
    seed : int, default 0
        Seed of the blend lengths.
    blend_s : (float, float), default BLEND_S
        Range of a blend's length in seconds. A blend is never longer than half of either clip.
    sources : sequence of str, optional
        What each clip is (recorded in its :class:`TakePiece`).

    Returns
    -------
    Take
        Positions and pieces.

    Raises
    ------
    ValueError
        For no clips, mismatched lengths, a clip of fewer than 2 frames or of the wrong shape, or
        a bad blend range.
    """
    if not clips:
        raise ValueError("clips is empty: a take needs at least one clip")
    if len(labels) != len(clips) or (sources is not None and len(sources) != len(clips)):
        raise ValueError(f"{len(clips)} clips but {len(labels)} labels (or sources)")
    lo, hi = blend_s
    if not (0 <= lo <= hi and math.isfinite(hi)):
        raise ValueError(f"blend_s={blend_s!r} must be a range 0 <= lo <= hi")
    arrays = [np.asarray(c, dtype=np.float64) for c in clips]
    for i, c in enumerate(arrays):
        if c.ndim != 3 or c.shape[1:] != (15, 3) or c.shape[0] < 2:
            raise ValueError(f"clip {i} has shape {c.shape}, expected (n_frames >= 2, 15, 3)")
    rng = np.random.default_rng(seed)
    names = list(sources) if sources is not None else [f"clip{i}" for i in range(len(clips))]
    take = arrays[0].copy()
    pieces = [TakePiece(str(labels[0]), 0.0, take.shape[0] / fps, names[0])]
    for i in range(1, len(arrays)):
        nxt = arrays[i]
        blend = int(round(rng.uniform(lo, hi) * fps))
        blend = max(0, min(blend, arrays[i - 1].shape[0] // 2, nxt.shape[0] // 2))
        at = take.shape[0] - blend  # first frame of the blend
        moved = _aligned(nxt, take[at] if blend else take[-1])
        if blend:
            w = (np.arange(blend) + 1) / (blend + 1)  # the new clip's weight
            mixed = blend_poses(take[at:], moved[:blend], w)
            # The root travels by the mixed steps of the two (a mix of two positions running
            # apart would add their gap's change to the speed), and the new clip goes on from
            # where the blend left it.
            steps = (
                np.diff(take[at:, _ROOT, ::2], axis=0),
                np.diff(moved[:blend, _ROOT, ::2], axis=0),
            )
            path = np.zeros((blend, 2))
            path[1:] = np.cumsum((1.0 - w[1:, None]) * steps[0] + w[1:, None] * steps[1], axis=0)
            mixed[..., ::2] += (take[at, _ROOT, ::2] + path - mixed[:, _ROOT, ::2])[:, None, :]
            take[at:] = mixed
            moved = moved.copy()
            moved[..., ::2] += mixed[-1, _ROOT, ::2] - moved[blend - 1, _ROOT, ::2]
        take = np.concatenate([take, moved[blend:]])
        pieces.append(TakePiece(str(labels[i]), at / fps, take.shape[0] / fps, names[i]))
    return Take(take, float(fps), tuple(pieces))


def synthetic_take(
    seed: int = 0,
    *,
    kinds: Sequence[str] = MOTION_KINDS,
    piece_s: tuple[float, float] = (2.0, 5.0),
    fps: float = 30.0,
    blend_s: tuple[float, float] = BLEND_S,
) -> Take:
    """Chain one procedural motion of each kind, in a seeded order, into a take.

    Parameters
    ----------
    seed : int, default 0
        Seed of the order, of each motion (``seed * 1000 + i``), its length and the blends.
    kinds : sequence of str, default MOTION_KINDS
        Motion kinds of :mod:`kinemetric.synth`, one piece each.
    piece_s : (float, float), default (2.0, 5.0)
        Range of a piece's length in seconds.
    fps : float, default 30.0
        Frame rate of the motions.
    blend_s : (float, float), default BLEND_S
        Range of a blend's length.

    Returns
    -------
    Take
        Each piece's ``label`` is its kind, ``source`` ``"synth:<kind>:<seed>"``.
    """
    rng = np.random.default_rng(seed)
    order = [kinds[i] for i in rng.permutation(len(kinds))]
    clips, sources = [], []
    for i, kind in enumerate(order):
        n = max(2, int(round(rng.uniform(*piece_s) * fps)))
        motion_seed = seed * 1000 + i
        clips.append(generate(kind, seed=motion_seed, n_frames=n, fps=fps).canonical_positions())
        sources.append(f"synth:{kind}:{motion_seed}")
    return chain_clips(clips, order, fps, seed=seed, blend_s=blend_s, sources=sources)
