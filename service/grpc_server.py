"""The gRPC server: ``ride.v1.Ride`` over a ``SessionManager``, plus the standard health and
reflection services.

Readiness: the server listens at once with health NOT_SERVING (Ride calls answer UNAVAILABLE),
loads the runtime, runs one warm-up step on a dummy frame (first ONNX runs allocate; the first
real frame should not pay for it), then sets SERVING. ``serve`` returns once it is SERVING.

Requests are parsed here, not by gRPC (``add_servicer``): bytes that are not the request message
get INVALID_ARGUMENT naming the message, like any other bad input. (gRPC's own parse failure is
INTERNAL, and in grpcio 1.86 a stream whose first message fails to parse while more follow is
never finished, so that ``server.stop`` hangs: tests/service/test_grpc_fuzz.py.)

Streams: a reader thread decodes incoming frames into the session's queue while the handler
answers them in order; when the client goes away (the RPC's termination callback fires before
every frame was answered) its queued frames are discarded and the session is DETACHED.

Every call goes through ``AccessInterceptor`` first: it runs in the trace context its client sent
(metadata ``traceparent``), answers ``traceparent`` in the initial metadata and writes one line
on logger ``ride.access`` when it terminates (service/tracing.py).

Handler threads: an open stream holds one for its whole life, even one that never sends a
frame, and so does a ProcessFrame call while its frame waits. At most ``settings.stream_limit``
streams are open at once (one more is answered RESOURCE_EXHAUSTED at once), and the pool
(``settings.handler_threads``) has room for all of them, for every ProcessFrame call the session
queues can hold and for a reserve, so health checks, CreateSession and GetServerStats are always
served.
"""

from __future__ import annotations

import functools
import itertools
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator
from concurrent import futures
from dataclasses import dataclass
from typing import TYPE_CHECKING

import grpc
import numpy as np
from google.protobuf.message import DecodeError
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection
from opentelemetry import context as context_api
from opentelemetry.trace import Status, StatusCode

from ride.config import ServerSettings
from ride.errors import ConfigError, InvalidInputError, RideError
from ride.geometry import make_K
from ride.records import rss_bytes
from ride.runtime.pipeline import QueryFrame, Runtime
from ride_client._gen import ride_pb2 as pb
from ride_client._gen import ride_pb2_grpc as pb_grpc
from service.auth import ApiKeyInterceptor, ApiKeys, owner_of_for, server_credentials
from service.errors import INTERNAL, NotReadyError, TooManyStreamsError, retry_after_of, status_of
from service.metrics import default_metrics, observe_error, observe_frame

if TYPE_CHECKING:
    from service.foxglove_live import FoxgloveLive
from service.sessions import FrameStream, SessionManager
from service.store import open_store
from service.tracing import access_log, continue_trace
from service.wire import (
    camera_distortion,
    camera_to_K,
    frame_from_proto,
    identity_to_proto,
    info_to_proto,
    map_to_proto,
    options_from_proto,
    outcome_to_proto,
)

log = logging.getLogger(__name__)

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["Ride"].full_name  # "ride.v1.Ride"
WARMUP_SIZE = (160, 120)  # W, H of the dummy warm-up frame
STREAM_RETRY_S = 1.0  # the retry hint of a stream refused at the cap
PROBE_PREFIX = "/grpc.health.v1.Health/"  # access lines at DEBUG
# codes that mark a server span as failed (OpenTelemetry semantic conventions for RPC)
SERVER_ERROR_CODES = frozenset(
    {"UNKNOWN", "DEADLINE_EXCEEDED", "UNIMPLEMENTED", "INTERNAL", "UNAVAILABLE", "DATA_LOSS"}
)


