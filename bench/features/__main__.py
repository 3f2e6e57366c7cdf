"""Speed and memory of the feature pipeline on the dev set, on one core.

    .venv/bin/python -m bench.features [--repeat 30] [--skip-cli]

Measures, per format (BVH, AMC), frames per second of parsing, forward kinematics (FK), GPD, VGPD
and the sketch, each separately; the median time of GPD, GPD + VGPD, each clip descriptor
(everything ingestion computes after parsing) and each descriptor's vector alone (what a query
needs) on a 600-frame clip, timed in turn round by round, each with the median of its per-round
ratio to GPD + VGPD (the load of a shared machine cancels in it); the median
parse time of a 1 MB BVH; the peak memory; and the wall time of featurising all 262 dev clips,
serially and through ``kinemetric features --manifest --jobs 2``.

Parse and FK are split by timing the readers' FK functions from outside
(``kinemetric.io.bvh._forward_kinematics``, ``kinemetric.io.asfamc._amc_forward_kinematics``):
kinemetric.io has no public split API, so "parse" is ``load_motion`` minus FK. If those names
change, the split is reported as unavailable and ``load_motion`` is timed as a whole.
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"
os.environ["OPENBLAS_NUM_THREADS"] = "1"
os.environ["MKL_NUM_THREADS"] = "1"

import argparse  # noqa: E402
import csv  # noqa: E402
import functools  # noqa: E402
import resource  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from collections import defaultdict  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

import kinemetric.io.asfamc as _asfamc  # noqa: E402
import kinemetric.io.bvh as _bvh  # noqa: E402
from bench.features.common import MOCAP_DEV, dev_rows  # noqa: E402
from kinemetric.cli import main as cli_main  # noqa: E402
from kinemetric.features.descriptor import (  # noqa: E402
    DESCRIPTORS,
    compute_descriptor,
    get_descriptor,
)
from kinemetric.features.gpd import compute_gpd, estimate_body_size  # noqa: E402
from kinemetric.features.sketch import compute_sketch  # noqa: E402
from kinemetric.features.stats import frame_statistics  # noqa: E402
from kinemetric.features.vgpd import compute_vgpd  # noqa: E402
from kinemetric.io import load_motion, to_canonical  # noqa: E402
from kinemetric.pipeline import (  # noqa: E402
    FeatureConfig,
    extract_features,
    features_from_canonical,
    resample_indices,
)

_FK_SECONDS = [0.0]


def _timed(fn):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            _FK_SECONDS[0] += time.perf_counter() - t0

    return wrapper


def _install_fk_timers() -> bool:
    ok = True
    for module, name in ((_bvh, "_forward_kinematics"), (_asfamc, "_amc_forward_kinematics")):
        if callable(getattr(module, name, None)):
            setattr(module, name, _timed(getattr(module, name)))
        else:
            ok = False
    return ok


def _median_s(fn, repeat: int) -> float:
    return _medians_s(fn, repeat)[0]


def _medians_s(fn, repeat: int) -> tuple[float, float]:
    """Median wall time (perf_counter) and median CPU time (process_time) of ``fn()``.

    On a shared machine the CPU time is what one core spends; the wall time adds the waits.
    """
    wall, cpu = [], []
    for _ in range(repeat):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)), float(np.median(cpu))


def descriptor_vector(positions: np.ndarray, descriptor: str) -> np.ndarray:
    """The raw descriptor vector alone, as a query needs it: no sketch, no checks."""
    body = estimate_body_size(positions)
    stats = frame_statistics(positions, body, with_sketch=False)
    return compute_descriptor(descriptor, stats, positions, body, 30.0)


def _interleaved_s(cases: dict, repeat: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Wall and CPU seconds of each case, ``repeat`` rounds, every case once per round.

    On a shared machine the load changes between seconds; running the cases in turn lets a
    per-round ratio cancel most of it, where cases timed one after the other would each see
    another load.
    """
    for fn in cases.values():
        fn()  # warm up
    wall: dict[str, list[float]] = {k: [] for k in cases}
    cpu: dict[str, list[float]] = {k: [] for k in cases}
    for _ in range(repeat):
        for k, fn in cases.items():
            c0, t0 = time.process_time(), time.perf_counter()
            fn()
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    return {k: (np.array(wall[k]), np.array(cpu[k])) for k in cases}


