"""Simulated relevance feedback on the dev set: does retraining with feedback pairs help search?

    nice -n 10 .venv/bin/python -m bench.feedback --seeds 20 --out var/bench-feedback.jsonl

or split over two processes (``--first-seed 0 --seeds 10`` and ``--first-seed 10 --seeds 10``
with two ``--out`` files), then ``--summarise A.jsonl B.jsonl`` prints the table of both.

Per seed, the project protocol's split (:func:`kinemetric.evaluate.protocol.stratified_split`,
METHOD.md sec 10.3) gives queries, a search database and training clips, 40 % of the labeled
classes' training clips labeled. As the service does, the learner is fitted transductively on the
training and database clips (the database unlabeled), with the library's default configuration.
Round 0 is that model without feedback. Each feedback round then

1. draws ``--queries-per-round`` feedback queries among the fitted clips (never a protocol query,
   never a clip used as a feedback query before), as a user searching with stored clips;
2. ranks the other fitted clips by the current model and marks the top ``--hits`` by the true
   label: a hit of the query's class is relevant (a must-link pair), any other not relevant (a
   cannot-link pair), the pairs adding up over the rounds;
3. refits the model with every pair so far (``must_link=`` / ``cannot_link=`` of
   :meth:`~kinemetric.learn.SemiSupervisedTraceRatio.fit`), for each ``--weights`` value on its own
   trajectory (the hits of round 2 depend on the model of round 1).

Each model is scored on the protocol's queries against the database (R-precision, mAP): none of
them gave feedback. Reported per weight and round: the mean over seeds and the paired difference
to round 0 of the same seed (mean ± standard error, ``std(d, ddof=1) / sqrt(n_seeds)``).
Prints a markdown table; ``--out`` also appends every seed's figures as one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.distance import cdist

from kinemetric.evaluate._prescale import ScaleCache
from kinemetric.evaluate.experiment import FeatureSet
from kinemetric.evaluate.metrics import evaluate_retrieval
from kinemetric.evaluate.protocol import encode_labels, stratified_split
from kinemetric.learn import SemiSupervisedTraceRatio
from kinemetric.learn.trace_ratio import SharedTerms

REPO = Path(__file__).resolve().parents[1]
DEFAULT_WEIGHTS = (3.0, 10.0, 30.0)


def _shared_dir() -> Path:
    return Path(os.environ.get("KINEMETRIC_SHARED", REPO.parent / "shared"))


def load_dev(cache: Path) -> FeatureSet:
    """The dev clips' features (the default descriptor), extracted once into ``cache``."""
    from kinemetric.commands.evaluate import load_feature_set

    manifest = _shared_dir() / "data" / "mocap-dev" / "manifest.csv"
    if not manifest.is_file():
        raise SystemExit(f"no dev manifest at {manifest}: set KINEMETRIC_SHARED")
    return load_feature_set(manifest, cache, progress=False)


def feedback_pairs(
    emb: np.ndarray, queries: np.ndarray, truth: np.ndarray, hits: int
) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """Mark the ``hits`` nearest clips of each query by their true label.

    Parameters
    ----------
    emb : ndarray of shape (n_clips, n_components)
        The fitted clips under the current model.
    queries : ndarray of int
        Rows of ``emb`` that query.
    truth : ndarray of int, shape (n_clips,)
        True class of every fitted clip.
    hits : int
        How many results of each answer are marked.

    Returns
    -------
    must_link, cannot_link : list of (int, int)
        Pairs ``(query, hit)`` of rows of ``emb``.
    """
    must: list[tuple[int, int]] = []
    cannot: list[tuple[int, int]] = []
    dist = cdist(emb[queries], emb, "sqeuclidean")  # (n_queries, n_clips)
    for row, q in enumerate(queries):
        dist[row, q] = np.inf  # the query is not its own hit
        order = np.argsort(dist[row], kind="stable")[:hits]
        for h in order:
            (must if truth[h] == truth[q] else cannot).append((int(q), int(h)))
    return must, cannot


