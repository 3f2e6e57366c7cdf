"""Segment search: find a motion inside long takes (quality, latency, ingest cost).

    nice -n 10 .venv/bin/python -m bench.segments                  # quality, seeds 0-4
    nice -n 10 .venv/bin/python -m bench.segments --spec 1,2,4:0.25 --spec 2,4:0.5
    nice -n 10 .venv/bin/python -m bench.segments --latency        # ten hours of windows
    nice -n 10 .venv/bin/python -m bench.segments --ingest         # a 10-minute take
    nice -n 10 .venv/bin/python -m bench.segments --refine 10 20   # a second stage, each N
    nice -n 10 .venv/bin/python -m bench.segments --latency --refine 10 20  # its cost

**Quality** (in process, real dev clips, ``$KINEMETRIC_SHARED/data/mocap-dev``). Per seed, the
project protocol's split (:func:`kinemetric.evaluate.stratified_split`): the default learner
(``semi_supervised``, with the ``motion@1`` scale fitted on the training clips, as
``kinemetric evaluate`` fits it) is trained on the training clips; the held-out database clips
are chained into takes of :data:`PIECES_PER_TAKE` clips, never two of a class in a row
(:func:`kinemetric.synth_takes.chain_clips`: root-aligned, cross-faded over 0.3-0.5 s, every clip
rescaled to the take's first actor's body size, as one actor plays a take); the query clips
(held out too, in no take) search every window of every take, embedded by the same scale and W,
nearest first, with non-maximum suppression (temporal IoU 0.5, per take). A window's class is
that of the piece it overlaps most. Reported per query and averaged:

- ``p5``: precision of the 5 hits kept after suppression (hit's class = query's class);
- ``p5_pieces``: the same, a piece counted once (a later hit on a piece already found counts as
  wrong);
- ``rprec``: precision of distinct pieces among the first R hits, R = the pieces of the query's
  class in the takes: the segment search's R-precision, comparable with the whole-clip one;
- ``iou_ok``: of the correct hits among the 5, the fraction whose range has IoU >= 0.5 with
  the range of the piece it overlaps most;
- whole-clip ``rprec`` and ``p5``: the same queries ranking the same database clips as clips;
- ``*_k_pieces``: the same measures over the queries whose class has at least :data:`K` pieces
  in the takes, the only ones whose p@5 can reach 1 (a class with 2 pieces caps a query's
  whole-clip p@5 at 0.4, so p@5 and R-precision measure different things there);
- ``--oracle``: one "window" per piece, exactly its range (what the window grid costs).

``--refine N [N ...]``: a second stage over the first pass's ``N`` best hits (after
suppression; every ``N`` scored from one refinement of the largest): ``--refine-mode frames``
(the default) moves each hit's start and end by up to ``--refine-steps`` steps of
``--refine-step-frac`` of its length and takes the range whose exact descriptor, computed from
the take's frames (:func:`kinemetric.features.refine.refine_hit`), is nearest the query;
``pairs`` and ``prior`` need no frames (:class:`Refine`). The refined hits are ranked by their
new distance and suppressed again, the first pass's later hits follow; a refined hit's class is
the piece its new range overlaps most. ``ms`` is the second stage's wall time per query,
``frames`` the frames its GPD read. With ``--latency``, :func:`refine_latency` times one
candidate by hit length.

A search keeps only the windows whose scale is within ``@ratio`` of the query's duration
(``--spec 1,2,4:0.25@1.5``; :func:`~kinemetric.features.windows.scale_mask`); without ``@`` every
window competes. The default is the library's (``DEFAULT_WINDOWS``, ``DEFAULT_MATCH``).

**Latency**: the embedded windows of seed 0's takes are replicated (with a little noise) to
``--hours`` of takes at 30 fps; a query is the exact float32 ``|x|^2 - 2 x.q`` over all of them
(matrix kept column-major, as ``service/core/index.py``'s ``ExactIndex``), then
:func:`~kinemetric.features.windows.non_max_suppression` for the 10 best. p50 / p95 over the
queries, one thread (``OMP_NUM_THREADS=1`` unless set), and the bytes per indexed hour.

**Ingest**: a 10-minute take (18,000 frames at 30 fps, dev clips chained; procedural motions
without the dev data) through :func:`kinemetric.features.windows.compute_clip_and_windows`
(GPD once, the take's clip statistics with its sketch, every window), CPU seconds, against the
GPD alone.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, as one API worker serves a query
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from bench.features.common import dev_rows, load_canonical  # noqa: E402
from kinemetric.evaluate import stratified_split  # noqa: E402
from kinemetric.evaluate._prescale import ScaleCache  # noqa: E402
from kinemetric.evaluate.protocol import encode_labels  # noqa: E402
from kinemetric.evaluate.selection import DEFAULT_LEARNER  # noqa: E402
from kinemetric.features.descriptor import compute_descriptor  # noqa: E402
from kinemetric.features.gpd import compute_gpd, estimate_body_size  # noqa: E402
from kinemetric.features.refine import (  # noqa: E402
    REFINE_STEP_FRAC,
    REFINE_STEPS,
    RefineGrid,
    refine_hit,
)
from kinemetric.features.stats import frame_statistics  # noqa: E402
from kinemetric.features.windows import (  # noqa: E402
    DEFAULT_MATCH,
    DEFAULT_WINDOWS,
    WindowSpec,
    compute_clip_and_windows,
    compute_windows,
    non_max_suppression,
    scale_mask,
    temporal_iou,
)
from kinemetric.learn import make_learner  # noqa: E402
from kinemetric.pipeline import FeatureConfig, features_from_canonical, resample_indices  # noqa: E402
from kinemetric.synth_takes import Take, chain_clips, synthetic_take  # noqa: E402

FPS = 30.0
#: Clips chained into one take.
PIECES_PER_TAKE = 8
#: Hits kept per query (precision at 5).
K = 5
#: Temporal IoU above which a hit suppresses another of the same take.
NMS_IOU = 0.5


@dataclass(frozen=True, eq=False)
class DevClips:
    """The dev clips, resampled to 30 fps, with their clip features."""

    positions: list[np.ndarray]
    labels: np.ndarray
    X: np.ndarray  # (n_clips, n_features) raw motion@1 vectors
    sketch: np.ndarray
    n_frames: np.ndarray
    paths: list[str]


def load_dev() -> DevClips:
    """Parse every dev clip once: canonical joints at 30 fps and its ``motion@1`` features."""
    positions, labels, X, sketches, counts, paths = [], [], [], [], [], []
    config = FeatureConfig()
    for row in dev_rows():
        canon = load_canonical(row)
        feats = features_from_canonical(canon, config)
        keep = resample_indices(canon.n_frames, canon.fps, FPS)
        positions.append(np.ascontiguousarray(canon.positions[keep]))
        labels.append(row["label"])
        X.append(feats.vector)
        sketches.append(feats.require_sketch())
        counts.append(feats.n_frames_used)
        paths.append(row["path"])
    return DevClips(
        positions, np.array(labels), np.array(X), np.array(sketches), np.array(counts), paths
    )


def _same_body(clips: list[np.ndarray]) -> list[np.ndarray]:
    """Rescale every clip to the first one's body size (one actor per take)."""
    target = estimate_body_size(clips[0])
    out = []
    for c in clips:
        f = target / estimate_body_size(c)
        origin = np.array([c[0, 0, 0], 0.0, c[0, 0, 2]])
        out.append((c - origin) * f + origin)
    return out