def per_format(rows) -> dict[str, dict[str, float]]:
    """Time parse, FK, canonical mapping, GPD, VGPD and sketch over every dev clip."""
    acc: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    for row in rows:
        a = acc[row["format"]]
        _FK_SECONDS[0] = 0.0
        t0 = time.perf_counter()
        motion = load_motion(row["path"], skeleton=row["skeleton"] or None)
        t1 = time.perf_counter()
        canonical = to_canonical(motion)
        positions = canonical.positions[resample_indices(canonical.n_frames, canonical.fps)]
        body = estimate_body_size(positions)
        t2 = time.perf_counter()
        gpd = compute_gpd(positions, length_scale_m=body)
        t3 = time.perf_counter()
        compute_vgpd(gpd)
        t4 = time.perf_counter()
        compute_sketch(gpd)
        t5 = time.perf_counter()
        a["clips"] += 1
        a["frames"] += motion.n_frames
        a["frames_used"] += positions.shape[0]
        a["load"] += t1 - t0
        a["fk"] += _FK_SECONDS[0]
        a["canonical"] += t2 - t1
        a["gpd"] += t3 - t2
        a["vgpd"] += t4 - t3
        a["sketch"] += t5 - t4
    return {k: dict(v) for k, v in acc.items()}


def one_mb_bvh(rows) -> bytes:
    """The largest dev BVH with its motion lines repeated up to 1 MB (a real file's format)."""
    bvhs = [r["path"] for r in rows if r["format"] == "bvh"]
    path = max(bvhs, key=lambda p: Path(p).stat().st_size)
    text = Path(path).read_text()
    head, motion = text.split("MOTION", 1)
    lines = motion.strip().splitlines()
    frames = [ln for ln in lines[2:] if ln.strip()]
    out = list(frames)
    size = len(head) + 40 + sum(len(ln) + 1 for ln in out)
    while size < 1_000_000:
        line = frames[len(out) % len(frames)]
        out.append(line)
        size += len(line) + 1
    return (head + f"MOTION\nFrames: {len(out)}\n{lines[1]}\n" + "\n".join(out) + "\n").encode()


