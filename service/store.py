"""Where sessions live beyond one replica's memory: the state store.

Two stores, one interface (``StateStore``):

- ``MemoryStore`` (``server.state_store = "memory"``, the default): this process's memory. It holds
  ``SessionState`` objects as they are (nothing is serialised), so a single replica pays nothing
  for it; several ``SessionManager``s in one process can share one (tests of the failover logic).
- ``RedisStore`` (``"redis://HOST:PORT/DB"``): every replica of a fleet sees every session. States
  travel as ``SessionState.to_bytes()``; every write is fenced by the writer's lease.

Per session the store keeps its metadata (owner id, map, options, frames processed, last
timestamp, the replica that wrote last), the last ``keep`` states (so that a frame re-sent after a
failover can be answered again from the state before it), a short series of frame summaries and
the latest depth preview for the dashboard, and a lease.

Leases: one replica steps a session at a time. ``acquire`` takes a free or expired lease and
hands out a fencing token that grows with every acquisition of that session's lease; ``renew``
extends it while the session streams; every ``put`` names its lease and is refused (False) once
another replica holds the session, so a stalled replica that wakes up writes nothing. Everything
expires ``ttl_s`` (the idle timeout) after the session's last write.
"""

from __future__ import annotations

import json
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit, urlunsplit

from ride.errors import ConfigError
from ride.runtime.state import SessionState

FRAME_SERIES = 300  # frame summaries kept per session for the dashboard's plots


@dataclass(frozen=True, slots=True)
class Lease:
    """The right to step one session: held by ``replica`` until it expires or is released."""

    replica: str
    token: int  # fencing token: grows with every acquisition of this session's lease

    @property
    def value(self) -> str:
        return f"{self.replica} {self.token}"


@dataclass(frozen=True, slots=True)
class SessionMeta:
    """What the store says about a session besides its states."""

    session_id: str
    owner: str | None
    map_id: str | None
    options: dict[str, str]  # SessionOptions by field name (frame_policy, depth_encoding)
    frames_processed: int
    last_timestamp_ns: int | None
    replica: str  # the replica that wrote last
    updated_at: float  # unix time of the last write, s
    width: int = 0
    height: int = 0
    frame_digests: dict[str, str] = field(default_factory=dict)  # kept state's frames processed → its frame's digest


@dataclass(frozen=True, slots=True)
class StoredSession:
    meta: SessionMeta
    states: list[SessionState]  # the kept states, oldest first; the last one is the session's now


@dataclass(frozen=True, slots=True)
class Tombstone:
    owner: str | None
    reason: str  # "closed" | "evicted"


class StateStore(ABC):
    """Sessions, their kept states and their leases (module docstring)."""

    kind: str  # "memory" | "redis"
    shared: bool  # whether other processes see what this store holds

    @property
    def description(self) -> str:
        return self.kind

    # leases
    @abstractmethod
    def acquire(self, session_id: str, replica: str, ttl_s: float) -> Lease | None:
        """The session's lease for ``replica``: its current one if ``replica`` holds it already,
        a new one (a larger token) if it is free or expired, None while another replica holds it."""

    @abstractmethod
    def holder(self, session_id: str) -> tuple[str, float] | None:
        """(replica, seconds until its lease expires) of the session's lease, None when free."""

    @abstractmethod
    def renew(self, session_id: str, lease: Lease, ttl_s: float) -> bool:
        """Extend ``lease`` by ``ttl_s``; False when it is no longer held (expired, taken)."""

    @abstractmethod
    def release(self, session_id: str, lease: Lease) -> None:
        """Give the lease up (nothing happens when ``lease`` is no longer the session's)."""

    # states
    @abstractmethod
    def put(self, lease: Lease, meta: SessionMeta, state: SessionState, *, keep: int, ttl_s: float) -> bool:
        """Write the session's new state (and metadata) under ``lease``, keeping the last ``keep``
        states; False, and nothing written, when ``lease`` is no longer the session's."""

    @abstractmethod
    def load(self, session_id: str) -> StoredSession | None:
        """The session's metadata and kept states, None when the store has no such session."""

    @abstractmethod
    def meta(self, session_id: str) -> SessionMeta | None:
        """The session's metadata alone (cheap: no state travels)."""

    @abstractmethod
    def delete(self, session_id: str, lease: Lease | None, *, reason: str, owner: str | None, ttl_s: float) -> bool:
        """Remove the session (under ``lease``, or when nobody holds it for ``lease=None``),
        leaving a tombstone with ``reason`` for ``ttl_s``; False when another replica holds it."""

    @abstractmethod
    def tombstone(self, session_id: str) -> Tombstone | None:
        """Why the session is gone, while its tombstone lasts."""

    # the fleet's view (dashboard)
    @abstractmethod
    def sessions(self) -> list[SessionMeta]:
        """Every live session of the fleet, most recently updated first."""

    @abstractmethod
    def record_frame(
        self, session_id: str, summary: dict[str, Any], preview_png: bytes | None, *, ttl_s: float
    ) -> None:
        """Append a frame summary (the last FRAME_SERIES are kept) and set the latest preview."""

    @abstractmethod
    def frames(self, session_id: str, limit: int = FRAME_SERIES) -> list[dict[str, Any]]:
        """The session's last ``limit`` frame summaries, oldest first."""

    @abstractmethod
    def preview(self, session_id: str) -> bytes | None:
        """The latest depth preview (PNG) of the session, if any."""

    def ping(self) -> bool:
        return True

    def close(self) -> None:  # noqa: B027 - the memory store holds no connection
        """Release connections."""


