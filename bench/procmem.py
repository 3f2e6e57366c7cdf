"""Peak resident memory of a process, for the benchmarks that measure one."""

from __future__ import annotations

import resource
from pathlib import Path

__all__ = ["peak_rss_mib"]


def peak_rss_mib(pid: int | None = None) -> float:
    """Peak resident set size (``VmHWM`` of ``/proc/<pid>/status``) in MiB.

    ``VmHWM`` is the process's own high-water mark. ``ru_maxrss`` is not: Linux carries the
    parent's peak over fork + exec, so a child of a large pytest process reported the parent's
    size. It is used only for this process where there is no ``/proc``.

    Parameters
    ----------
    pid : int, optional
        The process; this one by default.

    Returns
    -------
    float
        MiB (1024 kB).
    """
    status = Path(f"/proc/{'self' if pid is None else pid}/status")
    try:
        for line in status.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        if pid is not None:
            raise
    if pid is not None:
        raise RuntimeError(f"no VmHWM for process {pid}")
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