def peak_memory_of_largest(rows) -> tuple[str, float]:
    """tracemalloc peak (MB) of extract_features on the clip with the most frames."""
    row = max(rows, key=lambda r: int(r["frames"]))
    tracemalloc.start()
    extract_features(row["path"], skeleton=row["skeleton"] or None)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return f"{Path(row['path']).name} ({row['frames']} frames)", peak / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=30, help="runs per median (default 30)")
    parser.add_argument("--skip-cli", action="store_true", help="skip the --jobs 2 CLI run")
    args = parser.parse_args()
    rows = dev_rows()
    split_ok = _install_fk_timers()
    print(f"dev set: {len(rows)} clips at {MOCAP_DEV}; OMP/OpenBLAS threads = 1")
    print("load average at start (1, 5, 15 min): " + ", ".join(f"{x:.2f}" for x in os.getloadavg()))

    from kinemetric.synth import generate

    p600 = generate("walk", seed=0, fps=30.0, n_frames=600).canonical_positions()
    canonical600 = to_canonical(generate("walk", seed=0, fps=30.0, n_frames=600).to_motion())
    cases: dict[str, Callable[[], object]] = {
        "GPD": lambda: compute_gpd(p600),
        "GPD + VGPD": lambda: compute_vgpd(compute_gpd(p600)),
    }
    for name in sorted(DESCRIPTORS):
        config = FeatureConfig(descriptor=name)
        n_values = get_descriptor(name).n_features
        cases[
            f"descriptor {config.descriptor_key} ({n_values} values; GPD statistics, blocks, "
            "sketch and checks, from the canonical joints)"
        ] = functools.partial(features_from_canonical, canonical600, config)
        cases[
            f"descriptor {config.descriptor_key} vector alone (GPD statistics without the "
            "sketch, blocks)"
        ] = functools.partial(descriptor_vector, canonical600.positions, name)
    rounds = _interleaved_s(cases, args.repeat)
    base = rounds["GPD + VGPD"]
    for label, (wall, cpu) in rounds.items():
        ratio_wall = float(np.median(wall / base[0]))
        ratio_cpu = float(np.median(cpu / base[1]))
        print(
            f"600-frame clip, median of {args.repeat}: {label} "
            f"{np.median(wall) * 1e3:.1f} ms wall ({np.median(cpu) * 1e3:.1f} ms CPU); "
            f"to GPD + VGPD in the same round: {ratio_wall:.2f} wall, {ratio_cpu:.2f} CPU"
        )

    data = one_mb_bvh(rows)
    _FK_SECONDS[0] = 0.0
    t_mb, c_mb = _medians_s(lambda: load_motion(data, format="bvh"), max(5, args.repeat // 3))
    n_mb = load_motion(data, format="bvh").n_frames
    print(
        f"1 MB BVH ({len(data) / 1e6:.2f} MB, {n_mb} frames): load_motion (parse + FK) "
        f"{t_mb * 1e3:.0f} ms wall ({c_mb * 1e3:.0f} ms CPU), median"
    )

    c0, t0 = time.process_time(), time.perf_counter()
    stats = per_format(rows)
    serial, serial_cpu = time.perf_counter() - t0, time.process_time() - c0
    print(
        "| format | clips | frames (file) | frames at 30 fps | parse fps | FK fps | "
        "canonical+resample fps | GPD fps | VGPD fps | sketch fps |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for fmt, a in sorted(stats.items()):
        parse_s = a["load"] - a["fk"] if split_ok else a["load"]
        fk = f"{a['frames'] / a['fk']:,.0f}" if split_ok and a["fk"] > 0 else "n/a"
        print(
            f"| {fmt} | {a['clips']:.0f} | {a['frames']:,.0f} | {a['frames_used']:,.0f} "
            f"| {a['frames'] / parse_s:,.0f} | {fk} | {a['frames'] / a['canonical']:,.0f} "
            f"| {a['frames_used'] / a['gpd']:,.0f} | {a['frames_used'] / a['vgpd']:,.0f} "
            f"| {a['frames_used'] / a['sketch']:,.0f} |"
        )
    print("(parse and FK fps count the file's frames; GPD, VGPD and sketch the 30 fps frames)")
    print(
        f"all {len(rows)} dev clips, serial, one process: {serial:.1f} s ({serial_cpu:.1f} s CPU)"
    )

    where, peak_mb = peak_memory_of_largest(rows)
    print(f"peak traced memory of extract_features on {where}: {peak_mb:.1f} MB")

    if not args.skip_cli:
        with tempfile.TemporaryDirectory() as tmp:
            manifest = Path(tmp) / "manifest.csv"
            with manifest.open("w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(["path", "label", "skeleton"])
                for r in rows:
                    w.writerow([r["path"], r["label"], r["skeleton"]])
            t0 = time.perf_counter()
            code = cli_main(
                ["features", "--manifest", str(manifest), "--out", str(Path(tmp) / "f.npz"),
                 "--jobs", "2", "--no-progress"]
            )  # fmt: skip
            elapsed_s = time.perf_counter() - t0
        print(
            f"kinemetric features --manifest (262 clips) --jobs 2: {elapsed_s:.1f} s, exit {code}"
        )
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS of this process: {rss_mb:.0f} MB")
    print("load average at end (1, 5, 15 min): " + ", ".join(f"{x:.2f}" for x in os.getloadavg()))


if __name__ == "__main__":
    main()
