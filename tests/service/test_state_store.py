"""The state store (service/store.py) and sessions that move between replicas through it.

Every test runs on both stores: the memory store, and Redis — a real ``redis-server`` (Debian
package) started for the module (tests/fleet.py). Two ``SessionManager``s over one runtime stand
for two replicas sharing a store; what changes replica must give the same results, bit for bit,
as the route run on one (``reference``: the runtime stepped directly).
"""

from __future__ import annotations

import dataclasses
import time

import pytest

from ride.errors import IdentityMismatchError
from ride.runtime.pipeline import Runtime
from service.errors import DrainingError, SessionElsewhereError, SessionNotFoundError
from service.sessions import SessionManager
from service.store import MemoryStore, RedisStore, meta_for
from tests import fleet


@pytest.fixture(scope="module")
def redis_url(tmp_path_factory):
    r = fleet.redis_server(tmp_path_factory.mktemp("redis"))
    yield r.url
    r.stop()


@pytest.fixture(params=["memory", "redis"])
def make_store(request):
    """A factory of stores that share what they hold (one MemoryStore; clients of one Redis db, flushed first)."""
    if request.param == "memory":
        shared = MemoryStore()
        yield lambda: shared
        return
    url = request.getfixturevalue("redis_url")
    made = [RedisStore(url)]
    made[0]._r.flushdb()
    yield lambda: made.append(RedisStore(url)) or made[-1]
    for s in made:
        s.close()


def _create(m, seq):
    cam = seq.camera
    return m.create("room", cam.K, cam.width, cam.height).session_id


def _replica(runtime, store, name, **kw) -> SessionManager:
    return SessionManager(runtime, store=store, replica_id=name, **kw).start()


# ---- the store itself ------------------------------------------------------------------------


def test_leases_fence_writes_and_tokens_grow(make_store, runtime, seq):
    store = make_store()
    state = runtime.new_session("room", seq.camera.K, seq.camera.width, seq.camera.height)
    a = store.acquire("s1", "a", 0.3)
    assert a is not None and store.acquire("s1", "b", 0.3) is None
    assert store.acquire("s1", "a", 0.3) == a  # the holder gets its own lease again
    meta = meta_for(state, session_id="s1", owner=None, options={}, replica="a")
    assert store.put(a, meta, state, keep=3, ttl_s=10)
    assert store.holder("s1")[0] == "a"
    store.release("s1", a)
    b = store.acquire("s1", "b", 0.3)
    assert b is not None and b.token > a.token
    assert not store.put(a, meta, state, keep=3, ttl_s=10)  # a's lease is gone: nothing written
    assert not store.renew("s1", a, 0.3) and store.renew("s1", b, 0.3)
    assert store.load("s1").meta.replica == "a"


def test_a_lease_expires_and_the_store_keeps_the_last_states(make_store, runtime, seq, frames):
    store = make_store()
    if isinstance(store, MemoryStore):
        now = [0.0]
        store.clock = lambda: now[0]
        wait = lambda s: now.__setitem__(0, now[0] + s)  # noqa: E731
    else:
        wait = time.sleep
    state = runtime.new_session("room", seq.camera.K, seq.camera.width, seq.camera.height)
    a = store.acquire("s2", "a", 30)
    for f in frames[:5]:
        _, state = runtime.step(f, state)
        assert store.put(
            a, meta_for(state, session_id="s2", owner="k", options={}, replica="a"), state, keep=3, ttl_s=30
        )
    loaded = store.load("s2")
    assert [st.frame_index for st in loaded.states] == [3, 4, 5]
    assert loaded.states[-1].to_bytes() == state.to_bytes() and loaded.meta.owner == "k"
    assert store.renew("s2", a, 0.2)
    wait(0.3)
    assert store.holder("s2") is None
    b = store.acquire("s2", "b", 0.2)
    assert b is not None and b.token == a.token + 1
    assert [m.session_id for m in store.sessions()] == ["s2"]
    store.record_frame("s2", {"index": 4}, b"png", ttl_s=30)
    assert store.frames("s2") == [{"index": 4}] and store.preview("s2") == b"png"
    assert store.delete("s2", b, reason="closed", owner="k", ttl_s=30)
    assert store.load("s2") is None and store.tombstone("s2").reason == "closed" and store.sessions() == []


# ---- sessions that change replica ------------------------------------------------------------


