"""Long fuzz run of every parser on mutated real and synthetic motion files.

Run ``.venv/bin/python -m bench.fuzz --minutes 10`` (``--help`` for options). Seeds are
procedural clips in every format (BVH with random rotation orders, ASF/AMC, C3D, joint arrays as
NPZ and JSON) and, when ``$KINEMETRIC_SHARED/data/mocap-dev`` is present, a sample of the real
dev clips. Each round mutates one seed (truncation, byte runs replaced, inserted or deleted,
tokens swapped for parser-hostile ones, header counts inflated, lines repeated, two files
spliced) and feeds it to :func:`kinemetric.pipeline.extract_features` with the format sniffed,
so sniffing, the reader, the canonical mapping and the features are all exercised (an AMC gets
its ASF, which is mutated too in a fifth of the rounds).

Outcomes are counted per seed format: ``ok`` (parsed and featurised), ``parse_error`` (a
:class:`~kinemetric.errors.MotionParseError`, the only error bad input may raise), ``escaped``
(any other exception) and ``slow`` (over ``--timeout`` seconds). Every distinct escape or slow
input is written under ``--out`` (default ``bench/out/fuzz``) as the mutated file (and its
skeleton) plus a ``.txt`` with the traceback and a one-line reproducer; ``report.json`` holds
the counts. The process's address space is capped (``--max-memory-gb``), so an input that
balloons memory raises ``MemoryError`` and is reported like any escape instead of taking the
machine down. The exit code is 1 when anything escaped or was slow.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import hashlib
import json
import random
import re
import resource
import signal
import sys
import time
import traceback
import warnings
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path

from bench.features.common import MOCAP_DEV
from kinemetric import synth
from kinemetric.errors import MotionParseError
from kinemetric.pipeline import extract_features

REPO = Path(__file__).resolve().parents[1]
DEV = MOCAP_DEV
EXTENSIONS = {"bvh": ".bvh", "amc": ".amc", "c3d": ".c3d", "npz": ".npz", "json": ".json"}

NASTY = [b"", b"nan", b"inf", b"-inf", b"1e999", b"-1e308", b"-", b"+", b"{", b"}", b"JOINT",
         b"End", b"Site", b"ROOT", b"OFFSET", b"CHANNELS", b"MOTION", b"Frames:", b":DEGREES",
         b"999999999999999999999", b"-0", b"0x1F", b"1_0", b"\xc2\xb2", b"\x00", b"\xff\xfe",
         b"root", b"begin", b"end", b"\r", b"\n\n", b"7" * 5000, b"2147483648",
         b"-2147483649"]  # fmt: skip
MAX_INPUT_BYTES = 16 << 20  # repeated "long line" mutations are cut here
COUNTS = re.compile(rb"(Frames:\s*|CHANNELS\s+|:frames\s*|dof\s*)(\d+)")


@dataclass(frozen=True)
class Seed:
    """One well-formed file to mutate: its bytes, format, skeleton (AMC) and origin."""

    name: str
    kind: str  # bvh, amc, c3d, npz, json
    data: bytes
    skeleton: bytes | None = None


class _Slow(Exception):
    pass


def synthetic_seeds(rng: random.Random) -> list[Seed]:
    """Procedural clips in every format the service accepts."""
    seeds = []
    for i, kind in enumerate(("walk", "kick", "squat", "wave", "jump")):
        motion = synth.generate(kind, seed=i, n_frames=rng.randint(20, 60))
        bvh = motion.to_bvh(channel_order="random", seed=i) if i % 2 else motion.to_bvh()
        seeds.append(Seed(f"synth-{kind}.bvh", "bvh", bvh.encode()))
        asf, amc = motion.to_asf_amc(random_axes=bool(i % 2), seed=i)
        seeds.append(Seed(f"synth-{kind}.amc", "amc", amc.encode(), asf.encode()))
        seeds.append(Seed(f"synth-{kind}.c3d", "c3d", motion.to_c3d()))
        seeds.append(Seed(f"synth-{kind}.npz", "npz", motion.to_joint_array("npz")))
        seeds.append(Seed(f"synth-{kind}.json", "json", motion.to_joint_array("json")))
    return seeds


def real_seeds(rng: random.Random, n: int) -> list[Seed]:
    """Up to ``n`` real dev clips (BVH and AMC with its ASF), when the data is present."""
    manifest = DEV / "manifest.csv"
    if not manifest.is_file() or n <= 0:
        return []
    with manifest.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    seeds = []
    for row in rng.sample(rows, min(n, len(rows))):
        path = DEV / row["path"]
        skeleton = (DEV / row["skeleton"]).read_bytes() if row.get("skeleton") else None
        seeds.append(Seed(f"real-{path.name}", row["format"], path.read_bytes(), skeleton))
    return seeds


def mutate(data: bytes, rng: random.Random, other: bytes) -> tuple[bytes, str]:
    """Return a mutated copy of ``data`` and the name of the mutation."""
    out = bytearray(data)
    kind = rng.choice(["truncate", "bytes", "tokens", "counts", "lines", "splice", "stack"])
    if kind == "truncate" or not out:
        return bytes(out[: rng.randint(0, len(out))]), "truncate"
    if kind == "bytes":
        for _ in range(rng.randint(1, 8)):
            if not out:
                break
            pos = rng.randrange(len(out))
            run = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
            op = rng.choice(["replace", "insert", "delete"])
            if op == "replace":
                out[pos : pos + len(run)] = run
            elif op == "insert":
                out[pos:pos] = run
            else:
                del out[pos : pos + rng.randint(1, 256)]
        return bytes(out), kind
    if kind == "tokens":
        tokens = bytes(out).split(b" ")
        for _ in range(rng.randint(1, 6)):
            tokens[rng.randrange(len(tokens))] = rng.choice(NASTY)
        return b" ".join(tokens), kind
    if kind == "counts":  # headers claiming huge, zero or negative counts
        value = rng.choice([b"0", b"1", b"-1", b"99999999", b"18446744073709551617"])
        return COUNTS.sub(lambda m: m.group(1) + value, bytes(out), count=rng.randint(1, 3)), kind
    if kind == "lines":
        lines = bytes(out).split(b"\n")
        k = rng.randrange(len(lines))
        op = rng.choice(["repeat", "drop", "long", "swap"])
        if op == "repeat":
            times = min(rng.randint(2, 200), MAX_INPUT_BYTES // max(len(lines[k]), 1))
            lines[k:k] = [lines[k]] * times
        elif op == "drop":
            del lines[k : k + rng.randint(1, 20)]
        elif op == "long":
            times = min(rng.randint(100, 5000), MAX_INPUT_BYTES // max(len(lines[k]), 1))
            lines[k] = lines[k] * times
        else:
            j = rng.randrange(len(lines))
            lines[k], lines[j] = lines[j], lines[k]
        return b"\n".join(lines), f"lines-{op}"
    if kind == "splice":
        cut = rng.randint(0, len(out))
        return bytes(out[:cut]) + other[rng.randint(0, len(other)) :], kind
    stacked = bytes(out)
    for _ in range(rng.randint(2, 4)):
        stacked = mutate(stacked, rng, other)[0][:MAX_INPUT_BYTES]
    return stacked, "stack"


def _alarm(_signum, _frame):
    raise _Slow


def run_one(data: bytes, skeleton: bytes | None, timeout_s: float) -> tuple[str, str]:
    """Feed one input to the pipeline; return the outcome and a description."""
    signal.setitimer(signal.ITIMER_REAL, timeout_s)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            extract_features(data, skeleton=skeleton, name="fuzz")
        return "ok", ""
    except MotionParseError as exc:
        return "parse_error", type(exc).__name__
    except _Slow:
        return "slow", f"over {timeout_s:g} s"
    except Exception as exc:  # anything else escaped: the finding this tool exists for
        return "escaped", "".join(traceback.format_exception(exc))
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)


def _signature(description: str) -> str:
    """Exception type and innermost library frame: one reproducer per distinct bug."""
    frames = re.findall(r'File "([^"]+)", line (\d+)', description)
    lib = [f"{Path(f).name}:{n}" for f, n in frames if "kinemetric" in f] or ["?"]
    last = description.strip().splitlines()[-1].split(":")[0] if description.strip() else "?"
    return f"{last}@{lib[-1]}"


def write_reproducer(out: Path, seed: Seed, data: bytes, skeleton: bytes | None,
                     outcome: str, mutation: str, description: str) -> Path:  # fmt: skip
    """Save the input (and skeleton) and a text file saying how to replay it."""
    out.mkdir(parents=True, exist_ok=True)
    digest = hashlib.sha256(data + (skeleton or b"")).hexdigest()[:12]
    path = out / f"{outcome}-{digest}{EXTENSIONS.get(seed.kind, '.bin')}"
    path.write_bytes(data)
    replay = f"extract_features(open({str(path)!r}, 'rb').read()"
    if skeleton is not None:
        skel_path = path.with_suffix(".asf")
        skel_path.write_bytes(skeleton)
        replay += f", skeleton=open({str(skel_path)!r}, 'rb').read()"
    replay += ', name="fuzz")'
    path.with_suffix(".txt").write_text(
        f"seed: {seed.name}\nmutation: {mutation}\noutcome: {outcome}\n"
        f'reproduce: python -c "from kinemetric.pipeline import extract_features; {replay}"\n\n'
        f"{description}\n"
    )
    return path


def fuzz(minutes: float, seed: int, n_real: int, out: Path, timeout_s: float) -> dict:
    """Run the loop for ``minutes``; return the report (also written to ``out/report.json``)."""
    rng = random.Random(seed)
    seeds = synthetic_seeds(rng) + real_seeds(rng, n_real)
    counts: dict[str, Counter] = defaultdict(Counter)
    mutations: Counter = Counter()
    findings: dict[str, str] = {}
    started = time.perf_counter()
    deadline = started + minutes * 60
    n = 0
    while time.perf_counter() < deadline:
        chosen = rng.choice(seeds)
        data, mutation = mutate(chosen.data, rng, rng.choice(seeds).data)
        skeleton = chosen.skeleton
        if skeleton is not None and rng.random() < 0.2:
            skeleton, skel_mutation = mutate(skeleton, rng, rng.choice(seeds).data)
            mutation += f"+asf-{skel_mutation}"
        outcome, description = run_one(data, skeleton, timeout_s)
        counts[chosen.kind][outcome] += 1
        mutations[mutation.split("+")[0]] += 1
        n += 1
        if outcome in ("escaped", "slow"):
            key = f"{outcome}:{_signature(description)}"
            if key not in findings:
                path = write_reproducer(out, chosen, data, skeleton, outcome, mutation, description)
                findings[key] = str(path)
                print(f"[{n}] {key} -> {path}", file=sys.stderr)
    elapsed = time.perf_counter() - started
    report = {
        "minutes": round(elapsed / 60, 2),
        "inputs": n,
        "inputs_per_s": round(n / elapsed, 1) if elapsed else 0.0,
        "seeds": {
            "synthetic": sum(s.name.startswith("synth") for s in seeds),
            "real": sum(s.name.startswith("real") for s in seeds),
        },  # fmt: skip
        "outcomes": {kind: dict(c) for kind, c in sorted(counts.items())},
        "mutations": dict(mutations.most_common()),
        "findings": findings,
        "random_seed": seed,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    return report


def main(argv: list[str] | None = None) -> int:
    """Parse the command line, fuzz, print the report; exit 1 when anything escaped."""
    parser = argparse.ArgumentParser(
        prog="python -m bench.fuzz", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--minutes", type=float, default=5.0, help="how long to run (default 5)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--real", type=int, default=24,
                        help="real dev clips used as seeds when present (default 24)")  # fmt: skip
    parser.add_argument("--timeout", type=float, default=10.0,
                        help="seconds before an input counts as slow (default 10)")  # fmt: skip
    parser.add_argument("--max-memory-gb", type=float, default=4.0,
                        help="address-space cap: a larger allocation is a MemoryError, reported "
                        "as escaped, instead of the OOM killer (default 4)")  # fmt: skip
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "fuzz")
    args = parser.parse_args(argv)
    cap = int(args.max_memory_gb * 2**30)
    resource.setrlimit(resource.RLIMIT_AS, (cap, resource.getrlimit(resource.RLIMIT_AS)[1]))
    signal.signal(signal.SIGALRM, _alarm)
    with contextlib.suppress(KeyboardInterrupt):
        report = fuzz(args.minutes, args.seed, args.real, args.out, args.timeout)
    print(json.dumps(report, indent=2))
    return 1 if report["findings"] else 0


if __name__ == "__main__":
    sys.exit(main())
