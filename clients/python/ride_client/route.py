"""Failover bookkeeping of one route, without I/O: which frames to keep, what to send next, what to
re-send after a resume, which answers are duplicates. The sync and asyncio clients drive it.

The contract it relies on (PROCESS_ALL sessions; docs/service.md):

- the server numbers a session's frames 0, 1, 2, ... and answers them in order, one result each;
- every result carries ``durable_frames``: the frames folded into the state the store holds; a
  frame with index < durable_frames whose result arrived is never needed again;
- after ``ResumeSession`` says the state holds P frames, the client re-sends, in order, every kept
  frame that has no result yet or whose index is >= P; the server answers those with index < P
  from a kept state (``replayed``) and steps the others.

So the answers of a new stream start at or before the first index without a result, and an answer
whose index already has a result is a duplicate: dropped, its depth hash compared with the first.
"""

from __future__ import annotations

import random
from collections import deque
from dataclasses import dataclass, field
from typing import Generic, TypeVar

from ride_client.errors import ProtocolError

F = TypeVar("F")


@dataclass(slots=True)
class Kept(Generic[F]):
    """A frame the route may still have to send: ``depth_sha256`` is set once its result was delivered."""

    index: int
    frame: F
    sends: int = 0
    depth_sha256: str | None = None


@dataclass
class Route(Generic[F]):
    """One session's frames from index ``first_index`` on. ``window`` bounds the frames sent on
    the current stream whose answer has not arrived.

    Use: ``add`` each new frame while ``wants_frame``; send what ``next_send`` returns; give every
    answer to ``on_result`` (True: deliver it to the caller); after a broken stream call
    ``stream_lost``, resume the session, then ``resume(frames_processed)`` and send again."""

    window: int = 4
    first_index: int = 0
    next_index: int = field(init=False)  # the index the next new frame gets
    delivered: int = field(init=False)  # every index below has had its result delivered
    durable: int = field(init=False)  # the largest durable_frames seen
    frames_sent: int = 0  # Frame messages sent, re-sent ones included
    resends: int = 0  # of those, frames sent a second time or more
    duplicates: int = 0  # answers dropped because their index had a result already
    mismatches: int = 0  # duplicates whose depth hash differed from the first answer's
    replayed: int = 0  # answers the server marked replayed
    _kept: dict[int, Kept[F]] = field(default_factory=dict, init=False, repr=False)  # in index order
    _pending: deque[int] = field(default_factory=deque, init=False, repr=False)  # to send on this stream
    _awaiting: deque[int] = field(default_factory=deque, init=False, repr=False)  # sent, answer not yet in

    def __post_init__(self) -> None:
        if self.window < 1:
            raise ValueError(f"window must be >= 1, got {self.window}")
        self.next_index = self.delivered = self.durable = self.first_index

    # ---- sending ---------------------------------------------------------------------------

    @property
    def in_flight(self) -> int:
        """Frames sent on the current stream whose answer has not arrived."""
        return len(self._awaiting)

    @property
    def kept(self) -> list[int]:
        """Indices of the frames kept for a possible re-send, in order."""
        return list(self._kept)

    @property
    def wants_frame(self) -> bool:
        """Room in the window and nothing left to (re-)send: time to ``add`` a new frame."""
        return not self._pending and len(self._awaiting) < self.window

    def add(self, frame: F) -> int:
        """A new frame of the route; returns its index. It is sent by a later ``next_send``."""
        i = self.next_index
        self._kept[i] = Kept(i, frame)
        self._pending.append(i)
        self.next_index += 1
        return i

    def next_send(self) -> Kept[F] | None:
        """The next frame to send on the current stream, or None (nothing pending or the window full)."""
        if not self._pending or len(self._awaiting) >= self.window:
            return None
        k = self._kept[self._pending.popleft()]
        self._awaiting.append(k.index)
        self.frames_sent += 1
        self.resends += k.sends > 0
        k.sends += 1
        return k

    @property
    def all_sent(self) -> bool:
        return not self._pending

    @property
    def done(self) -> bool:
        """Every frame added so far has had its result delivered and nothing is in flight."""
        return self.delivered == self.next_index and not self._pending and not self._awaiting

    # ---- answers ---------------------------------------------------------------------------

    def on_result(self, index: int, depth_sha256: str, durable_frames: int, replayed: bool = False) -> bool:
        """Account for the answer to the oldest frame in flight. True: a first result, deliver it;
        False: a duplicate of a delivered one (dropped). ProtocolError for an answer out of order."""
        if not self._awaiting:
            raise ProtocolError(f"result {index} arrived but no frame is in flight")
        if index != self._awaiting[0]:
            raise ProtocolError(f"result {index} arrived, expected {self._awaiting[0]} (results come in order)")
        self._awaiting.popleft()
        self.replayed += bool(replayed)
        k = self._kept[index]
        if index < self.delivered:
            self.duplicates += 1
            self.mismatches += k.depth_sha256 != depth_sha256
            fresh = False
        elif index == self.delivered:
            k.depth_sha256 = depth_sha256
            self.delivered += 1
            fresh = True
        else:  # cannot happen: frames are sent in order and answered in order
            raise ProtocolError(f"result {index} arrived before result {self.delivered}")
        if durable_frames > self.next_index:
            raise ProtocolError(f"durable_frames {durable_frames} > the {self.next_index} frames sent")
        self.durable = max(self.durable, durable_frames)
        self._trim()
        return fresh

    def _trim(self) -> None:
        """Forget frames that are durable and have their result (never needed again)."""
        while self._kept:
            i = next(iter(self._kept))
            if i >= self.durable or i >= self.delivered:
                return
            del self._kept[i]

    # ---- failover --------------------------------------------------------------------------

    def stream_lost(self) -> None:
        """The current stream is gone: nothing is in flight or pending on it any more."""
        self._pending.clear()
        self._awaiting.clear()

    def resume(self, frames_processed: int) -> list[int]:
        """After ``ResumeSession`` answered ``frames_processed`` = P: queue, in order, every kept
        frame without a result or with index >= P (then the new frames). Returns those indices."""
        P = int(frames_processed)
        if P > self.next_index:
            raise ProtocolError(f"the session holds {P} frames, but this route sent only {self.next_index}")
        first_kept = next(iter(self._kept), self.next_index)
        if P < first_kept:
            raise ProtocolError(
                f"the session holds {P} frames, below the {first_kept} this route let go of as durable "
                f"(durable_frames {self.durable}); frames {P}..{first_kept - 1} cannot be re-sent"
            )
        self.stream_lost()
        self._pending.extend(i for i, k in self._kept.items() if i >= P or k.depth_sha256 is None)
        return list(self._pending)


def backoff_s(
    attempt: int,
    hint_ms: int | None = None,
    *,
    initial_s: float = 0.05,
    max_s: float = 2.0,
    rng: random.Random | None = None,
) -> float:
    """How long to wait before try ``attempt`` (0, 1, ...): the server's hint plus up to 25 %
    jitter when it gave one, else exponential ``initial_s * 2**attempt`` capped at ``max_s``,
    jittered to between half and all of it."""
    r = rng or random
    if hint_ms is not None and hint_ms > 0:
        return hint_ms / 1000 * r.uniform(1.0, 1.25)
    return min(max_s, initial_s * 2**attempt) * r.uniform(0.5, 1.0)
