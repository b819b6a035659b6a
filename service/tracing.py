"""Traces and access lines of both transports (OpenTelemetry; docs/operations.md, "Traces").

    provider = configure_tracing(settings)      # OTLP/HTTP export when an endpoint is configured
    instrument_http_app(app)                    # HTTP: AccessMiddleware (gRPC: grpc_server.AccessInterceptor)

Each HTTP request and each gRPC call continues the W3C trace context its client sent (header or
metadata ``traceparent`` / ``tracestate``) in a SERVER span (``continue_trace``), answers that
context (response header / initial metadata ``traceparent``) and writes one line on logger
``ride.access``: HTTP method, path, status, duration and client; gRPC method, code, duration and
peer. Probes (``/healthz``, ``/readyz``, ``/metrics``, gRPC health) log at DEBUG, the rest at
INFO. The context stays current while the request's handler runs, so ``SessionManager`` opens
each frame's span (``trace_frame``) inside the request that brought the frame.

Without an exporter configured every span is the API's no-op span: nothing is recorded, the
client's context is passed through, and a frame costs one no-op ``start_span``.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from typing import TYPE_CHECKING, Any

from opentelemetry import context as context_api
from opentelemetry import trace
from opentelemetry.trace import SpanKind, Status, StatusCode
from opentelemetry.trace.propagation.tracecontext import TraceContextTextMapPropagator

from service.logs import ACCESS_LOGGER

if TYPE_CHECKING:
    from opentelemetry.sdk.trace import TracerProvider

    from ride.config import ServerSettings
    from service.sessions import FrameOutcome

log = logging.getLogger(__name__)
access_log = logging.getLogger(ACCESS_LOGGER)

TRACER_NAME = "ride.service"
PROPAGATOR = TraceContextTextMapPropagator()  # traceparent / tracestate (W3C Trace Context)
HTTP_PROBE_PATHS = frozenset({"/healthz", "/readyz", "/metrics"})
POSE_STAGES = ("track", "reloc")  # in the order the step runs them (reloc after a failed track)
RELOC_STAGES = ("render", "match", "pnp")  # the parts of reloc, in order

_tracer: trace.Tracer = trace.get_tracer(TRACER_NAME)  # follows the global provider (configure_tracing)


def configure_tracing(settings: ServerSettings) -> TracerProvider | None:
    """With ``settings.otlp_endpoint``, or else ``$OTEL_EXPORTER_OTLP_TRACES_ENDPOINT`` /
    ``$OTEL_EXPORTER_OTLP_ENDPOINT`` set, make the process's tracer provider export spans over
    OTLP/HTTP in batches and return it (``shutdown()`` flushes it at exit); else None and nothing
    is recorded."""
    env = ("OTEL_EXPORTER_OTLP_TRACES_ENDPOINT", "OTEL_EXPORTER_OTLP_ENDPOINT")
    if settings.otlp_endpoint is None and not any(os.environ.get(k) for k in env):
        return None
    from opentelemetry.exporter.otlp.proto.http.trace_exporter import OTLPSpanExporter
    from opentelemetry.sdk.resources import Resource
    from opentelemetry.sdk.trace import TracerProvider
    from opentelemetry.sdk.trace.export import BatchSpanProcessor

    # no endpoint given: the exporter reads the environment itself (a base endpoint gets /v1/traces)
    exporter = OTLPSpanExporter(endpoint=settings.otlp_endpoint)
    resource = Resource.create(
        {"service.name": os.environ.get("OTEL_SERVICE_NAME", "ride"), "service.instance.id": socket.gethostname()}
    )
    provider = TracerProvider(resource=resource)
    provider.add_span_processor(BatchSpanProcessor(exporter))
    trace.set_tracer_provider(provider)
    endpoint = settings.otlp_endpoint or next(os.environ[k] for k in env if os.environ.get(k))
    log.info("exporting traces over OTLP/HTTP", extra={"endpoint": endpoint})
    return provider


def use_tracer_provider(provider: trace.TracerProvider | None) -> None:
    """Record this module's spans with ``provider`` (tests: an in-memory exporter); None: the
    process's global provider again."""
    global _tracer
    _tracer = provider.get_tracer(TRACER_NAME) if provider is not None else trace.get_tracer(TRACER_NAME)


# ---- frames ------------------------------------------------------------------------------------


