"""The synchronous client: unary calls with deadlines, and ``stream_route``, which streams a
route's frames and yields each frame's result exactly once, reconnecting through replica failures.

    client = RideClient("replica-a:50051,replica-b:50051", api_key="...")
    route = client.stream_route(NewSession("room", K, 640, 480), frames)   # frames: iterable of Frame
    for res in route:
        res.index, res.T_cw, res.depth, res.valid, res.depth_sha256
    route.session_id, route.failovers, client.frames_sent, client.resends
"""

from __future__ import annotations

import json
import queue
import random
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass

import grpc
import numpy as np

from ride_client._gen import ride_pb2 as pb
from ride_client._gen import ride_pb2_grpc as pb_grpc
from ride_client.errors import FailoverError, ProtocolError, RemoteError, SessionLostError, remote_error
from ride_client.frames import Frame
from ride_client.results import Result, SessionInfo, info_from_proto, result_from_proto
from ride_client.route import Route, backoff_s

API_KEY_HEADER = "x-api-key"
DEFAULT_MAX_MESSAGE_BYTES = 16 * 2**20
SERVICE = "ride.v1.Ride"
# unary calls that change nothing: gRPC itself retries them on UNAVAILABLE (honouring the
# server's grpc-retry-pushback-ms)
IDEMPOTENT = ("GetSession", "ListMaps", "GetServerStats")
SERVICE_CONFIG = json.dumps(
    {
        "methodConfig": [
            {
                "name": [{"service": SERVICE, "method": m} for m in IDEMPOTENT],
                "retryPolicy": {
                    "maxAttempts": 4,
                    "initialBackoff": "0.1s",
                    "maxBackoff": "1s",
                    "backoffMultiplier": 2,
                    "retryableStatusCodes": ["UNAVAILABLE"],
                },
            }
        ]
    }
)
# stream errors after which the session is resumed on the next endpoint (a replica died, drains,
# the connection broke, no answer in time); any other code ends the route with RemoteError
FAILOVER_CODES = frozenset(
    {"UNAVAILABLE", "DEADLINE_EXCEEDED", "CANCELLED", "UNKNOWN", "INTERNAL", "RESOURCE_EXHAUSTED", "ABORTED"}
)


def parse_endpoints(endpoints: str | Sequence[str]) -> list[str]:
    """``"a:1,b:2"``, ``["a:1", "b:2"]`` or one (load-balanced) address → a non-empty list."""
    items = endpoints.split(",") if isinstance(endpoints, str) else list(endpoints)
    out = [e.strip() for e in items if e and e.strip()]
    if not out:
        raise ValueError(f"no endpoint in {endpoints!r}")
    return out


def channel_options(max_message_bytes: int, tls_server_name: str | None = None) -> list[tuple[str, object]]:
    """Message limits, the retry policy of the idempotent calls, and a short reconnect backoff
    (gRPC's own grows to 120 s; the route's failover does its own backoff)."""
    opts: list[tuple[str, object]] = [
        ("grpc.max_receive_message_length", max_message_bytes),
        ("grpc.max_send_message_length", max_message_bytes),
        ("grpc.service_config", SERVICE_CONFIG),
        ("grpc.enable_retries", 1),
        ("grpc.initial_reconnect_backoff_ms", 100),
        ("grpc.min_reconnect_backoff_ms", 100),
        ("grpc.max_reconnect_backoff_ms", 2000),
    ]
    if tls_server_name:
        opts.append(("grpc.ssl_target_name_override", tls_server_name))
    return opts


def auth_metadata(api_key: str | None) -> tuple[tuple[str, str], ...]:
    return ((API_KEY_HEADER, api_key),) if api_key else ()


@dataclass(frozen=True)
class NewSession:
    """What ``CreateSession`` needs: the map, K [3, 3] px for width × height frames, the depth
    encoding of the results, the frame policy (``stream_route`` needs PROCESS_ALL) and the lens
    distortion as ROS CameraInfo states it."""

    map_id: str
    K: np.ndarray
    width: int
    height: int
    depth_encoding: str = "FLOAT32_M"  # | UINT16_MM | FLOAT32_M_NAN
    frame_policy: str = "PROCESS_ALL"  # | DROP_STALE
    distortion_model: str = ""
    distortion: tuple[float, ...] = ()

    def to_proto(self) -> pb.CreateSessionRequest:
        K = np.asarray(self.K, np.float64)
        return pb.CreateSessionRequest(
            map_id=self.map_id,
            camera=pb.CameraIntrinsics(
                fx=float(K[0, 0]),
                fy=float(K[1, 1]),
                cx=float(K[0, 2]),
                cy=float(K[1, 2]),
                width=int(self.width),
                height=int(self.height),
                distortion_model=self.distortion_model,
                distortion=list(self.distortion),
            ),
            options=pb.SessionOptions(
                frame_policy=pb.FramePolicy.Value(self.frame_policy),
                depth_encoding=pb.DepthEncoding.Value(self.depth_encoding),
            ),
        )