def open_store(url: str) -> StateStore:
    """``"memory"`` or ``"redis://[:PASSWORD@]HOST:PORT/DB"`` (``rediss://`` for TLS)."""
    if url == "memory":
        return MemoryStore()
    scheme = urlsplit(url).scheme
    if scheme in ("redis", "rediss", "unix"):
        return RedisStore(url)
    raise ConfigError(f"state_store must be 'memory' or redis://HOST:PORT/DB, got {url!r}")


# ---- memory ------------------------------------------------------------------------------------


@dataclass(slots=True)
class _Entry:
    meta: SessionMeta
    states: deque[SessionState]
    expires: float
    frames: deque[dict[str, Any]] = field(default_factory=lambda: deque(maxlen=FRAME_SERIES))
    preview: bytes | None = None


class MemoryStore(StateStore):
    """The state store of one process (module docstring). ``clock``: seconds, monotonic."""

    kind = "memory"
    shared = False

    def __init__(self, clock=time.monotonic):
        self.clock = clock
        self._lock = threading.Lock()
        self._entries: dict[str, _Entry] = {}
        self._leases: dict[str, tuple[Lease, float]] = {}  # session → (lease, expires)
        self._fences: dict[str, int] = {}
        self._tombstones: dict[str, tuple[Tombstone, float]] = {}

    def _live_lease(self, sid: str) -> Lease | None:
        held = self._leases.get(sid)
        if held is None or held[1] <= self.clock():
            return None
        return held[0]

    def _entry(self, sid: str) -> _Entry | None:
        e = self._entries.get(sid)
        if e is not None and e.expires <= self.clock():
            del self._entries[sid]
            return None
        return e

    def acquire(self, session_id: str, replica: str, ttl_s: float) -> Lease | None:
        with self._lock:
            held = self._live_lease(session_id)
            if held is not None and held.replica != replica:
                return None
            lease = held or Lease(replica, self._fences.get(session_id, 0) + 1)
            self._fences[session_id] = lease.token
            self._leases[session_id] = (lease, self.clock() + ttl_s)
            return lease

    def holder(self, session_id: str) -> tuple[str, float] | None:
        with self._lock:
            held = self._leases.get(session_id)
            if held is None or held[1] <= self.clock():
                return None
            return held[0].replica, held[1] - self.clock()

    def renew(self, session_id: str, lease: Lease, ttl_s: float) -> bool:
        with self._lock:
            if self._live_lease(session_id) != lease:
                return False
            self._leases[session_id] = (lease, self.clock() + ttl_s)
            return True

    def release(self, session_id: str, lease: Lease) -> None:
        with self._lock:
            if self._live_lease(session_id) == lease:
                del self._leases[session_id]

    def put(self, lease: Lease, meta: SessionMeta, state: SessionState, *, keep: int, ttl_s: float) -> bool:
        with self._lock:
            sid = meta.session_id
            if self._live_lease(sid) != lease:
                return False
            e = self._entry(sid)
            if e is None:
                e = self._entries[sid] = _Entry(meta, deque(maxlen=keep), 0.0)
            e.meta, e.expires = meta, self.clock() + ttl_s
            if e.states.maxlen != keep:
                e.states = deque(e.states, maxlen=keep)
            e.states.append(state)
            self._tombstones.pop(sid, None)
            return True

    def load(self, session_id: str) -> StoredSession | None:
        with self._lock:
            e = self._entry(session_id)
            return None if e is None else StoredSession(e.meta, list(e.states))

    def meta(self, session_id: str) -> SessionMeta | None:
        with self._lock:
            e = self._entry(session_id)
            return None if e is None else e.meta

    def delete(self, session_id: str, lease: Lease | None, *, reason: str, owner: str | None, ttl_s: float) -> bool:
        with self._lock:
            held = self._live_lease(session_id)
            if held is not None and held != lease:
                return False
            self._entries.pop(session_id, None)
            self._leases.pop(session_id, None)
            now = self.clock()
            self._tombstones = {k: v for k, v in self._tombstones.items() if v[1] > now}
            self._tombstones[session_id] = (Tombstone(owner, reason), now + ttl_s)
            return True

    def tombstone(self, session_id: str) -> Tombstone | None:
        with self._lock:
            t = self._tombstones.get(session_id)
            return None if t is None or t[1] <= self.clock() else t[0]

    def sessions(self) -> list[SessionMeta]:
        with self._lock:
            metas = [e.meta for sid in list(self._entries) if (e := self._entry(sid)) is not None]
        return sorted(metas, key=lambda m: -m.updated_at)

    def record_frame(
        self, session_id: str, summary: dict[str, Any], preview_png: bytes | None, *, ttl_s: float
    ) -> None:
        with self._lock:
            e = self._entry(session_id)
            if e is None:
                return
            e.frames.append(summary)
            if preview_png is not None:
                e.preview = preview_png

    def frames(self, session_id: str, limit: int = FRAME_SERIES) -> list[dict[str, Any]]:
        with self._lock:
            e = self._entry(session_id)
            return [] if e is None else list(e.frames)[-limit:]

    def preview(self, session_id: str) -> bytes | None:
        with self._lock:
            e = self._entry(session_id)
            return None if e is None else e.preview