def build_takes(dev: DevClips, members: np.ndarray, seed: int) -> tuple[list[Take], list[int]]:
    """Chain the clips ``members`` into takes, no two of one class in a row.

    Returns the takes and, per piece in take order, the clip index it came from.
    """
    rng = np.random.default_rng(seed + 7919)
    pool = list(rng.permutation(members))
    order: list[int] = []
    while pool:  # greedy: the next clip of another class than the last one
        j = next((i for i, c in enumerate(pool) if not order or
                  dev.labels[c] != dev.labels[order[-1]]), 0)  # fmt: skip
        order.append(int(pool.pop(j)))
    takes, pieces = [], []
    for t, at in enumerate(range(0, len(order), PIECES_PER_TAKE)):
        chunk = order[at : at + PIECES_PER_TAKE]
        clips = _same_body([dev.positions[i] for i in chunk])
        takes.append(
            chain_clips(clips, [str(dev.labels[i]) for i in chunk], FPS, seed=seed * 100 + t,
                        sources=[dev.paths[i] for i in chunk])
        )  # fmt: skip
        pieces.extend(chunk)
    return takes, pieces


@dataclass(frozen=True, eq=False)
class TakeWindows:
    """Every window of a set of takes, with its take, range and ground-truth piece."""

    take: np.ndarray  # (n_windows,) take index
    start_s: np.ndarray
    end_s: np.ndarray
    scale_s: np.ndarray
    piece: np.ndarray  # (n_windows,) global piece index it overlaps most
    vectors: np.ndarray  # raw descriptor vectors
    piece_start: np.ndarray  # (n_pieces,) per piece
    piece_end: np.ndarray
    piece_label: np.ndarray


def take_windows(takes: list[Take], spec: WindowSpec) -> TakeWindows:
    """Compute the windows of every take and label each with the piece it overlaps most."""
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("take", "s", "e", "c", "piece", "v")}
    p_s: list[np.ndarray] = []
    p_e: list[np.ndarray] = []
    p_l: list[str] = []
    offset = 0
    for t, take in enumerate(takes):
        body = estimate_body_size(take.positions)
        w = compute_windows(take.positions, body, take.fps, spec=spec)
        ps = np.array([p.start_s for p in take.pieces])
        pe = np.array([p.end_s for p in take.pieces])
        overlap = np.minimum(w.end_s[:, None], pe) - np.maximum(w.start_s[:, None], ps)
        parts["take"].append(np.full(len(w), t))
        parts["s"].append(w.start_s)
        parts["e"].append(w.end_s)
        parts["c"].append(w.scale_s)
        parts["piece"].append(offset + np.argmax(overlap, axis=1))
        parts["v"].append(w.vectors)
        p_s.append(ps)
        p_e.append(pe)
        p_l.extend(p.label for p in take.pieces)
        offset += len(take.pieces)
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    return TakeWindows(
        cat["take"], cat["s"], cat["e"], cat["c"], cat["piece"], cat["v"], np.concatenate(p_s),
        np.concatenate(p_e), np.array(p_l),
    )  # fmt: skip