def classify(err: RemoteError) -> str:
    """What a route does after ``err``: "fatal" (raise), "lost" (the session is gone) or "failover"."""
    if err.code == "NOT_FOUND":
        return "lost"
    if err.code == "FAILED_PRECONDITION":  # detached or still attached: resume; closed: the end
        return "fatal" if "was closed" in err.details else "failover"
    return "failover" if err.code in FAILOVER_CODES else "fatal"


class _Client:
    """What the sync and the asyncio client share: the endpoints, credentials and settings, the
    counters, and one channel per endpoint (made by ``_insecure_channel`` / ``_secure_channel``)."""

    _insecure_channel = staticmethod(grpc.insecure_channel)
    _secure_channel = staticmethod(grpc.secure_channel)

    def __init__(
        self,
        endpoints: str | Sequence[str],
        *,
        api_key: str | None = None,
        root_certificates: bytes | None = None,
        tls: bool = False,
        tls_server_name: str | None = None,
        timeout_s: float = 10.0,
        result_timeout_s: float = 30.0,
        reconnect_timeout_s: float = 60.0,
        window: int = 4,
        backoff_initial_s: float = 0.05,
        backoff_max_s: float = 2.0,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        seed: int | None = None,
    ):
        self.endpoints = parse_endpoints(endpoints)
        self.metadata = auth_metadata(api_key)
        self.timeout_s = timeout_s
        self.result_timeout_s = result_timeout_s
        self.reconnect_timeout_s = reconnect_timeout_s
        self.window = window
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = backoff_max_s
        self._options = channel_options(max_message_bytes, tls_server_name)
        self._creds = (
            grpc.ssl_channel_credentials(root_certificates=root_certificates)
            if tls or root_certificates is not None
            else None
        )
        self._channels: dict = {}  # endpoint → its channel
        self._current = 0
        self._rng = random.Random(seed)
        self.failovers = self.frames_sent = self.resends = self.duplicates = 0

    @property
    def endpoint(self) -> str:
        return self.endpoints[self._current]

    def _stub(self) -> pb_grpc.RideStub:
        address = self.endpoint
        ch = self._channels.get(address)
        if ch is None:
            ch = (
                self._insecure_channel(address, options=self._options)
                if self._creds is None
                else self._secure_channel(address, self._creds, options=self._options)
            )
            self._channels[address] = ch
        return pb_grpc.RideStub(ch)

    def next_endpoint(self) -> str:
        """Move on to the next endpoint of the list (round robin) and return it."""
        self._current = (self._current + 1) % len(self.endpoints)
        return self.endpoint


