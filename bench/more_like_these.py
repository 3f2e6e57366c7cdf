"""More like these: does a query of several example clips retrieve better than one?

    nice -n 10 .venv/bin/python -m bench.more_like_these [--seeds 20] [--tune-seeds 20]

The dev clips (``$KINEMETRIC_SHARED/data/mocap-dev``) are split by the project protocol
(:func:`kinemetric.evaluate.stratified_split`, seed by seed). The default learner
(``semi_supervised``, default parameters) is fitted on the training clips only, as
``kinemetric evaluate`` does; Euclidean uses the normalisation scale of the same clips. Every
query then comes from the held-out clips (the protocol's queries and database, never a
training clip), as a user of ``POST /v1/search`` picks examples in the library:

- for every class with at least 4 held-out clips, ``--draws`` times: 3 of them, at random, are
  the positives; the ranked set is every other held-out clip (all classes), so the 1-, 2- and
  3-positive queries (the first 1, 2 or 3 positives) are scored on the same set and the same
  relevant clips: R-precision of the query class, ties by index;
- the hard negative is the best-ranked clip of another class under the 3-positive query (what a
  user marks as wrong first); it leaves the ranked set of both the query with it and the one
  without it, so removing a wrong answer is not counted as the negative's merit. Likewise the
  1-positive query with its own hard negative.

Queries are combined by :func:`kinemetric.rocchio.combine_examples` (the service's function),
``(1 + w) mean(P) - w mean(N)``, and, for comparison, by the textbook ``mean(P) - w mean(N)``.
The per-seed mean of each paired difference is reported as mean +- se over seeds (se =
sd / sqrt(n_seeds)). The default ``negative_weight`` is the weight of the grid with the best
3 pos + 1 neg gain under the learned metric on the ``--tune-seeds`` seeds (from 100 on), chosen
before the reported seeds (0..``--seeds``-1) are scored. Prints markdown for docs/RESULTS.md.
"""

from __future__ import annotations

import argparse
import time
import warnings
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from bench._devset import add_dev_arguments, load_dev_features
from kinemetric.evaluate import evaluate_retrieval, stratified_split
from kinemetric.evaluate._prescale import ScaleCache
from kinemetric.evaluate.experiment import FeatureSet
from kinemetric.evaluate.protocol import encode_labels
from kinemetric.evaluate.selection import DEFAULT_LEARNER
from kinemetric.learn import make_learner
from kinemetric.rocchio import combine_examples

METRICS = ("learned", "euclidean")
N_POSITIVE = 3
WEIGHTS = (0.05, 0.1, 0.25, 0.5, 0.75, 1.0)
TUNE_SEED_BASE = 100


def embeddings(data: FeatureSet, seed: int) -> tuple[dict[str, NDArray], NDArray, NDArray]:
    """Fit one seed's split; return the held-out clips embedded per metric, their codes, ids.

    Returns
    -------
    embedded : dict of str to ndarray of shape (n_heldout, dim)
        ``learned``: ``W^T (x * scale)``; ``euclidean``: ``x * scale`` (training clips' scale).
    codes : ndarray of shape (n_heldout,)
        Class code of each held-out clip.
    heldout : ndarray of shape (n_heldout,)
        Their rows in ``data``.
    """
    split = stratified_split(data.labels, seed)
    _, codes = encode_labels(data.labels)
    fit_idx = split.training_indices()
    scales = ScaleCache(
        data.X[fit_idx], data.sketch[fit_idx], data.n_frames[fit_idx], data.descriptor
    )
    heldout = np.sort(np.concatenate([split.query, split.database]))
    out = {}
    for metric, learner in (("learned", DEFAULT_LEARNER), ("euclidean", "euclidean")):
        fit_in = scales.fit_inputs(learner, {})
        est = make_learner(learner, **fit_in.params).fit(
            fit_in.X,
            split.training_targets(codes),
            frame_sketches=fit_in.frame_sketches,
            frame_counts=fit_in.frame_counts,
        )
        out[metric] = np.asarray(est.transform(fit_in.prepare(data.X[heldout])), dtype=np.float64)
    return out, codes[heldout], heldout