def piece_windows(takes: list[Take]) -> TakeWindows:
    """One "window" per piece, exactly its range in the take: the oracle of the window grid."""
    parts: dict[str, list] = {k: [] for k in ("take", "s", "e", "v", "l")}
    for t, take in enumerate(takes):
        body = estimate_body_size(take.positions)
        for piece in take.pieces:
            a, b = round(piece.start_s * take.fps), round(piece.end_s * take.fps)
            frames = take.positions[a:b]
            stats = frame_statistics(frames, length_scale_m=body, with_sketch=False)
            parts["v"].append(compute_descriptor("motion", stats, frames, body, take.fps))
            parts["take"].append(t)
            parts["s"].append(piece.start_s)
            parts["e"].append(piece.end_s)
            parts["l"].append(piece.label)
    n = len(parts["take"])
    s0, s1 = np.array(parts["s"]), np.array(parts["e"])
    return TakeWindows(
        np.array(parts["take"]), s0, s1, s1 - s0, np.arange(n), np.array(parts["v"]), s0, s1,
        np.array(parts["l"]),
    )  # fmt: skip


def _rprec_whole(q: np.ndarray, db: np.ndarray, q_lab: np.ndarray, db_lab: np.ndarray) -> tuple:
    d = ((q[:, None, :] - db[None, :, :]) ** 2).sum(axis=-1)
    rp, p5 = [], []
    for i in range(len(q)):
        order = np.lexsort((np.arange(len(db)), d[i]))
        rel = db_lab[order] == q_lab[i]
        r = int(rel.sum())
        rp.append(rel[:r].mean() if r else np.nan)
        p5.append(rel[:K].mean())
    return np.array(rp), np.array(p5)


def segment_scores(
    q: np.ndarray,
    q_lab: np.ndarray,
    q_dur: np.ndarray,
    tw: TakeWindows,
    emb_windows: np.ndarray,
    match: float | None,
) -> dict[str, np.ndarray]:
    """Per-query precision at 5 and at R, and the IoU of the correct hits.

    ``match``: None searches every window; a ratio keeps the windows whose scale is within it of
    the query's duration (:func:`~kinemetric.features.windows.scale_mask`).
    """
    sq = (emb_windows * emb_windows).sum(axis=1)
    out: dict[str, list[float]] = {k: [] for k in _SCORES}
    for i in range(len(q)):
        r = int((tw.piece_label == q_lab[i]).sum())
        keep = _first_pass(q[i], float(q_dur[i]), tw, emb_windows, sq, match, max(K, r))
        _record(out, tw, q_lab[i], r, tw.piece[keep], tw.start_s[keep], tw.end_s[keep])
    return {k: np.array(v) for k, v in out.items()}


_SCORES = ("p5", "p5_pieces", "rprec", "iou", "ok")


def _first_pass(
    qv: np.ndarray,
    q_s: float,
    tw: TakeWindows,
    emb_windows: np.ndarray,
    sq: np.ndarray,
    match: float | None,
    k: int,
) -> np.ndarray:
    """The ``k`` best windows after suppression (indices into ``tw``), nearest first."""
    d = sq - 2.0 * emb_windows @ qv
    if match is not None:
        d[~scale_mask(tw.scale_s, q_s, match)] = np.nan
    return non_max_suppression(tw.take, tw.start_s, tw.end_s, d, k, iou=NMS_IOU)


def _record(
    out: dict[str, list[float]],
    tw: TakeWindows,
    label: str,
    r: int,
    piece: np.ndarray,
    start_s: np.ndarray,
    end_s: np.ndarray,
) -> None:
    """Score one query's hits (each a piece it overlaps most and a range), nearest first."""
    hits = tw.piece_label[piece] == label
    first = np.zeros(piece.size, dtype=bool)  # a hit on a piece no earlier hit found
    _, at = np.unique(piece, return_index=True)
    first[at] = True
    out["p5"].append(hits[:K].mean())
    out["p5_pieces"].append((hits & first)[:K].mean())
    out["rprec"].append((hits & first)[:r].mean() if r else np.nan)
    ok = np.flatnonzero(hits[:K])
    if ok.size:
        p = piece[ok]
        iou = temporal_iou(start_s[ok], end_s[ok], tw.piece_start[p], tw.piece_end[p])
        out["iou"].append(float((iou >= 0.5).sum()))
        out["ok"].append(float(ok.size))


@dataclass(frozen=True)
class Refine:
    """A second stage over the first pass's best hits (``--refine``).

    ``mode``: ``"frames"`` refines each hit's start and end from the take's frames
    (:func:`kinemetric.features.refine.refine_hit`); ``"pairs"`` needs no frames: each hit is
    also compared as the mean of its embedded window and each overlapping window (IoU >= 0.5,
    a scale the query matches) of its take, with the mean range, and keeps the nearest;
    ``"smooth"`` scores each hit by the mean distance of itself and those windows;
    ``"prior"`` needs no frames either: a length prior, each hit's distance times
    ``1 + prior * |log(length / query's duration)|``.
    """

    ns: tuple[int, ...]  # hits refined (the first N of the first pass), each scored
    mode: str = "frames"
    steps: int = REFINE_STEPS
    step_frac: float = REFINE_STEP_FRAC
    max_ratio: float | None = None  # refined lengths at most this times the query's
    prior: float = 0.5  # "prior": distance x (1 + prior |log(length / query's)|)

    @property
    def name(self) -> str:
        extra = "" if self.mode != "frames" else f" steps {self.steps} x {self.step_frac:g}"
        extra += "" if self.mode != "prior" else f" {self.prior:g}"
        extra += "" if self.max_ratio is None else f" <= {self.max_ratio:g}x query"
        return f"{self.mode}{extra}"


