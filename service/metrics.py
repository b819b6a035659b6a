"""Prometheus metrics shared by both transports (gRPC and HTTP) of one replica.

One ``Metrics`` (its own ``CollectorRegistry``) per process by default (``default_metrics()``);
the gRPC servicer and the HTTP app call the module functions, which record into it, and the HTTP
app's ``/metrics`` exposes it in the Prometheus text format:

    ride_frames_total{transport, status}                 processed frames by reloc status
    ride_frames_dropped_total{transport}                 frames dropped under DROP_STALE
    ride_stage_seconds{stage}                            histogram per pipeline stage (FrameResult.timings_ms)
                                                         and stage="queue" (submit → start of the step)
    ride_sessions_live                                   live sessions (ACTIVE + DETACHED) of the tracked manager
    ride_rejections_total{transport, reason}             too_many_sessions, too_many_streams, queue_full,
                                                         frame_dropped, upload_too_large, unauthenticated
    ride_errors_total{transport, code}                   every error answered, by gRPC status name
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

from service.errors import FrameDroppedError, QueueFullError, TooManySessionsError, TooManyStreamsError, status_of

if TYPE_CHECKING:
    from ride.runtime.pipeline import FrameResult
    from service.sessions import SessionManager

CONTENT_TYPE = CONTENT_TYPE_LATEST
# seconds; a step on this project's CPU machines is ~20 ms (160×120) to ~1 s (640×480, 2 threads)
STAGE_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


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
        self.stage = Histogram(
            "ride_stage_seconds",
            "time per pipeline stage of one frame step (FrameResult.timings_ms)",
            ["stage"],
            buckets=STAGE_BUCKETS_S,
            registry=r,
        )
        self.sessions = Gauge("ride_sessions_live", "live sessions (ACTIVE + DETACHED)", registry=r)
        self.rejections = Counter(
            "ride_rejections", "requests refused by a limit or by authentication", ["transport", "reason"], registry=r
        )
        self.errors = Counter("ride_errors", "errors answered, by gRPC status name", ["transport", "code"], registry=r)
        self._manager_lock = threading.Lock()

    def track_manager(self, manager: SessionManager) -> None:
        """``ride_sessions_live`` reads ``len(manager)`` at each scrape (the last manager tracked)."""
        with self._manager_lock:
            self.sessions.set_function(lambda: len(manager))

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
    """Count one processed frame, its stage timings (ms in the result, seconds in the histogram)
    and, when given, its wait before the step (stage ``queue``)."""
    m = metrics or default_metrics()
    m.frames.labels(transport, result.status.value).inc()
    if dropped_before:
        m.dropped.labels(transport).inc(dropped_before)
    for stage, ms in result.timings_ms.items():
        m.stage.labels(stage).observe(ms / 1e3)
    if queue_ms is not None:
        m.stage.labels("queue").observe(queue_ms / 1e3)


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