def run_seed(
    data: FeatureSet, seed: int, weights: tuple[float, ...], rounds: int, per_round: int, hits: int
) -> dict[str, Any]:
    """Round 0 and ``rounds`` feedback rounds for every weight on one seed's split."""
    _, codes = encode_labels(data.labels)
    split = stratified_split(data.labels, seed)
    fit_idx = split.training_indices(transductive=True)
    y = split.training_targets(codes, transductive=True)
    truth = codes[fit_idx]
    scales = ScaleCache(
        data.X[fit_idx], data.sketch[fit_idx], data.n_frames[fit_idx], data.descriptor
    )
    fit_in = scales.fit_inputs("semi_supervised", {})
    q_in = fit_in.prepare(data.X[split.query])
    d_in = fit_in.prepare(data.X[split.database])
    shared = SharedTerms()  # the terms without pairs are the same for every fit of the seed

    def fit(weight: float, must: list, cannot: list) -> SemiSupervisedTraceRatio:
        est = SemiSupervisedTraceRatio(**fit_in.params, feedback_weight=weight)
        return est.fit(
            fit_in.X,
            y,
            shared=shared,
            must_link=np.array(must, dtype=np.int64).reshape(-1, 2),
            cannot_link=np.array(cannot, dtype=np.int64).reshape(-1, 2),
        )

    def score(est: SemiSupervisedTraceRatio) -> dict[str, float]:
        s = evaluate_retrieval(
            est.transform(q_in), codes[split.query], est.transform(d_in), codes[split.database]
        )
        return {"r_precision": float(s.r_precision), "map": float(s.map)}

    rng = np.random.default_rng(10_000 + seed)
    order = rng.permutation(fit_idx.size)  # feedback queries, in the order they are used
    start = time.perf_counter()
    base = fit(0.0, [], [])
    out: dict[str, Any] = {"seed": seed, "round0": score(base), "weights": {}}
    for w in weights:
        est, trail = base, []
        must: list[tuple[int, int]] = []
        cannot: list[tuple[int, int]] = []
        for r in range(rounds):
            queries = order[r * per_round : (r + 1) * per_round]
            m, c = feedback_pairs(est.transform(fit_in.X), queries, truth, hits)
            must, cannot = must + m, cannot + c
            est = fit(w, must, cannot)
            trail.append(
                {
                    **score(est),
                    "n_must_link": len(set(map(frozenset, must))),
                    "n_cannot_link": len(set(map(frozenset, cannot))),
                }
            )
        out["weights"][str(w)] = trail
    out["seconds"] = time.perf_counter() - start
    return out


def summarise(runs: list[dict[str, Any]], weights: tuple[float, ...], rounds: int) -> str:
    """Markdown: per weight and round, mean R-precision and the paired gain over round 0."""
    base = np.array([r["round0"]["r_precision"] for r in runs])
    n = len(runs)
    lines = [
        f"Round 0 (no feedback): R-precision {base.mean():.4f} over {n} seeds.",
        "",
        "| weight | round | pairs (must / cannot) | R-precision | minus round 0 (paired) "
        "| mAP minus round 0 |",
        "|---:|---:|---|---:|---:|---:|",
    ]
    base_map = np.array([r["round0"]["map"] for r in runs])
    for w in weights:
        for k in range(rounds):
            rows = [r["weights"][str(w)][k] for r in runs]
            rp = np.array([row["r_precision"] for row in rows])
            mp = np.array([row["map"] for row in rows])
            d, dm = rp - base, mp - base_map
            se = d.std(ddof=1) / np.sqrt(n) if n > 1 else float("nan")
            sem = dm.std(ddof=1) / np.sqrt(n) if n > 1 else float("nan")
            ml = np.mean([row["n_must_link"] for row in rows])
            cl = np.mean([row["n_cannot_link"] for row in rows])
            lines.append(
                f"| {w:g} | {k + 1} | {ml:.0f} / {cl:.0f} | {rp.mean():.4f} | "
                f"{d.mean():+.4f} ± {se:.4f} | {dm.mean():+.4f} ± {sem:.4f} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the simulation (or summarise earlier runs) and print its table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20, help="how many seeds (default 20)")
    parser.add_argument("--first-seed", type=int, default=0, help="seeds start here (default 0)")
    parser.add_argument("--weights", type=float, nargs="+", default=list(DEFAULT_WEIGHTS))
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--queries-per-round", type=int, default=10)
    parser.add_argument("--hits", type=int, default=10, help="marked hits per answer")
    parser.add_argument("--features-cache", type=Path, default=REPO / "var" / "dev-features.npz")
    parser.add_argument(
        "--out", type=Path, default=None, help="JSON lines, one per seed, appended as each ends"
    )
    parser.add_argument(
        "--summarise",
        type=Path,
        nargs="+",
        default=None,
        help="only print the table of these --out files (runs split over processes)",
    )
    args = parser.parse_args(argv)
    weights = tuple(args.weights)
    if args.summarise:
        runs = [json.loads(line) for f in args.summarise for line in f.read_text().splitlines()]
        runs.sort(key=lambda r: r["seed"])
        print(summarise(runs, weights, args.rounds))
        return 0
    data = load_dev(args.features_cache)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
    runs = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        run = run_seed(data, seed, weights, args.rounds, args.queries_per_round, args.hits)
        runs.append(run)
        if args.out is not None:
            with args.out.open("a") as fh:
                fh.write(json.dumps(run) + "\n")
        print(
            f"seed {seed}: round 0 {run['round0']['r_precision']:.4f}; "
            + ", ".join(f"w={w:g} {run['weights'][str(w)][-1]['r_precision']:.4f}" for w in weights)
            + f" ({run['seconds']:.0f} s)",
            flush=True,
        )
    print(
        f"\n{data.n_clips} clips, descriptor {data.descriptor}, {args.rounds} rounds of "
        f"{args.queries_per_round} queries x {args.hits} hits; {platform.node()}\n"
    )
    print(summarise(runs, weights, args.rounds))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