def _abort(context: grpc.ServicerContext, error: BaseException) -> None:
    """Answer ``error`` with its STATUS_TABLE code; an error that says when to retry carries
    ``grpc-retry-pushback-ms`` (which gRPC's own retries honour) and ``retry-after-ms``."""
    st = status_of(error)
    observe_error(error, transport="grpc")
    retry = retry_after_of(error)
    if retry is not None:
        ms = str(math.ceil(retry * 1000))
        context.set_trailing_metadata((("grpc-retry-pushback-ms", ms), ("retry-after-ms", ms)))
    message = str(error)
    if st is INTERNAL or not isinstance(error, RideError):
        log.error("internal error", exc_info=error)
        message = f"internal error ({type(error).__name__}); see the server log"
    context.abort(getattr(grpc.StatusCode, st.grpc), message)


def _unary(fn: Callable) -> Callable:
    @functools.wraps(fn)
    def handler(self: RideServicer, request, context: grpc.ServicerContext):
        try:
            return fn(self, self.manager_or_unavailable(), request, self.owner_of(context))
        except Exception as e:  # every error becomes a status; grpc's own abort exception re-raised by abort
            _abort(context, e)

    return handler


class RideServicer(pb_grpc.RideServicer):
    """``ride.v1.Ride``. ``owner_of`` names the caller (API key) a session belongs to; None = no
    keys. At most ``max_streams`` StreamFrames calls are open at once (None = no cap)."""

    def __init__(
        self,
        owner_of: Callable[[grpc.ServicerContext], str | None] = lambda context: None,
        *,
        max_streams: int | None = None,
    ):
        self.manager: SessionManager | None = None  # set once the runtime is loaded and warm
        self.owner_of = owner_of
        self.ready_at: float | None = None  # time.monotonic() when the manager was set
        self.max_streams = max_streams
        self._streams_open = 0
        self._streams_lock = threading.Lock()

    @property
    def streams_open(self) -> int:
        """StreamFrames calls whose handler is running now."""
        with self._streams_lock:
            return self._streams_open

    def manager_or_unavailable(self) -> SessionManager:
        if self.manager is None:
            raise NotReadyError("the runtime is still loading; retry when health says SERVING")
        return self.manager

    @_unary
    def CreateSession(self, m: SessionManager, req: pb.CreateSessionRequest, owner: str | None) -> pb.SessionInfo:
        if not req.HasField("camera"):
            raise InvalidInputError("CreateSession needs camera (fx fy cx cy width height)")
        K, W, H = camera_to_K(req.camera)
        model, D = camera_distortion(req.camera)
        info = m.create(
            req.map_id,
            K,
            W,
            H,
            options=options_from_proto(req.options),
            owner=owner,
            distortion_model=model,
            distortion=D,
        )
        return info_to_proto(info)

    @_unary
    def GetSession(self, m: SessionManager, req: pb.GetSessionRequest, owner: str | None) -> pb.SessionInfo:
        return info_to_proto(m.get(req.session_id, owner=owner))

    @_unary
    def CloseSession(self, m: SessionManager, req: pb.CloseSessionRequest, owner: str | None) -> pb.SessionInfo:
        return info_to_proto(m.close(req.session_id, owner=owner))

    @_unary
    def ListMaps(self, m: SessionManager, req: pb.ListMapsRequest, owner: str | None) -> pb.ListMapsResponse:
        return pb.ListMapsResponse(maps=[map_to_proto(x) for x in m.list_maps()])

    @_unary
    def ProcessFrame(self, m: SessionManager, req: pb.Frame, owner: str | None) -> pb.FrameResult:
        outcome = m.process(req.session_id, frame_from_proto(req), owner=owner)
        observe_frame(
            outcome.result, transport="grpc", dropped_before=outcome.dropped_before, queue_ms=outcome.queue_ms
        )
        return outcome_to_proto(outcome)

    @_unary
    def SnapshotSession(
        self,
        m: SessionManager,
        req: pb.SnapshotSessionRequest,
        owner: str | None,
    ) -> pb.SessionSnapshot:
        s = m.snapshot(req.session_id, owner=owner)
        return pb.SessionSnapshot(
            session_id=s.session_id,
            frames_processed=s.frames_processed,
            last_timestamp_ns=s.last_timestamp_ns or 0,
            state=s.state,
        )

    @_unary
    def ResumeSession(self, m: SessionManager, req: pb.ResumeSessionRequest, owner: str | None) -> pb.SessionInfo:
        kind = req.WhichOneof("source")
        if kind == "session_id":
            return info_to_proto(m.resume(req.session_id, owner=owner))
        if kind == "state":
            return info_to_proto(m.resume_from_bytes(req.state, options=options_from_proto(req.options), owner=owner))
        raise InvalidInputError("ResumeSession needs session_id or state")

    @_unary
    def GetServerStats(
        self,
        m: SessionManager,
        req: pb.GetServerStatsRequest,
        owner: str | None,
    ) -> pb.ServerStats:
        return pb.ServerStats(
            rss_bytes=rss_bytes(),
            peak_rss_bytes=peak_rss_bytes(),
            sessions_live=len(m),
            max_sessions=m.max_sessions,
            uptime_s=time.monotonic() - (self.ready_at or 0.0),
            identity=identity_to_proto(m.runtime.identity),
            replica_id=m.replica_id,
            state_store=m.store.description,
            draining=m.draining,
        )

    def StreamFrames(
        self,
        request_iterator: Iterator[pb.Frame],
        context: grpc.ServicerContext,
    ) -> Iterator[pb.FrameResult]:
        with self._streams_lock:
            open_now = self._streams_open
            if self.max_streams is None or open_now < self.max_streams:
                self._streams_open += 1
        if self.max_streams is not None and open_now >= self.max_streams:
            _abort(
                context,
                TooManyStreamsError(
                    f"{open_now} streams are open (max_streams={self.max_streams}); close one or retry later",
                    STREAM_RETRY_S,
                ),
            )
        try:  # the slot is held while this handler runs, however it ends
            yield from self._stream_frames(request_iterator, context)
        finally:
            with self._streams_lock:
                self._streams_open -= 1

    def _stream_frames(
        self,
        request_iterator: Iterator[pb.Frame],
        context: grpc.ServicerContext,
    ) -> Iterator[pb.FrameResult]:
        try:
            first = next(request_iterator, None)
            if first is None:
                return
            stream = self.manager_or_unavailable().open_stream(first.session_id, owner=self.owner_of(context))
        except grpc.RpcError:
            return  # the client went away before its first frame
        except Exception as e:
            _abort(context, e)
        answered_all = threading.Event()
        # However the RPC ends; a client gone before every frame was answered detaches the session.
        context.add_callback(lambda: stream.close(detach=not answered_all.is_set()))
        threading.Thread(
            target=_read_frames,
            args=(stream, itertools.chain([first], request_iterator)),
            name=f"ride-stream-{stream.session_id}",
            daemon=True,
        ).start()
        try:
            for outcome in stream:
                observe_frame(
                    outcome.result, transport="grpc", dropped_before=outcome.dropped_before, queue_ms=outcome.queue_ms
                )
                yield outcome_to_proto(outcome)
        except Exception as e:
            answered_all.set()  # the server ends this stream with a status; not a disconnect
            stream.close(detach=False)
            _abort(context, e)
        answered_all.set()


