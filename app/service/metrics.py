"""Prometheus metrics of one service instance, in its own registry (no global state, no EPC labels).

Two kinds: histograms and counters updated where things happen (HTTP requests, pose-core runs,
captures, PML fetches, event-loop lag), and a collector that reads the counters the drivers keep
anyway (reader, camera, PML client, websocket hub, pose store) at scrape time, so the hot paths pay
nothing for them. Labels are bounded: route templates (never the raw path, which holds an EPC),
statuses, error kinds.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.registry import Collector

log = logging.getLogger(__name__)

NS = "rfid_pose"
_FAST = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5)
_SLOW = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
_LAG = (0.0005, 0.001, 0.002, 0.003, 0.004, 0.005, 0.0075, 0.01, 0.02, 0.05, 0.1, 0.25, 1.0)


class ServiceMetrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.http_requests = Counter(
            f"{NS}_http_requests",
            "HTTP requests by route template, method and status",
            ["route", "method", "status"],
            registry=r,
        )
        self.http_seconds = Histogram(
            f"{NS}_http_request_seconds",
            "HTTP request duration by route template",
            ["route"],
            buckets=_FAST,
            registry=r,
        )
        self.poses = Counter(f"{NS}_poses", "poses stored, by status", ["status"], registry=r)
        self.pose_seconds = Histogram(
            f"{NS}_pose_core_seconds", "pose core run time per frame", buckets=_SLOW, registry=r
        )
        self.capture_seconds = Histogram(
            f"{NS}_capture_seconds", "wait from capture request to frame", buckets=_SLOW, registry=r
        )
        self.pml_seconds = Histogram(
            f"{NS}_pml_get_seconds", "PML lookup time (cache hits too)", buckets=_SLOW, registry=r
        )
        self.arrival_to_pose_seconds = Histogram(
            f"{NS}_arrival_to_pose_seconds",
            "from a tag's arrival to its first stored pose",
            buckets=_SLOW,
            registry=r,
        )
        self.presence_events = Counter(
            f"{NS}_presence_events", "arrivals and departures", ["kind"], registry=r
        )
        self.reader_rounds = Counter(
            f"{NS}_reader_rounds_seen", "inventory rounds the service consumed", registry=r
        )
        self.reader_failures = Counter(
            f"{NS}_reader_failures_seen", "failed rounds the service saw, by kind", ["kind"], registry=r
        )
        self.failures = Counter(
            f"{NS}_pose_failures", "pose attempts that failed, by stage", ["stage"], registry=r
        )
        # Why the frames' candidate blobs were not posed (app.pose.estimate.Unposed): on a station whose
        # light or focus drifts, "cells" and "no outline" climb before the poses stop.
        self.rejected_blobs = Counter(
            f"{NS}_rejected_blobs",
            "candidate blobs the pose core did not pose, by the check that rejected them",
            ["kind"],
            registry=r,
        )
        self.loop_lag = Histogram(
            f"{NS}_event_loop_lag_seconds",
            "how late a 50 ms asyncio sleep wakes up",
            buckets=_LAG,
            registry=r,
        )
        self.ready = Gauge(f"{NS}_ready", "1 when reader, camera and PML store all answer", registry=r)

    def add_collector(self, collect: Callable[[], Iterable[Any]]) -> None:
        self.registry.register(_FnCollector(collect))

    async def watch_loop_lag(self, interval_s: float = 0.05) -> None:
        """Forever: sleep `interval_s` and record how late the loop woke us (a blocked loop shows here)."""
        loop = asyncio.get_running_loop()
        while True:
            start = loop.time()
            await asyncio.sleep(interval_s)
            lag = max(0.0, loop.time() - start - interval_s)
            self.loop_lag.observe(lag)


class _FnCollector(Collector):
    def __init__(self, fn: Callable[[], Iterable[Any]]) -> None:
        self._fn = fn

    def collect(self) -> Iterator[Any]:
        try:
            yield from self._fn()
        except Exception:  # a scrape must not fail because one component is half torn down
            log.exception("metrics collector failed")

    def describe(self) -> list[Any]:
        return []  # dynamic: nothing to check at registration


def counter(name: str, doc: str, value: float, labels: dict[str, str] | None = None) -> CounterMetricFamily:
    fam = CounterMetricFamily(f"{NS}_{name}", doc, labels=list(labels or {}))
    fam.add_metric(list((labels or {}).values()), value)
    return fam


def gauge(name: str, doc: str, value: float, labels: dict[str, str] | None = None) -> GaugeMetricFamily:
    fam = GaugeMetricFamily(f"{NS}_{name}", doc, labels=list(labels or {}))
    fam.add_metric(list((labels or {}).values()), value)
    return fam


def labelled_counter(name: str, doc: str, label: str, values: dict[str, int]) -> CounterMetricFamily:
    fam = CounterMetricFamily(f"{NS}_{name}", doc, labels=[label])
    for key, value in sorted(values.items()):
        fam.add_metric([key], value)
    return fam
