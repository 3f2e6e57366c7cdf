"""Long takes as unlabeled training clips: do they become hubs of whole-clip search? (issue 16)

    nice -n 10 .venv/bin/python -m bench.take_hubs                 # seeds 0-4
    nice -n 10 .venv/bin/python -m bench.take_hubs --seeds 0 --out var/take_hubs.json

In process, on the real dev clips (``$KINEMETRIC_SHARED/data/mocap-dev``). Per seed, the project
protocol's split (:func:`kinemetric.evaluate.stratified_split`); the held-out database clips are
also chained into takes of :data:`bench.segments.PIECES_PER_TAKE` clips
(:func:`bench.segments.build_takes`), and each take is featurised as a whole clip, as ingestion
stores it (:func:`kinemetric.features.windows.compute_clip_and_windows`: its clip statistics with
the sketch, then ``compute_descriptor``). The default learner (``semi_supervised`` with the
``motion@1`` scale, as :mod:`bench.segments` fits it) is trained

- ``today``: on the training clips (no take);
- ``takes``: on the training clips plus the takes as unlabeled clips (a retrain of a library that
  holds takes: they are unlabeled clips of its snapshot);
- ``rule``: on what :func:`kinemetric.evaluate.snapshot.long_unlabeled` keeps of ``takes``'s
  snapshot (the training job's rule); the bench checks that it drops every take and no dev clip,
  and that the embedding is then bit-identical to ``today``'s;
- ``windows``: the training clips plus, per take, its non-overlapping windows at the window scale
  nearest the labeled clips' median duration, as unlabeled samples (the take's content at clip
  size; the scale fitted on the training clips only, as windows have no stored sketch);

and ``supervised`` (``beta_g = beta_sr = 0``) with and without takes, to tell whether the
semi-supervised terms or the span / scale make the hubs. The Euclidean metric (the scale alone)
is scored too. The query clips then search the database clips PLUS the takes as clips (a take is
never relevant):

- ``rprec``: R-precision (R = the query's class in the database clips);
- ``rprec_no_takes``: the same without the takes in the list (the metric's quality by itself);
- ``takes_top5``: share of takes among each query's 5 nearest, averaged;
- ``take_nn_take``: share of takes whose nearest neighbour (database clips and other takes) is a
  take;
- ``take_gap``: median distance of a take to its nearest database clip over the median distance
  of a query to its nearest database clip (far from everything is > 1).

Paired differences by seed (mean ± se over seeds) are printed against ``today``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from bench import segments  # noqa: E402
from bench.segments import FPS, DevClips, _mean_se, build_takes, load_dev  # noqa: E402
from kinemetric.evaluate import stratified_split  # noqa: E402
from kinemetric.evaluate._prescale import ScaleCache  # noqa: E402
from kinemetric.evaluate.protocol import encode_labels  # noqa: E402
from kinemetric.evaluate.selection import DEFAULT_LEARNER, fit_with_validation  # noqa: E402
from kinemetric.evaluate.snapshot import LONG_TAKE_FACTOR, long_unlabeled  # noqa: E402
from kinemetric.features.descriptor import compute_descriptor  # noqa: E402
from kinemetric.features.gpd import estimate_body_size  # noqa: E402
from kinemetric.features.windows import (  # noqa: E402
    DEFAULT_WINDOWS,
    WindowSpec,
    compute_clip_and_windows,
)
from kinemetric.learn import make_learner  # noqa: E402
from kinemetric.synth_takes import Take  # noqa: E402

K = 5
#: What the learner is fitted on: the training clips (the protocol's inductive setting), also the
#: database clips unlabeled (``transductive``), or also the queries unlabeled (``library``: every
#: clip of the library is in the service's training snapshot, a new unlabeled clip included).
SNAPSHOTS = ("train", "transductive", "library")


@dataclass(frozen=True, eq=False)
class TakeClips:
    """The takes of one seed, featurised as whole clips, and their clip-sized windows."""

    X: np.ndarray  # (n_takes, n_features) raw descriptor vectors
    sketch: np.ndarray  # (n_takes, n_levels, 1683)
    n_frames: np.ndarray  # (n_takes,)
    duration_s: np.ndarray  # (n_takes,)
    windows: list[np.ndarray]  # per take (n_windows, n_features), raw


def take_clips(takes: list[Take], window_s: float) -> TakeClips:
    """Featurise each take as ingestion does, with its non-overlapping windows of ``window_s``."""
    spec = WindowSpec((window_s,), 1.0)
    X, sketches, counts, windows = [], [], [], []
    for take in takes:
        body = estimate_body_size(take.positions)
        stats, w = compute_clip_and_windows(take.positions, body, take.fps, spec=spec)
        X.append(compute_descriptor("motion", stats, take.positions, body, take.fps))
        sketches.append(stats.sketch)
        counts.append(take.n_frames)
        windows.append(np.asarray(w.vectors, dtype=np.float64))
    return TakeClips(
        np.array(X),
        np.array(sketches, dtype=np.float32),
        np.array(counts),
        np.array([t.duration_s for t in takes]),
        windows,
    )


def nearest_scale(duration_s: float, spec: WindowSpec = DEFAULT_WINDOWS) -> float:
    """The window scale of ``spec`` nearest ``duration_s`` (in ratio)."""
    scales = np.array(spec.scales_s)
    return float(scales[np.argmin(np.abs(np.log(scales / duration_s)))])


def scores(emb_q, q_lab, emb_db, db_lab, emb_takes) -> dict[str, float]:
    """Whole-clip retrieval of the queries over database clips plus takes (see module doc)."""
    n_db = len(emb_db)
    base = np.concatenate([emb_db, emb_takes])
    lab = np.concatenate([db_lab, np.full(len(emb_takes), "<take>")])
    d = ((emb_q[:, None, :] - base[None, :, :]) ** 2).sum(-1)  # (n_queries, n_db + n_takes)
    rp, rp0, top = [], [], []
    for i in range(len(emb_q)):
        order = np.lexsort((np.arange(base.shape[0]), d[i]))
        rel = lab[order] == q_lab[i]
        r = int((db_lab == q_lab[i]).sum())
        rp.append(rel[:r].mean())
        kept = order[order < n_db]
        rp0.append((db_lab[kept] == q_lab[i])[:r].mean())
        top.append((order[:K] >= n_db).mean())
    dt = ((emb_takes[:, None, :] - base[None, :, :]) ** 2).sum(-1)  # (n_takes, n_db + n_takes)
    dt[np.arange(len(emb_takes)), n_db + np.arange(len(emb_takes))] = np.inf
    nn_take = (np.argmin(dt, axis=1) >= n_db).mean()
    gap = np.median(np.sqrt(dt[:, :n_db].min(1))) / np.median(np.sqrt(d[:, :n_db].min(1)))
    return {
        "rprec": float(np.mean(rp)),
        "rprec_no_takes": float(np.mean(rp0)),
        "takes_top5": float(np.mean(top)),
        "take_nn_take": float(nn_take),
        "take_gap": float(gap),
    }


def fit_embed(learner, X, sketch, counts, y, extra=None, params=None, select=False):
    """Fit ``learner`` (the ``motion@1`` scale of these clips); return how to embed raw vectors.

    ``extra``: raw rows added as unlabeled samples after the scale is fitted (windows).
    ``select``: the default learner goes through the training job's model selection
    (:func:`~kinemetric.evaluate.selection.fit_with_validation`, its default grid), as a retrain.
    """
    if select and learner == DEFAULT_LEARNER and extra is None:
        result = fit_with_validation(X, y, sketch, counts, descriptor="motion", params=params)
        est = result.estimator
        return lambda raw: np.asarray(est.transform(raw), dtype=np.float64)
    cache = ScaleCache(X, sketch, counts, "motion")
    fit_in = cache.fit_inputs(learner, dict(params or {}) if learner == DEFAULT_LEARNER else {})
    Xf, yf = fit_in.X, y
    if extra is not None and len(extra):
        Xf = np.concatenate([Xf, fit_in.prepare(extra)])
        yf = np.concatenate([y, np.full(len(extra), -1, dtype=y.dtype)])
    est = make_learner(learner, **fit_in.params).fit(Xf, yf)
    return lambda raw: np.asarray(est.transform(fit_in.prepare(raw)), dtype=np.float64)


def run_seed(
    dev: DevClips,
    seed: int,
    factors: list[float],
    snapshot: str = "train",
    params: dict | None = None,
    select: bool = False,
) -> dict:
    """Every variant of one seed, the learner fitted on ``snapshot`` (see :data:`SNAPSHOTS`).

    ``params`` override the default learner's; ``select`` fits it as the training job does.
    """
    _, codes = encode_labels(dev.labels)
    split = stratified_split(dev.labels, seed)
    q_idx, db_idx = split.query, split.database
    train = split.training_indices(transductive=snapshot != "train")
    y = split.training_targets(codes, transductive=snapshot != "train")
    if snapshot == "library":  # the queries too, unlabeled: every clip the service holds
        train = np.concatenate([train, q_idx])
        y = np.concatenate([y, np.full(q_idx.size, -1, dtype=y.dtype)])
    dur = np.array([p.shape[0] / FPS for p in dev.positions])
    lab_dur = dur[train][y >= 0]
    takes, _ = build_takes(dev, db_idx, seed)
    window_s = nearest_scale(float(np.median(lab_dur)))
    tc = take_clips(takes, window_s)
    plain = (dev.X[train], dev.sketch[train], dev.n_frames[train], y)
    with_takes = (
        np.concatenate([dev.X[train], tc.X]),
        np.concatenate([dev.sketch[train], tc.sketch]),
        np.concatenate([dev.n_frames[train], tc.n_frames]),
        np.concatenate([y, np.full(len(takes), -1, dtype=y.dtype)]),
    )
    durations = np.concatenate([dur[train], tc.duration_s])
    info: dict[str, Any] = {
        "n_takes": len(takes),
        "take_s": [float(tc.duration_s.min()), float(np.median(tc.duration_s)),
                   float(tc.duration_s.max())],
        "labeled_s": [float(lab_dur.min()), float(np.median(lab_dur)), float(lab_dur.max())],
        "unlabeled_max_s": float(dur[train][y < 0].max()),
        "window_s": window_s,
        "n_windows": int(sum(len(w) for w in tc.windows)),
    }  # fmt: skip
    variants: dict[str, tuple[Any, ...]] = {
        "today": ("semi_supervised", *plain, None),
        "takes": ("semi_supervised", *with_takes, None),
        "windows": ("semi_supervised", *plain, np.concatenate(tc.windows)),
        "supervised_today": ("supervised", *plain, None),
        "supervised_takes": ("supervised", *with_takes, None),
        "euclidean_today": ("euclidean", *plain, None),
        "euclidean_takes": ("euclidean", *with_takes, None),
    }
    for f in factors:
        rule = long_unlabeled(durations, with_takes[3], factor=f)
        keep = ~rule.mask
        info[f"rule@{f:g}"] = {
            "threshold_s": rule.threshold_s,
            "drops_takes": int(rule.mask[len(train) :].sum()),
            "drops_dev_clips": int(rule.mask[: len(train)].sum()),
            # Without takes, does the rule leave anything out? (a bit-identical fit if not)
            "drops_without_takes": long_unlabeled(dur[train], y, factor=f).n_left_out,
        }
        variants[f"rule@{f:g}"] = ("semi_supervised", *(a[keep] for a in with_takes), None)
    assert DEFAULT_LEARNER == "semi_supervised"
    res: dict[str, dict[str, float]] = {}
    embedded: dict[str, np.ndarray] = {}
    for name, (learner, X, S, C, yy, extra) in variants.items():
        t0 = time.perf_counter()
        embed = fit_embed(learner, X, S, C, yy, extra, params, select)
        emb_q = embed(dev.X[q_idx])
        embedded[name] = emb_q
        res[name] = scores(emb_q, dev.labels[q_idx], embed(dev.X[db_idx]), dev.labels[db_idx],
                           embed(tc.X))  # fmt: skip
        res[name]["fit_s"] = time.perf_counter() - t0
    for f in factors:
        info[f"rule@{f:g}"]["bit_identical_to_today"] = bool(
            np.array_equal(embedded[f"rule@{f:g}"], embedded["today"])
        )
    return {"info": info, "scores": res}


def _row(row: dict, metrics: list[str], fmt: str) -> str:
    return "  ".join(f"{m} {fmt.format(row[m]['mean'])} ± {row[m]['se']:.3f}" for m in metrics)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument(
        "--pieces", type=int, default=segments.PIECES_PER_TAKE, help="clips chained per take"
    )
    parser.add_argument(
        "--factors", type=float, nargs="+", default=[2.0, LONG_TAKE_FACTOR, 4.0],
        help="factors of the rule to score (rule@F)",
    )  # fmt: skip
    parser.add_argument(
        "--snapshot", choices=SNAPSHOTS, default="train", help="what the learner is fitted on"
    )
    parser.add_argument(
        "--params",
        type=json.loads,
        default={},
        help='default learner params, JSON: {"beta_g": 0.3}',
    )
    parser.add_argument(
        "--select", action="store_true", help="fit the default learner as the training job does"
    )
    parser.add_argument("--out", type=Path, help="write the results as JSON here")
    args = parser.parse_args(argv)
    segments.PIECES_PER_TAKE = args.pieces  # build_takes reads it
    dev = load_dev()
    per_seed = {}
    for seed in args.seeds:
        t0 = time.perf_counter()
        per_seed[seed] = run_seed(dev, seed, args.factors, args.snapshot, args.params, args.select)
        r = per_seed[seed]
        print(f"seed {seed} ({time.perf_counter() - t0:.0f} s): {json.dumps(r['info'])}")
        for name, s in r["scores"].items():
            print(f"  {name:18s} " + " ".join(f"{k} {v:.3f}" for k, v in s.items()), flush=True)
    names = list(per_seed[args.seeds[0]]["scores"])
    metrics = [k for k in per_seed[args.seeds[0]]["scores"]["today"] if k != "fit_s"]
    summary = {
        n: {m: _mean_se([per_seed[s]["scores"][n][m] for s in args.seeds]) for m in metrics}
        for n in names
    }
    paired = {
        n: {
            m: _mean_se(
                [
                    per_seed[s]["scores"][n][m] - per_seed[s]["scores"]["today"][m]
                    for s in args.seeds
                ]
            )  # fmt: skip
            for m in metrics
        }
        for n in names
        if n != "today"
    }
    print("\nmean ± se over seeds " + str(args.seeds))
    for n in names:
        print(f"  {n:18s} " + _row(summary[n], metrics, "{:.3f}"))
    print("\npaired minus today (mean ± se over seeds)")
    for n, row in paired.items():
        print(f"  {n:18s} " + _row(row, metrics, "{:+.3f}"))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        result = {
            "args": vars(args) | {"out": str(args.out)},
            "per_seed": per_seed,
            "summary": summary,
            "paired_minus_today": paired,
        }
        args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