class RideClient(_Client):
    """A client of one or more replicas of the RIDE service.

    ``endpoints``: a list of HOST:PORT, a comma-separated string of them, or one load-balanced
    address. Unary calls go to the current endpoint with deadline ``timeout_s``; a stream that
    breaks moves the route to the next endpoint (the same one when there is only one). ``api_key``
    travels as metadata ``x-api-key``; ``root_certificates`` (PEM) or ``tls=True`` make every
    channel TLS. ``result_timeout_s``: a frame in flight with no answer for that long is a
    failure (the stream is cancelled and the session resumed elsewhere). ``reconnect_timeout_s``
    bounds one failover: failures without a result in between for that long raise FailoverError.
    Counters ``failovers``, ``frames_sent``, ``resends`` and ``duplicates`` sum over routes."""

    def close(self) -> None:
        for ch in self._channels.values():
            ch.close()
        self._channels.clear()

    def __enter__(self) -> RideClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- unary calls -----------------------------------------------------------------------

    def _call(self, method: str, request):
        try:
            return getattr(self._stub(), method)(request, timeout=self.timeout_s, metadata=self.metadata)
        except grpc.RpcError as e:
            raise remote_error(e) from None

    def _sleep(self, attempt: int, hint_ms: int | None) -> None:
        time.sleep(
            backoff_s(attempt, hint_ms, initial_s=self.backoff_initial_s, max_s=self.backoff_max_s, rng=self._rng)
        )

    def _on_any_endpoint(self, method: str, request, retry: Iterable[str] = ("UNAVAILABLE",)):
        """``method`` on the current endpoint, moving on to the next with backoff while it answers
        a code in ``retry``, for up to ``reconnect_timeout_s``."""
        deadline = time.monotonic() + self.reconnect_timeout_s
        attempt = 0
        while True:
            try:
                return self._call(method, request)
            except RemoteError as e:
                if e.code not in retry or time.monotonic() >= deadline:
                    raise
                self.next_endpoint()
                self._sleep(attempt, e.retry_after_ms)
                attempt += 1

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        """Block until the current endpoint's channel connects."""
        self._stub()
        grpc.channel_ready_future(self._channels[self.endpoint]).result(timeout=timeout_s)

    def create_session(self, spec: NewSession) -> SessionInfo:
        """A new session. UNAVAILABLE (a replica down or draining) is tried on the next
        endpoint. (Should an answer be lost after the server created it, that session idles out.)"""
        return info_from_proto(self._on_any_endpoint("CreateSession", spec.to_proto()))

    def get_session(self, session_id: str) -> SessionInfo:
        return info_from_proto(self._on_any_endpoint("GetSession", pb.GetSessionRequest(session_id=session_id)))

    def close_session(self, session_id: str) -> SessionInfo:
        return info_from_proto(self._on_any_endpoint("CloseSession", pb.CloseSessionRequest(session_id=session_id)))

    def list_maps(self) -> list[dict]:
        return [
            {"map_id": m.map_id, "n_gaussians": m.n_gaussians, "sha256": m.sha256}
            for m in self._on_any_endpoint("ListMaps", pb.ListMapsRequest()).maps
        ]

    def server_stats(self) -> pb.ServerStats:
        """The current endpoint's ``GetServerStats`` (memory, load, replica id, draining) as the message."""
        return self._call("GetServerStats", pb.GetServerStatsRequest())

    def resume_session(self, session_id: str, hint_ms: int | None = None) -> SessionInfo:
        """``ResumeSession(session_id)`` until a replica takes the session: UNAVAILABLE (e.g. the
        lease of a replica that just died, or a draining one) waits the server's hint plus jitter
        and tries the next endpoint; FAILED_PRECONDITION "attached" (the old stream not yet seen
        ended) backs off and retries. NOT_FOUND → SessionLostError; past ``reconnect_timeout_s``
        → FailoverError."""
        deadline = time.monotonic() + self.reconnect_timeout_s
        req = pb.ResumeSessionRequest(session_id=session_id)
        attempt = 0
        while True:
            if hint_ms is not None or attempt:
                self._sleep(attempt, hint_ms)
            try:
                return info_from_proto(self._call("ResumeSession", req))
            except RemoteError as e:
                kind = classify(e)
                if kind == "lost":
                    raise SessionLostError(e.code, e.details) from None
                if kind == "fatal":
                    raise
                if time.monotonic() >= deadline:
                    raise FailoverError(e.code, f"no replica resumed session {session_id}: {e.details}") from None
                if e.code != "FAILED_PRECONDITION":
                    self.next_endpoint()
                hint_ms = e.retry_after_ms
                attempt += 1

    def stream_frames(self, session_id: str, frames: Iterable) -> Iterator[Result]:
        """One plain stream to the current endpoint, no failover: the results as they come (fewer
        than the frames under DROP_STALE, see ``dropped_before``); a failure raises RemoteError.
        Closing the iterator early cancels the stream."""
        call = self._stub().StreamFrames((Frame.of(f).to_proto(session_id) for f in frames), metadata=self.metadata)
        try:
            for msg in call:
                yield result_from_proto(msg)
        except grpc.RpcError as e:
            raise remote_error(e) from None
        finally:
            call.cancel()

    # ---- the route -------------------------------------------------------------------------

    def stream_route(
        self,
        session: str | NewSession,
        frames: Iterable,
        *,
        window: int | None = None,
        result_timeout_s: float | None = None,
    ) -> RouteStream:
        """Stream ``frames`` (``Frame``, or objects with image, T_cw_coarse, timestamp_ns) through
        a session: an id (resumed first, so a detached one works too, continuing at its
        ``frames_processed``) or a ``NewSession`` (created now). Iterate the returned RouteStream
        for one result per frame, in order, exactly once, whatever failovers happen in between.
        The session must be PROCESS_ALL. It stays open at the end (``close_session``)."""
        if isinstance(session, NewSession) and session.frame_policy != "PROCESS_ALL":
            raise ValueError(f"stream_route needs a PROCESS_ALL session, not {session.frame_policy}")
        info = self.create_session(session) if isinstance(session, NewSession) else self.resume_session(session)
        if info.frame_policy != "PROCESS_ALL":
            raise ValueError(f"stream_route needs a PROCESS_ALL session; {info.session_id} is {info.frame_policy}")
        return RouteStream(
            self,
            info,
            frames,
            window=self.window if window is None else window,
            result_timeout_s=self.result_timeout_s if result_timeout_s is None else result_timeout_s,
        )


