"""The cost of :class:`kinemetric.client.Client` over raw httpx, per search request.

Run ``.venv/bin/python -m bench.client_overhead`` (``--help`` for options). It starts the
benchmark server of :mod:`bench.query` (N synthetic clips, index installed directly), then sends
``--requests`` searches alternately through raw ``httpx`` (one ``POST /v1/search`` and its JSON)
and through ``Client.search`` (no retries) over one keep-alive connection each, and prints both
medians, their ratio and their difference. Interleaving gives both the same machine load.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time

import httpx

from bench.query import REPO, K, synthetic_vectors
from kinemetric.client import Client
from tests.harness import free_port


def measure(n: int, n_requests: int) -> dict[str, float]:
    """Median milliseconds per search of raw httpx and of the client, interleaved."""
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "bench.query", "--serve", str(n), "--port", str(port)]
        proc = subprocess.Popen([*cmd, "--workdir", tmp], cwd=REPO)
        base = f"http://127.0.0.1:{port}"
        try:
            with (
                Client(base, retries=0, timeout_s=30) as km,
                httpx.Client(base_url=base, timeout=30) as raw,
            ):
                km.wait_until_up(timeout_s=300, alive=lambda: proc.poll() is None)
                ids, _, _ = synthetic_vectors(n)
                for cid in ids[:50]:  # warm up both
                    km.search(cid, k=K)
                    raw.post("/v1/search", json={"clip_id": cid, "k": K}).json()
                raw_s, client_s = [], []
                for i in range(n_requests):
                    cid = ids[(100 + i) % n]
                    t0 = time.perf_counter()
                    raw.post("/v1/search", json={"clip_id": cid, "k": K}).json()
                    raw_s.append(time.perf_counter() - t0)
                    t0 = time.perf_counter()
                    km.search(cid, k=K)
                    client_s.append(time.perf_counter() - t0)
        finally:
            proc.terminate()
            proc.wait(timeout=30)
    raw_ms, client_ms = statistics.median(raw_s) * 1e3, statistics.median(client_s) * 1e3
    return {
        "n": n,
        "requests": n_requests,
        "raw_httpx_p50_ms": round(raw_ms, 3),
        "client_p50_ms": round(client_ms, 3),
        "ratio": round(client_ms / raw_ms, 3),
        "difference_ms": round(client_ms - raw_ms, 3),
    }


def main(argv: list[str] | None = None) -> int:
    """Run the measurement and print it."""
    parser = argparse.ArgumentParser(prog="python -m bench.client_overhead", description=__doc__)
    parser.add_argument("--n", type=int, default=10_000, help="clips in the index")
    parser.add_argument("--requests", type=int, default=1000, help="requests of each kind")
    args = parser.parse_args(argv)
    print(measure(args.n, args.requests))
    return 0


if __name__ == "__main__":
    sys.exit(main())
