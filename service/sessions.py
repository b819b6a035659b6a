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

The state store (``service.store``): every session is also in the manager's store, under a lease
the manager holds while it steps the session. With the ``memory`` store (one replica) the store is
this process's memory and costs nothing. With a shared store (Redis) any replica serves any
session: a call for a session this replica does not have loads it from the store once its lease
is free (``SessionElsewhereError`` with the lease's time left until then), a detached session's
lease is released at once, and every new state is written by a writer thread off the response
path (``durable_frames`` in each outcome: what the store holds). The last ``KEEP_STATES`` states
are kept, here and in the store: a frame re-sent after a failover (same session, a timestamp
already processed) is stepped again from the state before it and answered with the same result
(``replayed``), the session's state unchanged. ``drain`` hands every session over before the
replica stops.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import itertools
import logging
import os
import secrets
import socket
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
    DrainingError,
    FrameDroppedError,
    MapNotFoundError,
    QueueFullError,
    SessionBusyError,
    SessionClosedError,
    SessionDetachedError,
    SessionElsewhereError,
    SessionNotFoundError,
    StoreUnavailableError,
    TooManySessionsError,
)
from service.store import Lease, MemoryStore, StateStore, StoredSession
from service.store_writer import StoreWriter
from service.tracing import trace_frame

log = logging.getLogger(__name__)

TOMBSTONES_PER_SESSION = 4  # closed/evicted ids remembered: at most this many per allowed session
STEP_EMA = 0.2  # weight of the newest step time in the per-session average (retry hints)
KEEP_STATES = 8  # states kept per session (here and in the store): re-sent frames answered again
DRAIN_RETRY_S = 0.2  # the retry hint of a draining replica: the session moves at once


def frame_digest(frame: QueryFrame) -> str:
    """What identifies a re-sent frame: every 4th row of its pixels, its size, coarse pose and
    timestamp (sha1, ~0.2 ms at 640x480; telling a re-send from another frame at the same
    timestamp needs no more, and a crafted collision could only confuse its own session)."""
    h = hashlib.sha1(np.ascontiguousarray(frame.image[::4]).data, usedforsecurity=False)
    h.update(np.asarray(frame.image.shape, np.int64).tobytes())
    h.update(np.ascontiguousarray(frame.T_cw_coarse, np.float64).data)
    h.update(int(frame.timestamp_ns).to_bytes(8, "little", signed=True))
    return h.hexdigest()


def default_replica_id() -> str:
    """HOSTNAME-PID: unique per process on a host (Kubernetes: set server.replica_id to the pod name)."""
    return f"{socket.gethostname()}-{os.getpid()}"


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
    replica: str = ""  # the replica serving the session (it takes the lease whenever it steps it)
    durable_frames: int = 0  # frames folded into the state the store holds


