"""Memory-bomb benchmark: peak memory of ingest and search-by-upload on crafted clips.

Run ``.venv/bin/python -m bench.memory`` (``--help`` for options). Every case runs in its own
subprocess whose address space is capped (``--cap-gib``, default 1.25), so a regression is a
quick ``MemoryError`` instead of a machine swapping. The figure is that process's peak resident set
(``VmHWM``: interpreter, libraries and the file included; not ``ru_maxrss``, which Linux carries
over fork + exec from the parent, so under a large pytest process it reported the parent's peak);
the RSS before the work is reported beside it. ``extract`` runs
:func:`kinemetric.pipeline.extract_features` with the ingest job's configuration
(:func:`worker.jobs.ingest.feature_config`, so ``KINEMETRIC_MAX_FRAMES`` applies) in a child
process; ``search`` starts the API (uvicorn, a
fresh SQLite database) as a child and posts the file to ``/v1/search/upload`` from the parent,
so the figure is the server's alone, as in production.

The cases are crafted within the default upload limit (64 MiB), after issue 10 item 2 (a 200 KB
file peaked at 2.7 GB RSS, an 802 KB one asked for 5 GiB):

- ``bomb_2m``: the 15 canonical joints with one channel in all, 2,000,000 frames of 2 bytes
  (4 MB), far over the default cap of 36,000 frames: refused;
- ``bomb_cap``: the same skeleton, 36,000 frames (72 KB): exactly the cap, computed;
- ``bomb_120fps``: 144,000 frames at 120 fps (288 KB), 36,000 at 30 fps: computed;
- ``dense``: a 24-joint procedural walk, 36,000 frames at 30 fps (34 MB): computed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from bench.procmem import peak_rss_mib

REPO = Path(__file__).resolve().parents[1]
LIMIT_MB = 512
DEFAULT_CAP_GIB = 1.25

_SCRIPT = r"""
import json, resource, sys, time
cap, path = int(sys.argv[1]), sys.argv[2]
resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
from pathlib import Path
from kinemetric.errors import MotionParseError
from kinemetric.pipeline import extract_features
from service.core.settings import Settings
from worker.jobs.ingest import feature_config
from bench.procmem import peak_rss_mib
data = Path(path).read_bytes()
config = feature_config(Settings(_env_file=None))  # the ingest job's, KINEMETRIC_MAX_FRAMES
out = {}
base_mb = peak_rss_mib()  # the child's own peak, not its parent's
started = time.perf_counter()
try:
    f = extract_features(data, format="bvh", name="bomb", config=config)
    out["outcome"] = f"ready: {f.n_frames_used} frames"
except MotionParseError as exc:
    out["outcome"] = f"refused: {type(exc).__name__}: {exc}"
except MemoryError as exc:
    out["outcome"] = f"MemoryError: {exc}"