# ---- redis -------------------------------------------------------------------------------------

# Every key of a session shares the hash tag {sid}: one Redis Cluster slot per session.
_K = "ride:{%s}:"
SESSIONS_KEY = "ride:sessions"  # sorted set: session id → unix time of its last write

_ACQUIRE = """
local v = redis.call('GET', KEYS[1])
if v then
  local sp = string.find(v, ' ')
  if string.sub(v, 1, sp - 1) == ARGV[1] then
    redis.call('PEXPIRE', KEYS[1], ARGV[2])
    return tonumber(string.sub(v, sp + 1))
  end
  return -1
end
local t = redis.call('INCR', KEYS[2])
redis.call('PEXPIRE', KEYS[2], ARGV[3])
redis.call('SET', KEYS[1], ARGV[1] .. ' ' .. t, 'PX', ARGV[2])
return t
"""

_RENEW = """
if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('PEXPIRE', KEYS[1], ARGV[2]) end
return 0
"""

_RELEASE = """
if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end
return 0
"""

# KEYS: lease, meta, fence, sessions; ARGV: lease value, index, state bytes, meta json, keep,
# ttl ms, now, session id, key prefix
_PUT = """
if redis.call('GET', KEYS[1]) ~= ARGV[1] then return 0 end
local prefix, ttl = ARGV[9], tonumber(ARGV[6])
local kept = {}
local raw = redis.call('HGET', KEYS[2], 'kept')
if raw then kept = cjson.decode(raw) end
local index = tonumber(ARGV[2])
local out = {}
for _, k in ipairs(kept) do
  if k < index then table.insert(out, k) else redis.call('DEL', prefix .. 'state:' .. k) end
end
table.insert(out, index)
while #out > tonumber(ARGV[5]) do
  redis.call('DEL', prefix .. 'state:' .. table.remove(out, 1))
end
redis.call('SET', prefix .. 'state:' .. index, ARGV[3], 'PX', ttl)
for _, k in ipairs(out) do redis.call('PEXPIRE', prefix .. 'state:' .. k, ttl) end
redis.call('HSET', KEYS[2], 'meta', ARGV[4], 'kept', cjson.encode(out))
redis.call('PEXPIRE', KEYS[2], ttl)
redis.call('PEXPIRE', KEYS[3], ttl + 60000)
redis.call('ZADD', KEYS[4], ARGV[7], ARGV[8])
redis.call('DEL', prefix .. 'tombstone')
return 1
"""