# ---- every call: its trace context and its access line (service.tracing) ---------------------


class _GrpcCall:
    """One gRPC call in flight: its span and context; ``end`` (its termination callback) logs it."""

    def __init__(self, method: str, metadata, context: grpc.ServicerContext):
        self.method = method
        self.t0 = time.perf_counter()
        self.peer = context.peer()
        self.servicer_context = context
        self.finished = False  # the handler returned (every response sent)
        self.raised = False  # the handler raised (an abort included)
        self._ended = False
        self._lock = threading.Lock()
        carrier = {k: v for k, v in metadata or () if isinstance(v, str)}
        service, _, name = method.lstrip("/").partition("/")
        self.span, self.context, answer = continue_trace(
            carrier, method.lstrip("/"), {"rpc.system": "grpc", "rpc.service": service, "rpc.method": name}
        )
        if answer:
            try:
                context.send_initial_metadata(tuple(answer.items()))
            except grpc.RpcError:
                pass  # the client is gone already
        if not context.add_callback(self.end):
            self.end()

    def end(self) -> None:
        with self._lock:
            if self._ended:
                return
            self._ended = True
        set_code = self.servicer_context.code()
        if set_code is not None:
            code = set_code.name
        elif self.raised:
            code = "UNKNOWN"
        else:
            code = "OK" if self.finished and not _client_cancelled(self.servicer_context) else "CANCELLED"
        ms = (time.perf_counter() - self.t0) * 1e3
        if self.span.is_recording():
            self.span.set_attribute("rpc.grpc.status_code", getattr(grpc.StatusCode, code).value[0])
            if code in SERVER_ERROR_CODES:
                self.span.set_status(Status(StatusCode.ERROR, code))
        level = logging.DEBUG if self.method.startswith(PROBE_PREFIX) else logging.INFO
        token = context_api.attach(self.context)
        try:
            access_log.log(
                level,
                "grpc",
                extra={"method": self.method, "code": code, "duration_ms": round(ms, 3), "peer": self.peer},
            )
        finally:
            context_api.detach(token)
        self.span.end()

    def responses(self, responses: Iterator) -> Iterator:
        """Iterate the handler's responses with the call's context current while each is made."""
        while True:
            token = context_api.attach(self.context)
            try:
                item = next(responses)
            except StopIteration:
                self.finished = True
                return
            except BaseException:
                self.raised = True
                raise
            finally:
                context_api.detach(token)
            yield item


