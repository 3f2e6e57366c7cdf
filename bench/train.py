"""Training benchmark: fit time, peak memory and time per step of the metric learners vs N.

Run ``.venv/bin/python -m bench.train`` (``--help`` for options); ``--job`` times the whole
training job instead (see :func:`_job_child`). Every fit runs in its own
subprocess, which generates its synthetic data, fits, and reports its wall time and its peak
resident set size (``VmHWM`` of that process, so the interpreter, the libraries and the data are
included; not ``ru_maxrss``, which Linux carries over fork + exec from the parent; the RSS before
the fit is reported beside it). ``--write-docs`` replaces the "## Training" section of
docs/BENCHMARKS.md with the results, leaving the other sections as they are.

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
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench.procmem import peak_rss_mib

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
    rss_before = peak_rss_mib()
    model = make_learner(spec["learner"], **spec["params"])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        start, cpu = time.perf_counter(), time.process_time()
        model.fit(X, y)
        seconds = time.perf_counter() - start
        cpu = time.process_time() - cpu
    out = {
        "seconds": seconds,
        "cpu_seconds": cpu,
        "rss_before_mib": rss_before,
        "peak_rss_mib": peak_rss_mib(),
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


def resampled_dev(
    n_clips: int, descriptor: str, cache: Path, *, labeled_fraction: float = 0.25, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A library of ``n_clips`` from the dev clips, as in RESULTS.md, "Cost of model selection".

    Clips are drawn with replacement from the dev set; each vector gets multiplicative
    log-normal noise (sigma 0.3) per feature; the sketch and frame count are the source clip's;
    a random ``labeled_fraction`` keeps its label, the rest are unlabeled (``"-1"``).

    Returns
    -------
    X : ndarray of shape (n_clips, n_features)
    y : ndarray of str, shape (n_clips,)
    sketches : ndarray of shape (n_clips, n_levels, 1683), float32 as the worker stores them
    counts : ndarray of shape (n_clips,)
    """
    from kinemetric.commands.evaluate import load_feature_set

    manifest = Path(os.environ.get("KINEMETRIC_SHARED", REPO.parent / "shared"))
    manifest = manifest / "data" / "mocap-dev" / "manifest.csv"
    data = load_feature_set(
        manifest, cache, feature_options={"descriptor": descriptor}, progress=False
    )
    rng = np.random.default_rng(seed)
    src = rng.integers(0, data.n_clips, size=n_clips)
    X = data.X[src]  # (n_clips, n_features)
    for start in range(0, n_clips, 1024):  # in blocks: no N x d temporaries (same numbers)
        block = X[start : start + 1024]
        block *= np.exp(0.3 * rng.standard_normal(block.shape))
    y = np.where(rng.random(n_clips) < labeled_fraction, data.labels[src], "-1").astype(str)
    return X, y, np.ascontiguousarray(data.sketch[src]), data.n_frames[src].copy()


def _job_child(spec: dict) -> dict:
    """Run the training job's selection and refit, as ``worker.jobs.train`` calls it."""
    from threadpoolctl import threadpool_limits

    from kinemetric.evaluate.selection import fit_with_validation
    from kinemetric.features.descriptor import get_descriptor

    X, y, sketches, counts = resampled_dev(spec["n"], spec["descriptor"], Path(spec["cache"]))
    rss_before = peak_rss_mib()
    steps: list[tuple[float, str]] = []
    start = time.perf_counter()
    cpu = time.process_time()

    def progress(fraction: float, message: str) -> None:
        steps.append((time.perf_counter() - start, message))

    with threadpool_limits(limits=spec.get("blas_threads") or None, user_api="blas"):
        result = fit_with_validation(
            X,
            y,
            sketches,
            counts,
            progress=progress,
            descriptor=get_descriptor(spec["descriptor"]).key,
        )
    seconds = time.perf_counter() - start
    m = result.metrics
    refit_at = next((t for t, msg in steps if msg.startswith("refit")), seconds)
    return {
        "seconds": seconds,
        "cpu_seconds": time.process_time() - cpu,
        "selection_seconds": refit_at,
        "refit_seconds": m["refit_seconds"],
        "rss_before_mib": rss_before,
        "peak_rss_mib": peak_rss_mib(),
        "n_labeled": m["n_labeled"],
        "n_validation": m["n_validation"],
        "n_features": int(X.shape[1]),
        "validation_r_precision": m["validation"]["r_precision"],
        "euclidean_r_precision": m["euclidean_baseline"]["r_precision"],
        "chosen": m["validation"]["params"],
        "grid_fit_seconds": [row["fit_seconds"] for row in m["grid"]],
        "n_components": int(result.estimator.n_components_),
        "rank": int(result.estimator.rank_),
    }


