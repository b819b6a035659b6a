"""The gRPC server: ``ride.v1.Ride`` over a ``SessionManager``, plus the standard health and
reflection services.

Readiness: the server listens at once with health NOT_SERVING (Ride calls answer UNAVAILABLE),
loads the runtime, runs one warm-up step on a dummy frame (first ONNX runs allocate; the first
real frame should not pay for it), then sets SERVING. ``serve`` returns once it is SERVING.

Streams: a reader thread decodes incoming frames into the session's queue while the handler
answers them in order; when the client goes away (the RPC's termination callback fires before
every frame was answered) its queued frames are discarded and the session is DETACHED.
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

import grpc
import numpy as np
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from ride.errors import ConfigError, InvalidInputError, RideError
from ride.geometry import make_K
from ride.pipeline import QueryFrame, Runtime
from service._gen import ride_pb2 as pb
from service._gen import ride_pb2_grpc as pb_grpc
from service.errors import INTERNAL, NotReadyError, ResourceExhaustedError, status_of
from service.sessions import FrameStream, SessionManager
from service.wire import (camera_to_K, frame_from_proto, info_to_proto, map_to_proto, options_from_proto,
                          outcome_to_proto)

log = logging.getLogger(__name__)

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["Ride"].full_name   # "ride.v1.Ride"
MiB = 2**20
WARMUP_SIZE = (160, 120)   # W, H of the dummy warm-up frame


@dataclass(frozen=True, slots=True, kw_only=True)
class ServerSettings:
    """Limits of one replica. ``max_message_bytes`` (both directions) fits 1920×1080 at 16 MiB:
    a FLOAT32_M result needs about W·H·4 + W·H/8 + 8 KiB bytes (docs/service.md)."""
    max_sessions: int = 16
    max_queued_frames: int = 4
    idle_timeout_s: float = 300.0
    max_message_bytes: int = 16 * MiB
    max_workers: int = 32           # handler threads: each open stream holds one for its lifetime
    keepalive_time_s: float = 30.0  # server pings an idle connection; a dead client's stream ends
    warmup: bool = True

    def __post_init__(self) -> None:
        for name in ("max_sessions", "max_queued_frames", "max_message_bytes", "max_workers"):
            if getattr(self, name) < 1:
                raise ConfigError(f"server setting {name} must be >= 1, got {getattr(self, name)}")
        for name in ("idle_timeout_s", "keepalive_time_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"server setting {name} must be > 0, got {getattr(self, name)}")


def _abort(context: grpc.ServicerContext, error: BaseException) -> None:
    """Answer ``error`` with its STATUS_TABLE code; RESOURCE_EXHAUSTED carries ``retry-after-ms``."""
    st = status_of(error)
    if isinstance(error, ResourceExhaustedError):
        context.set_trailing_metadata((("retry-after-ms", str(math.ceil(error.retry_after_s * 1000))),))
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
        except Exception as e:   # every error becomes a status; grpc's own abort exception re-raised by abort
            _abort(context, e)
    return handler


class RideServicer(pb_grpc.RideServicer):
    """``ride.v1.Ride``. ``owner_of`` names the caller (API key) a session belongs to; None = no keys."""

    def __init__(self, owner_of: Callable[[grpc.ServicerContext], str | None] = lambda context: None):
        self.manager: SessionManager | None = None   # set once the runtime is loaded and warm
        self.owner_of = owner_of

    def manager_or_unavailable(self) -> SessionManager:
        if self.manager is None:
            raise NotReadyError("the runtime is still loading; retry when health says SERVING")
        return self.manager

    @_unary
    def CreateSession(self, m: SessionManager, req: pb.CreateSessionRequest, owner: str | None) -> pb.SessionInfo:
        if not req.HasField("camera"):
            raise InvalidInputError("CreateSession needs camera (fx fy cx cy width height)")
        K, W, H = camera_to_K(req.camera)
        return info_to_proto(m.create(req.map_id, K, W, H, options=options_from_proto(req.options), owner=owner))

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
        return outcome_to_proto(m.process(req.session_id, frame_from_proto(req), owner=owner))

    @_unary
    def SnapshotSession(self, m: SessionManager, req: pb.SnapshotSessionRequest, owner: str | None,
                        ) -> pb.SessionSnapshot:
        s = m.snapshot(req.session_id, owner=owner)
        return pb.SessionSnapshot(session_id=s.session_id, frames_processed=s.frames_processed,
                                  last_timestamp_ns=s.last_timestamp_ns or 0, state=s.state)

    @_unary
    def ResumeSession(self, m: SessionManager, req: pb.ResumeSessionRequest, owner: str | None) -> pb.SessionInfo:
        kind = req.WhichOneof("source")
        if kind == "session_id":
            return info_to_proto(m.resume(req.session_id, owner=owner))
        if kind == "state":
            return info_to_proto(m.resume_from_bytes(req.state, options=options_from_proto(req.options), owner=owner))
        raise InvalidInputError("ResumeSession needs session_id or state")

    def StreamFrames(self, request_iterator: Iterator[pb.Frame], context: grpc.ServicerContext,
                     ) -> Iterator[pb.FrameResult]:
        try:
            first = next(request_iterator, None)
            if first is None:
                return
            stream = self.manager_or_unavailable().open_stream(first.session_id, owner=self.owner_of(context))
        except Exception as e:
            _abort(context, e)
        answered_all = threading.Event()
        # However the RPC ends; a client gone before every frame was answered detaches the session.
        context.add_callback(lambda: stream.close(detach=not answered_all.is_set()))
        threading.Thread(target=_read_frames, args=(stream, itertools.chain([first], request_iterator)),
                         name=f"ride-stream-{stream.session_id}", daemon=True).start()
        try:
            for outcome in stream:
                yield outcome_to_proto(outcome)
        except Exception as e:
            answered_all.set()   # the server ends this stream with a status; not a disconnect
            stream.close(detach=False)
            _abort(context, e)
        answered_all.set()


def _read_frames(stream: FrameStream, requests: Iterator[pb.Frame]) -> None:
    """The reading side of a stream: decode each frame into the session's queue, in order."""
    try:
        for msg in requests:
            if msg.session_id != stream.session_id:
                stream.fail(InvalidInputError(f"frame for session {msg.session_id!r} on the stream of session "
                                              f"{stream.session_id}; a stream carries one session"))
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
        return   # the client went away; the termination callback closes the stream
    except Exception as e:
        stream.fail(e)