_END = object()


def _requests(q: queue.Queue) -> Iterator[pb.Frame]:
    while (item := q.get()) is not _END:
        yield item


def _read(call, out: queue.Queue) -> None:
    """The reading side of one stream: every answer, then ("end", None) or ("error", RpcError)."""
    try:
        for msg in call:
            out.put(("result", msg))
        out.put(("end", None))
    except grpc.RpcError as e:
        out.put(("error", e))


class _RouteStream:
    """What the sync and the asyncio route streams share: the session, the failover bookkeeping
    (a ``ride_client.route.Route``) and its counters."""

    def __init__(self, client, info: SessionInfo, frames, *, window: int, result_timeout_s: float):
        self.client = client
        self.session_id = info.session_id
        self.replica = info.replica
        self.route: Route[Frame] = Route(window=window, first_index=info.frames_processed)
        self.result_timeout_s = result_timeout_s
        self.failovers = 0
        self._frames = frames
        self._started = False

    @property
    def frames_sent(self) -> int:
        return self.route.frames_sent

    @property
    def resends(self) -> int:
        return self.route.resends


class RouteStream(_RouteStream):
    """One route through a session (``RideClient.stream_route``); iterate it once for the results.
    ``session_id``, ``replica`` (of the last resume or creation), ``failovers`` and the ``route``
    (a ``ride_client.route.Route``: frames_sent, resends, duplicates, kept) tell how it went."""

    def __iter__(self) -> Iterator[Result]:
        if self._started:
            raise RuntimeError("a RouteStream is iterated once")
        self._started = True
        return self._run()

    def _account(self, before: tuple[int, int, int]) -> None:
        c, r = self.client, self.route
        c.frames_sent += r.frames_sent - before[0]
        c.resends += r.resends - before[1]
        c.duplicates += r.duplicates - before[2]

    def _run(self) -> Iterator[Result]:
        c, route = self.client, self.route
        source = iter(self._frames)
        exhausted = False
        failing_since: float | None = None  # first failure since the last result
        hint_ms: int | None = None
        need_resume = False  # the session was just created or resumed
        while True:
            if need_resume:
                info = c.resume_session(self.session_id, hint_ms)
                self.replica = info.replica
                route.resume(info.frames_processed)
            sends = queue.Queue()
            answers = queue.Queue()
            call = c._stub().StreamFrames(_requests(sends), metadata=c.metadata)
            threading.Thread(target=_read, args=(call, answers), daemon=True, name="ride-client-stream").start()
            half_closed = False
            failure: RemoteError | None = None
            before = (route.frames_sent, route.resends, route.duplicates)
            try:
                while failure is None:
                    while True:  # fill the window: pending re-sends first, then new frames
                        if route.wants_frame and not exhausted:
                            try:
                                route.add(Frame.of(next(source)))
                            except StopIteration:
                                exhausted = True
                        k = route.next_send()
                        if k is None:
                            break
                        sends.put(k.frame.to_proto(self.session_id))
                    if exhausted and route.all_sent and not half_closed:
                        sends.put(_END)  # half-close: the server ends the stream once all is answered
                        half_closed = True
                    try:
                        kind, x = answers.get(timeout=self.result_timeout_s)
                    except queue.Empty:
                        failure = RemoteError("DEADLINE_EXCEEDED", f"no answer within {self.result_timeout_s:g} s")
                        continue
                    if kind == "result":
                        res = result_from_proto(x)
                        fresh = route.on_result(res.index, res.depth_sha256, res.durable_frames, res.replayed)
                        failing_since = None
                        if fresh:
                            self._account(before)
                            before = (route.frames_sent, route.resends, route.duplicates)
                            yield res
                    elif kind == "end":
                        if exhausted and route.done:
                            return
                        failure = RemoteError("UNAVAILABLE", "the server ended the stream before answering every frame")
                    else:
                        failure = remote_error(x)
            finally:
                sends.put(_END)
                call.cancel()
                self._account(before)
            kind = classify(failure)
            if kind == "lost":
                raise SessionLostError(failure.code, failure.details)
            if kind == "fatal":
                raise failure
            now = time.monotonic()
            failing_since = failing_since or now
            if now - failing_since > c.reconnect_timeout_s:
                raise FailoverError(failure.code, f"session {self.session_id}: {failure.details}")
            self.failovers += 1
            c.failovers += 1
            route.stream_lost()
            if failure.code != "FAILED_PRECONDITION":
                c.next_endpoint()
            hint_ms = failure.retry_after_ms
            need_resume = True


__all__ = ["NewSession", "ProtocolError", "RideClient", "RouteStream", "parse_endpoints"]
