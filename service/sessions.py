"""Sessions over one ``ride.runtime.pipeline.Runtime``, independent of any transport (gRPC now, HTTP next).

A session is one route: its ``SessionState`` plus metadata (owner, options, counters). Its
frames run strictly in order through a per-session FIFO of tickets: the thread that submitted a
frame (a unary call) or the stream consuming it runs ``runtime.step`` once the ticket reaches the
head and one of ``step_workers`` compute slots is free, so one session never runs two steps at
once and at most ``step_workers`` steps run at once across sessions (slots are granted in the
order they were asked for: no session starves). Each outcome says how long its frame waited
(``queue_ms``: submit → start of its step, session queue and compute slot together) and how long
the step took (``compute_ms``); it gets a span ``ride.frame`` in the context of the call that
brought it (``service.tracing.trace_frame``) and a DEBUG line with its timings. Limits raise
``service.errors`` exceptions; ``STATUS_TABLE`` maps them to status codes.

Lifecycle: ``create`` / ``resume_from_bytes`` → ACTIVE; a stream whose client goes away leaves
the session DETACHED (its queued frames discarded) until ``resume`` by id; ``close`` ends it
(later calls: ``SessionClosedError``); a session idle longer than ``idle_timeout_s`` (nothing
queued, running or attached) is evicted by the sweeper thread or on the next access
(``SessionNotFoundError`` saying so). Closed and evicted ids are remembered for
``idle_timeout_s`` to give those answers.

Every operation takes ``owner``: a session answers only to the owner that created it; anyone
else gets the same ``SessionNotFoundError`` as for an unknown id.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import itertools
import logging
import secrets
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ride.config import usable_cpus
from ride.errors import InvalidInputError, quoted
from ride.runtime.pipeline import FrameResult, QueryFrame, Runtime, SessionState
from service.codec import DepthEncoding
from service.errors import (
    FrameDroppedError,
    MapNotFoundError,
    QueueFullError,
    SessionBusyError,
    SessionClosedError,
    SessionDetachedError,
    SessionNotFoundError,
    TooManySessionsError,
)
from service.tracing import trace_frame

log = logging.getLogger(__name__)

TOMBSTONES_PER_SESSION = 4  # closed/evicted ids remembered: at most this many per allowed session
STEP_EMA = 0.2  # weight of the newest step time in the per-session average (retry hints)


class FramePolicy(str, enum.Enum):
    PROCESS_ALL = "PROCESS_ALL"  # every frame runs; a full queue raises QueueFullError
    DROP_STALE = "DROP_STALE"  # a new frame drops every queued, not yet started frame


class SessionStatus(str, enum.Enum):
    ACTIVE = "ACTIVE"
    DETACHED = "DETACHED"  # its stream's client went away; ``resume`` by id to continue
    CLOSED = "CLOSED"


@dataclass(frozen=True, slots=True)
class SessionOptions:
    frame_policy: FramePolicy = FramePolicy.PROCESS_ALL
    depth_encoding: DepthEncoding = DepthEncoding.FLOAT32_M  # how transports send the depth


@dataclass(frozen=True, slots=True)
class SessionInfo:
    """A session as callers see it."""

    session_id: str
    map_id: str
    K: np.ndarray  # [3, 3] px
    width: int
    height: int
    options: SessionOptions
    status: SessionStatus
    frames_processed: int  # = index of the next frame
    frames_dropped: int  # total under DROP_STALE
    last_timestamp_ns: int | None
    queued_frames: int
    idle_s: float
    idle_timeout_s: float
    state_bytes: int
    distortion_model: str = ""  # the frames' lens distortion (ROS CameraInfo names); "" = none
    distortion: tuple[float, ...] = ()  # its coefficients; the results are in the rectified camera


@dataclass(frozen=True, slots=True)
class FrameOutcome:
    """One processed frame: the runtime's result, how many frames were dropped before it, how
    long it waited and how long its step took."""

    result: FrameResult
    dropped_before: int
    options: SessionOptions
    queue_ms: float = 0.0  # submit → start of its step: the session's queue and a compute slot
    compute_ms: float = 0.0  # the step itself (runtime.step, wall clock)

    @property
    def timings_ms(self) -> dict[str, float]:
        """What the transports send as ``timings_ms``: the runtime's stages plus ``queue``."""
        return {**{k: float(v) for k, v in self.result.timings_ms.items()}, "queue": float(self.queue_ms)}