def _client_cancelled(context: grpc.ServicerContext) -> bool:
    """Whether the client cancelled the call. grpc's sync server has no public accessor for it; a
    stream the client cancels can also end its handler as if the client had half-closed (the failed
    read reports end of stream first), so only the call's own state tells. Without that state
    (another grpc), a handler that returned counts as answered."""
    state = getattr(context, "_state", None)
    return getattr(state, "client", None) == "cancelled"


def _traced(behavior: Callable, method: str, metadata, *, streaming: bool) -> Callable:
    @functools.wraps(behavior)
    def call(request, context: grpc.ServicerContext):
        c = _GrpcCall(method, metadata, context)
        token = context_api.attach(c.context)
        try:
            out = behavior(request, context)
        except BaseException:
            c.raised = True
            raise
        finally:
            context_api.detach(token)
        if streaming:
            return c.responses(iter(out))
        c.finished = True
        return out

    return call


_HANDLER_KINDS = {  # (request_streaming, response_streaming) → (behavior attribute, factory)
    (False, False): ("unary_unary", grpc.unary_unary_rpc_method_handler),
    (False, True): ("unary_stream", grpc.unary_stream_rpc_method_handler),
    (True, False): ("stream_unary", grpc.stream_unary_rpc_method_handler),
    (True, True): ("stream_stream", grpc.stream_stream_rpc_method_handler),
}


class AccessInterceptor(grpc.ServerInterceptor):
    """Every gRPC call in its client's trace context, answered with ``traceparent`` in the initial
    metadata and written to the access log when it terminates. First in the interceptor list, it
    also sees the calls that a later interceptor refuses."""

    def intercept_service(self, continuation, handler_call_details: grpc.HandlerCallDetails):
        handler = continuation(handler_call_details)
        if handler is None:
            return None
        attr, factory = _HANDLER_KINDS[(handler.request_streaming, handler.response_streaming)]
        behavior = _traced(
            getattr(handler, attr),
            handler_call_details.method,
            handler_call_details.invocation_metadata,
            streaming=handler.response_streaming,
        )
        return factory(
            behavior,
            request_deserializer=handler.request_deserializer,
            response_serializer=handler.response_serializer,
        )


def _parse(request_cls, data: bytes):
    try:
        return request_cls.FromString(data)
    except (DecodeError, RuntimeWarning, ValueError) as e:
        raise InvalidInputError(
            f"request is not a valid {request_cls.DESCRIPTOR.full_name} ({len(data)} B): {type(e).__name__}"
        ) from None