def refined_scores(
    refine: Refine,
    queries: tuple[np.ndarray, np.ndarray, np.ndarray],
    tw: TakeWindows,
    emb_windows: np.ndarray,
    match: float | None,
    takes: list[Take],
    embed,
) -> dict[int, dict[str, np.ndarray]]:
    """Per-query scores after refining the first pass's ``N`` best hits, for each ``N``.

    ``queries``: the embedded queries, their labels and durations, as for
    :func:`segment_scores`.

    The refined hits are ranked by their refined distance and suppressed again (IoU
    :data:`NMS_IOU`, per take); the first pass's later hits follow in their order. Also per
    query: ``ms`` (wall time of the second stage), ``frames`` (GPD frames it read).
    """
    q, q_lab, q_dur = queries
    sq = (emb_windows * emb_windows).sum(axis=1)
    bodies = [estimate_body_size(t.positions) for t in takes]
    piece_at = np.cumsum([0] + [len(t.pieces) for t in takes])
    n_max = max(refine.ns)
    out: dict[int, dict[str, list[float]]] = {
        n: {k: [] for k in (*_SCORES, "ms", "frames")} for n in refine.ns
    }
    for i in range(len(q)):
        r = int((tw.piece_label == q_lab[i]).sum())
        keep = _first_pass(q[i], float(q_dur[i]), tw, emb_windows, sq, match, max(K, r, n_max))
        t0 = time.perf_counter()
        if refine.mode == "frames":
            ranges, dist, frames = _refine_frames(q[i], float(q_dur[i]), tw, keep[:n_max], takes,
                                                  bodies, embed, refine)  # fmt: skip
        elif refine.mode == "smooth":
            ranges, dist = _refine_pairs(q[i], float(q_dur[i]), tw, emb_windows, match,
                                         keep[:n_max], smooth=True)  # fmt: skip
            frames = np.zeros(len(dist), dtype=np.int64)
        elif refine.mode == "prior":
            ranges = np.stack([tw.start_s[keep[:n_max]], tw.end_s[keep[:n_max]]], axis=1)
            d = np.sqrt(((emb_windows[keep[:n_max]] - q[i]) ** 2).sum(axis=1))
            off = np.abs(np.log((ranges[:, 1] - ranges[:, 0]) / float(q_dur[i])))
            dist, frames = d * (1.0 + refine.prior * off), np.zeros(len(d), dtype=np.int64)
        else:
            ranges, dist = _refine_pairs(q[i], float(q_dur[i]), tw, emb_windows, match,
                                         keep[:n_max])  # fmt: skip
            frames = np.zeros(len(dist), dtype=np.int64)
        elapsed = time.perf_counter() - t0
        for n in refine.ns:
            m = min(n, keep.size)
            t_id = np.concatenate([tw.take[keep[:m]], tw.take[keep[m:]]])
            s0 = np.concatenate([ranges[:m, 0], tw.start_s[keep[m:]]])
            s1 = np.concatenate([ranges[:m, 1], tw.end_s[keep[m:]]])
            # The refined hits by refined distance, then the rest in their first-pass order.
            after = (dist[:m].max() if m else 0.0) + 1.0 + np.arange(keep.size - m)
            rank = np.concatenate([dist[:m], after])
            kept = non_max_suppression(t_id, s0, s1, rank, keep.size, iou=NMS_IOU)
            piece = np.array([_piece_of(tw, piece_at, int(t_id[j]), s0[j], s1[j]) for j in kept])
            row = out[n]
            _record(row, tw, q_lab[i], r, piece.astype(np.int64), s0[kept], s1[kept])
            row["ms"].append(elapsed * 1e3 * m / max(1, min(n_max, keep.size)))
            row["frames"].append(float(frames[:m].sum()))
    return {n: {k: np.array(v) for k, v in row.items()} for n, row in out.items()}


def _piece_of(tw: TakeWindows, piece_at: np.ndarray, t: int, s0: float, s1: float) -> int:
    """The global piece of take ``t`` that the range overlaps most."""
    lo, hi = int(piece_at[t]), int(piece_at[t + 1])
    overlap = np.minimum(s1, tw.piece_end[lo:hi]) - np.maximum(s0, tw.piece_start[lo:hi])
    return lo + int(np.argmax(overlap))