# KEYS: lease, meta, sessions, tombstone; ARGV: lease value or '', session id, tombstone json, ttl ms, prefix
_DELETE = """
local v = redis.call('GET', KEYS[1])
if v and v ~= ARGV[1] then return 0 end
local raw = redis.call('HGET', KEYS[2], 'kept')
if raw then
  for _, k in ipairs(cjson.decode(raw)) do redis.call('DEL', ARGV[5] .. 'state:' .. k) end
end
redis.call('DEL', KEYS[1], KEYS[2], ARGV[5] .. 'frames', ARGV[5] .. 'preview')
redis.call('ZREM', KEYS[3], ARGV[2])
redis.call('SET', KEYS[4], ARGV[3], 'PX', ARGV[4])
return 1
"""


def _meta_json(meta: SessionMeta) -> str:
    d = {
        "owner": meta.owner,
        "map_id": meta.map_id,
        "options": meta.options,
        "frames_processed": meta.frames_processed,
        "last_timestamp_ns": meta.last_timestamp_ns,
        "replica": meta.replica,
        "updated_at": meta.updated_at,
        "width": meta.width,
        "height": meta.height,
        "frame_digests": meta.frame_digests,
    }
    return json.dumps(d)


def _meta_from(session_id: str, raw: bytes) -> SessionMeta:
    d = json.loads(raw)
    return SessionMeta(
        session_id,
        d["owner"],
        d["map_id"],
        dict(d["options"]),
        int(d["frames_processed"]),
        None if d["last_timestamp_ns"] is None else int(d["last_timestamp_ns"]),
        str(d["replica"]),
        float(d["updated_at"]),
        int(d.get("width", 0)),
        int(d.get("height", 0)),
        {str(k): str(v) for k, v in d.get("frame_digests", {}).items()},
    )


