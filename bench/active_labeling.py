"""Simulated labeling sessions on the dev set: the "to label" queue against random picks.

Run ``nice -n 10 .venv/bin/python -m bench.active_labeling`` (``--help`` for options). For each
seed, the protocol's stratified split (:func:`kinemetric.evaluate.protocol.stratified_split`,
every class labeled) gives held-out queries; the other clips (its database and training parts)
are the library, unlabeled but for ``--start`` labels per class. Each round the learner is
refitted on the library (the default ``semi_supervised`` configuration of the training job,
:data:`kinemetric.evaluate.selection.PREFERRED`), the queries' R-precision against the library is
recorded, and ``--batch`` more library clips are labeled: the first of the
queue (:func:`kinemetric.labeling.labeling_priority` over the suggestions and calibrated
confidences the service would show), or random ones. Both strategies see the same split and start
from the same labels. Prints one JSON line per seed and strategy, then the summary (mean ± se of
R-precision per round, and the first round at which the queue reaches random's last round), and
writes ``docs/results/active_labeling.json`` and ``docs/results/active_labeling.png``.
"""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from bench._devset import add_dev_arguments, load_dev_features
from kinemetric.evaluate._prescale import ScaleCache
from kinemetric.evaluate.metrics import evaluate_retrieval
from kinemetric.evaluate.protocol import encode_labels, stratified_split
from kinemetric.evaluate.selection import DEFAULT_LEARNER, PREFERRED
from kinemetric.labeling import LEARNED_CALIBRATION, labeling_priority, suggest_labels
from kinemetric.learn import make_learner

STRATEGIES = ("queue", "random", "uncertainty")  # uncertainty: the queue's first factor alone
DEFAULT_STRATEGIES = ("queue", "random")


def _fit_embed(scales: ScaleCache, X_all: np.ndarray, y_fit: np.ndarray):
    fit_in = scales.fit_inputs(DEFAULT_LEARNER, dict(PREFERRED))
    est = make_learner(DEFAULT_LEARNER, **fit_in.params)
    y_str = np.where(y_fit >= 0, y_fit.astype(str), "-1")
    est.fit(fit_in.X, y_str)
    return est.transform(fit_in.prepare(X_all))


def _session(data, codes, n_classes, split, strategy, args, seed) -> list[float]:
    rng = np.random.default_rng(seed + 1000)
    pool = np.concatenate([split.train, split.database])  # the library: every non-query clip
    fit_idx = pool
    scales = ScaleCache(
        data.X[fit_idx], data.sketch[fit_idx], data.n_frames[fit_idx], data.descriptor
    )
    start_rng = np.random.default_rng(seed)  # same start for both strategies
    known = np.zeros(pool.size, dtype=bool)
    for cls in range(n_classes):
        members = np.flatnonzero(codes[pool] == cls)
        known[start_rng.permutation(members)[: args.start]] = True
    curve = []
    n_rounds = _rounds(args, strategy)
    for _round in range(n_rounds + 1):
        y_fit = np.full(fit_idx.size, -1, dtype=np.int64)
        y_fit[known] = codes[pool][known]
        Z = _fit_embed(scales, data.X, y_fit)  # (n_clips, n_components)
        scores = evaluate_retrieval(Z[split.query], codes[split.query], Z[pool], codes[pool])
        curve.append(float(scores.r_precision))
        if _round == n_rounds or known.all():
            break
        y_pool = np.where(known, codes[pool], -1)
        if strategy == "random":
            n_pick = min(args.batch, int((~known).sum()))
            pick = rng.choice(np.flatnonzero(~known), size=n_pick, replace=False)
        else:
            Zp = Z[pool]
            s = suggest_labels(Zp, y_pool, n_classes=n_classes)
            conf = LEARNED_CALIBRATION(s.score)
            if strategy == "uncertainty":
                pick = s.index[np.argsort(conf, kind="stable")[: args.batch]]
            else:
                pick = labeling_priority(Zp, y_pool, conf, s.code, n=args.batch)
        known[pick] = True
    return curve


_WORKER: dict = {}


def _init_worker(args) -> None:
    data = load_dev_features(args)
    classes, codes = encode_labels(data.labels)
    _WORKER.update(data=data, codes=codes, n_classes=classes.size, args=args)


def _rounds(args, strategy: str) -> int:
    return args.rounds if strategy == "random" else args.queue_rounds


def _task(seed: int, strategy: str) -> list[float]:
    w = _WORKER
    split = stratified_split(w["data"].labels, seed, labeled_class_fraction=1.0)
    with threadpool_limits(1), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return _session(w["data"], w["codes"], w["n_classes"], split, strategy, w["args"], seed)