def _r_precision(y: NDArray, query: NDArray, codes: NDArray, cls: int, rows: NDArray) -> float:
    """R-precision of ``query`` (dim,) for class ``cls`` over the clips ``rows`` of ``y``."""
    d = np.sqrt(((y[rows] - query) ** 2).sum(axis=1))[None, :]  # (1, n_rows)
    return float(evaluate_retrieval(None, [cls], None, codes[rows], distances=d).r_precision)


def _hard_negative(y: NDArray, query: NDArray, codes: NDArray, cls: int, rows: NDArray) -> int:
    """The best-ranked clip of another class among ``rows`` (ties by index)."""
    others = rows[codes[rows] != cls]
    d = ((y[others] - query) ** 2).sum(axis=1)
    return int(others[np.argsort(d, kind="stable")[0]])


def score_seed(data: FeatureSet, seed: int, draws: int) -> dict[str, dict[str, float]]:
    """Mean R-precision of every condition over one seed's queries, per metric."""
    embedded, codes, _ = embeddings(data, seed)
    rng = np.random.default_rng([seed, 17])
    everyone = np.arange(codes.size)
    scores: dict[str, dict[str, list[float]]] = {m: {} for m in METRICS}

    def add(metric: str, name: str, value: float) -> None:
        scores[metric].setdefault(name, []).append(value)

    for cls in np.unique(codes):
        members = np.flatnonzero(codes == cls)
        if members.size < N_POSITIVE + 1:
            continue
        for _ in range(draws):
            pos = rng.choice(members, size=N_POSITIVE, replace=False)
            rows = np.setdiff1d(everyone, pos)
            for metric, y in embedded.items():
                for n in range(1, N_POSITIVE + 1):
                    q = combine_examples(y[pos[:n]])
                    add(metric, f"{n}pos", _r_precision(y, q, codes, cls, rows))
                for n in (1, N_POSITIVE):
                    q = combine_examples(y[pos[:n]])
                    neg = _hard_negative(y, q, codes, cls, rows)
                    rest = rows[rows != neg]
                    add(metric, f"{n}pos|-neg", _r_precision(y, q, codes, cls, rest))
                    for w in WEIGHTS:
                        q_neg = combine_examples(y[pos[:n]], y[[neg]], negative_weight=w)
                        add(metric, f"{n}pos+neg@{w}", _r_precision(y, q_neg, codes, cls, rest))
                        literal = q - w * y[neg]
                        add(
                            metric,
                            f"{n}pos+neg@{w}/lit",
                            _r_precision(y, literal, codes, cls, rest),
                        )
    return {m: {k: float(np.mean(v)) for k, v in s.items()} for m, s in scores.items()}


def paired(rows: Sequence[dict[str, dict[str, float]]], metric: str, a: str, b: str) -> str:
    """``mean +- se`` over seeds of the per-seed difference ``a - b``."""
    d = np.array([r[metric][a] - r[metric][b] for r in rows])
    return f"{d.mean():+.3f} ± {d.std(ddof=1) / np.sqrt(d.size):.3f}"


def mean_se(rows: Sequence[dict[str, dict[str, float]]], metric: str, a: str) -> str:
    """``mean +- se`` over seeds of condition ``a``."""
    v = np.array([r[metric][a] for r in rows])
    return f"{v.mean():.3f} ± {v.std(ddof=1) / np.sqrt(v.size):.3f}"


def choose_weight(rows: Sequence[dict[str, dict[str, float]]]) -> float:
    """The grid weight with the largest mean learned-metric gain of 3 pos + 1 hard negative."""
    gains = [
        np.mean([r["learned"][f"3pos+neg@{w}"] - r["learned"]["3pos|-neg"] for r in rows])
        for w in WEIGHTS
    ]
    return WEIGHTS[int(np.argmax(gains))]


