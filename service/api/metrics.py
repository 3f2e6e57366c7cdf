"""Prometheus metrics of one app: request counts and latencies, jobs, clips, model, index.

Each app owns its :class:`~prometheus_client.CollectorRegistry` (tests build many apps in one
process, and the global registry would mix them). Request metrics are recorded by a pure ASGI
middleware keyed by the route *template* (``/v1/clips/{clip_id}``), never the raw path, so the
label set stays bounded. The catalog gauges are read from the database when ``/metrics`` is
scraped, so every replica reports the same numbers.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from typing import Any

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Histogram,
    disable_created_metrics,
)
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.exposition import generate_latest
from prometheus_client.registry import Collector

__all__ = [
    "CONTENT_TYPE_LATEST",
    "CatalogCollector",
    "CatalogStats",
    "MetricsMiddleware",
    "ServiceMetrics",
    "route_template",
]

log = logging.getLogger(__name__)

_UNMATCHED = "<unmatched>"
_LATENCY_BUCKETS_S = (
    0.001,
    0.0025,
    0.005,
    0.01,
    0.025,
    0.05,
    0.1,
    0.25,
    0.5,
    1.0,
    2.5,
    5.0,
    10.0,
    30.0,
)


class CatalogStats:
    """A point-in-time reading of the catalog for the gauges.

    Parameters
    ----------
    jobs : dict of (str, str) to int
        Job counts by ``(kind, status)``.
    clips : dict of str to int
        Clip counts by status.
    active_model_version : int or None
        The active model, ``None`` when there is none.
    index_size : int
        Clips in this replica's current search index.
    index_excluded : int, default 0
        Distinct clips this replica left out of its index since it started because their
        vectors are not finite or beyond float32 (each is also marked ``failed``).
    index_missing : int, default 0
        Ready clips left out of that index: no vector of the descriptor search uses.
    index_descriptor : str or None, default None
        The descriptor of the index's vectors (None before the first search).
    """

    def __init__(
        self,
        jobs: dict[tuple[str, str], int],
        clips: dict[str, int],
        active_model_version: int | None,
        index_size: int,
        index_excluded: int = 0,
        index_missing: int = 0,
        index_descriptor: str | None = None,
    ) -> None:
        self.jobs = jobs
        self.clips = clips
        self.active_model_version = active_model_version
        self.index_size = index_size
        self.index_excluded = index_excluded
        self.index_missing = index_missing
        self.index_descriptor = index_descriptor


class CatalogCollector(Collector):
    """Gauges computed at scrape time from a ``read_stats`` callable.

    Parameters
    ----------
    read_stats : callable returning CatalogStats
        Reads the database (and the index); an exception is logged and the gauges are skipped
        for that scrape rather than failing it, so ``/metrics`` keeps answering while the
        database is down.
    """

    def __init__(self, read_stats: Callable[[], CatalogStats]) -> None:
        self._read_stats = read_stats

    def describe(self) -> list:  # no eager collect at registration time
        """Describe nothing up front, so registering does not read the database."""
        return []

    def collect(self) -> Iterator[GaugeMetricFamily | CounterMetricFamily]:
        """Yield the job, clip, model and index gauges, and the excluded-clips counter."""
        try:
            stats = self._read_stats()
        except Exception:  # the database may be down; /metrics must still answer
            log.warning("catalog metrics unavailable", exc_info=True)
            up = GaugeMetricFamily(
                "kinemetric_catalog_up", "1 when the catalog gauges could be read from the DB"
            )
            up.add_metric([], 0.0)
            yield up
            return
        up = GaugeMetricFamily(
            "kinemetric_catalog_up", "1 when the catalog gauges could be read from the DB"
        )
        up.add_metric([], 1.0)
        yield up
        jobs = GaugeMetricFamily(
            "kinemetric_jobs", "Jobs by kind and status", labels=["kind", "status"]
        )
        for (kind, status), count in sorted(stats.jobs.items()):
            jobs.add_metric([kind, status], float(count))
        yield jobs
        clips = GaugeMetricFamily("kinemetric_clips", "Clips by status", labels=["status"])
        for status, count in sorted(stats.clips.items()):
            clips.add_metric([status], float(count))
        yield clips
        model = GaugeMetricFamily(
            "kinemetric_active_model_version", "Version of the active model (0 when none)"
        )
        model.add_metric([], float(stats.active_model_version or 0))
        yield model
        size = GaugeMetricFamily(
            "kinemetric_index_size", "Clips in this replica's current search index"
        )
        size.add_metric([], float(stats.index_size))
        yield size
        excluded = CounterMetricFamily(
            "kinemetric_index_excluded_clips",
            "Clips this replica left out of its search index (vectors not finite or beyond "
            "float32; each is marked failed)",
        )
        excluded.add_metric([], float(stats.index_excluded))
        yield excluded
        missing = GaugeMetricFamily(
            "kinemetric_index_missing_vectors",
            "Ready clips left out of this replica's search index: no vector of its descriptor "
            "(a reindex has not reached them, or failed on them)",
        )
        missing.add_metric([], float(stats.index_missing))
        yield missing
        if stats.index_descriptor is not None:
            descriptor = GaugeMetricFamily(
                "kinemetric_index_descriptor",
                "1 for the descriptor of this replica's search index",
                labels=["descriptor"],
            )
            descriptor.add_metric([stats.index_descriptor], 1.0)
            yield descriptor


class ServiceMetrics:
    """The registry of one app plus its request counter and latency histogram.

    Parameters
    ----------
    read_stats : callable returning CatalogStats, optional
        Source of the catalog gauges; without it only request metrics are exported.
    """

    def __init__(self, read_stats: Callable[[], CatalogStats] | None = None) -> None:
        disable_created_metrics()  # no *_created series: they double the output for nothing
        self.registry = CollectorRegistry(auto_describe=False)
        self.requests = Counter(
            "kinemetric_http_requests",
            "HTTP requests by method, route template and status code",
            labelnames=("method", "route", "status"),
            registry=self.registry,
        )
        self.latency = Histogram(
            "kinemetric_http_request_duration_seconds",
            "HTTP request latency by method and route template, seconds",
            labelnames=("method", "route"),
            buckets=_LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        if read_stats is not None:
            self.registry.register(CatalogCollector(read_stats))

    def observe(self, method: str, route: str, status: int, seconds: float) -> None:
        """Count one finished request and record its latency."""
        self.requests.labels(method, route, str(status)).inc()
        self.latency.labels(method, route).observe(seconds)

    def render(self) -> bytes:
        """Render every metric in the Prometheus text exposition format."""
        return generate_latest(self.registry)


def route_template(scope: dict[str, Any]) -> str:
    """Return the matched route's full path template, or ``<unmatched>`` (unknown paths).

    FastAPI >= 0.120 keeps included routes un-prefixed and records the effective (prefixed) route
    in ``scope["fastapi"]``; older versions put the prefixed route in ``scope["route"]``.
    """
    extra = scope.get("fastapi")
    if isinstance(extra, dict):
        for value in extra.values():
            path = getattr(value, "path_format", None)
            if isinstance(path, str) and path:
                return path
    route = scope.get("route")
    path = getattr(route, "path_format", None) or getattr(route, "path", None)
    return str(path) if path else _UNMATCHED


class MetricsMiddleware:
    """Pure ASGI middleware recording every HTTP request in :class:`ServiceMetrics`.

    Parameters
    ----------
    app : ASGI app
        The wrapped application.
    metrics : ServiceMetrics
        Where to record.
    """

    def __init__(self, app: Any, metrics: ServiceMetrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        """Time the request and count it under its route template and status."""
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status_holder = [500]

        async def send_wrapper(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start":
                status_holder[0] = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            self.metrics.observe(
                scope.get("method", "GET"),
                route_template(scope),
                status_holder[0],
                time.perf_counter() - start,
            )
