"""service.sessions.SessionManager on a real Runtime: order, limits, drop policy, eviction,
ownership, close, detach/resume — without any transport."""

from __future__ import annotations

import dataclasses
import threading
import time

import pytest

from ride.errors import InvalidInputError
from ride.runtime.pipeline import SessionState
from service.codec import DepthEncoding
from service.errors import (
    FrameDroppedError,
    MapNotFoundError,
    QueueFullError,
    SessionClosedError,
    SessionDetachedError,
    SessionNotFoundError,
    TooManySessionsError,
)
from service.sessions import FramePolicy, SessionManager, SessionOptions, SessionStatus


def _create(m, seq, **kw):
    cam = seq.camera
    return m.create("room", cam.K, cam.width, cam.height, **kw).session_id


def _in_thread(fn, *args, **kw):
    """Run fn in a thread; returns (thread, box) where box gets 'result' or 'error'."""
    box: dict = {}

    def run():
        try:
            box["result"] = fn(*args, **kw)
        except Exception as e:
            box["error"] = e

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t, box


def test_process_matches_direct_steps_in_order(runtime, seq, frames, reference, same):
    m = SessionManager(runtime)
    sid = _create(m, seq)
    for f, ref in zip(frames[:4], reference):
        out = m.process(sid, f)
        assert out.dropped_before == 0
        same(out.result, ref)
    info = m.get(sid)
    assert info.frames_processed == 4 and info.last_timestamp_ns == frames[3].timestamp_ns
    assert info.status is SessionStatus.ACTIVE and info.queued_frames == 0 and info.state_bytes > 0


def test_session_cap_gives_retry_hint_until_the_first_idle_eviction(runtime, seq, clock):
    m = SessionManager(runtime, max_sessions=2, idle_timeout_s=60, clock=clock)
    _create(m, seq)
    clock.t += 10
    _create(m, seq)
    with pytest.raises(TooManySessionsError, match="max_sessions=2") as e:
        _create(m, seq)
    assert e.value.retry_after_s == pytest.approx(50.0)  # the first session is evicted 60 s after its use
    clock.t += 51
    _create(m, seq)  # the first one was evicted to make room
    assert len(m) == 2


def test_queue_cap_raises_and_the_queued_frames_still_run(gated, seq, frames, reference, same):
    m = SessionManager(gated, max_queued_frames=1)
    sid = _create(m, seq)
    gated.gate.clear()
    t1, b1 = _in_thread(m.process, sid, frames[0])
    gated.wait_entered(1)
    t2, b2 = _in_thread(m.process, sid, frames[1])
    while m.get(sid).queued_frames < 1:
        time.sleep(0.01)
    with pytest.raises(QueueFullError, match="max_queued_frames=1") as e:
        m.process(sid, frames[2])
    assert e.value.retry_after_s >= 0
    gated.gate.set()
    t1.join(30), t2.join(30)
    same(b1["result"].result, reference[0])
    same(b2["result"].result, reference[1])


def test_drop_stale_drops_queued_frames_and_reports_them(gated, seq, frames):
    m = SessionManager(gated, max_queued_frames=1)
    sid = _create(m, seq, options=SessionOptions(FramePolicy.DROP_STALE, DepthEncoding.FLOAT32_M))
    gated.gate.clear()
    t0, b0 = _in_thread(m.process, sid, frames[0])
    gated.wait_entered(1)
    t1, b1 = _in_thread(m.process, sid, frames[1])
    while m.get(sid).queued_frames < 1:
        time.sleep(0.01)
    t2, b2 = _in_thread(m.process, sid, frames[2])  # drops frame 1, never over the queue cap
    t1.join(30)
    assert isinstance(b1["error"], FrameDroppedError) and "DROP_STALE" in str(b1["error"])
    gated.gate.set()
    t0.join(30), t2.join(30)
    assert b0["result"].dropped_before == 0
    assert b2["result"].dropped_before == 1 and b2["result"].result.index == 1
    info = m.get(sid)
    assert info.frames_dropped == 1 and info.frames_processed == 2


def test_idle_sessions_are_evicted_by_sweep_and_on_access(runtime, seq, frames, clock):
    m = SessionManager(runtime, idle_timeout_s=30, clock=clock)
    a, b = _create(m, seq), _create(m, seq)
    clock.t += 20
    m.process(b, frames[0])  # b is used, a is not
    clock.t += 15
    assert m.sweep() == [a]
    with pytest.raises(SessionNotFoundError, match="evicted after 30 s idle"):
        m.get(a)
    clock.t += 31  # b: no sweep ran, the access finds it expired
    with pytest.raises(SessionNotFoundError, match="evicted"):
        m.process(b, frames[1])
    assert len(m) == 0