@dataclass(frozen=True, slots=True)
class MapInfo:
    map_id: str
    n_gaussians: int
    bounds_min: tuple[float, float, float]  # world, m
    bounds_max: tuple[float, float, float]
    sha256: str  # of the map's Gaussians (ride.runtime.identity.map_sha256)


SIGNED_PREFIX = b"RIDE-SNAPSHOT-HMAC-SHA256\n"
TAG_BYTES = 32


def _tag(secret: bytes, owner: str | None, body: bytes) -> bytes:
    return hmac.new(secret, (owner or "").encode() + b"\n" + body, hashlib.sha256).digest()


@dataclass(frozen=True, slots=True)
class Snapshot:
    session_id: str
    frames_processed: int
    last_timestamp_ns: int | None
    state: bytes  # SessionState.to_bytes()


@dataclass(eq=False, slots=True)
class _Ticket:
    frame: QueryFrame
    submitted: float = field(default_factory=time.perf_counter)  # s, for queue_ms
    dropped: bool = False
    error: BaseException | None = None  # set when discarded (close, disconnect)


@dataclass(eq=False, slots=True)
class _Session:
    session_id: str
    owner: str | None
    options: SessionOptions
    state: SessionState
    last_used: float
    status: SessionStatus = SessionStatus.ACTIVE
    queue: deque[_Ticket] = field(default_factory=deque)
    busy: bool = False
    frames_dropped: int = 0
    dropped_pending: int = 0  # dropped since the last result
    step_s: float = 0.0  # running average of step time (retry hints)
    stream: FrameStream | None = None
    cond: threading.Condition = field(default_factory=threading.Condition)


class _ComputeSlots:
    """At most ``n`` steps at once, granted first come first served: each request takes a number,
    and the lowest waiting number gets the next free slot (so no session starves)."""

    def __init__(self, n: int):
        self.n = n
        self._cond = threading.Condition()
        self._issued = 0  # numbers handed out
        self._granted = 0  # numbers that got a slot (the next one to serve)
        self._running = 0

    def acquire(self) -> None:
        with self._cond:
            me = self._issued
            self._issued += 1
            self._cond.wait_for(lambda: self._granted == me and self._running < self.n)
            self._granted += 1
            self._running += 1
            self._cond.notify_all()  # the next number may fit a free slot too

    def release(self) -> None:
        with self._cond:
            self._running -= 1
            self._cond.notify_all()


@dataclass(frozen=True, slots=True)
class _Tombstone:
    owner: str | None
    reason: str  # "closed" | "evicted"
    at: float


