"""How close the sketch-merged percentiles come to the exact ones, on the whole dev set.

    .venv/bin/python -m bench.features.sketch_accuracy [--levels 9 17 33 49 65]

For each number of levels: every dev clip's raw GPD (30 fps, body-scaled) is sketched, the
sketches are merged into the 0.1st/99.9th percentiles per feature (``fit_scale``), and those are
compared with numpy's exact percentiles over all pooled frames: the relative error of the range
``M - m`` and of the scale ``1 / (M - m)^2``, and the leave-one-out Euclidean R-precision of
``vgpd * scale`` with either scale (every clip queries the other 261).
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import time  # noqa: E402

import numpy as np  # noqa: E402

from bench.descriptor_loo import loo_scores  # noqa: E402
from bench.features.common import dev_rows, load_canonical  # noqa: E402
from kinemetric.features.gpd import compute_gpd, estimate_body_size  # noqa: E402
from kinemetric.features.normalize import (  # noqa: E402
    exact_percentile_range,
    fit_scale,
    scale_from_range,
)
from kinemetric.features.sketch import compute_sketch, sketch_levels  # noqa: E402
from kinemetric.features.vgpd import compute_vgpd  # noqa: E402
from kinemetric.pipeline import resample_indices  # noqa: E402


def loo_r_precision(x: np.ndarray, labels: np.ndarray) -> float:
    """Leave-one-out R-precision with Euclidean distance, ties broken by index."""
    return float(np.nanmean(loo_scores(x, labels)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--levels", type=int, nargs="+", default=[9, 17, 33, 49, 65])
    args = parser.parse_args()

    rows = dev_rows()
    gpds, label_list = [], []
    for row in rows:
        canonical = load_canonical(row)
        p = canonical.positions[resample_indices(canonical.n_frames, canonical.fps)]
        gpds.append(compute_gpd(p, length_scale_m=estimate_body_size(p)))
        label_list.append(row["label"])
    labels = np.array(label_list)
    n_frames = np.array([len(g) for g in gpds])
    vgpd = np.stack([compute_vgpd(g) for g in gpds])
    print(f"{len(gpds)} clips, {n_frames.sum()} frames at 30 fps")

    m_ex, big_m_ex = exact_percentile_range(gpds)
    width_ex = big_m_ex - m_ex
    scale_ex = scale_from_range(m_ex, big_m_ex)
    live = width_ex >= 1e-12
    rp_ex = loo_r_precision(vgpd * scale_ex, labels)
    print(f"exact percentiles: {live.sum()} non-flat features; R-precision {rp_ex:.4f}")
    print(
        "| levels | KB/clip | range rel. err. median / p99 / max | scale rel. err. median / max "
        "| fit s | R-precision |"
    )
    print("|---:|---:|---|---|---:|---:|")
    for n_levels in args.levels:
        lv = sketch_levels(n_levels)
        sketches = np.stack([compute_sketch(g, lv) for g in gpds])
        t0 = time.perf_counter()
        scale, m, big_m = fit_scale(sketches, n_frames, "global_robust", levels=lv)
        fit_s = time.perf_counter() - t0
        err_w = np.abs((big_m - m) - width_ex)[live] / width_ex[live]
        err_s = np.abs(scale - scale_ex)[live] / scale_ex[live]
        rp = loo_r_precision(vgpd * scale, labels)
        kb = n_levels * gpds[0].shape[1] * 4 / 1024
        print(
            f"| {n_levels} | {kb:.0f} | {np.median(err_w):.2e} / {np.percentile(err_w, 99):.2e} / "
            f"{err_w.max():.2e} | {np.median(err_s):.2e} / {err_s.max():.2e} | {fit_s:.2f} "
            f"| {rp:.4f} |"
        )


if __name__ == "__main__":
    main()