def run_job(n: int, descriptor: str, cache: Path, blas_threads: int | None) -> dict:
    """Time one whole training job in a fresh subprocess."""
    spec = {"n": n, "descriptor": descriptor, "cache": str(cache), "blas_threads": blas_threads}
    return _run_child("--job-child", spec, dict(os.environ))


def _run_child(flag: str, spec: dict, env: dict) -> dict:
    """Run ``python -m bench.train FLAG SPEC`` and return the JSON of its last line."""
    proc = subprocess.run(
        [sys.executable, "-m", "bench.train", flag, json.dumps(spec)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"{flag} {spec} failed:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def render_job(results: list[dict], command: str, descriptor: str) -> str:
    """Markdown table of ``--job`` runs, with the growth exponents."""
    lines = [
        f"Command: `{command}` (one run; {platform.machine()}, {_cpu_count()} cores shared "
        f"with other work, numpy {np.__version__}). Descriptor `{descriptor}`; the dev clips "
        "resampled with multiplicative log-normal noise (sigma 0.3) per feature, a quarter "
        "labeled; `fit_with_validation` with the worker's arguments (12-configuration grid, "
        "one-SE rule, sketches for the normalisation), one BLAS thread; each job in its own "
        "process; memory is its peak RSS (`VmHWM`, data and sketches included; before the job "
        "in brackets).",
        "",
        "| N | labeled | validation queries | r | d' | whole job s (CPU s) | selection s | "
        "refit s | peak RSS MiB | validation R-prec (Euclidean) |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in results:
        lines.append(
            f"| {r['n']} | {r['n_labeled']} | {r['n_validation']} | {r['rank']} | "
            f"{r['n_components']} | {r['seconds']:.1f} ({r['cpu_seconds']:.1f}) | "
            f"{r['selection_seconds']:.1f} | {r['refit_seconds']:.1f} | "
            f"{r['peak_rss_mib']:.0f} ({r['rss_before_mib']:.0f}) | "
            f"{r['validation_r_precision']:.3f} ({r['euclidean_r_precision']:.3f}) |"
        )
    ns = [r["n"] for r in results]
    if len(ns) >= 2:
        lines += [
            "",
            f"Growth exponent b of time ~ N^b over N = {min(ns)}..{max(ns)}: wall "
            f"{_slope(ns, [r['seconds'] for r in results]):.2f}, CPU "
            f"{_slope(ns, [r['cpu_seconds'] for r in results]):.2f}.",
        ]
    loads = [x for r in results for x in r.get("load", ())]
    if loads:
        lines.append(
            f"1-minute load average during the runs: {min(loads):.1f} to {max(loads):.1f}."
        )
    return "\n".join(lines) + "\n"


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
    return _run_child("--child", spec, env)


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
        "size (`VmHWM`: interpreter, libraries and data included; the RSS "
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
    parser.add_argument(
        "--job",
        action="store_true",
        help="time the whole training job (selection + refit) on resampled dev clips at "
        "--sizes (default 1000 3634 10000); prints a table, --write-docs does not apply",
    )
    parser.add_argument("--descriptor", default="motion", help="--job: the clip descriptor")
    parser.add_argument(
        "--features-cache",
        type=Path,
        default=REPO / "var" / "bench-train-dev.npz",
        help="--job: NPZ cache of the dev clips' features",
    )
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--job-child", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(_child(json.loads(args.child))))
        return 0
    if args.job_child:
        print(json.dumps(_job_child(json.loads(args.job_child))))
        return 0
    if args.job:
        sizes = args.sizes if args.sizes != list(DEFAULT_SIZES) else [1000, 3634, 10000]
        args.features_cache.parent.mkdir(parents=True, exist_ok=True)
        jobs = []
        for n in sizes:
            load_before = os.getloadavg()[0]
            res = run_job(n, args.descriptor, args.features_cache, args.blas_threads or 1)
            res.update(n=n, load=(load_before, os.getloadavg()[0]))
            jobs.append(res)
            print(
                f"N={n:6d} job {res['seconds']:8.1f} s (CPU {res['cpu_seconds']:.1f} s; "
                f"selection {res['selection_seconds']:.1f} s, refit {res['refit_seconds']:.1f} s)"
                f"  peak RSS {res['peak_rss_mib']:7.0f} MiB  r={res['rank']} d'="
                f"{res['n_components']}  chosen {res['chosen']}",
                flush=True,
            )
        command = ".venv/bin/python -m bench.train " + " ".join(argv or sys.argv[1:])
        print(render_job(jobs, command.strip(), args.descriptor))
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
                f"N={n:5d} {learner:16s} {res['seconds']:8.2f} s (CPU {res['cpu_seconds']:.2f} s)"
                f"  peak RSS "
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