def test_sweeper_thread_evicts_on_its_own(runtime, seq):
    with SessionManager(runtime, idle_timeout_s=0.2, sweep_interval_s=0.05) as m:
        _create(m, seq)
        deadline = time.monotonic() + 10
        while len(m) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(m) == 0


def test_other_owner_and_unknown_ids_are_not_found(runtime, seq):
    m = SessionManager(runtime)
    sid = _create(m, seq, owner="key-a")
    assert m.get(sid, owner="key-a").session_id == sid
    for owner in ("key-b", None):
        with pytest.raises(SessionNotFoundError, match="unknown session"):
            m.get(sid, owner=owner)
        with pytest.raises(SessionNotFoundError, match="unknown session"):
            m.close(sid, owner=owner)
    with pytest.raises(MapNotFoundError, match="unknown map 'nope'"):
        m.create("nope", seq.camera.K, 160, 120)


def test_closed_session_rejects_frames_and_is_remembered(runtime, seq, frames):
    m = SessionManager(runtime)
    sid = _create(m, seq)
    m.process(sid, frames[0])
    assert m.close(sid).status is SessionStatus.CLOSED
    with pytest.raises(SessionClosedError, match="was closed"):
        m.process(sid, frames[1])
    assert len(m) == 0


def test_invalid_frame_leaves_the_session_unharmed(runtime, seq, frames, reference, same):
    m = SessionManager(runtime)
    sid = _create(m, seq)
    m.process(sid, frames[0])
    earlier = dataclasses.replace(frames[0], timestamp_ns=frames[0].timestamp_ns - 1)
    with pytest.raises(InvalidInputError, match="does not increase"):
        m.process(sid, earlier)
    same(m.process(sid, frames[1]).result, reference[1])


def test_a_re_sent_frame_is_answered_again_and_changes_nothing(runtime, seq, frames, reference, same):
    m = SessionManager(runtime)
    sid = _create(m, seq)
    first = [m.process(sid, f) for f in frames[:3]]
    assert [o.replayed for o in first] == [False] * 3
    assert [o.durable_frames for o in first] == [1, 2, 3]  # the memory store: at once
    again = m.process(sid, frames[1])  # re-sent after a lost answer: stepped from the kept state before it
    assert again.replayed and again.result.index == 1
    same(again.result, reference[1])
    assert m.get(sid).frames_processed == 3
    same(m.process(sid, frames[3]).result, reference[3])  # the state went on from frame 2, not from the replay


def test_stream_detach_discards_queued_frames_and_resume_continues(gated, seq, frames, reference, same):
    m = SessionManager(gated, max_queued_frames=4)
    sid = _create(m, seq)
    stream = m.open_stream(sid)
    assert stream.submit(frames[0])
    same(next(stream).result, reference[0])
    gated.gate.clear()
    for f in frames[1:4]:
        assert stream.submit(f)
    t, box = _in_thread(next, stream)  # frame 1 runs (held at the gate), 2 and 3 wait
    gated.wait_entered(2)
    assert stream.close(detach=True) == 2  # the client went away
    gated.gate.set()
    t.join(30)
    same(box["result"].result, reference[1])  # the step in flight completes
    info = m.get(sid)
    assert info.status is SessionStatus.DETACHED and info.queued_frames == 0 and info.frames_processed == 2
    assert gated.entered == 2  # nothing of the discarded frames ran
    with pytest.raises(SessionDetachedError, match="ResumeSession"):
        m.process(sid, frames[2])
    assert m.resume(sid).status is SessionStatus.ACTIVE
    same(m.process(sid, frames[2]).result, reference[2])


def test_snapshot_resume_from_bytes_continues_identically(runtime, seq, frames, reference, same):
    m = SessionManager(runtime)
    sid = _create(m, seq)
    for f in frames[:3]:
        m.process(sid, f)
    snap = m.snapshot(sid)
    m.close(sid)
    assert snap.frames_processed == 3 and snap.last_timestamp_ns == frames[2].timestamp_ns
    new = m.resume_from_bytes(snap.state)
    assert new.session_id != sid and new.frames_processed == 3
    for f, ref in zip(frames[3:5], reference[3:5]):
        same(m.process(new.session_id, f).result, ref)
    with pytest.raises(InvalidInputError, match="cannot be decoded"):
        m.resume_from_bytes(b"garbage")