def _parse_each(request_cls, requests: Iterator[bytes]) -> Iterator:
    for data in requests:
        yield _parse(request_cls, data)


def add_servicer(servicer: RideServicer, server: grpc.Server) -> None:
    """Register ``ride.v1.Ride`` like the generated ``add_RideServicer_to_server``, but with the
    requests parsed inside the handler (a parse failure is INVALID_ARGUMENT, see the docstring)."""
    handlers = {}
    for m in pb.DESCRIPTOR.services_by_name["Ride"].methods:
        request_cls, fn = getattr(pb, m.input_type.name), getattr(servicer, m.name)
        if m.client_streaming and m.server_streaming:
            handlers[m.name] = grpc.stream_stream_rpc_method_handler(
                lambda it, ctx, fn=fn, cls=request_cls: fn(_parse_each(cls, it), ctx),
                request_deserializer=None,
                response_serializer=lambda msg: msg.SerializeToString(),
            )
        elif not m.client_streaming and not m.server_streaming:

            def unary(data, ctx, fn=fn, cls=request_cls):
                try:
                    request = _parse(cls, data)
                except InvalidInputError as e:
                    _abort(ctx, e)
                return fn(request, ctx)

            handlers[m.name] = grpc.unary_unary_rpc_method_handler(
                unary, request_deserializer=None, response_serializer=lambda msg: msg.SerializeToString()
            )
        else:  # the contract has none; a new kind must be added here on purpose
            raise NotImplementedError(f"ride.v1.Ride/{m.name}: only unary and bidirectional RPCs are registered")
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE_NAME, handlers),))
    server.add_registered_method_handlers(SERVICE_NAME, handlers)


def _read_frames(stream: FrameStream, requests: Iterator[pb.Frame]) -> None:
    """The reading side of a stream: decode each frame into the session's queue, in order."""
    try:
        for msg in requests:
            if msg.session_id != stream.session_id:
                stream.fail(
                    InvalidInputError(
                        f"frame for session {msg.session_id!r} on the stream of session "
                        f"{stream.session_id}; a stream carries one session"
                    )
                )
                return
            try:
                frame = frame_from_proto(msg)
            except InvalidInputError as e:
                stream.fail(e)
                return
            if not stream.submit(frame):
                return
        stream.end()
    except grpc.RpcError:
        return  # the client went away; the termination callback closes the stream
    except Exception as e:
        stream.fail(e)


def peak_rss_bytes() -> int:
    """High-water mark of this process's resident memory (Linux VmHWM; 0 where unavailable)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


@dataclass
class RideServer:
    """A running server: ``port`` is the bound port (useful with port 0)."""

    server: grpc.Server
    port: int
    manager: SessionManager
    health: health.HealthServicer
    servicer: RideServicer | None = None
    foxglove: FoxgloveLive | None = None  # the live Foxglove server (settings.foxglove_port), if any
    drain_timeout_s: float = 10.0

    def stop(self, grace_s: float | None = None) -> None:
        """Stop serving: health NOT_SERVING first (balancers move traffic), then drain the
        sessions (``SessionManager.drain``: in-flight frames answered, streams ended with
        UNAVAILABLE, states written, leases released), wait up to ``grace_s`` for other calls,
        stop the manager's threads."""
        self.health.enter_graceful_shutdown()
        self.manager.drain(self.drain_timeout_s)
        self.server.stop(grace_s).wait()
        self.manager.stop()
        self.manager.store.close()
        if self.foxglove is not None:
            self.foxglove.stop()


def warm_up(runtime: Runtime) -> float:
    """One step on a grey dummy frame at the identity pose of the first map; returns seconds."""
    t0 = time.perf_counter()
    W, H = WARMUP_SIZE
    state = runtime.new_session(sorted(runtime.maps)[0], make_K(W, W, (W - 1) / 2, (H - 1) / 2), W, H)
    runtime.step(QueryFrame(np.full((H, W, 3), 128, np.uint8), np.eye(4), 1), state)
    return time.perf_counter() - t0


