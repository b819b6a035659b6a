"""Prometheus metrics shared by both transports (gRPC and HTTP) of one replica.

One ``Metrics`` (its own ``CollectorRegistry``) per process by default (``default_metrics()``);
the gRPC servicer and the HTTP app call the module functions, which record into it, and the HTTP
app's ``/metrics`` exposes it in the Prometheus text format:

    ride_frames_total{transport, status}                 processed frames by reloc status
    ride_frames_dropped_total{transport}                 frames dropped under DROP_STALE
    ride_frame_seconds                                   histogram: one frame's step (timings_ms["total"])
    ride_stage_seconds{stage}                            histogram per leaf stage of the step: render, match,
                                                         pnp, track, prior, flow, calibrator
    ride_queue_wait_seconds                              histogram: a frame's arrival → the start of its step
    ride_sessions_live{map}                              live sessions (ACTIVE + DETACHED) of the tracked manager
    ride_rejections_total{transport, reason}             too_many_sessions, too_many_streams, queue_full,
                                                         frame_dropped, upload_too_large, unauthenticated
    ride_errors_total{transport, code}                   every error answered, by gRPC status name
    process_*, python_*                                  the process (CPU, memory, fds), the interpreter, its GC

A label's values never sum to another of its values: ``reloc`` (= render + match + pnp) and
``total`` are not stages; the step has its own histogram.
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

from prometheus_client import (
    CollectorRegistry,
    Counter,
    GCCollector,
    Histogram,
    PlatformCollector,
    ProcessCollector,
    generate_latest,
)
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.exposition import CONTENT_TYPE_LATEST
from prometheus_client.registry import Collector

from service.errors import FrameDroppedError, QueueFullError, TooManySessionsError, TooManyStreamsError, status_of

if TYPE_CHECKING:
    from ride.runtime.pipeline import FrameResult
    from service.sessions import SessionManager

CONTENT_TYPE = CONTENT_TYPE_LATEST
# seconds; a step on this project's CPU machines is ~20 ms (160×120) to ~1 s (640×480, 2 threads)
STAGE_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
# the step's leaf stages (FrameResult.timings_ms less reloc = render + match + pnp, and total)
STAGES = ("render", "match", "pnp", "track", "prior", "flow", "calibrator")


class _LiveSessions(Collector):
    """``ride_sessions_live{map}``, read from the tracked manager at each scrape."""

    def __init__(self):
        self.manager: SessionManager | None = None

    def describe(self):
        return [self._family()]

    def collect(self):
        family = self._family()
        manager = self.manager
        for map_id, n in (manager.live_by_map() if manager is not None else {}).items():
            family.add_metric([map_id], n)
        return [family]

    @staticmethod
    def _family() -> GaugeMetricFamily:
        return GaugeMetricFamily("ride_sessions_live", "live sessions (ACTIVE + DETACHED) by map", labels=["map"])


class Metrics:
    """The instruments of one replica, in their own registry (tests may make a private one)."""

    def __init__(self, registry: CollectorRegistry | None = None):
        self.registry = registry or CollectorRegistry()
        r = self.registry
        self.frames = Counter(
            "ride_frames", "frames processed, by relocalization status", ["transport", "status"], registry=r
        )
        self.dropped = Counter(
            "ride_frames_dropped", "frames dropped unprocessed under DROP_STALE", ["transport"], registry=r
        )
        self.frame = Histogram(
            "ride_frame_seconds",
            "time of one frame's step, every stage (FrameResult.timings_ms total)",
            buckets=STAGE_BUCKETS_S,
            registry=r,
        )
        self.stage = Histogram(
            "ride_stage_seconds",
            "time per leaf stage of one frame's step (FrameResult.timings_ms; prior and flow may run beside reloc)",
            ["stage"],
            buckets=STAGE_BUCKETS_S,
            registry=r,
        )
        self.queue = Histogram(
            "ride_queue_wait_seconds",
            "time from a frame's arrival to the start of its step: its session's queue and a compute slot",
            buckets=STAGE_BUCKETS_S,
            registry=r,
        )
        self.sessions = _LiveSessions()
        r.register(self.sessions)
        self.rejections = Counter(
            "ride_rejections", "requests refused by a limit or by authentication", ["transport", "reason"], registry=r
        )
        self.errors = Counter("ride_errors", "errors answered, by gRPC status name", ["transport", "code"], registry=r)
        ProcessCollector(registry=r)
        PlatformCollector(registry=r)
        GCCollector(registry=r)

    def track_manager(self, manager: SessionManager) -> None:
        """``ride_sessions_live{map}`` reads ``manager.live_by_map()`` at each scrape (the last manager tracked)."""
        self.sessions.manager = manager

    def exposition(self) -> bytes:
        """The Prometheus text format of every instrument."""
        return generate_latest(self.registry)


_default: Metrics | None = None
_default_lock = threading.Lock()


def default_metrics() -> Metrics:
    """The process's metrics (created on first use)."""
    global _default
    with _default_lock:
        if _default is None:
            _default = Metrics()
        return _default


def observe_frame(
    result: FrameResult,
    *,
    transport: str,
    dropped_before: int = 0,
    queue_ms: float | None = None,
    metrics: Metrics | None = None,
) -> None:
    """Count one processed frame, its step and its leaf stages (ms in the result, seconds in the
    histograms) and, when given, its wait before the step."""
    m = metrics or default_metrics()
    m.frames.labels(transport, result.status.value).inc()
    if dropped_before:
        m.dropped.labels(transport).inc(dropped_before)
    timings = result.timings_ms
    m.frame.observe(timings["total"] / 1e3)
    for stage in STAGES:
        if stage in timings:
            m.stage.labels(stage).observe(timings[stage] / 1e3)
    if queue_ms is not None:
        m.queue.observe(queue_ms / 1e3)


def observe_error(error: BaseException, *, transport: str, metrics: Metrics | None = None) -> None:
    """Count an error answered to a client by its status; limits also count as rejections."""
    m = metrics or default_metrics()
    m.errors.labels(transport, status_of(error).grpc).inc()
    reason = {
        TooManySessionsError: "too_many_sessions",
        TooManyStreamsError: "too_many_streams",
        QueueFullError: "queue_full",
        FrameDroppedError: "frame_dropped",
    }.get(type(error))
    if reason is not None:
        m.rejections.labels(transport, reason).inc()


def observe_rejection(reason: str, *, transport: str, code: str, metrics: Metrics | None = None) -> None:
    """A refusal that is not a RIDE error (an upload over the limit, a missing API key)."""
    m = metrics or default_metrics()
    m.rejections.labels(transport, reason).inc()
    m.errors.labels(transport, code).inc()
