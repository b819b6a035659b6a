"""Writes sessions to the state store off the response path (``service.store``).

One thread per ``SessionManager``. Each session has a FIFO of operations, served round-robin
across sessions: a new state to ``put`` (fenced by the session's lease), a frame summary and
depth preview for the dashboard, releasing an idle session's lease, removing an evicted session.
A state reaches a shared store about one frame after its result was answered; the session's
``durable`` count says how far the store is. While the store is unreachable the head operation is
retried with backoff and at most ``MAX_PENDING`` operations wait per session (the oldest are
dropped: ``durable`` then lags, and clients keep their frames longer). With the memory store a
state's ``put`` is a reference kept in memory and happens at once, in the caller's thread.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from ride.robot.conventions import camera_pose
from ride.runtime.state import SessionState
from service.store import meta_for

if TYPE_CHECKING:
    from service.sessions import FrameOutcome, SessionManager, _Session

log = logging.getLogger(__name__)

MAX_PENDING = 32  # operations waiting per session while the store is slow or down
PREVIEW_WIDTH = 160  # px of the dashboard's depth preview
PREVIEW_EVERY_S = 0.5  # a session's preview is made at most this often (the dashboard polls every 1 s)
BACKOFF_S = (0.05, 2.0)  # first and largest wait between tries while the store is unreachable


@dataclass(frozen=True, slots=True)
class _Op:
    kind: str  # "put" | "summary" | "release" | "forget"
    state: SessionState | None = None
    outcome: FrameOutcome | None = None
    reason: str = ""


def depth_preview(depth: np.ndarray, valid: np.ndarray, width: int = PREVIEW_WIDTH) -> bytes:
    """A small colour PNG of metric depth (near: warm, far: cool; invalid: black)."""
    h = max(1, round(depth.shape[0] * width / depth.shape[1]))
    d = cv2.resize(np.where(valid, depth, 0).astype(np.float32), (width, h), interpolation=cv2.INTER_NEAREST)
    ok = d > 0
    hi = float(np.percentile(d[ok], 98)) if ok.any() else 1.0
    img = cv2.applyColorMap(np.clip(255 - d / max(hi, 1e-6) * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    img[~ok] = 0
    good, png = cv2.imencode(".png", img)
    return png.tobytes() if good else b""


def frame_summary(outcome: FrameOutcome, replica: str) -> dict[str, Any]:
    """What the dashboard plots per frame."""
    r = outcome.result
    position, _ = camera_pose(r.T_cw)
    return {
        "index": int(r.index),
        "timestamp_ns": int(r.timestamp_ns),
        "t": time.time(),
        "total_ms": float(r.timings_ms.get("total", outcome.compute_ms)),
        "queue_ms": float(outcome.queue_ms),
        "n_anchors": len(r.anchors_z),
        "alpha_global": float(r.alpha_global),
        "scale": math.exp(float(r.alpha_global)),
        "status": r.status.value,
        "pose_source": r.pose_source,
        "position": [float(x) for x in position],
        "replica": replica,
    }


class StoreWriter:
    def __init__(self, manager: SessionManager):
        self.m = manager
        self._cond = threading.Condition()
        self._ops: OrderedDict[str, tuple[_Session, deque[_Op]]] = OrderedDict()
        self._working: str | None = None  # the session whose head operation runs now
        self._stop = False
        self._thread: threading.Thread | None = None
        self.dropped = 0  # operations dropped while the store was unreachable
        self._previewed: dict[str, float] = {}  # session → when its last preview was made (monotonic s)

    def start(self) -> None:
        with self._cond:
            if self._thread is not None:
                return
            self._stop = False
            self._thread = threading.Thread(target=self._loop, name="ride-store-writer", daemon=True)
            self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Write what is pending (up to ``timeout_s``), then end the thread."""
        self.flush(timeout_s=timeout_s)
        with self._cond:
            self._stop = True
            self._cond.notify_all()
            th, self._thread = self._thread, None
        if th is not None:
            th.join(timeout_s)

    # ---- what the manager asks for ------------------------------------------------------------

    def put(self, s: _Session, state: SessionState) -> None:
        """Write ``state`` as the session's newest. The memory store: now. Caller holds ``s.cond``."""
        if not self.m.store.shared:
            self._put(s, state)
            return
        self._enqueue(s, _Op("put", state=state))

    def summary(self, s: _Session, outcome: FrameOutcome) -> None:
        self._enqueue(s, _Op("summary", outcome=outcome))

    def release(self, s: _Session) -> None:
        """Release the session's lease after its pending writes, unless it is in use again by then."""
        self._enqueue(s, _Op("release"))

    def forget(self, s: _Session, reason: str) -> None:
        """Remove the session from the store (evicted here), after its pending writes."""
        self._enqueue(s, _Op("forget", reason=reason))

    def flush(self, session_id: str | None = None, *, timeout_s: float = 5.0) -> bool:
        """Wait until nothing is pending (for ``session_id``, or for every session); False on timeout."""
        deadline = time.monotonic() + timeout_s

        def pending() -> bool:
            if session_id is None:
                return bool(self._ops) or self._working is not None
            return session_id in self._ops or self._working == session_id

        with self._cond:
            while pending():
                left = deadline - time.monotonic()
                if left <= 0 or self._thread is None:
                    return False
                self._cond.wait(left)
        return True

    # ---- the thread ---------------------------------------------------------------------------

    def _enqueue(self, s: _Session, op: _Op) -> None:
        with self._cond:
            _, ops = self._ops.setdefault(s.session_id, (s, deque()))
            ops.append(op)
            while len(ops) > MAX_PENDING:  # the store is slow or down: bounded memory
                ops.remove(next(o for o in ops if o is not ops[0]))
                self.dropped += 1
            self._cond.notify_all()

    def _loop(self) -> None:
        wait = BACKOFF_S[0]
        while True:
            with self._cond:
                while not self._ops and not self._stop:
                    self._cond.wait()
                if not self._ops:
                    return
                sid, (s, ops) = next(iter(self._ops.items()))
                op = ops[0]
                self._working = sid
            try:
                done = self._run(s, op)
            except Exception:  # noqa: BLE001 - one bad write must not stop every later one
                log.exception("store writer: %s failed", op.kind, extra={"session_id": sid})
                done = True
            with self._cond:
                self._working = None
                if done and ops and ops[0] is op:
                    ops.popleft()
                if not ops:
                    self._ops.pop(sid, None)
                elif sid in self._ops:
                    self._ops.move_to_end(sid)
                self._cond.notify_all()
            if done:
                wait = BACKOFF_S[0]
            else:
                with self._cond:
                    if self._stop:
                        return
                    self._cond.wait(wait)
                wait = min(wait * 2, BACKOFF_S[1])

    def _run(self, s: _Session, op: _Op) -> bool:
        """Do ``op``; False when the store cannot be reached (tried again later)."""
        errors = self.m.store_errors
        try:
            if op.kind == "put":
                return self._put(s, op.state)
            if op.kind == "summary":
                o = op.outcome
                now = time.monotonic()
                png = None
                if now - self._previewed.get(s.session_id, -PREVIEW_EVERY_S) >= PREVIEW_EVERY_S:
                    png = depth_preview(o.result.depth, o.result.valid)
                    self._previewed[s.session_id] = now
                ttl = self.m.idle_timeout_s
                self.m.store.record_frame(s.session_id, frame_summary(o, self.m.replica_id), png, ttl_s=ttl)
            elif op.kind == "release":
                self.m._release_if_idle(s)
            elif op.kind == "forget":
                self.m._delete_from_store(s, op.reason)
                self._previewed.pop(s.session_id, None)
            return True
        except errors as e:
            log.warning("state store unreachable (%s); retrying", e, extra={"session_id": s.session_id})
            return False

    def _put(self, s: _Session, state: SessionState) -> bool:
        """One fenced write; on a refused lease, take it again if nobody holds it (the store
        restarted or the lease expired while idle), else the session is lost to another replica."""
        m = self.m
        if s.lost is not None:
            return True
        for _ in range(2):
            lease = s.lease
            if lease is None and not m._retake_lease(s, None):
                return True  # lost: the manager has failed the session's calls
            lease = s.lease
            meta = meta_for(
                state,
                session_id=s.session_id,
                owner=s.owner,
                options=s.options_dict,
                replica=m.replica_id,
                digests=dict(s.digests),
            )
            if m.store.put(lease, meta, state, keep=m.keep_states, ttl_s=m.idle_timeout_s):
                s.durable = max(s.durable, state.frame_index)
                return True
            if not m._retake_lease(s, lease):
                return True  # lost: the manager has failed the session's calls
        return True
