"""Time of the label suggestions and the "to label" queue at library sizes up to 10,000 clips.

Run ``nice -n 10 .venv/bin/python -m bench.suggest_speed``. What the service computes once
per catalog version (:func:`service.core.suggestions.compute_suggestions` calls these two
functions): the suggestions of every unlabeled clip (:func:`kinemetric.labeling.suggest_labels`
with its calibration) and the queue's first 200 clips
(:func:`kinemetric.labeling.labeling_priority`), on random clustered embeddings with 40 % of the
clips labeled in 30 classes. ``dim`` 28 is a learned model's embedding on the dev set (one fewer
than its classes), 3655 the raw ``motion@1`` vector the Euclidean metric uses before any model is
active. Prints one JSON line per size, with the load average, since the host is shared.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
from threadpoolctl import threadpool_limits

from kinemetric.labeling import LEARNED_CALIBRATION, labeling_priority, suggest_labels


def _library(n: int, dim: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    truth = rng.integers(0, 30, n)
    centres = rng.normal(size=(30, dim)).astype(np.float32) * 3
    Z = centres[truth] + rng.normal(size=(n, dim)).astype(np.float32)
    codes = np.where(rng.random(n) < 0.4, truth, -1)
    return Z, codes


def main(argv: list[str] | None = None) -> int:
    """Time each size and print the lines."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000])
    parser.add_argument("--dims", type=int, nargs="+", default=[28, 3655])
    parser.add_argument("--repeat", type=int, default=3, help="best of N (default 3)")
    args = parser.parse_args(argv)
    with threadpool_limits(1):
        for dim in args.dims:
            for n in args.sizes:
                Z, codes = _library(n, dim)
                best_s = best_q = float("inf")
                for _ in range(args.repeat):
                    start = time.perf_counter()
                    s = suggest_labels(Z, codes, n_classes=30)
                    conf = LEARNED_CALIBRATION(s.score)
                    mid = time.perf_counter()
                    labeling_priority(Z, codes, conf, s.code, n=200)
                    end = time.perf_counter()
                    best_s, best_q = min(best_s, mid - start), min(best_q, end - mid)
                line = {
                    "n_clips": n,
                    "dim": dim,
                    "n_unlabeled": int((codes < 0).sum()),
                    "suggest_s": round(best_s, 3),
                    "queue_s": round(best_q, 3),
                    "load_average_1min": round(os.getloadavg()[0], 1),
                }
                print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