@dataclass(frozen=True, slots=True)
class FrameOutcome:
    """One processed frame: the runtime's result, how many frames were dropped before it, how
    long it waited and how long its step took."""

    result: FrameResult
    dropped_before: int
    options: SessionOptions
    queue_ms: float = 0.0  # submit → start of its step: the session's queue and a compute slot
    compute_ms: float = 0.0  # the step itself (runtime.step, wall clock)
    durable_frames: int = 0  # frames of the session folded into the state the store holds
    replayed: bool = False  # a re-sent frame answered again from the kept state before it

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
    lease: Lease | None = None  # held while this replica steps the session; None once released
    kept: deque[SessionState] = field(default_factory=lambda: deque(maxlen=KEEP_STATES))  # last is ``state``
    digests: dict[int, str] = field(default_factory=dict)  # frames processed → digest of the frame that got there
    durable: int = 0  # frames folded into the state the store holds
    lost: BaseException | None = None  # another replica took the session: every call raises this
    lease_until: float = 0.0  # clock time the lease lasts until, as last renewed

    @property
    def options_dict(self) -> dict[str, str]:
        return {"frame_policy": self.options.frame_policy.value, "depth_encoding": self.options.depth_encoding.value}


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
        store: where sessions live beyond this replica (``service.store``); default a MemoryStore
            of this manager alone.
        replica_id: this replica's name in the store; default HOSTNAME-PID.
        lease_ttl_s: a lease on a session lasts this long unless renewed (every third of it).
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
        store: StateStore | None = None,
        replica_id: str = "",
        lease_ttl_s: float = 3.0,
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
        self.store = store if store is not None else MemoryStore(clock=clock)
        self.replica_id = replica_id or default_replica_id()
        self.lease_ttl_s = float(lease_ttl_s)
        self.draining = False
        # frame summaries and depth previews in the store, for the dashboard's Fleet view: on
        # with a shared store, and once an HTTP app serves this manager (service.http_app)
        self.record_frames = self.store.shared
        self._adopting = threading.Lock()  # one load from the store at a time
        self._writer = StoreWriter(self)
        self._renewer: threading.Thread | None = None

    # ---- lifecycle of the manager -------------------------------------------------------------

    def start(self) -> SessionManager:
        """Start the background sweeper thread (idempotent)."""
        if self._sweeper is None:
            self._stop.clear()
            self._sweeper = threading.Thread(target=self._sweep_loop, name="ride-session-sweeper", daemon=True)
            self._sweeper.start()
            self._renewer = threading.Thread(target=self._renew_loop, name="ride-lease-renewer", daemon=True)
            self._renewer.start()
        self._writer.start()
        return self

    def stop(self) -> None:
        """Stop the sweeper, the lease renewer and the store writer (after writing what is
        pending); sessions stay as they are."""
        self._stop.set()
        for th in (self._sweeper, self._renewer):
            if th is not None:
                th.join()
        self._sweeper = self._renewer = None
        self._writer.stop()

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
        self._check_accepting()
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
        self._check_accepting()
        state = SessionState.from_bytes(self._verify(data, owner))
        if state.map_id is not None:
            self._check_map(state.map_id)
        return self._add(self.runtime.check_state(state), options, owner)

    def get(self, session_id: str, *, owner: str | None = None) -> SessionInfo:
        return self._info(self._lookup(session_id, owner))

    def close(self, session_id: str, *, owner: str | None = None) -> SessionInfo:
        """End a session: queued frames are discarded (their callers get SessionClosedError)."""
        s = self._lookup(session_id, owner, lease=True)
        with self._lock:
            self._sessions.pop(session_id, None)
            self._bury(session_id, s.owner, "closed")
        with s.cond:
            s.status = SessionStatus.CLOSED
            self._discard(s, list(s.queue), SessionClosedError(f"session {s.session_id} was closed"))
        self._forget(s, "closed")
        log.info("session closed", extra={"session_id": session_id, "frame_index": s.state.frame_index})
        return self._info(s)

    def resume(self, session_id: str, *, owner: str | None = None) -> SessionInfo:
        """Attach a live session again after its client went away; its info says where it stands
        (``frames_processed``, ``last_timestamp_ns``) so the client knows which frame comes next.
        With a shared store this also takes over a session another replica held (its lease free)."""
        self._check_accepting()
        s = self._lookup(session_id, owner, lease=True)
        with s.cond:
            if s.stream is not None:
                raise SessionBusyError(
                    f"session {session_id} still has a stream attached; it detaches when that client's connection ends"
                )
            s.status = SessionStatus.ACTIVE
            s.last_used = self.clock()
        info = self._info(s)
        self._release_soon(s)
        return info

    def snapshot(self, session_id: str, *, owner: str | None = None) -> Snapshot:
        """The state after the session's last processed frame."""
        s = self._lookup(session_id, owner, lease=True)
        with s.cond:
            state = s.state
            s.last_used = self.clock()
        return Snapshot(session_id, state.frame_index, state.last_timestamp_ns, self._sign(state.to_bytes(), owner))

    def process(self, session_id: str, frame: QueryFrame, *, owner: str | None = None) -> FrameOutcome:
        """Run one frame in the session's order. InvalidInputError leaves the session unchanged;
        FrameDroppedError when a newer frame dropped it (DROP_STALE)."""
        s = self._lookup(session_id, owner, lease=True)
        return self._run(s, self._submit(s, frame))

    def open_stream(self, session_id: str, *, owner: str | None = None) -> FrameStream:
        """Attach a stream (one per session at a time): ``submit`` frames from the reading side,
        iterate outcomes in order on the answering side, ``close`` however the transport ends."""
        s = self._lookup(session_id, owner, lease=True)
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
            s.kept.append(state)
            self._sessions[sid] = s
        try:  # in the store before its id is handed out: every replica can find it from then on
            s.lease = self.store.acquire(sid, self.replica_id, self.lease_ttl_s)
            s.lease_until = self.clock() + self.lease_ttl_s
            with s.cond:
                self._writer.put(s, state)
            if self.store.shared and not self._writer.flush(sid, timeout_s=self.lease_ttl_s):
                raise StoreUnavailableError("the state store did not take the new session in time", 1.0)
        except BaseException as e:
            with self._lock:
                self._sessions.pop(sid, None)
            if isinstance(e, self.store_errors):
                raise StoreUnavailableError(f"the state store is unreachable ({e}); retry shortly", 1.0) from None
            raise
        log.info("session created", extra={"session_id": sid, "map_id": state.map_id, "frame_index": state.frame_index})
        info = self._info(s)
        self._release_soon(s)
        return info

    def _release_soon(self, s: _Session) -> None:
        """With a shared store, let the lease go once nothing streams or runs: a balancer may
        send the session's next call to another replica."""
        if self.store.shared:
            self._writer.release(s)

    def _lookup(self, session_id: str, owner: str | None, *, lease: bool = False) -> _Session:
        """The session, from this replica or else the store; ``lease``: make sure this replica
        holds its lease (the calls that step it or hand out its state)."""
        found = None
        with self._lock:
            s = self._sessions.get(session_id)
            if s is not None and s.owner == owner:
                if not self._idle_expired(s):
                    found = s
                else:
                    self._evict_locked(session_id)
            if found is None:
                t = self._tombstones.get(session_id)
                if t is not None and t.owner == owner:
                    if t.reason == "closed":
                        raise SessionClosedError(f"session {session_id} was closed")
                    raise SessionNotFoundError(f"session {session_id} was evicted after {self.idle_timeout_s:g} s idle")
        if found is None:
            found = self._adopt(session_id, owner)
        if found.lost is not None:
            raise found.lost
        if lease:
            self._ensure_lease(found)
        return found

    # ---- the store: taking sessions over, leases, hand-over -----------------------------------

    @property
    def store_errors(self) -> tuple[type[BaseException], ...]:
        """The exceptions of an unreachable store (none for the memory store)."""
        return getattr(self.store, "errors", ())

    keep_states = KEEP_STATES

    def _check_accepting(self) -> None:
        if self.draining:
            raise DrainingError(
                "this replica is stopping: it takes no session; resume on another replica", DRAIN_RETRY_S
            )

    def _elsewhere(self, session_id: str) -> SessionElsewhereError:
        try:
            held = self.store.holder(session_id)
        except self.store_errors:
            held = None
        if held is None:
            return SessionElsewhereError(f"session {session_id} is changing replicas; retry", 0.05)
        replica, left = held
        return SessionElsewhereError(
            f"session {session_id} is held by replica {quoted(replica)}; its lease ends within {left:.1f} s "
            "unless that replica renews it (it does while it lives and streams the session)",
            # a live holder lets an idle session go within a third of the lease (renew_leases)
            min(left, self.lease_ttl_s / 3) + 0.05,
        )

    def _adopt(self, session_id: str, owner: str | None) -> _Session:
        """Take a session over from the store: its lease once free, its kept states checked
        against this runtime, then registered here. NOT_FOUND for an unknown id or another owner."""
        with self._adopting:
            with self._lock:
                s = self._sessions.get(session_id)
                if s is not None and s.owner == owner:
                    return s
            try:
                stored = self.store.load(session_id)
                if stored is None or stored.meta.owner != owner:
                    tomb = self.store.tombstone(session_id)
                    if tomb is not None and tomb.owner == owner and tomb.reason == "closed":
                        raise SessionClosedError(f"session {session_id} was closed")
                    raise SessionNotFoundError(f"unknown session {quoted(session_id)}")
                self._check_accepting()
                lease = self.store.acquire(session_id, self.replica_id, self.lease_ttl_s)
                if lease is None:
                    raise self._elsewhere(session_id)
                stored = self.store.load(session_id) or stored  # what the last holder wrote before it let go
            except self.store_errors as e:
                raise StoreUnavailableError(f"the state store is unreachable ({e}); retry shortly", 1.0) from None
            try:
                s = self._session_from(stored, owner, lease)
                with self._lock:
                    if len(self._sessions) >= self.max_sessions:
                        raise TooManySessionsError(
                            f"{len(self._sessions)} sessions are live (max_sessions={self.max_sessions}); "
                            "retry later or elsewhere",
                            self._retry_after_session_s(),
                        )
                    self._sessions[session_id] = s
            except BaseException:
                self.store.release(session_id, lease)
                raise
        log.info(
            "session taken over from the store",
            extra={"session_id": session_id, "frame_index": s.state.frame_index, "from_replica": stored.meta.replica},
        )
        return s

    def _session_from(self, stored: StoredSession, owner: str | None, lease: Lease) -> _Session:
        states = [self.runtime.check_state(st) for st in stored.states]  # other weights: FAILED_PRECONDITION
        o = stored.meta.options
        options = SessionOptions(
            FramePolicy(o.get("frame_policy", FramePolicy.PROCESS_ALL.value)),
            DepthEncoding(o.get("depth_encoding", DepthEncoding.FLOAT32_M.value)),
        )
        s = _Session(stored.meta.session_id, owner, options, states[-1], last_used=self.clock())
        s.kept.extend(states)
        s.digests = {int(k): v for k, v in stored.meta.frame_digests.items()}
        s.lease, s.lease_until, s.durable = lease, self.clock() + self.lease_ttl_s, states[-1].frame_index
        return s

    def _ensure_lease(self, s: _Session) -> None:
        """Hold the session's lease before stepping it: renewed when it runs short, taken again
        (and the state reloaded if another replica stepped it meanwhile) after a release."""
        with s.cond:
            held, prev = s.lease is not None and self.clock() < s.lease_until - self.lease_ttl_s / 3, s.lease
        if held:
            return
        try:
            lease = self.store.acquire(s.session_id, self.replica_id, self.lease_ttl_s)
            if lease is None:
                self._lose(s, self._elsewhere(s.session_id))
                raise s.lost
            stored = None
            if prev is None or lease.token != prev.token:  # a gap: did another replica step it meanwhile?
                meta = self.store.meta(s.session_id)
                # (this replica's own writes may lag behind its memory; another's cannot be in it)
                moved = meta is None or meta.replica != self.replica_id or meta.frames_processed > s.state.frame_index
                stored = self.store.load(s.session_id) if moved else None
                if meta is not None and not moved:
                    prev = lease  # nothing changed: keep going from memory
        except self.store_errors as e:
            if prev is not None:
                return  # keep serving from memory; the fenced writes catch a lease taken meanwhile
            raise StoreUnavailableError(f"the state store is unreachable ({e}); retry shortly", 1.0) from None
        self._take(s, lease, stored, renewed=prev is not None and lease.token == prev.token)

    def _take(self, s: _Session, lease: Lease, stored: StoredSession | None, *, renewed: bool) -> None:
        """Hold ``lease`` from now on. After a gap in holding it (``renewed`` False): continue
        from the store's state when another replica stepped the session meanwhile, or write this
        replica's state again when the store lost the session (it restarted empty)."""
        with s.cond:
            if stored is not None and stored.states:
                newest = stored.states[-1]
                if stored.meta.replica != self.replica_id or newest.frame_index > s.state.frame_index:
                    fresh = self._session_from(stored, s.owner, lease)
                    s.state, s.kept, s.durable, s.digests = fresh.state, fresh.kept, fresh.durable, fresh.digests
            s.lease, s.lease_until = lease, self.clock() + self.lease_ttl_s
            if stored is None and not renewed:
                self._writer.put(s, s.state)

    def _retake_lease(self, s: _Session, refused: Lease | None) -> bool:
        """A write under ``refused`` was refused. Nobody holds the lease (it expired, or the store
        restarted empty): take it again, True. Another replica holds it: the session is lost here."""
        lease = self.store.acquire(s.session_id, self.replica_id, self.lease_ttl_s)
        if lease is None:
            self._lose(s, self._elsewhere(s.session_id))
            return False
        if s.lease != refused:
            return True  # another thread took it again meanwhile
        meta = self.store.meta(s.session_id)
        if meta is not None and meta.replica != self.replica_id:
            # another replica stepped the session while this one did not hold it: the work
            # stepped here since is not the route's; hand the session over
            self.store.release(s.session_id, lease)
            self._lose(s, self._elsewhere(s.session_id))
            return False
        with s.cond:
            s.lease, s.lease_until = lease, self.clock() + self.lease_ttl_s
        log.info("lease taken again after a refused write", extra={"session_id": s.session_id})
        return True

    def _lose(self, s: _Session, error: BaseException) -> None:
        """Another replica holds the session now: drop it here; its waiting calls and its stream get ``error``."""
        with self._lock:
            if self._sessions.get(s.session_id) is s:
                del self._sessions[s.session_id]
        with s.cond:
            if s.lost is not None:
                return
            s.lost, s.lease = error, None
            self._discard(s, list(s.queue), error)
            stream = s.stream
        if stream is not None:
            stream.fail(error)
        log.warning("session lost to another replica", extra={"session_id": s.session_id})

    def _renew_loop(self) -> None:
        while not self._stop.wait(self.lease_ttl_s / 3):
            self.renew_leases()

    def renew_leases(self) -> None:
        """Renew the leases of sessions in use; let idle ones go (after their writes)."""
        with self._lock:
            sessions = list(self._sessions.values())
        for s in sessions:
            with s.cond:
                lease = s.lease
                active = s.stream is not None or s.busy or bool(s.queue)
            if lease is None or s.lost is not None:
                continue
            if not active:  # free for whichever replica the session's next call reaches
                self._writer.release(s)
                continue
            try:
                if self.store.renew(s.session_id, lease, self.lease_ttl_s):
                    with s.cond:
                        s.lease_until = self.clock() + self.lease_ttl_s
                else:
                    self._retake_lease(s, lease)
            except self.store_errors as e:
                log.warning("cannot renew a lease: state store unreachable (%s)", e, extra={"session_id": s.session_id})

    def _release_if_idle(self, s: _Session) -> None:
        """Give the lease up (the writer calls this after the session's pending writes)."""
        with s.cond:
            if s.lease is None or s.stream is not None or s.busy or s.queue:
                return
            lease, s.lease = s.lease, None
        self.store.release(s.session_id, lease)

    def _forget(self, s: _Session, reason: str) -> None:
        """Remove a closed session from the store."""
        self._writer.flush(s.session_id, timeout_s=1.0)
        self._writer._previewed.pop(s.session_id, None)
        try:
            self.store.delete(s.session_id, s.lease, reason=reason, owner=s.owner, ttl_s=self.idle_timeout_s)
        except self.store_errors as e:
            log.warning("closed session left in the store until it expires (%s)", e, extra={"session_id": s.session_id})
        s.lease = None

    def _delete_from_store(self, s: _Session, reason: str) -> None:
        """Remove an evicted session from the store when this replica wrote its newest state."""
        lease = s.lease or self.store.acquire(s.session_id, self.replica_id, self.lease_ttl_s)
        if lease is None:
            return  # another replica serves it now
        stored = self.store.load(s.session_id)
        if stored is None or (
            stored.meta.replica == self.replica_id and stored.meta.frames_processed == s.state.frame_index
        ):
            self.store.delete(s.session_id, lease, reason=reason, owner=s.owner, ttl_s=self.idle_timeout_s)
        else:
            self.store.release(s.session_id, lease)
        s.lease = None

    def drain(self, timeout_s: float = 10.0) -> int:
        """Hand every session over before this replica stops: take no new session, end every
        stream after the frames it has already sent are answered (UNAVAILABLE: its client moves to
        another replica), write every pending state, release every lease. Returns the sessions
        handed over."""
        self.draining = True
        err = DrainingError("this replica is stopping; resume the session on another replica", DRAIN_RETRY_S)
        with self._lock:
            sessions = list(self._sessions.values())
        for s in sessions:
            with s.cond:
                stream = s.stream
            if stream is not None:
                stream.fail(err)
        deadline = time.monotonic() + timeout_s
        for s in sessions:
            with s.cond:
                s.cond.wait_for(lambda s=s: not s.queue and not s.busy, timeout=max(deadline - time.monotonic(), 0.0))
        self._writer.flush(timeout_s=max(deadline - time.monotonic(), 1.0))
        for s in sessions:
            with s.cond:
                lease, s.lease = s.lease, None
                if s.lost is None:
                    s.lost = err
            if lease is not None:
                try:
                    self.store.release(s.session_id, lease)
                except self.store_errors as e:
                    log.warning("lease left to expire: state store unreachable (%s)", e)
        log.info("drained: %d sessions handed over", len(sessions))
        return len(sessions)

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
        self._writer.forget(s, "evicted")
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
            if self.draining:
                raise DrainingError("this replica is stopping; resume the session on another replica", DRAIN_RETRY_S)
            if s.lost is not None:
                raise s.lost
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
        digest = frame_digest(t.frame)
        self._slots.acquire()
        try:
            with s.cond:
                if s.status is SessionStatus.CLOSED:  # closed while it waited for a slot
                    self._release(s)
                    raise SessionClosedError(f"session {s.session_id} was closed")
                if s.lost is not None:  # taken over by another replica while it waited
                    self._release(s)
                    raise s.lost
                try:
                    base = self._kept_base(s, t.frame.timestamp_ns, digest)
                except InvalidInputError:
                    self._release(s)
                    raise
                replayed = base is not None
                state, reported = (base, 0) if replayed else (s.state, s.dropped_pending)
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
            if s.status is not SessionStatus.CLOSED and not replayed:
                s.state = new_state
                s.kept.append(new_state)
                s.digests[new_state.frame_index] = digest
                for k in [k for k in s.digests if k <= new_state.frame_index - KEEP_STATES]:
                    del s.digests[k]
                s.dropped_pending -= reported
                self._writer.put(s, new_state)
            durable = s.durable
            self._release(s)
        outcome = FrameOutcome(
            result,
            reported,
            s.options,
            queue_ms=(t0 - t.submitted) * 1e3,
            compute_ms=dt * 1e3,
            durable_frames=durable,
            replayed=replayed,
        )
        trace_frame(outcome, session_id=s.session_id, map_id=state.map_id, start_ns=start_ns)
        if replayed:
            log.info("re-sent frame answered again", extra={"session_id": s.session_id, "frame_index": result.index})
            return outcome
        if self.record_frames:
            self._writer.summary(s, outcome)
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

    @staticmethod
    def _kept_base(s: _Session, timestamp_ns: int, digest: str) -> SessionState | None:
        """For a re-sent frame (a timestamp the session has processed, the same frame): the kept
        state it was stepped from; None when it is not re-sent or no longer kept. Another frame at
        a processed timestamp is refused. Caller holds ``s.cond``."""
        last = s.state.last_timestamp_ns
        if last is None or timestamp_ns > last:
            return None
        kept = list(s.kept)
        for before, after in zip(kept, kept[1:]):
            if after.last_timestamp_ns == timestamp_ns and (
                before.last_timestamp_ns is None or before.last_timestamp_ns < timestamp_ns
            ):
                if s.digests.get(after.frame_index) != digest:
                    raise InvalidInputError(
                        f"timestamp_ns {timestamp_ns} does not increase (the session is at {last}), and the "
                        f"frame is not the one processed at that time: only the very same frame is answered again"
                    )
                return before
        return None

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
                self.replica_id,
                s.durable,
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
        except (SessionClosedError, SessionDetachedError, DrainingError, SessionElsewhereError) as e:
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
            if self._manager.store.shared:
                self._manager._writer.release(s)  # its client may come back through another replica
        return len(tickets)