def _refine_frames(
    qv: np.ndarray,
    q_s: float,
    tw: TakeWindows,
    hits: np.ndarray,
    takes: list[Take],
    bodies: list[float],
    embed,
    refine: Refine,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each hit's best range near it from the take's frames: ranges (s), distances, frames."""
    ranges = np.empty((hits.size, 2))
    dist = np.empty(hits.size)
    frames = np.empty(hits.size, dtype=np.int64)

    def score(raw: np.ndarray) -> np.ndarray:
        e = embed(raw)
        return np.sqrt(((e - qv) ** 2).sum(axis=1))

    longest = None if refine.max_ratio is None else int(round(refine.max_ratio * q_s * FPS))
    for j, w in enumerate(hits.tolist()):
        take = takes[int(tw.take[w])]
        a, b = round(tw.start_s[w] * FPS), round(tw.end_s[w] * FPS)
        best = refine_hit(take.positions, bodies[int(tw.take[w])], FPS, a, b, score,
                          grid=RefineGrid(refine.steps, refine.step_frac),
                          max_frames=longest)  # fmt: skip
        ranges[j] = best.start / FPS, best.stop / FPS
        dist[j] = best.distance
        frames[j] = best.frames
    return ranges, dist, frames


def _refine_pairs(
    qv: np.ndarray,
    q_s: float,
    tw: TakeWindows,
    emb_windows: np.ndarray,
    match: float | None,
    hits: np.ndarray,
    smooth: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Each hit as the best of itself and its mean with each overlapping matched window.

    ``smooth``: instead, each hit keeps its range and scores the mean distance of itself and
    every overlapping matched window of its take.
    """
    allowed = (np.ones(len(tw.take), dtype=bool) if match is None
               else scale_mask(tw.scale_s, q_s, match))  # fmt: skip
    ranges = np.empty((hits.size, 2))
    dist = np.empty(hits.size)
    for j, w in enumerate(hits.tolist()):
        same = np.flatnonzero((tw.take == tw.take[w]) & allowed)
        near = same[temporal_iou(tw.start_s[same], tw.end_s[same], tw.start_s[w],
                                 tw.end_s[w]) >= 0.5]  # fmt: skip
        if smooth:
            ranges[j] = tw.start_s[w], tw.end_s[w]
            dist[j] = np.sqrt(((emb_windows[near] - qv) ** 2).sum(axis=1)).mean()
            continue
        vec = (emb_windows[near] + emb_windows[w]) / 2.0  # near includes w itself
        d = np.sqrt(((vec - qv) ** 2).sum(axis=1))
        best = int(np.argmin(d))
        ranges[j] = ((tw.start_s[near[best]] + tw.start_s[w]) / 2,
                     (tw.end_s[near[best]] + tw.end_s[w]) / 2)  # fmt: skip
        dist[j] = d[best]
    return ranges, dist


def _mean_se(values: list[float]) -> dict[str, float]:
    v = np.asarray(values, dtype=np.float64)
    se = float(v.std(ddof=1) / math.sqrt(v.size)) if v.size > 1 else float("nan")
    return {"mean": float(v.mean()), "se": se}


@dataclass(frozen=True)
class Setting:
    """Windows and how a query picks among them."""

    spec: WindowSpec
    match: float | None  # None: every window; else scale_mask's max_ratio

    @property
    def name(self) -> str:
        scales = ",".join(f"{s:g}" for s in self.spec.scales_s)
        tail = "" if self.match is None else f"@{self.match:g}"
        return f"{scales}:{self.spec.stride_frac:g}{tail}"


def parse_setting(text: str) -> Setting:
    """``"1,2,4:0.25"`` (every window) or ``"1,2,4,8:0.25@1.5"`` (scales within 1.5x)."""
    head, _, match = text.partition("@")
    scales, _, stride = head.partition(":")
    spec = WindowSpec(tuple(float(s) for s in scales.split(",")), float(stride or 0.25))
    return Setting(spec, float(match) if match else None)


#: The setting the library and the service use (the default windows, duration-matched).
DEFAULT_SETTING = Setting(DEFAULT_WINDOWS, DEFAULT_MATCH)


def quality(
    dev: DevClips,
    seeds: list[int],
    settings: list[Setting],
    oracle: bool = False,
    refines: list[Refine] | None = None,
) -> dict:
    """Run the quality evaluation for every seed and setting."""
    classes, codes = encode_labels(dev.labels)
    per: dict[str, dict[str, list[float]]] = {st.name: {} for st in settings}
    whole: dict[str, list[float]] = {"rprec": [], "p5": []}
    durations = np.array([p.shape[0] / FPS for p in dev.positions])
    for seed in seeds:
        t0 = time.perf_counter()
        split = stratified_split(dev.labels, seed)
        train = split.training_indices()
        y = split.training_targets(codes)
        cache = ScaleCache(dev.X[train], dev.sketch[train], dev.n_frames[train], "motion")
        fit_in = cache.fit_inputs(DEFAULT_LEARNER, {})
        est = make_learner(DEFAULT_LEARNER, **fit_in.params).fit(fit_in.X, y)

        def embed(raw: np.ndarray, est=est, fit_in=fit_in) -> np.ndarray:
            return np.asarray(est.transform(fit_in.prepare(raw)), dtype=np.float64)

        q_idx, db_idx = split.query, split.database
        q = embed(dev.X[q_idx])
        q_lab = dev.labels[q_idx]
        rp, p5 = _rprec_whole(q, embed(dev.X[db_idx]), q_lab, dev.labels[db_idx])
        whole["rprec"].append(float(np.nanmean(rp)))
        whole["p5"].append(float(p5.mean()))
        # The queries whose class has at least K pieces in the takes: there p@5 can reach 1.
        full = np.array([(dev.labels[db_idx] == lab).sum() >= K for lab in q_lab])
        whole.setdefault("rprec_k_pieces", []).append(float(np.nanmean(rp[full])))
        whole.setdefault("p5_k_pieces", []).append(float(p5[full].mean()))
        takes, _ = build_takes(dev, db_idx, seed)
        hours = sum(t.duration_s for t in takes) / 3600
        cached: dict[WindowSpec, tuple[TakeWindows, np.ndarray]] = {}
        if oracle:
            tw = piece_windows(takes)
            sc = segment_scores(q, q_lab, durations[q_idx], tw, embed(tw.vectors), None)
            row = per.setdefault("oracle: the pieces themselves", {})
            row.setdefault("p5_pieces", []).append(float(sc["p5_pieces"].mean()))
            row.setdefault("rprec", []).append(float(np.nanmean(sc["rprec"])))
        for st in settings:
            if st.spec not in cached:
                tw = take_windows(takes, st.spec)
                cached[st.spec] = (tw, embed(tw.vectors))
            tw, emb = cached[st.spec]
            sc = segment_scores(q, q_lab, durations[q_idx], tw, emb, st.match)
            row = per[st.name]
            for key in ("p5", "p5_pieces"):
                row.setdefault(key, []).append(float(sc[key].mean()))
                row.setdefault(f"{key}_k_pieces", []).append(float(sc[key][full].mean()))
            row.setdefault("rprec", []).append(float(np.nanmean(sc["rprec"])))
            row.setdefault("iou_ok", []).append(float(sc["iou"].sum() / max(1, sc["ok"].sum())))
            row.setdefault("windows_per_hour", []).append(len(tw.take) / hours)
            for rf in refines or []:
                scored = refined_scores(rf, (q, q_lab, durations[q_idx]), tw, emb, st.match,
                                        takes, embed)  # fmt: skip
                for n, sc in scored.items():
                    row = per.setdefault(f"{st.name} + refine {n} {rf.name}", {})
                    for key in ("p5", "p5_pieces", "ms", "frames"):
                        row.setdefault(key, []).append(float(sc[key].mean()))
                    row.setdefault("rprec", []).append(float(np.nanmean(sc["rprec"])))
                    iou_ok = float(sc["iou"].sum() / max(1, sc["ok"].sum()))
                    row.setdefault("iou_ok", []).append(iou_ok)
        print(
            f"seed {seed}: {len(takes)} takes, {hours * 60:.1f} min, {len(q_idx)} queries, "
            f"whole rprec {whole['rprec'][-1]:.3f} p5 {whole['p5'][-1]:.3f}; "
            + "; ".join(
                f"{n} "
                + " ".join(f"{k} {v[-1]:.3f}" for k, v in r.items() if k != "windows_per_hour")
                for n, r in per.items()
            )
            + f" ({time.perf_counter() - t0:.0f} s)",
            flush=True,
        )
    return {
        "seeds": seeds,
        "whole_clip": {k: _mean_se(v) for k, v in whole.items()},
        "settings": {n: {k: _mean_se(v) for k, v in r.items()} for n, r in per.items()},
        "p5_minus_whole_rprec": {  # the target, paired by seed
            n: {
                scope: _mean_se([a - b for a, b in zip(r[p5], whole[rp], strict=True)])
                for scope, p5, rp in (
                    ("all queries", "p5", "rprec"),
                    (f"classes with >= {K} pieces", "p5_k_pieces", "rprec_k_pieces"),
                )
            }
            for n, r in per.items()
            if "p5_k_pieces" in r
        },
    }


def latency(dev: DevClips | None, hours: float, n_queries: int, setting: Setting) -> dict:
    """Exact float32 search over ``hours`` of windows, then NMS; p50 / p95 and bytes per hour.

    Two searches per query: over every window, and (with ``setting.match``) over the windows of
    the scales matched to the query's duration only, the columns of a scale being contiguous.
    """
    rng = np.random.default_rng(0)
    spec = setting.spec
    if dev is not None:
        split = stratified_split(dev.labels, 0)
        _, codes = encode_labels(dev.labels)
        train = split.training_indices()
        cache = ScaleCache(dev.X[train], dev.sketch[train], dev.n_frames[train], "motion")
        fit_in = cache.fit_inputs(DEFAULT_LEARNER, {})
        est = make_learner(DEFAULT_LEARNER, **fit_in.params).fit(
            fit_in.X, split.training_targets(codes)
        )
        takes, _ = build_takes(dev, split.database, 0)
        tw = take_windows(takes, spec)
        base = np.asarray(est.transform(fit_in.prepare(tw.vectors)), dtype=np.float32)
        queries = np.asarray(est.transform(fit_in.prepare(dev.X[split.query])), np.float32)
        q_dur = np.array([dev.positions[i].shape[0] / FPS for i in split.query])
        source = "dev takes (seed 0), the default learner's embedding"
    else:
        takes = [synthetic_take(s) for s in range(4)]
        tw = take_windows(takes, spec)
        base = rng.normal(size=(len(tw.take), 64)).astype(np.float32)
        queries = rng.normal(size=(n_queries, 64)).astype(np.float32)
        q_dur = rng.uniform(1.0, 8.0, size=n_queries)
        source = "synthetic takes, random 64-d embedding"
    base_hours = sum(t.duration_s for t in takes) / 3600
    reps = max(1, int(math.ceil(hours / base_hours)))
    order = np.argsort(np.tile(tw.scale_s, reps), kind="stable")  # each scale contiguous
    n = len(base) * reps
    spread = float(np.abs(base).mean())
    rows = np.concatenate(
        [base + rng.normal(scale=0.01 * spread, size=base.shape).astype(np.float32)
         for _ in range(reps)]
    )[order]  # fmt: skip
    cols = np.ascontiguousarray(rows.T)  # (dim, n): column-major, as ExactIndex
    del rows
    sq = np.einsum("ij,ij->j", cols, cols)
    take_id = (np.arange(reps)[:, None] * (tw.take.max() + 1) + tw.take[None, :]).ravel()[order]
    start = np.tile(tw.start_s, reps)[order]
    end = np.tile(tw.end_s, reps)[order]
    scale = np.tile(tw.scale_s, reps)[order]
    bounds = {
        float(c): (int(np.searchsorted(scale, c, "left")), int(np.searchsorted(scale, c, "right")))
        for c in np.unique(scale)
    }
    t_all, t_match, searched = [], [], []
    for i in range(n_queries):
        qv = queries[i % len(queries)]
        t0 = time.perf_counter()
        d = sq - 2.0 * (qv @ cols)
        keep = non_max_suppression(take_id, start, end, d, 10, iou=NMS_IOU)
        t_all.append(time.perf_counter() - t0)
        assert keep.size == 10
        if setting.match is not None:
            t0 = time.perf_counter()
            chosen = np.array(list(bounds))  # ascending scales
            mask = scale_mask(chosen, float(q_dur[i % len(q_dur)]), setting.match)
            # The matched scales are adjacent (a band of ratios): one slice of the columns.
            lo, hi = bounds[float(chosen[mask][0])][0], bounds[float(chosen[mask][-1])][1]
            d = sq[lo:hi] - 2.0 * (qv @ cols[:, lo:hi])
            keep = lo + non_max_suppression(
                take_id[lo:hi], start[lo:hi], end[lo:hi], d, 10, iou=NMS_IOU
            )
            t_match.append(time.perf_counter() - t0)
            searched.append(hi - lo)
    per_window = cols.shape[0] * 4 + 4 + 4 + 8 + 8  # vector, |x|^2, take id, start, end
    indexed_hours = reps * base_hours
    out = {
        "source": source,
        "hours": indexed_hours,
        "windows": n,
        "dim": int(cols.shape[0]),
        "all_p50_ms": float(np.percentile(np.array(t_all[3:]) * 1e3, 50)),
        "all_p95_ms": float(np.percentile(np.array(t_all[3:]) * 1e3, 95)),
        "windows_per_hour": n / indexed_hours,
        "index_mb_per_hour": per_window * n / indexed_hours / 2**20,
        "raw_float32_mb_per_hour": 3655 * 4 * n / indexed_hours / 2**20,
    }
    if t_match:
        out["matched_p50_ms"] = float(np.percentile(np.array(t_match[3:]) * 1e3, 50))
        out["matched_p95_ms"] = float(np.percentile(np.array(t_match[3:]) * 1e3, 95))
        out["matched_windows_mean"] = float(np.mean(searched))
    return out


def refine_latency(dev: DevClips | None, ns: list[int], repeats: int = 20) -> dict:
    """Wall time of refining one hit (:func:`kinemetric.features.refine.refine_hit`), by length.

    Hits of 1, 2, 3, 4 and 8 s at random places of seed 0's takes (procedural takes without the
    dev data), scored by a random 64-d projection of the raw vector (the embedding's cost). The
    cost does not depend on the library's size: a query pays it once per refined candidate.
    """
    rng = np.random.default_rng(0)
    if dev is not None:
        takes, _ = build_takes(dev, stratified_split(dev.labels, 0).database, 0)
    else:
        takes = [synthetic_take(s) for s in range(4)]
    bodies = [estimate_body_size(t.positions) for t in takes]
    w = rng.normal(size=(3655, 64)) / 60.0
    q = rng.normal(size=64)

    def score(raw: np.ndarray) -> np.ndarray:
        return np.sqrt((((raw @ w) - q) ** 2).sum(axis=1))

    out: dict = {"load_avg_1min": os.getloadavg()[0], "by_length_s": {}}
    for length_s in (1.0, 2.0, 3.0, 4.0, 8.0):
        n = int(round(length_s * FPS))
        times, frames = [], []
        for _ in range(repeats):
            t = int(rng.integers(len(takes)))
            a = int(rng.integers(0, takes[t].n_frames - n))
            t0 = time.perf_counter()
            best = refine_hit(takes[t].positions, bodies[t], FPS, a, a + n, score)
            times.append(time.perf_counter() - t0)
            frames.append(best.frames)
        per = float(np.median(times) * 1e3)
        out["by_length_s"][f"{length_s:g}"] = {
            "ms_per_candidate_p50": per,
            "frames_per_candidate": float(np.mean(frames)),
            **{f"ms_per_query_{k}": per * k for k in ns},
        }
    return out


def ten_minute_take(dev: DevClips | None) -> Take:
    """A 10-minute take (18,000 frames): dev clips chained, or procedural motions."""
    target = 18000
    if dev is not None:
        rng = np.random.default_rng(1)
        order: list[int] = []
        frames = 0
        while frames < target + 600:
            i = int(rng.integers(len(dev.positions)))
            if order and dev.labels[i] == dev.labels[order[-1]]:
                continue
            order.append(i)
            frames += dev.positions[i].shape[0] - 12
        clips = _same_body([dev.positions[i] for i in order])
        take = chain_clips(clips, [str(dev.labels[i]) for i in order], FPS, seed=1)
    else:
        take = synthetic_take(1, piece_s=(20.0, 30.0))
        while take.n_frames < target:
            reps = int(math.ceil(target / take.n_frames))
            take = Take(np.concatenate([take.positions] * reps), take.fps, take.pieces)
    return Take(take.positions[:target], take.fps, take.pieces)


def ingest(dev: DevClips | None, spec: WindowSpec, repeats: int = 3) -> dict:
    """CPU seconds of one take's clip statistics (with sketch) and windows, and of GPD alone."""
    take = ten_minute_take(dev)
    body = estimate_body_size(take.positions)
    full, no_sketch, gpd = [], [], []
    for _ in range(repeats):
        t0 = time.process_time()
        _, w = compute_clip_and_windows(take.positions, body, FPS, spec=spec)
        full.append(time.process_time() - t0)
        t0 = time.process_time()
        compute_clip_and_windows(take.positions, body, FPS, spec=spec, with_sketch=False)
        no_sketch.append(time.process_time() - t0)
        t0 = time.process_time()
        for s in range(0, take.n_frames, 4096):
            compute_gpd(take.positions[max(0, s - 256) : s + 4096], length_scale_m=body)
        gpd.append(time.process_time() - t0)
    return {
        "frames": take.n_frames,
        "windows": len(w),
        "source": "dev clips chained" if dev is not None else "procedural motions",
        "cpu_s_with_sketch": float(np.median(full)),
        "cpu_s_without_sketch": float(np.median(no_sketch)),
        "cpu_s_gpd_alone": float(np.median(gpd)),
        "load_avg_1min": os.getloadavg()[0],
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument(
        "--spec", action="append", help="scales:stride[@match], e.g. 1,2,4:0.25 or 1,2,4,8:0.25@1.5"
    )
    parser.add_argument("--latency", action="store_true", help="search latency and memory")
    parser.add_argument("--ingest", action="store_true", help="CPU of a 10-minute take")
    parser.add_argument("--hours", type=float, default=10.0)
    parser.add_argument("--queries", type=int, default=200)
    parser.add_argument(
        "--oracle", action="store_true", help="also score one window per piece (its exact range)"
    )
    parser.add_argument(
        "--refine", type=int, nargs="+", metavar="N",
        help="also refine the first pass's N best hits (several N: each scored)",
    )  # fmt: skip
    parser.add_argument(
        "--refine-mode", action="append", choices=["frames", "pairs", "smooth", "prior"],
        help="frames: exact descriptors of ranges near each hit; pairs, smooth, prior: no frames "
        "(repeatable)",
    )  # fmt: skip
    parser.add_argument("--refine-prior", type=float, action="append",
                        help="the prior's weight(s) (mode prior; default 0.5)")  # fmt: skip
    parser.add_argument("--refine-steps", type=int, default=REFINE_STEPS)
    parser.add_argument("--refine-step-frac", type=float, default=REFINE_STEP_FRAC)
    parser.add_argument(
        "--refine-max-ratio", type=float, help="refined ranges at most this times the query"
    )
    parser.add_argument("--synthetic", action="store_true", help="no dev data (procedural)")
    parser.add_argument("--out", type=Path, help="write the results as JSON here")
    args = parser.parse_args(argv)
    settings = [parse_setting(s) for s in args.spec] if args.spec else [DEFAULT_SETTING]
    spec = settings[0].spec
    dev = None if args.synthetic else load_dev()
    result: dict = {}
    if args.ingest:
        result["ingest"] = ingest(dev, spec)
        print(json.dumps(result["ingest"], indent=1), flush=True)
    if args.latency:
        result["latency"] = latency(dev, args.hours, args.queries, settings[0])
        print(json.dumps(result["latency"], indent=1), flush=True)
        if args.refine:
            result["refine_latency"] = refine_latency(dev, args.refine)
            print(json.dumps(result["refine_latency"], indent=1), flush=True)
    if not (args.ingest or args.latency):
        if dev is None:
            parser.error("the quality evaluation needs the dev clips (drop --synthetic)")
        refines = [
            Refine(tuple(args.refine), mode, args.refine_steps, args.refine_step_frac,
                   args.refine_max_ratio, prior)
            for mode in (args.refine_mode or ["frames"])
            for prior in (args.refine_prior or [0.5] if mode == "prior" else [0.5])
        ] if args.refine else []  # fmt: skip
        result["quality"] = quality(dev, args.seeds, settings, args.oracle, refines)
        print(json.dumps(result["quality"], indent=1))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
