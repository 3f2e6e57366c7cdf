"""Training benchmark: fit time, peak memory and time per step of the metric learners vs N.

Run ``.venv/bin/python -m bench.train`` (``--help`` for options). Every fit runs in its own
subprocess, which generates its synthetic data, fits, and reports its wall time and its peak
resident set size (``resource.getrusage(RUSAGE_SELF).ru_maxrss`` of that process, so the
interpreter, the libraries and the data are included; the RSS before the fit is reported beside
it). ``--write-docs`` replaces the "## Training" section of docs/BENCHMARKS.md with the results,
leaving the other sections as they are.

The synthetic data imitate normalised VGPD: non-negative, highly correlated vectors (pairwise
cosine above 0.9) from a low-rank non-negative mixture with class structure plus non-negative
noise, each feature rescaled to a maximum between 0.008 and 0.25 (variances of values in
[0, 1]); 52 classes, 40 of them with 40% of their clips labeled (about 30% of all clips), as in
METHOD.md sec 10.1.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs" / "BENCHMARKS.md"
SECTION = "## Training"
N_FEATURES = 1683
DEFAULT_SIZES = (500, 1000, 2000, 3634)
STEPS = ("svd", "group_lasso", "sparse_coding", "products", "trace_ratio")


def synthetic_vgpd(
    n_clips: int,
    n_features: int = N_FEATURES,
    *,
    n_classes: int = 52,
    n_labeled_classes: int = 40,
    labeled_fraction: float = 0.4,
    rank: int = 20,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """VGPD-like training data.

    Returns
    -------
    X : ndarray of shape (n_clips, n_features)
        Non-negative clips.
    y : ndarray of shape (n_clips,)
        Class index for labeled clips, -1 for unlabeled ones.
    classes : ndarray of shape (n_clips,)
        The true class of every clip.
    """
    rng = np.random.default_rng(seed)
    feature_scale = 10.0 ** rng.uniform(-1.0, 1.0, size=n_features)  # spread before the rescale
    basis = rng.gamma(2.0, 1.0, size=(rank, n_features)) * feature_scale
    proto = rng.gamma(1.0, 1.0, size=(n_classes, rank))
    classes = rng.permutation(np.arange(n_clips) % n_classes)
    coef = proto[classes] * rng.uniform(0.6, 1.4, size=(n_clips, rank))
    noise = 0.3 * rng.gamma(1.0, 1.0, size=(n_clips, n_features)) * feature_scale
    X = coef @ basis + noise
    # like normalised VGPD (variances of values in [0, 1], so at most 0.25), with features that
    # barely move beside features that move a lot
    X *= (0.25 / X.max(axis=0)) * 10.0 ** rng.uniform(-1.5, 0.0, size=n_features)
    labeled_classes = rng.permutation(n_classes)[:n_labeled_classes]
    labeled = np.isin(classes, labeled_classes) & (rng.random(n_clips) < labeled_fraction)
    y = np.where(labeled, classes, -1)
    return X, y, classes


def _child(spec: dict) -> dict:
    """Fit one learner on freshly generated data; runs inside the subprocess."""
    import warnings

    from kinemetric.learn import make_learner

    X, y, _ = synthetic_vgpd(spec["n"], spec.get("n_features", N_FEATURES), seed=spec["seed"])
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    model = make_learner(spec["learner"], **spec["params"])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        start = time.perf_counter()
        model.fit(X, y)
        seconds = time.perf_counter() - start
    out = {
        "seconds": seconds,
        "rss_before_mib": rss_before / 1024,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "n_components": int(getattr(model, "n_components_", 0)),
        "n_labeled": int(np.sum(y != -1)),
        "warnings": sorted({f"{w.category.__name__}: {w.message}"[:160] for w in caught}),
    }
    for name in ("timings_", "n_nonzero_"):
        value = getattr(model, name, None)
        if value is not None:
            out[name] = {k: float(v) for k, v in value.items() if np.ndim(v) == 0}
    for name in ("ratio_", "n_iter_", "rank_"):  # n_iter_: Newton steps, or NCA's L-BFGS
        if hasattr(model, name):
            out[name] = float(getattr(model, name))
    return out


def run_fit(
    n: int,
    learner: str,
    params: dict,
    seed: int = 0,
    blas_threads: int | None = None,
    n_features: int = N_FEATURES,
) -> dict:
    """Fit in a fresh subprocess and return its measurements."""
    spec = {"n": n, "learner": learner, "params": params, "seed": seed, "n_features": n_features}
    env = dict(os.environ)
    if blas_threads is not None:
        env.update({k: str(blas_threads) for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")})
    proc = subprocess.run(
        [sys.executable, "-m", "bench.train", "--child", json.dumps(spec)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"fit {spec} failed:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _slope(ns: list[int], values: list[float]) -> float:
    """Least-squares slope of log(value) against log(N): the empirical growth exponent."""
    ok = [(a, b) for a, b in zip(ns, values, strict=True) if b > 0]
    if len(ok) < 2:
        return float("nan")
    x, v = np.log([a for a, _ in ok]), np.log([b for _, b in ok])
    return float(np.polyfit(x, v, 1)[0])


def render(
    results: list[dict],
    command: str,
    nca_max_iter: int,
    blas_threads: int | None,
    n_features: int = N_FEATURES,
) -> str:
    """The "## Training" section as markdown."""
    ours = [r for r in results if r["learner"] == "semi_supervised"]
    by = {(r["learner"], r["n"]): r for r in results}
    lines = [
        SECTION,
        "",
        f"Command: `{command}` (one run; {platform.machine()}, "
        f"{_cpu_count()} cores shared with other work, numpy {np.__version__}, BLAS threads "
        f"{blas_threads or 'default'}). "
        "Each fit runs in its own subprocess; memory is that process's peak resident set "
        "size (`getrusage` `ru_maxrss`: interpreter, libraries and data included; the RSS "
        f"before the fit is in brackets). Synthetic VGPD-like data at d = {n_features} (see "
        "`bench/train.py`: non-negative low-rank mixture with class structure plus noise, "
        "pairwise cosine > 0.9), 52 classes, 40 of them 40% labeled (about 30% of the clips "
        'labeled), `norm="none"`.',
        "",
        "`semi_supervised` is `SemiSupervisedTraceRatio` with its defaults (beta_s 1, beta_G "
        "0.03, beta_S 0.1, rho 0.1, debiased residuals, gamma 1e-2, d' = min(N_L - 1 + 40, "
        f"r // 2)). NCA runs at the same d' on the labeled clips (L-BFGS capped at "
        f"max_iter={nca_max_iter}); LDA has at most C_L - 1 = 39 directions, so it runs at 39.",
        "",
        "| N | N_L | d' | semi_supervised s | peak RSS MiB | NCA s (ratio) | NCA MiB | "
        "LDA s (ratio) | LDA MiB |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in ours:
        nca, lda = by.get(("nca", r["n"])), by.get(("lda", r["n"]))

        def cell(other, r=r):
            if other is None:
                return "-", "-"
            ratio = other["seconds"] / r["seconds"]
            return f"{other['seconds']:.1f} ({ratio:.2f}x)", f"{other['peak_rss_mib']:.0f}"

        nca_s, nca_m = cell(nca)
        lda_s, lda_m = cell(lda)
        lines.append(
            f"| {r['n']} | {r['n_labeled']} | {r['n_components']} | {r['seconds']:.1f} | "
            f"{r['peak_rss_mib']:.0f} ({r['rss_before_mib']:.0f}) | {nca_s} | {nca_m} | "
            f"{lda_s} | {lda_m} |"
        )
    lines += [
        "",
        "Time per step of `semi_supervised` (seconds), the share of the fit, and the growth "
        "exponent b of time ~ N^b fitted over the sizes:",
        "",
        "| N | " + " | ".join(STEPS) + " | mean nnz per sparse code | non-zero rows per class |",
        "|---:|" + "---:|" * (len(STEPS) + 2),
    ]
    for r in ours:
        t = r.get("timings_", {})
        cells = [f"{t.get(s, 0.0):.2f} ({100 * t.get(s, 0.0) / r['seconds']:.0f}%)" for s in STEPS]
        nz = r.get("n_nonzero_", {})
        lines.append(
            f"| {r['n']} | "
            + " | ".join(cells)
            + f" | {nz.get('sparse_nnz_mean', float('nan')):.1f}"
            + f" | {nz.get('group_rows_mean', float('nan')):.1f} |"
        )
    ns = [r["n"] for r in ours]
    exps = [_slope(ns, [r.get("timings_", {}).get(s, 0.0) for r in ours]) for s in STEPS]
    total_exp = _slope(ns, [r["seconds"] for r in ours])
    lines.append("| b | " + " | ".join(f"{e:.2f}" for e in exps) + f" | total {total_exp:.2f} | |")
    loads = [x for r in results for x in r.get("load", ())]
    if loads:
        lines += [
            "",
            f"1-minute load average of the machine during the fits: {min(loads):.1f} to "
            f"{max(loads):.1f} (2 cores; other engineers' jobs ran at the same time, so times "
            "are upper bounds for an idle machine).",
        ]
    warned = sorted({w for r in results for w in r.get("warnings", [])})
    lines += ["", "Warnings during the fits: " + ("; ".join(warned) if warned else "none") + "."]
    return "\n".join(lines) + "\n"


def _cpu_count() -> int:
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def write_section(path: Path, section: str) -> None:
    """Replace (or append) the "## Training" section of ``path``, keeping every other section."""
    text = path.read_text() if path.exists() else "# Benchmarks\n"
    pattern = re.compile(rf"^{re.escape(SECTION)}\n.*?(?=^## |\Z)", re.S | re.M)
    if pattern.search(text):
        text = pattern.sub(lambda _: section + "\n", text, count=1)
    else:
        text = text.rstrip("\n") + "\n\n" + section
    path.write_text(text.rstrip("\n") + "\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=list(DEFAULT_SIZES))
    parser.add_argument("--learners", nargs="+", default=["semi_supervised", "nca", "lda"])
    parser.add_argument("--nca-max-iter", type=int, default=50)
    parser.add_argument(
        "--blas-threads",
        type=int,
        default=None,
        help="OPENBLAS_NUM_THREADS for the fits (default: the library's own choice)",
    )
    parser.add_argument(
        "--features",
        type=int,
        default=N_FEATURES,
        help=f"length of the clip vectors (default {N_FEATURES}, the VGPD; 3655 is motion@1)",
    )
    parser.add_argument("--write-docs", action="store_true", help=f"update {DOCS.name}")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(_child(json.loads(args.child))))
        return 0
    results = []
    for n in args.sizes:
        d_prime = None
        for learner in args.learners:
            params: dict = {"norm": "none"}
            if learner == "nca":
                params.update(n_components=d_prime, max_iter=args.nca_max_iter)
            load_before = os.getloadavg()[0]
            res = run_fit(
                n, learner, params, blas_threads=args.blas_threads, n_features=args.features
            )
            res.update(n=n, learner=learner, load=(load_before, os.getloadavg()[0]))
            if learner == "semi_supervised":
                d_prime = res["n_components"]
            results.append(res)
            print(
                f"N={n:5d} {learner:16s} {res['seconds']:8.2f} s  peak RSS "
                f"{res['peak_rss_mib']:7.0f} MiB  d'={res['n_components']}  "
                f"n_iter={res.get('n_iter_', float('nan')):.0f}  "
                + " ".join(f"{k}={v:.2f}" for k, v in res.get("timings_", {}).items()),
                flush=True,
            )
    command = ".venv/bin/python -m bench.train " + " ".join(argv or sys.argv[1:])
    section = render(results, command.strip(), args.nca_max_iter, args.blas_threads, args.features)
    print(section)
    if args.write_docs:
        write_section(DOCS, section)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