def main(argv: list[str] | None = None) -> int:
    """Run the sessions, print their curves and the summary, write the figure."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1 (default 10)")
    parser.add_argument("--rounds", type=int, default=10, help="labeling rounds (default 10)")
    parser.add_argument(
        "--queue-rounds",
        type=int,
        default=7,
        help="rounds of the queue strategies (default 7: the target compares them with random's "
        "last round)",
    )
    parser.add_argument("--batch", type=int, default=10, help="labels per round (default 10)")
    parser.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument(
        "--resume", type=Path, default=None, help="JSON-lines file of finished sessions to reuse"
    )
    parser.add_argument(
        "--strategies", nargs="+", choices=STRATEGIES, default=list(DEFAULT_STRATEGIES)
    )
    parser.add_argument("--start", type=int, default=2, help="labels per class at start")
    add_dev_arguments(parser, out=True)
    args = parser.parse_args(argv)
    load_dev_features(args)  # fills the cache for the worker processes
    done: dict[tuple[int, str], list[float]] = {}
    if args.resume is not None and args.resume.is_file():
        for line in args.resume.read_text().splitlines():
            row = json.loads(line)
            done[(row["seed"], row["strategy"])] = row["r_precision"]
    tasks = [
        (seed, strategy)
        for seed in range(args.seeds)
        for strategy in args.strategies
        if (seed, strategy) not in done
    ]
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(
        max_workers=args.jobs, initializer=_init_worker, initargs=(args,)
    ) as pool:
        futures = {pool.submit(_task, seed, strategy): (seed, strategy) for seed, strategy in tasks}
        for future in as_completed(futures):
            seed, strategy = futures[future]
            done[(seed, strategy)] = future.result()
            line = json.dumps(
                {"seed": seed, "strategy": strategy, "r_precision": done[(seed, strategy)]}
            )
            print(line, flush=True)
            if args.resume is not None:
                with args.resume.open("a") as fh:
                    fh.write(line + "\n")
    curves = {
        strategy: [
            done[(seed, strategy)][: _rounds(args, strategy) + 1] for seed in range(args.seeds)
        ]
        for strategy in args.strategies
    }
    summary = _summary(curves, args)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "active_labeling.json").write_text(json.dumps(summary, indent=1) + "\n")
    _plot(summary, args.out / "active_labeling.png")
    print(json.dumps(summary, indent=1))
    return 0


def _summary(curves: dict[str, list[list[float]]], args) -> dict:
    out: dict = {"seeds": args.seeds, "batch": args.batch, "start_per_class": args.start}
    for strategy, rows in curves.items():
        a = np.asarray(rows)  # (n_seeds, n_rounds + 1)
        out[strategy] = {
            "mean": np.round(a.mean(axis=0), 4).tolist(),
            "se": np.round(a.std(axis=0, ddof=1) / np.sqrt(a.shape[0]), 4).tolist(),
        }
    target = out["random"]["mean"][-1]
    out["random_final"] = target
    r = np.asarray(curves["random"])
    for strategy in curves:
        if strategy == "random":
            continue
        q = np.asarray(curves[strategy])
        reached = [i for i, v in enumerate(out[strategy]["mean"]) if v >= target]
        n = min(q.shape[1], r.shape[1])
        diff = q[:, :n] - r[:, :n]  # paired by seed, over the rounds both ran
        per_seed = []
        for qs, rs in zip(q, r, strict=True):  # per seed: first round at random's last value
            hit = np.flatnonzero(qs >= rs[-1])
            per_seed.append(int(hit[0]) if hit.size else None)
        prefix = "" if strategy == "queue" else f"{strategy}_"
        out[f"{strategy}_rounds_to_reach_random_final"] = reached[0] if reached else None
        out[f"{prefix}per_seed_rounds_to_reach"] = per_seed
        out[f"{prefix}paired_gain"] = {
            "mean": np.round(diff.mean(axis=0), 4).tolist(),
            "se": np.round(diff.std(axis=0, ddof=1) / np.sqrt(diff.shape[0]), 4).tolist(),
        }
    return out


def _plot(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    styles = {"queue": "o-", "random": "s--", "uncertainty": "^:"}
    for strategy, style in styles.items():
        if strategy not in summary:
            continue
        m, se = summary[strategy]["mean"], summary[strategy]["se"]
        ax.errorbar(range(len(m)), m, yerr=se, fmt=style, label=strategy, capsize=2)
    ax.axhline(summary["random_final"], color="grey", linestyle=":", label="random, last round")
    ax.set(
        xlabel=f"round ({summary['batch']} labels each)",
        ylabel="R-precision (held-out queries vs library)",
        title=f"Labeling sessions, {summary['seeds']} seeds, mean ± se",
    )
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)


if __name__ == "__main__":
    raise SystemExit(main())
