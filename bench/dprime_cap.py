"""Experiment behind the default d' cap (docs/RESULTS.md, "Defaults changed on this evidence").

For each seed of the dev split (METHOD.md sec 10.3), fits the semi-supervised metric twice on the
same training clips, with d' = min(N_L - 1 + 40, r - 1) (METHOD.md 7.5) and with
d' = min(N_L - 1 + 40, r // 2) (the shipped default), in two regimes: the paper's split (40 % of
the training clips of 77 % of the classes labeled) and a fully labeled library (every training
clip labeled). Prints per-seed R-precision and the paired mean differences.

    python -m bench.dprime_cap --features var/dev-features.npz --seeds 10

``--features`` is the cache ``kinemetric evaluate --features-cache`` writes (or
``kinemetric features --manifest … --out``).
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np
from threadpoolctl import threadpool_limits

from kinemetric.evaluate.metrics import evaluate_retrieval
from kinemetric.evaluate.protocol import stratified_split
from kinemetric.learn import make_learner


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--features", required=True)
    parser.add_argument("--seeds", type=int, default=10)
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    data = np.load(args.features, allow_pickle=False)
    X, S, n = data["vgpd"], data["sketch"], data["n_frames_used"]
    labels = data["labels"].astype(str)
    codes = np.unique(labels, return_inverse=True)[1]
    runs: dict[str, dict[str, list[float]]] = {
        m: {"euclidean": [], "r-1": [], "r//2": []} for m in ("paper", "full")
    }
    with threadpool_limits(1):
        for seed in range(args.seeds):
            split = stratified_split(labels, seed)
            Q, D = np.asarray(split.query), np.asarray(split.database)
            for mode, scores in runs.items():
                if mode == "paper":
                    train = np.asarray(split.training_indices())
                    y = np.asarray(split.training_targets(codes))
                else:
                    train = np.asarray(split.train)
                    y = codes[train]
                fit = {"frame_sketches": S[train], "frame_counts": n[train]}
                n_labeled = int(np.sum(y != -1))
                probe = make_learner("euclidean").fit(X[train], y, **fit)
                rank = np.linalg.matrix_rank(X[train])
                for name, d in (
                    ("euclidean", None),
                    ("r-1", min(n_labeled - 1 + 40, rank - 1)),
                    ("r//2", min(n_labeled - 1 + 40, rank // 2)),
                ):
                    est = probe if d is None else make_learner("semi_supervised", n_components=d)
                    if d is not None:
                        est.fit(X[train], y, **fit)
                    r = evaluate_retrieval(
                        est.transform(X[Q]), labels[Q], est.transform(X[D]), labels[D]
                    )
                    scores[name].append(r.r_precision)
                print(seed, mode, {k: round(v[-1], 3) for k, v in scores.items()}, flush=True)
    for mode, scores in runs.items():
        diff = np.array(scores["r//2"]) - np.array(scores["r-1"])
        means = {k: round(float(np.mean(v)), 3) for k, v in scores.items()}
        se = float(np.std(diff, ddof=1) / np.sqrt(len(diff))) if len(diff) > 1 else float("nan")
        print(f"{mode}: {means}  r//2 - (r-1): {np.mean(diff):+.3f} ± {se:.3f}")


if __name__ == "__main__":
    main()