out["seconds"] = round(time.perf_counter() - started, 2)
out["base_mb"] = round(base_mb, 1)
out["peak_mb"] = round(peak_rss_mib(), 1)
print(json.dumps(out))
"""

_SERVER_SCRIPT = r"""
import resource, sys
cap, workdir, port = int(sys.argv[1]), sys.argv[2], int(sys.argv[3])
resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
from pathlib import Path
import uvicorn
from service.api.app import create_app
from service.core.db.migrate import upgrade
from service.core.settings import Settings
settings = Settings(
    database_url=f"sqlite:///{workdir}/kinemetric.db", data_dir=Path(workdir) / "data",
    embedded_worker=False, env="test", admin_token="memory-bench-admin-token-0123456789",
)
upgrade(settings.database_url)
uvicorn.run(create_app(settings), host="127.0.0.1", port=port, log_level="warning")
"""

_CANONICAL_TREE = (
    # (name, parent, offset in cm): the 15 canonical joints under their usual BVH names
    ("Hips", None, (0, 0, 0)),
    ("Neck", "Hips", (0, 50, 0)),
    ("Head", "Neck", (0, 15, 0)),
    ("LeftArm", "Neck", (18, -5, 0)),
    ("LeftForeArm", "LeftArm", (28, 0, 0)),
    ("LeftHand", "LeftForeArm", (25, 0, 0)),
    ("RightArm", "Neck", (-18, -5, 0)),
    ("RightForeArm", "RightArm", (-28, 0, 0)),
    ("RightHand", "RightForeArm", (-25, 0, 0)),
    ("LeftUpLeg", "Hips", (10, -5, 0)),
    ("LeftLeg", "LeftUpLeg", (0, -42, 0)),
    ("LeftFoot", "LeftLeg", (0, -40, 0)),
    ("RightUpLeg", "Hips", (-10, -5, 0)),
    ("RightLeg", "RightUpLeg", (0, -42, 0)),
    ("RightFoot", "RightLeg", (0, -40, 0)),
)


def frame_bomb_bvh(n_frames: int, *, frame_time_s: float = 1 / 30) -> bytes:
    """A BVH of the 15 canonical joints with one channel (the root's Xposition) in all.

    Parameters
    ----------
    n_frames : int
        Frames; each is one digit and its newline (2 bytes), cycling 0-9 so the clip moves (by
        up to 9 cm) rather than holding one pose.
    frame_time_s : float
        Seconds per frame (1/30: no resampling, every frame is kept).

    Returns
    -------
    bytes
        The file, ``2 * n_frames`` bytes after a 1.2 KB header.
    """
    children: dict[str | None, list[str]] = {}
    for name, parent, _ in _CANONICAL_TREE:
        children.setdefault(parent, []).append(name)
    offsets = {name: off for name, _, off in _CANONICAL_TREE}
    out = ["HIERARCHY"]

    def emit(name: str, depth: int) -> None:
        pad = "  " * depth
        out.append(f"{pad}{'ROOT' if depth == 0 else 'JOINT'} {name}")
        out.append(f"{pad}{{")
        out.append(f"{pad}  OFFSET {' '.join(str(v) for v in offsets[name])}")
        out.append(f"{pad}  CHANNELS {'1 Xposition' if depth == 0 else '0'}")
        kids = children.get(name, [])
        for kid in kids:
            emit(kid, depth + 1)
        if not kids:
            out.extend([f"{pad}  End Site", f"{pad}  {{", f"{pad}    OFFSET 0 5 0", f"{pad}  }}"])
        out.append(f"{pad}}}")

    emit("Hips", 0)
    out += ["MOTION", f"Frames: {n_frames}", f"Frame Time: {frame_time_s:.10f}"]
    body = (b"0\n1\n2\n3\n4\n5\n6\n7\n8\n9\n" * (n_frames // 10 + 1))[: 2 * n_frames]
    return ("\n".join(out) + "\n").encode() + body


def dense_bvh(n_frames: int) -> bytes:
    """A 24-joint procedural walk of ``n_frames`` frames (3,600 frames repeated: fast to build).

    Parameters
    ----------
    n_frames : int
        Frames at 30 fps, a multiple of 3,600.

    Returns
    -------
    bytes
        About 950 bytes a frame.
    """
    from kinemetric import synth

    text = synth.generate("walk", seed=3, n_frames=3600).to_bvh()
    head, motion = text.split("MOTION\n", 1)
    lines = motion.splitlines()
    frames = lines[2:]
    body = "\n".join(frames * (n_frames // len(frames))) + "\n"
    return f"{head}MOTION\nFrames: {n_frames}\n{lines[1]}\n{body}".encode()


CASES: dict[str, tuple[Callable[[], bytes], str]] = {
    "bomb_2m": (lambda: frame_bomb_bvh(2_000_000), "refused"),
    "bomb_cap": (lambda: frame_bomb_bvh(36_000), "ready"),
    "bomb_120fps": (lambda: frame_bomb_bvh(144_000, frame_time_s=1 / 120), "ready"),
    "dense": (lambda: dense_bvh(36_000), "ready"),
}
"""Case name -> (builder of the file, expected start of the extraction outcome)."""


def _search_on_a_server(
    data: bytes, workdir: Path, env: dict[str, str], cap_bytes: int, timeout_s: float
) -> dict[str, object]:
    from kinemetric.client import Client, ClientError
    from tests.harness import free_port

    port = free_port()
    server = subprocess.Popen(
        [sys.executable, "-c", _SERVER_SCRIPT, str(cap_bytes), str(workdir), str(port)],
        env=env,
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        with Client(url, retries=0, timeout_s=timeout_s) as client:
            try:
                client.wait_until_up(timeout_s=60, poll_s=0.2, alive=lambda: server.poll() is None)
            except ClientError as exc:
                raise RuntimeError(
                    f"the API server did not start ({exc.detail}):\n{server.communicate()[1]}"
                ) from exc
            base_mb = peak_rss_mib(server.pid)
            started = time.perf_counter()
            try:
                outcome = f"200: {json.dumps(client.search_by_file(('bomb.bvh', data)))}"
            except ClientError as exc:
                outcome = f"{exc.status}: {exc.detail}"
            seconds = time.perf_counter() - started
            peak_mb = peak_rss_mib(server.pid)
    finally:
        server.terminate()
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()
    return {
        "outcome": outcome[:300],
        "seconds": round(seconds, 2),
        "base_mb": round(base_mb, 1),
        "peak_mb": round(peak_mb, 1),
    }


def measure(
    mode: str,
    data: bytes,
    workdir: Path,
    *,
    cap_bytes: int = int(DEFAULT_CAP_GIB * 2**30),
    timeout_s: float = 300,
) -> dict[str, object]:
    """Run one extraction (``"extract"``) or search-by-upload (``"search"``) in a subprocess.

    ``extract`` runs in a child of its own; ``search`` starts an API server (uvicorn, SQLite) as
    a child, posts the file to it from this process (so the client's copies of the body are not
    counted), and reads the server's peak RSS (``VmHWM``) before and after the request.

    Parameters
    ----------
    mode : {"extract", "search"}
        What to run.
    data : bytes
        The clip.
    workdir : Path
        Folder for the file, and the database of ``search``.
    cap_bytes : int
        Address-space cap of the child (``RLIMIT_AS``).
    timeout_s : float
        Seconds before the work is given up.

    Returns
    -------
    dict
        ``outcome`` (``"ready: …"``, ``"refused: …"``, ``"MemoryError: …"``, or the HTTP status
        and body), ``seconds``, ``base_mb`` (RSS before the work) and ``peak_mb``.
    """
    workdir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    if mode == "search":
        return _search_on_a_server(data, workdir, env, cap_bytes, timeout_s)
    path = workdir / "clip.bvh"
    path.write_bytes(data)
    proc = subprocess.run(
        [sys.executable, "-c", _SCRIPT, str(cap_bytes), str(path)],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        env=env,
        cwd=REPO,
        check=False,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"the extraction subprocess failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    """Measure every case in both modes and print a Markdown table."""
    parser = argparse.ArgumentParser(prog="python -m bench.memory", description=__doc__)
    parser.add_argument("--cases", nargs="*", default=list(CASES), choices=list(CASES))
    parser.add_argument("--modes", nargs="*", default=["extract", "search"])
    parser.add_argument("--cap-gib", type=float, default=DEFAULT_CAP_GIB)
    args = parser.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory(prefix="kinemetric-memory-") as tmp:
        for case in args.cases:
            data = CASES[case][0]()
            for mode in args.modes:
                result = measure(
                    mode, data, Path(tmp) / f"{case}-{mode}", cap_bytes=int(args.cap_gib * 2**30)
                )
                outcome = str(result["outcome"]).replace("|", "/")[:90]
                rows.append(
                    f"| {case} | {len(data):,} | {mode} | {outcome} | {result['seconds']} | "
                    f"{result['base_mb']} | **{result['peak_mb']}** |"
                )
                print(rows[-1], file=sys.stderr, flush=True)
    print("| case | bytes | mode | outcome | s | RSS before (MB) | peak RSS (MB) |")
    print("|---|---:|---|---|---:|---:|---:|")
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
