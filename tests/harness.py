"""Test harness shared by the tests and the benchmarks: processes, servers, Postgres databases.

``bench/`` may import this module; it imports nothing from ``bench/`` nor from any ``conftest``
(``tests/test_imports.py`` checks both directions). Everything here is bounded: every wait has a
deadline and names what it waited for when it runs out.

- :func:`free_port`, :func:`wait_for` (poll a condition until a deadline), :func:`wait_healthy`
  (poll ``/healthz`` of a server process), :func:`stop_process`;
- :class:`Process` and :class:`Deployment`: an installation run as real processes (API server(s)
  and workers on one database);
- :class:`PostgresDatabase`: a fresh Postgres database, dropped on exit; :class:`FrozenClock`;
- :func:`synthetic_clip` and :func:`upload`: distinct procedural clips and their upload.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any, NoReturn, TypeVar

from kinemetric.client import Client

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("KINEMETRIC_SHARED", REPO.parent / "shared"))
MOCAP_DEV = SHARED / "data" / "mocap-dev"
PG_ADMIN_URL = os.environ.get(
    "KINEMETRIC_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)
#: Admin token of every :class:`Deployment`.
ADMIN_TOKEN = "bench-load-admin-token-0123456789abcdef"

T = TypeVar("T")


def in_ci() -> bool:
    """Whether the suite runs under CI, where missing data or services are failures."""
    return os.environ.get("CI", "").strip().lower() in {"1", "true", "yes"}


def skip_or_fail(reason: str) -> NoReturn:
    """Skip the running test with ``reason``, or fail it under CI."""
    import pytest

    if in_ci():
        pytest.fail(f"CI=true and {reason}", pytrace=False)
    pytest.skip(reason)


class FrozenClock:
    """A clock that moves only when told to (``advance``)."""

    def __init__(self, start: datetime | None = None) -> None:
        self.now = start or datetime(2026, 12, 13, 21, 0, tzinfo=UTC)

    def __call__(self) -> datetime:
        return self.now

    def advance(self, seconds: float) -> datetime:
        self.now += timedelta(seconds=seconds)
        return self.now


def wait_for(
    condition: Callable[[], T], *, timeout_s: float, what: str, interval_s: float = 0.02
) -> T:
    """Call ``condition`` until it returns a truthy value, and return that value.

    Parameters
    ----------
    condition : callable
        Called with no argument, first at once, then every ``interval_s`` seconds.
    timeout_s : float
        Deadline in seconds from the call.
    what : str
        What is awaited, for the message of the error.
    interval_s : float
        Pause between two calls, in seconds.

    Raises
    ------
    TimeoutError
        When the deadline passes first; the message names ``what`` and the last value seen.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what}: not reached within {timeout_s} s (last: {value!r})")
        time.sleep(interval_s)


def wait_healthy(
    base_url: str,
    process: subprocess.Popen | None = None,
    *,
    ready: bool = False,
    timeout_s: float = 120.0,
    poll_s: float = 0.1,
    log: Callable[[], str] | None = None,
) -> None:
    """Wait until the server starting at ``base_url`` answers ``/healthz`` (``/readyz``).

    One implementation, :meth:`kinemetric.client.Client.wait_until_up`, for every test and
    benchmark that starts a server.

    Parameters
    ----------
    base_url : str
        ``http://127.0.0.1:PORT``.
    process : subprocess.Popen, optional
        The server's process: its exit ends the wait at once.
    ready : bool
        Wait for ``/readyz`` (database reachable, schema current) instead of ``/healthz``.
    timeout_s, poll_s : float
        Deadline and pause between tries, in seconds.
    log : callable, optional
        Returns the server's output so far; its tail goes into the error.

    Raises
    ------
    RuntimeError
        When the process exits or the deadline passes first.
    """
    from kinemetric.client import Client, ServerUnreachable

    alive = (lambda: process.poll() is None) if process is not None else None
    with Client(base_url, retries=0, timeout_s=2.0) as probe:
        try:
            probe.wait_until_up(ready=ready, timeout_s=timeout_s, poll_s=poll_s, alive=alive)
        except ServerUnreachable as exc:
            tail = (log() if log is not None else "")[-3000:]
            raise RuntimeError(f"{exc.detail}:\n{tail}") from exc