def serve(
    runtime: Runtime | Callable[[], Runtime],
    *,
    host: str = "127.0.0.1",
    port: int = 0,
    settings: ServerSettings = ServerSettings(),
    clock: Callable[[], float] = time.monotonic,
    owner_of: Callable[[grpc.ServicerContext], str | None] | None = None,
) -> RideServer:
    """Start the server on host:port (0 = any free port), load the runtime (a Runtime or a
    factory), warm it up and return once health is SERVING. ``settings.api_keys`` turns on API
    keys (``owner_of`` then defaults to the caller's key); ``settings.tls_*`` turn on TLS."""
    n = settings.max_message_bytes
    ka_ms = int(settings.keepalive_time_s * 1000)
    keys = ApiKeys(settings.api_keys)
    credentials = server_credentials(settings.tls_cert_file, settings.tls_key_file)
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=settings.handler_threads, thread_name_prefix="ride-grpc"),
        interceptors=[AccessInterceptor(), *([ApiKeyInterceptor(keys)] if keys else [])],
        options=[
            ("grpc.max_receive_message_length", n),
            ("grpc.max_send_message_length", n),
            ("grpc.keepalive_time_ms", ka_ms),
            ("grpc.keepalive_timeout_ms", 10_000),
        ],
    )
    servicer = RideServicer(owner_of or owner_of_for(keys), max_streams=settings.stream_limit)
    add_servicer(servicer, server)
    health_servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    for name in ("", SERVICE_NAME):
        health_servicer.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
    reflection.enable_server_reflection((SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), server)
    address = f"{host}:{port}"
    bound = server.add_insecure_port(address) if credentials is None else server.add_secure_port(address, credentials)
    if bound == 0:
        raise ConfigError(f"cannot listen on {host}:{port}")
    server.start()
    try:
        rt = runtime if isinstance(runtime, Runtime) else runtime()
        if settings.warmup:
            log.info("runtime warmed up in %.2f s", warm_up(rt))
    except BaseException:
        server.stop(None)
        raise
    try:
        store = open_store(settings.state_store)
    except BaseException:
        server.stop(None)
        raise
    manager = SessionManager(
        rt,
        max_sessions=settings.max_sessions,
        max_queued_frames=settings.max_queued_frames,
        idle_timeout_s=settings.idle_timeout_s,
        step_workers=settings.step_limit,
        reloc_phases=settings.reloc_phases,
        snapshot_secret=settings.snapshot_secret,
        store=store,
        replica_id=settings.replica_id,
        lease_ttl_s=settings.lease_ttl_s,
        clock=clock,
    ).start()
    servicer.manager = manager
    default_metrics().track_manager(manager)  # ride_sessions_live (service/metrics.py)
    live = None
    if settings.foxglove_port is not None:  # sessions live in Foxglove (service/foxglove_live.py)
        from service.foxglove_live import FoxgloveLive

        live = FoxgloveLive(host, settings.foxglove_port)
        manager.frame_listeners.append(live.publish)
        log.info("Foxglove WebSocket server on ws://%s:%d", host, live.port, extra={"foxglove_port": live.port})
    servicer.ready_at = time.monotonic()
    for name in ("", SERVICE_NAME):
        health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    log.info(
        "serving %s on %s:%d as replica %s, state store %s (maps %s, %d steps at once, %d streams, "
        "%d handler threads, %s, %s)",
        SERVICE_NAME,
        host,
        bound,
        manager.replica_id,
        store.description,
        sorted(rt.maps),
        manager.step_workers,
        settings.stream_limit,
        settings.handler_threads,
        "TLS" if credentials else "plaintext",
        f"{len(keys.keys)} API keys" if keys else "no API keys",
    )
    return RideServer(server, bound, manager, health_servicer, servicer, live, settings.drain_timeout_s)
