"""Prometheus metrics (``GET /metrics``).

Per-process counters for HTTP traffic and uploads, and a collector that reads the job table at scrape time: jobs by
state, the queue depth and the job-duration histogram. Job metrics come from the database rather than from the
process that ran the job, so they are right whichever worker (embedded or Celery, on any host) ran it, and survive
restarts. Each app has its own registry (tests build several apps in one process).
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
    generate_latest,
)
from prometheus_client.core import GaugeMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.registry import Collector
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.db.models import JOB_STATES

log = logging.getLogger("calibbev.service.metrics")

LATENCY_BUCKETS = (0.002, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
JOB_DURATION_BUCKETS = (1.0, 5.0, 15.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0, 3600.0)


class JobsCollector(Collector):
    """Reads job counts and durations from the store when Prometheus scrapes."""

    def __init__(self, stats: Callable[[tuple[float, ...]], dict[str, Any]]) -> None:
        self._stats = stats

    def collect(self) -> Iterator[Metric]:
        try:
            s = self._stats(JOB_DURATION_BUCKETS)
        except Exception as exc:  # a scrape must not fail because the database hiccuped
            log.warning("job metrics unavailable: %s", exc)
            return
        by_state = GaugeMetricFamily("calibbev_jobs", "calibration jobs by state", labels=["state"])
        for state in JOB_STATES:
            by_state.add_metric([state], s["by_state"].get(state, 0))
        yield by_state
        yield GaugeMetricFamily("calibbev_queue_depth", "jobs waiting to be claimed by a worker",
                                value=s["by_state"].get("queued", 0))
        hist = HistogramMetricFamily("calibbev_job_duration_seconds", "run time of finished calibration jobs",
                                     labels=["state"])
        for state, (counts, total) in s["durations"].items():
            cumulative = [(str(b), c) for b, c in zip(JOB_DURATION_BUCKETS, counts, strict=False)]
            cumulative.append(("+Inf", counts[-1]))
            hist.add_metric([state], cumulative, total)
        yield hist


class Metrics:
    """The app's registry and its instruments."""

    def __init__(self) -> None:
        disable_created_metrics()  # the *_created series only double the output
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter("calibbev_http_requests", "HTTP requests", ["method", "route", "status"], registry=r)
        self.latency = Histogram("calibbev_http_request_duration_seconds", "HTTP request latency",
                                 ["method", "route"], buckets=LATENCY_BUCKETS, registry=r)
        self.upload_bytes = Counter("calibbev_upload_bytes", "bytes received in MCAP uploads", registry=r)
        self.uploads = Counter("calibbev_uploads", "MCAP uploads by outcome", ["outcome"], registry=r)
        self.jobs_submitted = Counter("calibbev_jobs_submitted", "jobs created", ["source"], registry=r)
        self.worker_restarts = Counter("calibbev_worker_restarts", "embedded worker processes restarted",
                                       registry=r)

    def add_job_collector(self, stats: Callable[[tuple[float, ...]], dict[str, Any]]) -> None:
        self.registry.register(JobsCollector(stats))

    def render(self) -> tuple[bytes, str]:
        return generate_latest(self.registry), CONTENT_TYPE_LATEST


class MetricsMiddleware:
    """Counts requests and times them, labelled by the matched route's *template* (``/v1/calibration-jobs/{job_id}``)
    so that ids do not explode the label space.

    FastAPI keeps included routers nested, so the matched route's own ``path`` lacks its routers' prefixes; the full
    template is looked up by the route's (explicit, unique) operation id in the OpenAPI document instead.
    """

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics
        self._templates: dict[str, str] | None = None

    def _template(self, scope: Scope) -> str:
        route = scope.get("route")
        if route is None:
            return "<unmatched>"
        op = getattr(route, "operation_id", None)
        if op and self._templates is None and scope.get("app") is not None:
            try:
                paths = scope["app"].openapi().get("paths", {})
                self._templates = {o["operationId"]: p for p, item in paths.items() for o in item.values()
                                   if isinstance(o, dict) and "operationId" in o}
            except Exception:  # never let metrics break a request
                self._templates = {}
        return (self._templates or {}).get(op or "", None) or getattr(route, "path", None) or "<unmatched>"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500

        async def send_wrapper(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            method = scope.get("method", "GET")
            template = self._template(scope)
            self.metrics.requests.labels(method, template, str(status)).inc()
            self.metrics.latency.labels(method, template).observe(time.perf_counter() - start)