def test_stream_waits_for_room_instead_of_failing(gated, seq, frames, reference, same):
    m = SessionManager(gated, max_queued_frames=1)
    sid = _create(m, seq)
    stream = m.open_stream(sid)
    assert stream.submit(frames[0])  # the queue is full now (nothing consumes yet)

    def feed():
        for f in frames[1:3]:
            stream.submit(f)
        stream.end()

    feeder, _ = _in_thread(feed)
    time.sleep(0.3)
    assert feeder.is_alive() and m.get(sid).queued_frames == 1  # held back, not rejected
    outs = list(stream)
    feeder.join(30)
    assert [o.result.index for o in outs] == [0, 1, 2]
    for o, ref in zip(outs, reference):
        same(o.result, ref)
    stream.close(detach=False)
    assert m.get(sid).status is SessionStatus.ACTIVE


class _Overlap:
    """A runtime wrapper that counts the steps running at once and records the order they start
    (by frame timestamp)."""

    def __init__(self, inner):
        self.inner = inner
        self.maps, self.identity, self.check_state = inner.maps, inner.identity, inner.check_state
        self._lock = threading.Lock()
        self.active = self.max_active = 0
        self.started: list[int] = []

    def new_session(self, *args, **kw):
        return self.inner.new_session(*args, **kw)

    def step(self, frame, state):
        with self._lock:
            self.active += 1
            self.max_active = max(self.max_active, self.active)
            self.started.append(frame.timestamp_ns)
        try:
            return self.inner.step(frame, state)
        finally:
            with self._lock:
                self.active -= 1


def _wait_slot_requests(m, n: int, timeout_s: float = 30.0) -> None:
    """Until ``n`` steps have asked for a compute slot (running or waiting)."""
    deadline = time.monotonic() + timeout_s
    while m._slots._issued < n:
        assert time.monotonic() < deadline, f"{m._slots._issued} < {n} slot requests"
        time.sleep(0.005)


def test_one_step_worker_never_steps_two_sessions_at_once_and_reports_the_wait(gated, seq, frames, reference, same):
    probe = _Overlap(gated)
    m = SessionManager(probe, step_workers=1)
    assert m.step_workers == 1
    a, b = _create(m, seq), _create(m, seq)
    gated.gate.clear()
    ta, ba = _in_thread(m.process, a, frames[0])
    gated.wait_entered(1)
    tb, bb = _in_thread(m.process, b, frames[0])
    _wait_slot_requests(m, 2)
    time.sleep(0.3)
    assert gated.entered == 1  # b is at the head of its session but waits for the compute slot
    gated.gate.set()
    ta.join(60), tb.join(60)
    oa, ob = ba["result"], bb["result"]
    same(oa.result, reference[0]), same(ob.result, reference[0])
    assert ob.queue_ms >= 300 and oa.queue_ms < ob.queue_ms  # b waited for a's whole step
    assert oa.compute_ms >= 300 and ob.compute_ms > 0  # a's step includes the time it was held
    assert ob.timings_ms["queue"] == ob.queue_ms and ob.timings_ms["total"] == ob.result.timings_ms["total"]
    # the rest of both routes at once, from two threads: still one step at a time, same results
    outs: dict[str, list] = {a: [], b: []}
    threads = [_in_thread(lambda s=s: [outs[s].append(m.process(s, f)) for f in frames[1:4]])[0] for s in (a, b)]
    for t in threads:
        t.join(120)
    assert probe.max_active == 1
    for s in (a, b):
        for o, ref in zip(outs[s], reference[1:4]):
            same(o.result, ref)
            assert o.queue_ms >= 0 and o.compute_ms > 0


def test_step_workers_bound_concurrent_steps_and_grant_slots_in_arrival_order(gated, seq, frames):
    probe = _Overlap(gated)
    m = SessionManager(probe, step_workers=2)
    a, b, c = _create(m, seq), _create(m, seq), _create(m, seq)
    gated.gate.clear()
    threads = [_in_thread(m.process, a, frames[0]), _in_thread(m.process, b, frames[1])]
    gated.wait_entered(2)  # two slots: both step at once
    threads.append(_in_thread(m.process, c, frames[2]))
    _wait_slot_requests(m, 3)
    threads.append(_in_thread(m.process, a, frames[3]))  # a's next frame asks after c
    time.sleep(0.2)
    assert gated.entered == 2 and probe.active == 2
    gated.gate.set()
    for t, box in threads:
        t.join(60)
        assert "result" in box, box
    assert probe.max_active == 2
    assert probe.started[2:] == [frames[2].timestamp_ns, frames[3].timestamp_ns]  # first come, first served


