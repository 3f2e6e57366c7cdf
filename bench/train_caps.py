"""Does capping the span and the reconstructions cost R-precision where the caps bind?

    .venv/bin/python -m bench.train_caps --seeds 5 --n-train 1000

On the dev set (128 training clips) ``max_rank=512`` and ``max_unlabeled=2000`` never bind, so
``kinemetric evaluate`` compares them with the uncapped fit only trivially. Here each seed's
protocol split (queries, database, training clips and which of them are labeled) is drawn as
``kinemetric evaluate`` draws it; the training clips are then resampled to ``--n-train`` clips
(with replacement, multiplicative log-normal noise of sigma 0.3 per feature, the source clip's
label status and sketch), so the fit sees a library where the caps bind, and the real query clips
are ranked against the real database clips. The same library is fitted with the defaults
(capped) and with ``max_rank=None, max_unlabeled=None`` (``--caps`` gives other cap values).
Prints per-seed R-precision and the paired difference.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def enlarge(data, split, n_train: int, seed: int):
    """Append ``n_train`` noisy copies of the split's training clips; return data and split."""
    from kinemetric.evaluate.protocol import Split

    rng = np.random.default_rng(seed + 1000)
    src = rng.choice(split.train, size=n_train, replace=True)
    noise = np.exp(0.3 * rng.standard_normal((n_train, data.X.shape[1])))
    n0 = data.n_clips
    big = dataclasses.replace(
        data,
        vgpd=np.concatenate([data.vgpd, data.vgpd[src]]),
        vectors=np.concatenate([data.X, data.X[src] * noise]),
        sketch=np.concatenate([data.sketch, data.sketch[src]]),
        n_frames=np.concatenate([data.n_frames, data.n_frames[src]]),
        labels=np.concatenate([data.labels, data.labels[src]]),
        sources=np.concatenate([data.sources, data.sources[src]]),
        paths=np.concatenate([data.paths, data.paths[src]]),
    )
    copies = n0 + np.arange(n_train)
    labeled = copies[np.isin(src, split.labeled)]
    return big, Split(
        split.seed,
        split.classes,
        split.labeled_classes,
        split.query,
        split.database,
        copies,
        labeled,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--n-train", type=int, default=1000)
    parser.add_argument("--descriptor", default="motion")
    parser.add_argument("--features-cache", type=Path, default=REPO / "var" / "bench-train-dev.npz")
    parser.add_argument("--caps", type=int, nargs=2, default=None, metavar=("RANK", "UNLABELED"))
    args = parser.parse_args(argv)

    from threadpoolctl import threadpool_limits

    from kinemetric.commands.evaluate import load_feature_set
    from kinemetric.evaluate.experiment import MethodSpec, run_method
    from kinemetric.evaluate.protocol import stratified_split

    shared = Path(os.environ.get("KINEMETRIC_SHARED", REPO.parent / "shared"))
    manifest = shared / "data" / "mocap-dev" / "manifest.csv"
    data = load_feature_set(
        manifest,
        args.features_cache,
        feature_options={"descriptor": args.descriptor},
        progress=False,
    )
    capped = {} if args.caps is None else {"max_rank": args.caps[0], "max_unlabeled": args.caps[1]}
    specs = [
        MethodSpec("capped", "semi_supervised", capped),
        MethodSpec("exact", "semi_supervised", {"max_rank": None, "max_unlabeled": None}),
    ]
    rows = []
    with threadpool_limits(limits=1, user_api="blas"):
        for seed in range(args.seeds):
            split = stratified_split(data.labels, seed)
            big, big_split = enlarge(data, split, args.n_train, seed)
            out = {}
            for spec in specs:
                start = time.process_time()
                res = run_method(spec, big, big_split)
                out[spec.name] = (res.scores.r_precision, time.process_time() - start)
            rows.append(out)
            print(
                f"seed {seed}: capped {out['capped'][0]:.4f} ({out['capped'][1]:.0f} s CPU), "
                f"exact {out['exact'][0]:.4f} ({out['exact'][1]:.0f} s CPU)",
                flush=True,
            )
    d = np.array([r["capped"][0] - r["exact"][0] for r in rows])
    se = d.std(ddof=1) / np.sqrt(d.size) if d.size > 1 else float("nan")
    print(
        f"capped - exact over {d.size} seeds (N = {args.n_train} training clips): "
        f"{d.mean():+.4f} ± {se:.4f} (se); wins/ties/losses "
        f"{int((d > 1e-12).sum())}/{int((abs(d) <= 1e-12).sum())}/{int((d < -1e-12).sum())}; "
        f"mean R-precision capped {np.mean([r['capped'][0] for r in rows]):.4f}, "
        f"exact {np.mean([r['exact'][0] for r in rows]):.4f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