def main(argv: list[str] | None = None) -> int:
    """Tune the negative weight, score the reported seeds, print the tables."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20, help="reported splits 0..N-1 (20)")
    parser.add_argument("--tune-seeds", type=int, default=20, help="splits that choose w (20)")
    parser.add_argument("--draws", type=int, default=3, help="positive sets per class (3)")
    add_dev_arguments(parser)
    args = parser.parse_args(argv)
    data = load_dev_features(args)
    started = time.perf_counter()
    with threadpool_limits(1), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # convergence chatter of the fits
        tune = [score_seed(data, TUNE_SEED_BASE + s, args.draws) for s in range(args.tune_seeds)]
        w = choose_weight(tune)
        rows = [score_seed(data, s, args.draws) for s in range(args.seeds)]
    n_q = len([c for c in np.unique(data.labels)])
    print(
        f"descriptor {data.descriptor}, {data.n_clips} clips, {n_q} classes; "
        f"{args.seeds} seeds reported, {args.tune_seeds} tuning seeds, {args.draws} draws; "
        f"{time.perf_counter() - started:.0f} s\n"
    )
    print("Tuning seeds: gain of 3 pos + 1 hard negative over 3 pos, learned metric")
    print("| w | affine (1+w)P - wN | textbook P - wN |\n|---:|---:|---:|")
    for x in WEIGHTS:
        print(
            f"| {x} | {paired(tune, 'learned', f'3pos+neg@{x}', '3pos|-neg')} | "
            f"{paired(tune, 'learned', f'3pos+neg@{x}/lit', '3pos|-neg')} |"
        )
    print(f"\nchosen negative_weight = {w}\n")
    print("Reported seeds: R-precision of the query class (mean ± se over seeds)")
    print("| metric | 1 pos | 2 pos | 3 pos | 3 pos − 1 pos | 2 pos − 1 pos |")
    print("|---|---:|---:|---:|---:|---:|")
    for m in METRICS:
        print(
            f"| {m} | {mean_se(rows, m, '1pos')} | {mean_se(rows, m, '2pos')} | "
            f"{mean_se(rows, m, '3pos')} | {paired(rows, m, '3pos', '1pos')} | "
            f"{paired(rows, m, '2pos', '1pos')} |"
        )
    print(
        f"\nlearned − euclidean: 1 pos {paired_cross(rows, '1pos')}, "
        f"3 pos {paired_cross(rows, '3pos')}\n"
    )
    print(f"Negatives (w = {w}; the hard negative is left out of both rankings)")
    print("| metric | n pos | without | with 1 hard neg | gain | gain, textbook form |")
    print("|---|---:|---:|---:|---:|---:|")
    for m in METRICS:
        for n in (1, N_POSITIVE):
            print(
                f"| {m} | {n} | {mean_se(rows, m, f'{n}pos|-neg')} | "
                f"{mean_se(rows, m, f'{n}pos+neg@{w}')} | "
                f"{paired(rows, m, f'{n}pos+neg@{w}', f'{n}pos|-neg')} | "
                f"{paired(rows, m, f'{n}pos+neg@{w}/lit', f'{n}pos|-neg')} |"
            )
    print("\nReported seeds, every weight (gain of 3 pos + 1 neg, learned / euclidean)")
    print("| w | learned | euclidean |\n|---:|---:|---:|")
    for x in WEIGHTS:
        print(
            f"| {x} | {paired(rows, 'learned', f'3pos+neg@{x}', '3pos|-neg')} | "
            f"{paired(rows, 'euclidean', f'3pos+neg@{x}', '3pos|-neg')} |"
        )
    return 0


def paired_cross(rows: Sequence[dict[str, dict[str, float]]], cond: str) -> str:
    """``mean +- se`` over seeds of learned minus Euclidean for one condition."""
    d = np.array([r["learned"][cond] - r["euclidean"][cond] for r in rows])
    return f"{d.mean():+.3f} ± {d.std(ddof=1) / np.sqrt(d.size):.3f}"


if __name__ == "__main__":
    raise SystemExit(main())