def test_a_session_moves_to_the_other_replica_and_gives_the_same_results(
    make_store, runtime, seq, frames, reference, same
):
    a = _replica(runtime, make_store(), "a")
    b = _replica(runtime, make_store(), "b")
    try:
        sid = _create(a, seq)
        for i in range(3):
            a.process(sid, frames[i])
        with pytest.raises(SessionElsewhereError, match="held by replica 'a'") as e:
            b.process(sid, frames[3])  # a holds the lease while it serves the session
        assert 0 < e.value.retry_after_s <= a.lease_ttl_s + 0.1
        assert a.drain(5.0) == 1  # a stops: its states written, its leases released
        with pytest.raises(DrainingError):
            a.process(sid, frames[3])
        info = b.resume(sid)
        assert info.frames_processed == 3 and info.replica == "b" and info.durable_frames == 3
        again = b.process(sid, frames[2])  # answered before; its answer lost with a: re-sent
        assert again.replayed
        same(again.result, reference[2])
        for i in range(3, len(frames)):
            out = b.process(sid, frames[i])
            assert not out.replayed
            same(out.result, reference[i])
        assert b.get(sid).frames_processed == len(frames)
    finally:
        a.stop()
        b.stop()


def test_a_replica_that_stalls_past_its_lease_gives_the_session_up_or_continues_from_the_store(
    make_store, runtime, seq, frames, reference, same
):
    a = SessionManager(runtime, store=make_store(), replica_id="a", lease_ttl_s=0.3)  # not started: no renewals
    a._writer.start()
    b = _replica(runtime, make_store(), "b", lease_ttl_s=0.3)
    try:
        sid = _create(a, seq)
        a.process(sid, frames[0])
        assert a._writer.flush(sid)
        time.sleep(0.5)  # a stalls: its lease expires
        assert b.resume(sid).frames_processed == 1
        same(b.process(sid, frames[1]).result, reference[1])
        assert b._writer.flush(sid)
        held = b.store.acquire(sid, "b", 5.0)  # b streams the session now
        # a wakes up with its stale copy: it may not step it while b holds the session
        with pytest.raises(SessionElsewhereError, match="held by replica 'b'"):
            a.process(sid, frames[2])
        assert len(a) == 0
        b.store.release(sid, held)
        # once b lets go, a continues from what b wrote, not from its own stale state
        same(a.process(sid, frames[2]).result, reference[2])
        assert a.get(sid).frames_processed == 3
    finally:
        a.stop()
        b.stop()


def test_sessions_of_other_owners_stay_hidden_across_replicas(make_store, runtime, seq):
    a = _replica(runtime, make_store(), "a")
    b = _replica(runtime, make_store(), "b")
    try:
        cam = seq.camera
        sid = a.create("room", cam.K, cam.width, cam.height, owner="key-1").session_id
        a.drain(5.0)
        with pytest.raises(SessionNotFoundError, match="unknown session"):
            b.resume(sid, owner="key-2")
        assert b.resume(sid, owner="key-1").session_id == sid
    finally:
        a.stop()
        b.stop()


def test_a_replica_with_other_weights_refuses_the_session_and_leaves_its_lease(make_store, runtime, seq):
    a = _replica(runtime, make_store(), "a")
    other = Runtime(runtime.maps, prior="map", threads=1)
    object.__setattr__(
        other,
        "identity",
        dataclasses.replace(
            runtime.identity, calibrator=dataclasses.replace(runtime.identity.calibrator, sha256="0" * 64)
        ),
    )
    b = _replica(other, make_store(), "b")
    c = _replica(runtime, make_store(), "c")
    try:
        sid = _create(a, seq)
        a.drain(5.0)
        with pytest.raises(IdentityMismatchError, match="calibrator"):
            b.resume(sid)
        assert len(b) == 0 and b.store.holder(sid) is None
        assert c.resume(sid).replica == "c"
    finally:
        for m in (a, b, c):
            m.stop()


def test_a_redis_restart_mid_route_loses_no_frame_and_the_state_is_written_again(
    tmp_path, runtime, seq, frames, reference, same
):
    r = fleet.redis_server(tmp_path)
    a = _replica(runtime, RedisStore(r.url), "a")
    try:
        sid = _create(a, seq)
        for i in range(3):
            same(a.process(sid, frames[i]).result, reference[i])
        r.restart()  # every key is gone
        for i in range(3, len(frames)):
            same(a.process(sid, frames[i]).result, reference[i])
        assert a._writer.flush(sid)
        stored = RedisStore(r.url).load(sid)
        assert stored is not None and stored.meta.frames_processed == len(frames)
        assert a.get(sid).durable_frames == len(frames)
    finally:
        a.stop()
        r.stop()