def wait_for_server(url: str, process, log: Path, timeout_s: float = 120.0) -> None:
    """Wait until the server process at ``url`` answers ``GET /healthz``, or fail the test.

    Parameters
    ----------
    url : str
        The server's base URL.
    process : subprocess.Popen
        Its process (the wait ends at once when it exits).
    log : Path
        Where it writes its output, shown on failure.
    timeout_s : float
        Seconds before giving up.
    """
    import pytest

    def tail() -> str:
        return log.read_text(errors="replace") if log.exists() else ""

    try:
        wait_healthy(url, process, timeout_s=timeout_s, log=tail)
    except RuntimeError as exc:
        pytest.fail(str(exc), pytrace=False)


def stop_process(
    process: subprocess.Popen, *, timeout_s: float = 15.0, sig: int = signal.SIGTERM
) -> int:
    """Send ``sig``, wait up to ``timeout_s``, then SIGKILL; reap it and return its exit code."""
    if process.poll() is None:
        process.send_signal(sig)
        try:
            process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
    return process.wait(timeout=30)


def free_port() -> int:
    """Return a TCP port free on 127.0.0.1 now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Process:
    """A child process of a deployment, its log and how to end it."""

    name: str
    popen: subprocess.Popen
    log_path: Path

    @property
    def alive(self) -> bool:
        """Whether it still runs."""
        return self.popen.poll() is None

    def kill(self) -> None:
        """SIGKILL it (no cleanup of any kind) and reap it."""
        if self.alive:
            self.popen.kill()
        self.popen.wait(timeout=30)

    def stop(self, timeout_s: float = 30.0) -> int | None:
        """Ask it to stop (SIGTERM), SIGKILL after ``timeout_s``; return its exit code."""
        return stop_process(self.popen, timeout_s=timeout_s)

    def log(self) -> str:
        """Return what it wrote so far."""
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""


class Deployment:
    """An installation run as real processes: API server(s) and workers on one database.

    Parameters
    ----------
    workdir : Path
        Folder of the data dir (``data/``) and the process logs.
    database_url : str
        The database (migrated by :meth:`migrate`).
    lease_s, poll_s : float
        ``KINEMETRIC_WORKER_LEASE_S`` and ``KINEMETRIC_WORKER_POLL_S`` of every process.
    embedded_worker : bool
        Whether the API runs its own worker thread.
    env : mapping, optional
        More environment variables.
    """

    def __init__(
        self,
        workdir: Path,
        database_url: str,
        *,
        lease_s: float = 60.0,
        poll_s: float = 0.1,
        embedded_worker: bool = False,
        env: dict[str, str] | None = None,
    ) -> None:
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.database_url = database_url
        self.data_dir = self.workdir / "data"
        self.env = os.environ | {
            "DATABASE_URL": database_url,
            "KINEMETRIC_DATA_DIR": str(self.data_dir),
            "KINEMETRIC_ADMIN_TOKEN": ADMIN_TOKEN,
            "KINEMETRIC_WORKER_LEASE_S": str(lease_s),
            "KINEMETRIC_WORKER_POLL_S": str(poll_s),
            "KINEMETRIC_JOB_BACKOFF_S": "0.5",
            "KINEMETRIC_EMBEDDED_WORKER": "1" if embedded_worker else "0",
            "OPENBLAS_NUM_THREADS": "1",
            "OMP_NUM_THREADS": "1",
            "PYTHONUNBUFFERED": "1",
        }
        self.env.update(env or {})
        self.processes: list[Process] = []
        self._base_url: str | None = None
        self._count = 0

    @property
    def base_url(self) -> str:
        """``http://127.0.0.1:PORT`` of the API started last.

        Raises
        ------
        RuntimeError
            Before :meth:`start_api`.
        """
        if self._base_url is None:
            raise RuntimeError("no API started yet: call start_api() first")
        return self._base_url

    def migrate(self) -> None:
        """Upgrade the database to the newest migration."""
        from service.core.db.migrate import upgrade

        upgrade(self.database_url)

    def _spawn(self, name: str, argv: Sequence[str]) -> Process:
        self._count += 1
        log_path = self.workdir / f"{self._count:02d}-{name}.log"
        with log_path.open("w") as log:
            popen = subprocess.Popen(
                list(argv), env=self.env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT
            )
        proc = Process(name, popen, log_path)
        self.processes.append(proc)
        return proc

    def start_api(self, *, command: str = "uvicorn", port: int | None = None) -> Process:
        """Start the API (``uvicorn service.api.app:app`` or ``kinemetric serve``) and wait for it.

        The port of the previous API is reused by default, so clients keep their base URL.
        """
        if port is None:
            port = int(self._base_url.rsplit(":", 1)[1]) if self._base_url else free_port()
        if command == "uvicorn":
            argv = [sys.executable, "-m", "uvicorn", "service.api.app:app", "--host", "127.0.0.1"]
            argv += ["--port", str(port), "--log-level", "warning", "--no-access-log"]
        elif command == "serve":
            argv = [sys.executable, "-m", "kinemetric.cli", "serve", "--port", str(port)]
            argv += ["--log-level", "warning"]
        else:
            raise ValueError(f"command={command!r}: use 'uvicorn' or 'serve'")
        proc = self._spawn(f"api-{command}", argv)
        self._base_url = f"http://127.0.0.1:{port}"
        wait_healthy(self._base_url, proc.popen, ready=True, timeout_s=120, log=proc.log)
        return proc

    def client(self, *, retries: int = 0, timeout_s: float = 60.0) -> Client:
        """A :class:`~kinemetric.client.Client` of the API, with the admin token.

        No retries by default: the load and crash tests count every failed request.
        """
        return Client(self.base_url, admin_token=ADMIN_TOKEN, retries=retries, timeout_s=timeout_s)

    def start_worker(self, worker_id: str | None = None) -> Process:
        """Start one ``python -m worker`` process."""
        argv = [sys.executable, "-m", "worker"]
        if worker_id:
            argv += ["--worker-id", worker_id]
        return self._spawn(f"worker-{worker_id or self._count}", argv)

    def close(self) -> None:
        """Stop every process still running (SIGTERM, then SIGKILL)."""
        for proc in reversed(self.processes):
            proc.stop(timeout_s=20)

    def __enter__(self) -> Deployment:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def synthetic_clip(index: int, *, label_every: int = 2) -> tuple[str, bytes, str | None]:
    """Return ``(name, BVH bytes, label or None)`` of distinct clip number ``index``."""
    from kinemetric.synth import MOTION_KINDS, generate

    kind = MOTION_KINDS[index % len(MOTION_KINDS)]
    motion = generate(kind, seed=10_000 + index, noise=0.02, style=0.3)
    label = kind if label_every and index % label_every == 0 else None
    return f"{kind}_{index:05d}.bvh", motion.to_bvh().encode(), label


def upload(client: Client, name: str, data: bytes, label: str | None) -> dict[str, Any]:
    """Upload one clip; return the server's ``Clip`` (``"duplicate": true`` for known bytes)."""
    return client.upload((name, data), label=label)