class SessionManager:
    """All sessions of one replica over one runtime. Thread-safe; see the module docstring.

    Args:
        runtime: the loaded models shared by every session.
        max_sessions: live (ACTIVE or DETACHED) sessions at once; more → TooManySessionsError.
        max_queued_frames: frames of one session waiting to start (PROCESS_ALL); more → QueueFullError.
        idle_timeout_s: a session unused this long, with nothing queued or running, is evicted.
        step_workers: steps computed at once across sessions; 0 = the usable CPU cores.
        reloc_phases: created routes get relocalization phases 0, 1, 2, … so that routes started
            together relocalize on different frames; False: all on the schedule of a route run alone.
        snapshot_secret: signs the snapshots this manager hands out and checks those it resumes
            (HMAC-SHA256 over the API key's owner id and the bytes); None: unsigned bytes.
        clock: seconds, monotonic; a fake one makes eviction testable.
        sweep_interval_s: how often the sweeper thread (``start``) evicts; default idle_timeout_s / 4.
    """

    def __init__(
        self,
        runtime: Runtime,
        *,
        max_sessions: int = 16,
        max_queued_frames: int = 4,
        idle_timeout_s: float = 300.0,
        step_workers: int = 0,
        reloc_phases: bool = True,
        snapshot_secret: bytes | None = None,
        clock: Callable[[], float] = time.monotonic,
        sweep_interval_s: float | None = None,
    ):
        if max_sessions < 1 or max_queued_frames < 1 or idle_timeout_s <= 0 or step_workers < 0:
            raise ValueError(
                f"max_sessions ({max_sessions}) and max_queued_frames ({max_queued_frames}) must be "
                f">= 1, idle_timeout_s ({idle_timeout_s}) > 0 and step_workers ({step_workers}) >= 0"
            )
        self.runtime = runtime
        # successive relocalization phases per created route (Runtime.new_session's reloc_phase),
        # or phase 0 for all (the schedule of a route run alone)
        self._phases = itertools.count() if reloc_phases else itertools.repeat(0)
        self._secret = snapshot_secret or None
        # called with (session id, the state the frame ran on, its outcome) after every frame, in
        # the thread that stepped it (e.g. service.foxglove_live); a listener's error is logged,
        # never the frame's
        self.frame_listeners: list[Callable[[str, SessionState, FrameOutcome], None]] = []
        self.max_sessions = max_sessions
        self.max_queued_frames = max_queued_frames
        self.idle_timeout_s = float(idle_timeout_s)
        self.clock = clock
        self.sweep_interval_s = sweep_interval_s or self.idle_timeout_s / 4
        self.step_workers = step_workers or usable_cpus()
        self._slots = _ComputeSlots(self.step_workers)
        self._lock = threading.Lock()
        self._sessions: dict[str, _Session] = {}
        self._tombstones: OrderedDict[str, _Tombstone] = OrderedDict()
        self._stop = threading.Event()
        self._sweeper: threading.Thread | None = None

    # ---- lifecycle of the manager -------------------------------------------------------------

    def start(self) -> SessionManager:
        """Start the background sweeper thread (idempotent)."""
        if self._sweeper is None:
            self._stop.clear()
            self._sweeper = threading.Thread(target=self._sweep_loop, name="ride-session-sweeper", daemon=True)
            self._sweeper.start()
        return self

    def stop(self) -> None:
        """Stop the sweeper; sessions stay as they are."""
        self._stop.set()
        if self._sweeper is not None:
            self._sweeper.join()
            self._sweeper = None

    def __enter__(self) -> SessionManager:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _sweep_loop(self) -> None:
        while not self._stop.wait(self.sweep_interval_s):
            self.sweep()

    # ---- sessions -----------------------------------------------------------------------------

    def list_maps(self) -> list[MapInfo]:
        out = []
        for map_id, gmap in sorted(self.runtime.maps.items()):
            lo, hi = gmap.bounds()
            out.append(
                MapInfo(
                    map_id,
                    len(gmap),
                    tuple(map(float, lo)),
                    tuple(map(float, hi)),
                    self.runtime.identity.map(map_id).sha256,
                )
            )
        return out

    def create(
        self,
        map_id: str,
        K: np.ndarray,
        width: int,
        height: int,
        *,
        options: SessionOptions = SessionOptions(),
        owner: str | None = None,
        distortion_model: str = "",
        distortion: np.ndarray | None = None,
    ) -> SessionInfo:
        """A new route on ``map_id`` for width×height frames with intrinsics ``K`` [3, 3] px and,
        optionally, lens distortion (``Runtime.new_session``: frames undistorted, results in the
        rectified camera)."""
        self._check_map(map_id)
        state = self.runtime.new_session(
            map_id,
            K,
            width,
            height,
            reloc_phase=next(self._phases),
            distortion_model=distortion_model,
            distortion=distortion,
        )
        return self._add(state, options, owner)

    def resume_from_bytes(
        self, data: bytes, *, options: SessionOptions = SessionOptions(), owner: str | None = None
    ) -> SessionInfo:
        """A new session continuing the route a ``snapshot`` came from. Every check runs before the
        session exists: undecodable bytes (InvalidInputError), an unknown map (MapNotFoundError), a
        snapshot from other weights or another map (IdentityMismatchError), a bad size or K; with
        a snapshot secret, bytes it did not sign for this owner (InvalidInputError)."""
        state = SessionState.from_bytes(self._verify(data, owner))
        if state.map_id is not None:
            self._check_map(state.map_id)
        return self._add(self.runtime.check_state(state), options, owner)

    def get(self, session_id: str, *, owner: str | None = None) -> SessionInfo:
        return self._info(self._lookup(session_id, owner))

    def close(self, session_id: str, *, owner: str | None = None) -> SessionInfo:
        """End a session: queued frames are discarded (their callers get SessionClosedError)."""
        s = self._lookup(session_id, owner)
        with self._lock:
            self._sessions.pop(session_id, None)
            self._bury(session_id, s.owner, "closed")
        with s.cond:
            s.status = SessionStatus.CLOSED
            self._discard(s, list(s.queue), SessionClosedError(f"session {s.session_id} was closed"))
        log.info("session closed", extra={"session_id": session_id, "frame_index": s.state.frame_index})
        return self._info(s)

    def resume(self, session_id: str, *, owner: str | None = None) -> SessionInfo:
        """Attach a live session again after its client went away; its info says where it stands
        (``frames_processed``, ``last_timestamp_ns``) so the client knows which frame comes next."""
        s = self._lookup(session_id, owner)
        with s.cond:
            if s.stream is not None:
                raise SessionBusyError(
                    f"session {session_id} still has a stream attached; it detaches when that client's connection ends"
                )
            s.status = SessionStatus.ACTIVE
            s.last_used = self.clock()
        return self._info(s)

    def snapshot(self, session_id: str, *, owner: str | None = None) -> Snapshot:
        """The state after the session's last processed frame."""
        s = self._lookup(session_id, owner)
        with s.cond:
            state = s.state
            s.last_used = self.clock()
        return Snapshot(session_id, state.frame_index, state.last_timestamp_ns, self._sign(state.to_bytes(), owner))

    def process(self, session_id: str, frame: QueryFrame, *, owner: str | None = None) -> FrameOutcome:
        """Run one frame in the session's order. InvalidInputError leaves the session unchanged;
        FrameDroppedError when a newer frame dropped it (DROP_STALE)."""
        s = self._lookup(session_id, owner)
        return self._run(s, self._submit(s, frame))

    def open_stream(self, session_id: str, *, owner: str | None = None) -> FrameStream:
        """Attach a stream (one per session at a time): ``submit`` frames from the reading side,
        iterate outcomes in order on the answering side, ``close`` however the transport ends."""
        s = self._lookup(session_id, owner)
        with s.cond:
            self._check_open(s)
            if s.stream is not None:
                raise SessionBusyError(f"session {session_id} already has a stream attached")
            s.stream = FrameStream(self, s)
            s.last_used = self.clock()
            return s.stream

    def sweep(self) -> list[str]:
        """Evict sessions idle past ``idle_timeout_s`` now; returns their ids."""
        with self._lock:
            evicted = [sid for sid, s in list(self._sessions.items()) if self._idle_expired(s)]
            for sid in evicted:
                self._evict_locked(sid)
            self._purge_tombstones_locked()
        return evicted

    def __len__(self) -> int:
        with self._lock:
            return len(self._sessions)

    def live_by_map(self) -> dict[str, int]:
        """Live sessions per served map, 0 for a map without any (``ride_sessions_live{map}``)."""
        with self._lock:
            counts = dict.fromkeys(sorted(self.runtime.maps), 0)
            for s in self._sessions.values():
                counts[s.state.map_id] = counts.get(s.state.map_id, 0) + 1
        return counts

    # ---- internals ----------------------------------------------------------------------------

    def _sign(self, data: bytes, owner: str | None) -> bytes:
        """Snapshot bytes as handed out: with a secret, SIGNED_PREFIX + HMAC-SHA256(secret, owner,
        bytes) + bytes, so that only this service's replicas accept them, and only for the API
        key that made them; without one, the bytes as they are."""
        if self._secret is None:
            return data
        return SIGNED_PREFIX + _tag(self._secret, owner, data) + data

    def _verify(self, data: bytes, owner: str | None) -> bytes:
        """The state bytes inside a snapshot ``_sign`` made, checked before anything is decoded."""
        signed = data[: len(SIGNED_PREFIX)] == SIGNED_PREFIX
        if self._secret is None:
            if signed:
                raise InvalidInputError("the snapshot is signed, and this server has no snapshot secret to check it")
            return data
        if not signed or len(data) < len(SIGNED_PREFIX) + TAG_BYTES:
            raise InvalidInputError("the snapshot is not signed by this service (a snapshot secret is configured)")
        tag, body = data[len(SIGNED_PREFIX) : len(SIGNED_PREFIX) + TAG_BYTES], data[len(SIGNED_PREFIX) + TAG_BYTES :]
        if not hmac.compare_digest(tag, _tag(self._secret, owner, body)):
            raise InvalidInputError(
                "the snapshot's signature does not match: not made by this service for this API key"
            )
        return body

    def _check_map(self, map_id: str) -> None:
        if map_id not in self.runtime.maps:
            raise MapNotFoundError(f"unknown map {quoted(map_id)}; this server has {sorted(self.runtime.maps)}")

    def _add(self, state: SessionState, options: SessionOptions, owner: str | None) -> SessionInfo:
        with self._lock:
            for sid in [sid for sid, s in self._sessions.items() if self._idle_expired(s)]:
                self._evict_locked(sid)
            if len(self._sessions) >= self.max_sessions:
                raise TooManySessionsError(
                    f"{len(self._sessions)} sessions are live (max_sessions="
                    f"{self.max_sessions}); close one or retry later",
                    self._retry_after_session_s(),
                )
            sid = secrets.token_hex(8)
            s = _Session(sid, owner, options, state, last_used=self.clock())
            self._sessions[sid] = s
        log.info("session created", extra={"session_id": sid, "map_id": state.map_id, "frame_index": state.frame_index})
        return self._info(s)

    def _lookup(self, session_id: str, owner: str | None) -> _Session:
        with self._lock:
            s = self._sessions.get(session_id)
            if s is not None and s.owner == owner:
                if not self._idle_expired(s):
                    return s
                self._evict_locked(session_id)
            t = self._tombstones.get(session_id)
            if t is not None and t.owner == owner:
                if t.reason == "closed":
                    raise SessionClosedError(f"session {session_id} was closed")
                raise SessionNotFoundError(f"session {session_id} was evicted after {self.idle_timeout_s:g} s idle")
        raise SessionNotFoundError(f"unknown session {quoted(session_id)}")

    def _idle_expired(self, s: _Session) -> bool:
        """Idle past the timeout with nothing queued, running or attached (a connected stream's
        client is alive: keepalive ends a dead one's stream, which detaches the session)."""
        with s.cond:
            return not s.queue and not s.busy and s.stream is None and self.clock() - s.last_used > self.idle_timeout_s

    def _evict_locked(self, session_id: str) -> None:
        s = self._sessions.pop(session_id)
        self._bury(session_id, s.owner, "evicted")
        with s.cond:
            s.status = SessionStatus.CLOSED
        log.info(
            "session evicted after idle timeout", extra={"session_id": session_id, "frame_index": s.state.frame_index}
        )

    def _bury(self, session_id: str, owner: str | None, reason: str) -> None:
        self._tombstones[session_id] = _Tombstone(owner, reason, self.clock())
        self._purge_tombstones_locked()

    def _purge_tombstones_locked(self) -> None:
        now = self.clock()
        while self._tombstones:
            sid, t = next(iter(self._tombstones.items()))
            fits = len(self._tombstones) <= TOMBSTONES_PER_SESSION * self.max_sessions
            if now - t.at <= self.idle_timeout_s and fits:
                break
            del self._tombstones[sid]

    def _retry_after_session_s(self) -> float:
        """Until the first idle session would be evicted (idle_timeout_s when none is idle)."""
        now = self.clock()
        waits = [s.last_used + self.idle_timeout_s - now for s in self._sessions.values() if not s.queue and not s.busy]
        return max(min(waits, default=self.idle_timeout_s), 0.0)

    def _check_open(self, s: _Session) -> None:
        if s.status is SessionStatus.CLOSED:
            raise SessionClosedError(f"session {s.session_id} was closed")
        if s.status is SessionStatus.DETACHED:
            raise SessionDetachedError(
                f"session {s.session_id} was detached when its client went away after frame "
                f"{s.state.frame_index}; call ResumeSession with its id to continue"
            )

    def _submit(self, s: _Session, frame: QueryFrame, stream: FrameStream | None = None) -> _Ticket:
        """Queue a frame. A full queue (PROCESS_ALL) raises QueueFullError, except for the
        session's stream, which waits for room: the transport stops reading, and its flow control
        holds the client back."""
        with s.cond:
            if stream is not None:
                s.cond.wait_for(
                    lambda: (
                        len(s.queue) < self.max_queued_frames
                        or s.stream is not stream
                        or s.status is not SessionStatus.ACTIVE
                    )
                )
                if s.stream is not stream:
                    raise SessionDetachedError(f"session {s.session_id}: stream closed")
            self._check_open(s)
            if s.options.frame_policy is FramePolicy.DROP_STALE:
                for t in list(s.queue):
                    t.dropped = True
                    s.frames_dropped += 1
                    s.dropped_pending += 1
                s.queue.clear()
                s.cond.notify_all()
            elif len(s.queue) >= self.max_queued_frames:
                raise QueueFullError(
                    f"session {s.session_id} has {len(s.queue)} frames queued (max_queued_frames="
                    f"{self.max_queued_frames}); send slower or use DROP_STALE",
                    s.step_s * (len(s.queue) + 1),
                )
            t = _Ticket(frame)
            s.queue.append(t)
            s.last_used = self.clock()
            return t

    def _discard(self, s: _Session, tickets: list[_Ticket], error: BaseException) -> None:
        """Remove not yet started tickets; their waiters raise ``error``. Caller holds ``s.cond``."""
        for t in tickets:
            if t in s.queue:
                s.queue.remove(t)
            t.error = error
        s.cond.notify_all()

    def _run(self, s: _Session, t: _Ticket) -> FrameOutcome:
        """Wait for ``t`` to reach the head of its session's queue, then for a compute slot, then
        step it. A session closed meanwhile runs no step (SessionClosedError)."""
        with s.cond:
            while not (t.dropped or t.error) and not (s.queue and s.queue[0] is t and not s.busy):
                s.cond.wait()
            if t.error is not None:
                raise t.error
            if t.dropped:
                raise FrameDroppedError(
                    f"frame {t.frame.timestamp_ns} ns of session {s.session_id} was dropped: a "
                    f"newer frame arrived before it started (DROP_STALE)"
                )
            s.queue.popleft()
            s.busy = True
            s.cond.notify_all()  # room in the queue for a waiting stream
        self._slots.acquire()
        try:
            with s.cond:
                if s.status is SessionStatus.CLOSED:  # closed while it waited for a slot
                    self._release(s)
                    raise SessionClosedError(f"session {s.session_id} was closed")
                state, reported = s.state, s.dropped_pending
            t0, start_ns = time.perf_counter(), time.time_ns()
            try:
                result, new_state = self.runtime.step(t.frame, state)
            except BaseException:
                with s.cond:  # a rejected frame (InvalidInputError) leaves the state as it was
                    self._release(s)
                raise
            t1 = time.perf_counter()
        finally:
            self._slots.release()
        with s.cond:  # the new state is in place before the next ticket may start
            dt = t1 - t0
            s.step_s = (1 - STEP_EMA) * s.step_s + STEP_EMA * dt if s.step_s else dt
            if s.status is not SessionStatus.CLOSED:
                s.state = new_state
                s.dropped_pending -= reported
            self._release(s)
        outcome = FrameOutcome(result, reported, s.options, queue_ms=(t0 - t.submitted) * 1e3, compute_ms=dt * 1e3)
        trace_frame(outcome, session_id=s.session_id, map_id=state.map_id, start_ns=start_ns)
        for listener in self.frame_listeners:
            try:
                listener(s.session_id, state, outcome)
            except Exception:  # noqa: BLE001 - an observer must not fail the frame it observes
                log.exception("frame listener %r failed", listener, extra={"session_id": s.session_id})
        if log.isEnabledFor(logging.DEBUG):
            log.debug(
                "frame",
                extra={
                    "session_id": s.session_id,
                    "frame_index": result.index,
                    "status": result.status.value,
                    "pose_source": result.pose_source,
                    "timings_ms": {k: round(v, 2) for k, v in outcome.timings_ms.items()},
                },
            )
        return outcome

    def _release(self, s: _Session) -> None:
        """End a step: the next ticket may start. Caller holds ``s.cond``."""
        s.busy = False
        s.last_used = self.clock()
        s.cond.notify_all()

    def _info(self, s: _Session) -> SessionInfo:
        with s.cond:
            st = s.state
            return SessionInfo(
                s.session_id,
                st.map_id,
                st.K,
                st.width,
                st.height,
                s.options,
                s.status,
                st.frame_index,
                s.frames_dropped,
                st.last_timestamp_ns,
                len(s.queue),
                max(self.clock() - s.last_used, 0.0),
                self.idle_timeout_s,
                st.nbytes,
                st.distortion_model,
                () if st.distortion is None else tuple(map(float, st.distortion)),
            )