def redacted(url: str) -> str:
    """``url`` without its password (for logs and ServerStats)."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    netloc = f"{parts.username or ''}:***@{parts.hostname}" + (f":{parts.port}" if parts.port else "")
    return urlunsplit(parts._replace(netloc=netloc))


class RedisStore(StateStore):
    """The state store of a fleet, in Redis (redis-py). Calls that fail to reach Redis raise
    ``redis.exceptions.ConnectionError`` after redis-py's retries; the session manager keeps
    serving from memory and writes again when Redis is back (``SessionManager``)."""

    kind = "redis"
    shared = True

    def __init__(self, url: str, *, socket_timeout_s: float = 2.0):
        try:
            import redis
            from redis.backoff import ExponentialBackoff
            from redis.retry import Retry
        except ImportError as e:  # pragma: no cover - the serve extra installs it
            raise ConfigError("state_store redis:// needs redis-py (pip install 'ride-depth[serve]')") from e
        self.url = url
        self._errors = (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError)
        self._r = redis.Redis.from_url(
            url,
            socket_timeout=socket_timeout_s,
            socket_connect_timeout=socket_timeout_s,
            retry=Retry(ExponentialBackoff(cap=0.5, base=0.05), 3),
            retry_on_error=[redis.exceptions.ConnectionError, redis.exceptions.TimeoutError],
            health_check_interval=10,
        )
        self._acquire = self._r.register_script(_ACQUIRE)
        self._renew = self._r.register_script(_RENEW)
        self._release = self._r.register_script(_RELEASE)
        self._put = self._r.register_script(_PUT)
        self._delete = self._r.register_script(_DELETE)

    @property
    def description(self) -> str:
        return redacted(self.url)

    @property
    def errors(self) -> tuple[type[BaseException], ...]:
        """The exceptions of an unreachable Redis."""
        return self._errors

    def ping(self) -> bool:
        try:
            return bool(self._r.ping())
        except self._errors:
            return False

    def close(self) -> None:
        self._r.close()

    def acquire(self, session_id: str, replica: str, ttl_s: float) -> Lease | None:
        p = _K % session_id
        ms = max(int(ttl_s * 1000), 1)
        token = int(self._acquire(keys=[p + "lease", p + "fence"], args=[replica, ms, 86_400_000]))
        return None if token < 0 else Lease(replica, token)

    def holder(self, session_id: str) -> tuple[str, float] | None:
        p = _K % session_id
        with self._r.pipeline() as pipe:
            value, pttl = pipe.get(p + "lease").pttl(p + "lease").execute()
        if value is None or pttl is None or pttl < 0:
            return None
        return value.decode().rsplit(" ", 1)[0], pttl / 1000

    def renew(self, session_id: str, lease: Lease, ttl_s: float) -> bool:
        p = _K % session_id
        return bool(self._renew(keys=[p + "lease"], args=[lease.value, max(int(ttl_s * 1000), 1)]))

    def release(self, session_id: str, lease: Lease) -> None:
        p = _K % session_id
        self._release(keys=[p + "lease"], args=[lease.value])

    def put(self, lease: Lease, meta: SessionMeta, state: SessionState, *, keep: int, ttl_s: float) -> bool:
        sid = meta.session_id
        p = _K % sid
        args = [lease.value, state.frame_index, state.to_bytes(), _meta_json(meta), keep, int(ttl_s * 1000)]
        args += [meta.updated_at, sid, p]
        return bool(self._put(keys=[p + "lease", p + "meta", p + "fence", SESSIONS_KEY], args=args))

    def load(self, session_id: str) -> StoredSession | None:
        p = _K % session_id
        raw, kept = self._r.hmget(p + "meta", "meta", "kept")
        if raw is None:
            return None
        indices = json.loads(kept) if kept else []
        blobs = self._r.mget([f"{p}state:{k}" for k in indices]) if indices else []
        states = [SessionState.from_bytes(b) for b in blobs if b is not None]
        return StoredSession(_meta_from(session_id, raw), states) if states else None

    def meta(self, session_id: str) -> SessionMeta | None:
        raw = self._r.hget((_K % session_id) + "meta", "meta")
        return None if raw is None else _meta_from(session_id, raw)

    def delete(self, session_id: str, lease: Lease | None, *, reason: str, owner: str | None, ttl_s: float) -> bool:
        p = _K % session_id
        tomb = json.dumps({"owner": owner, "reason": reason})
        keys = [p + "lease", p + "meta", SESSIONS_KEY, p + "tombstone"]
        args = ["" if lease is None else lease.value, session_id, tomb, max(int(ttl_s * 1000), 1), p]
        return bool(self._delete(keys=keys, args=args))

    def tombstone(self, session_id: str) -> Tombstone | None:
        raw = self._r.get((_K % session_id) + "tombstone")
        if raw is None:
            return None
        d = json.loads(raw)
        return Tombstone(d["owner"], d["reason"])

    def sessions(self) -> list[SessionMeta]:
        sids = [s.decode() for s in self._r.zrevrange(SESSIONS_KEY, 0, -1)]
        if not sids:
            return []
        raws = self._r.pipeline()
        for sid in sids:
            raws.hget((_K % sid) + "meta", "meta")
        out, gone = [], []
        for sid, raw in zip(sids, raws.execute()):
            if raw is None:
                gone.append(sid)  # expired: its TTL ran out
            else:
                out.append(_meta_from(sid, raw))
        if gone:
            self._r.zrem(SESSIONS_KEY, *gone)
        return out

    def record_frame(
        self, session_id: str, summary: dict[str, Any], preview_png: bytes | None, *, ttl_s: float
    ) -> None:
        p = _K % session_id
        ms = max(int(ttl_s * 1000), 1)
        with self._r.pipeline(transaction=False) as pipe:
            pipe.rpush(p + "frames", json.dumps(summary)).ltrim(p + "frames", -FRAME_SERIES, -1)
            pipe.pexpire(p + "frames", ms)
            if preview_png is not None:
                pipe.set(p + "preview", preview_png, px=ms)
            pipe.execute()

    def frames(self, session_id: str, limit: int = FRAME_SERIES) -> list[dict[str, Any]]:
        return [json.loads(x) for x in self._r.lrange((_K % session_id) + "frames", -limit, -1)]

    def preview(self, session_id: str) -> bytes | None:
        return self._r.get((_K % session_id) + "preview")


def meta_for(
    state: SessionState,
    *,
    session_id: str,
    owner: str | None,
    options: dict[str, str],
    replica: str,
    digests: dict[int, str] | None = None,
) -> SessionMeta:
    """The metadata written beside ``state``; ``digests``: of the frames that led to the kept states."""
    return SessionMeta(
        session_id,
        owner,
        state.map_id,
        options,
        state.frame_index,
        state.last_timestamp_ns,
        replica,
        time.time(),
        state.width,
        state.height,
        {str(k): v for k, v in (digests or {}).items() if k <= state.frame_index},
    )


__all__ = [
    "FRAME_SERIES",
    "Lease",
    "MemoryStore",
    "RedisStore",
    "SessionMeta",
    "StateStore",
    "StoredSession",
    "Tombstone",
    "meta_for",
    "open_store",
    "redacted",
]