@dataclass
class RideServer:
    """A running server: ``port`` is the bound port (useful with port 0)."""
    server: grpc.Server
    port: int
    manager: SessionManager
    health: health.HealthServicer

    def stop(self, grace_s: float | None = None) -> None:
        """Stop serving (health NOT_SERVING first), wait up to ``grace_s`` for calls, stop the sweeper."""
        self.health.enter_graceful_shutdown()
        self.server.stop(grace_s).wait()
        self.manager.stop()


def warm_up(runtime: Runtime) -> float:
    """One step on a grey dummy frame at the identity pose of the first map; returns seconds."""
    t0 = time.perf_counter()
    W, H = WARMUP_SIZE
    state = runtime.new_session(sorted(runtime.maps)[0], make_K(W, W, (W - 1) / 2, (H - 1) / 2), W, H)
    runtime.step(QueryFrame(np.full((H, W, 3), 128, np.uint8), np.eye(4), 1), state)
    return time.perf_counter() - t0


def serve(runtime: Runtime | Callable[[], Runtime], *, host: str = "127.0.0.1", port: int = 0,
          settings: ServerSettings = ServerSettings(), clock: Callable[[], float] = time.monotonic,
          owner_of: Callable[[grpc.ServicerContext], str | None] = lambda context: None) -> RideServer:
    """Start the server on host:port (0 = any free port), load the runtime (a Runtime or a
    factory), warm it up and return once health is SERVING."""
    n = settings.max_message_bytes
    ka_ms = int(settings.keepalive_time_s * 1000)
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=settings.max_workers, thread_name_prefix="ride-grpc"),
                         options=[("grpc.max_receive_message_length", n), ("grpc.max_send_message_length", n),
                                  ("grpc.keepalive_time_ms", ka_ms), ("grpc.keepalive_timeout_ms", 10_000)])
    servicer = RideServicer(owner_of)
    pb_grpc.add_RideServicer_to_server(servicer, server)
    health_servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    for name in ("", SERVICE_NAME):
        health_servicer.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
    reflection.enable_server_reflection((SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME), server)
    bound = server.add_insecure_port(f"{host}:{port}")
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
    manager = SessionManager(rt, max_sessions=settings.max_sessions, max_queued_frames=settings.max_queued_frames,
                             idle_timeout_s=settings.idle_timeout_s, clock=clock).start()
    servicer.manager = manager
    for name in ("", SERVICE_NAME):
        health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    log.info("serving %s on %s:%d (maps %s)", SERVICE_NAME, host, bound, sorted(rt.maps))
    return RideServer(server, bound, manager, health_servicer)