class FrameStream:
    """One stream attached to a session (``SessionManager.open_stream``).

    The reading side calls ``submit`` per frame (or ``fail`` with a decoding error) and ``end``
    when the client half-closes; the answering side iterates ``FrameOutcome``s in order — an
    error is raised at its place in the order. ``close`` releases the stream however it ended.
    """

    def __init__(self, manager: SessionManager, session: _Session):
        self._manager = manager
        self._session = session
        self._cond = threading.Condition()
        self._pending: deque[_Ticket | BaseException] = deque()
        self._ended = False
        self._closed = False

    @property
    def session_id(self) -> str:
        return self._session.session_id

    def submit(self, frame: QueryFrame) -> bool:
        """Queue a frame, waiting while the session's queue is full. A closed session becomes an
        error at this place in the stream's order; returns False then (the reading side should
        stop) or when the stream is closed."""
        try:
            item: _Ticket | BaseException = self._manager._submit(self._session, frame, self)
        except (SessionClosedError, SessionDetachedError) as e:
            item = e
        with self._cond:
            if self._closed:
                if isinstance(item, _Ticket):
                    with self._session.cond:
                        self._manager._discard(self._session, [item], SessionDetachedError("stream closed"))
                return False
            self._pending.append(item)
            self._cond.notify_all()
        return isinstance(item, _Ticket)

    def fail(self, error: BaseException) -> None:
        """An error for the frame after those already submitted (e.g. undecodable bytes)."""
        with self._cond:
            self._pending.append(error)
            self._cond.notify_all()

    def end(self) -> None:
        """No more frames: iteration stops after the submitted ones."""
        with self._cond:
            self._ended = True
            self._cond.notify_all()

    def __iter__(self) -> FrameStream:
        return self

    def __next__(self) -> FrameOutcome:
        while True:
            with self._cond:
                while not self._pending and not self._ended and not self._closed:
                    self._cond.wait()
                if self._closed or not self._pending:
                    raise StopIteration
                item = self._pending.popleft()
            if isinstance(item, BaseException):
                raise item
            try:
                return self._manager._run(self._session, item)
            except FrameDroppedError:
                continue  # reported as the next result's dropped_before

    def close(self, *, detach: bool) -> int:
        """Release the stream: its unstarted frames are discarded and, with ``detach`` (the client
        went away before its frames were answered), the session becomes DETACHED. Returns the
        number of frames discarded."""
        s = self._session
        with self._cond:
            if self._closed:
                return 0
            self._closed = True
            tickets = [t for t in self._pending if isinstance(t, _Ticket)]
            self._pending.clear()
            self._cond.notify_all()
        with s.cond:
            self._manager._discard(s, tickets, SessionDetachedError(f"session {s.session_id}: stream closed"))
            if s.stream is self:
                s.stream = None
            if detach and s.status is SessionStatus.ACTIVE:
                s.status = SessionStatus.DETACHED
            s.last_used = self._manager.clock()
        if detach:
            log.info(
                "stream client gone: session detached",
                extra={"session_id": s.session_id, "frame_index": s.state.frame_index, "discarded": len(tickets)},
            )
        return len(tickets)