def stage_layout(timings_ms: dict[str, float]) -> list[tuple[str, str | None, float, float]]:
    """Where each stage of a step lay in time: (stage, parent stage or None for the frame,
    start ms, end ms) from the step's start, parents before their children.

    The step reports durations, not start times, so the layout follows how it runs: the pose
    stages (track, then reloc made of render → match → pnp) from the step's start and the
    calibrator last, ending with the step (``total``). Prior then flow follow the pose stage
    when all of them fit before the calibrator (the step ran them in turn); otherwise they ran
    beside it (``PipelineConfig.overlap``): flow from the step's start, and prior too unless it
    fits between the pose stage and the calibrator (a map prior waits for the refined pose)."""
    total = timings_ms["total"]
    calibrator_start = total - timings_ms.get("calibrator", 0.0)
    out: list[tuple[str, str | None, float, float]] = []
    t = 0.0
    for stage in POSE_STAGES:
        if stage in timings_ms:
            out.append((stage, None, t, t + timings_ms[stage]))
            if stage == "reloc":
                part = t
                for sub in RELOC_STAGES:
                    if sub in timings_ms:
                        out.append((sub, "reloc", part, part + timings_ms[sub]))
                        part += timings_ms[sub]
            t += timings_ms[stage]
    prior, flow = timings_ms.get("prior"), timings_ms.get("flow")
    in_turn = t + (prior or 0.0) + (flow or 0.0) <= calibrator_start
    if prior is not None:
        start = t if in_turn or t + prior <= calibrator_start else 0.0
        out.append(("prior", None, start, start + prior))
        if in_turn:
            t += prior
    if flow is not None:
        start = t if in_turn else 0.0
        out.append(("flow", None, start, start + flow))
    if "calibrator" in timings_ms:
        out.append(("calibrator", None, calibrator_start, total))
    return out


def trace_frame(outcome: FrameOutcome, *, session_id: str, map_id: str | None, start_ns: int) -> None:
    """The span ``ride.frame`` of one processed frame (its step, from ``start_ns``, epoch ns,
    for ``timings_ms["total"]``) in the current context, with a child span per stage."""
    result = outcome.result
    timings = result.timings_ms
    frame = _tracer.start_span("ride.frame", start_time=start_ns)
    if not frame.is_recording():
        return
    attributes: dict[str, Any] = {
        "ride.session_id": session_id,
        "ride.frame_index": result.index,
        "ride.status": result.status.value,
        "ride.pose_source": result.pose_source,
        "ride.relocalized": result.relocalized,
        "ride.queue_ms": float(outcome.queue_ms),
        "ride.dropped_before": outcome.dropped_before,
    }
    if map_id is not None:
        attributes["ride.map_id"] = map_id
    frame.set_attributes(attributes)
    spans = {None: frame}
    for stage, parent, start_ms, end_ms in stage_layout(timings):
        span = _tracer.start_span(
            f"ride.{stage}",
            context=trace.set_span_in_context(spans[parent]),
            start_time=start_ns + round(start_ms * 1e6),
            attributes={"ride.stage": stage},
        )
        span.end(end_time=start_ns + round(end_ms * 1e6))
        spans[stage] = span
    frame.end(end_time=start_ns + round(timings["total"] * 1e6))


# ---- requests ----------------------------------------------------------------------------------


def continue_trace(carrier: dict[str, str], name: str, attributes: dict[str, Any]):
    """(server span, the context to run the request in, what to answer: {"traceparent": …})."""
    parent = PROPAGATOR.extract(carrier)
    span = _tracer.start_span(name, context=parent, kind=SpanKind.SERVER, attributes=attributes)
    ctx = trace.set_span_in_context(span, parent) if span.is_recording() else parent
    answer: dict[str, str] = {}
    PROPAGATOR.inject(answer, context=ctx)
    return span, ctx, answer


class AccessMiddleware:
    """ASGI middleware: every HTTP request in its client's trace context, answered with a
    ``traceparent`` header and written to the access log when its response is done."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0 = time.perf_counter()
        method, path = scope["method"], scope["path"]
        carrier = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        span, ctx, answer = continue_trace(carrier, method, {"http.request.method": method, "url.path": path})
        extra_headers = [(k.encode("latin-1"), v.encode("latin-1")) for k, v in answer.items()]
        status = 500  # unless the app starts a response

        async def send_answer(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                if extra_headers:
                    message = {**message, "headers": [*message.get("headers", ()), *extra_headers]}
            await send(message)

        token = context_api.attach(ctx)
        try:
            await self.app(scope, receive, send_answer)
        finally:
            route = getattr(scope.get("route"), "path", None)  # the matched template, e.g. /v1/sessions/{session_id}
            if span.is_recording():
                if route is not None:
                    span.update_name(f"{method} {route}")
                    span.set_attribute("http.route", route)
                span.set_attribute("http.response.status_code", status)
                if status >= 500:
                    span.set_status(Status(StatusCode.ERROR, str(status)))
            client = scope.get("client")
            access_log.log(
                logging.DEBUG if path in HTTP_PROBE_PATHS else logging.INFO,
                "http",
                extra={
                    "method": method,
                    "path": path,
                    "status": status,
                    "duration_ms": round((time.perf_counter() - t0) * 1e3, 3),
                    "client": f"{client[0]}:{client[1]}" if client else None,
                },
            )
            span.end()
            context_api.detach(token)


def instrument_http_app(app):
    """Add ``AccessMiddleware`` to a FastAPI / Starlette app, outside every middleware added before."""
    app.add_middleware(AccessMiddleware)
    return app