def test_a_session_closed_while_its_frame_waits_for_a_slot_runs_no_step(gated, seq, frames):
    m = SessionManager(gated, step_workers=1)
    a, b = _create(m, seq), _create(m, seq)
    gated.gate.clear()
    ta, ba = _in_thread(m.process, a, frames[0])
    gated.wait_entered(1)
    tb, bb = _in_thread(m.process, b, frames[0])
    _wait_slot_requests(m, 2)
    m.close(b)
    gated.gate.set()
    ta.join(60), tb.join(60)
    assert "result" in ba and isinstance(bb["error"], SessionClosedError)
    assert gated.entered == 1  # b's frame never stepped
    assert m.process(a, frames[1]).result.index == 1  # the slot was given back


def test_sessions_of_one_replica_get_successive_reloc_phases(runtime, seq, frames):
    """Routes created on one replica get relocalization phases 0, 1, 2, … (Runtime.new_session's
    reloc_phase, modulo the interval), which their state holds through the first relocalization,
    so routes started together relocalize on different frames (the schedule itself:
    tests/runtime/test_pipeline.py, test_reloc_phase_brings_the_first_scheduled_relocalization_early)."""
    m = SessionManager(runtime)
    interval = runtime.config.tracking.reloc_interval
    sids = [_create(m, seq) for _ in range(interval + 2)]
    for k, sid in enumerate(sids):
        assert m.process(sid, frames[0]).result.pose_source == "reloc"
        assert SessionState.from_bytes(m.snapshot(sid).state).since_reloc == k % interval
    # reloc_phases=False: every route on the schedule of a route run alone
    m = SessionManager(runtime, reloc_phases=False)
    for sid in [_create(m, seq) for _ in range(3)]:
        m.process(sid, frames[0])
        assert SessionState.from_bytes(m.snapshot(sid).state).since_reloc == 0


def test_frame_listeners_see_every_frame_and_cannot_fail_one(runtime, seq, frames, reference, same, caplog):
    """A listener gets (session id, the state the frame ran on, its outcome) after each frame; one
    that raises is logged, and the frame is answered as without it."""
    m = SessionManager(runtime, reloc_phases=False)
    seen = []

    def broken(sid, state, outcome):
        raise RuntimeError("viewer went away")

    m.frame_listeners += [lambda sid, state, o: seen.append((sid, state.frame_index, o.result.index)), broken]
    sid = _create(m, seq)
    for f, ref in zip(frames[:2], reference[:2]):
        same(m.process(sid, f).result, ref)
    assert seen == [(sid, 0, 0), (sid, 1, 1)]
    assert sum("frame listener" in r.getMessage() and "failed" in r.getMessage() for r in caplog.records) == 2


def test_errors_quote_client_input_truncated(runtime, seq):
    """A 9,000-character session id or map name is quoted cut short with its length, so the error
    stays small enough for a gRPC status (whose metadata has a soft limit)."""
    m = SessionManager(runtime)
    with pytest.raises(SessionNotFoundError) as e:
        m.get("s" * 9000)
    assert len(str(e.value)) < 120 and "(9002 characters)" in str(e.value)
    cam = seq.camera
    with pytest.raises(MapNotFoundError) as e:
        m.create("m" * 9000, cam.K, cam.width, cam.height)
    assert len(str(e.value)) < 200 and "(9002 characters)" in str(e.value)


def test_snapshots_are_signed_for_their_key_with_a_secret(runtime, seq, frames, reference, same):
    """With a snapshot secret, a snapshot carries an HMAC over its owner and bytes: another
    replica with the same secret resumes it for the same key and continues identically; another
    key, another secret, a flipped byte or unsigned bytes are refused before a session exists."""
    secret = b"s" * 40
    a = SessionManager(runtime, snapshot_secret=secret, reloc_phases=False)
    b = SessionManager(runtime, snapshot_secret=secret, reloc_phases=False)
    sid = _create(a, seq, owner="key-a")
    for f in frames[:2]:
        a.process(sid, f, owner="key-a")
    data = a.snapshot(sid, owner="key-a").state
    plain = SessionState.from_bytes(data[len(b"RIDE-SNAPSHOT-HMAC-SHA256\n") + 32 :]).to_bytes()
    flipped = bytearray(data)
    flipped[-100] ^= 1
    for bad, m, owner, match in (
        (data, b, "key-b", "does not match"),
        (data, SessionManager(runtime, snapshot_secret=b"t" * 40), "key-a", "does not match"),
        (bytes(flipped), b, "key-a", "does not match"),
        (plain, b, "key-a", "not signed by this service"),
        (data, SessionManager(runtime), "key-a", "no snapshot secret"),
    ):
        with pytest.raises(InvalidInputError, match=match):
            m.resume_from_bytes(bad, owner=owner)
        assert len(m) == 0
    sid_b = b.resume_from_bytes(data, owner="key-a").session_id
    for f, ref in zip(frames[2:4], reference[2:4]):
        same(b.process(sid_b, f, owner="key-a").result, ref)