def upload_new(client: Client, name: str, data: bytes, label: str | None) -> str:
    """Upload bytes the server has not seen before; return the new clip's id.

    Raises
    ------
    RuntimeError
        When the server already held the bytes (its answer was a duplicate, not a 202).
    """
    clip = upload(client, name, data, label)
    if clip.get("duplicate"):
        raise RuntimeError(f"{name}: the server already holds these bytes as {clip['id']}")
    return clip["id"]


class PostgresDatabase:
    """A fresh, empty Postgres database, dropped on exit (its sessions terminated first).

    Parameters
    ----------
    admin_url : str
        A database URL on the server whose role may create databases.
    prefix : str
        Start of the database's name (a random suffix follows).
    """

    def __init__(self, admin_url: str = PG_ADMIN_URL, *, prefix: str = "kinemetric_test") -> None:
        import sqlalchemy as sa

        self.name = f"{prefix}_{uuid.uuid4().hex[:12]}"
        self._admin = sa.create_engine(admin_url, isolation_level="AUTOCOMMIT")
        self.url = sa.engine.make_url(admin_url).set(database=self.name).render_as_string(False)

    def __enter__(self) -> str:
        import sqlalchemy as sa

        with self._admin.connect() as conn:
            conn.execute(sa.text(f'CREATE DATABASE "{self.name}"'))
        return self.url

    def __exit__(self, *exc: object) -> None:
        import sqlalchemy as sa

        with self._admin.connect() as conn:
            conn.execute(
                sa.text(
                    "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                    "WHERE datname = :n AND pid <> pg_backend_pid()"
                ),
                {"n": self.name},
            )
            conn.execute(sa.text(f'DROP DATABASE IF EXISTS "{self.name}"'))
        self._admin.dispose()
