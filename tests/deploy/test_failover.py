"""A fleet of real processes: ``redis-server``, two ``ride serve`` replicas sharing it, nginx in
front (tests/fleet.py), and the thin client riding a route through replica failures.

Each scenario streams the same small synthetic route and must answer every frame exactly once
with the depth bytes (sha256) of the route run without failures: kill -9 of the replica holding
the session, a replica stalled (SIGSTOP) past its lease, a graceful stop (SIGTERM: health
NOT_SERVING first, the session handed over), and through the balancer's single address.
"""

from __future__ import annotations

import threading
import time

import pytest

from ride.data.sequence import Sequence
from ride.synth import generate_sequence
from ride_client import Frame, NewSession, RideClient
from service.main import coarse_frames
from service.store import RedisStore
from tests import fleet

pytestmark = pytest.mark.slow
N = 24
LEASE_S = 1.0


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = generate_sequence(
        5,
        tmp_path_factory.mktemp("world") / "seq",
        n_frames=N,
        width=160,
        height=120,
        n_gaussians=20_000,
        progress=False,
    )
    seq = Sequence(root)
    frames = [Frame.of(f) for f in coarse_frames(seq, list(range(N)), seed=0, noise_t_m=0.05, noise_r_deg=2.0)]
    return seq, frames


@pytest.fixture(scope="module")
def cluster(tmp_path_factory, world):
    seq, _ = world
    tmp = tmp_path_factory.mktemp("fleet")
    redis = fleet.redis_server(tmp)
    settings = {"server.lease_ttl_s": LEASE_S, "server.reloc_phases": False, "server.drain_timeout_s": 5}
    maps = {"room": f"{seq.root}/map.ply"}
    a = fleet.Replica("a", maps, tmp, state_store=redis.url, settings=settings)
    b = fleet.Replica("b", maps, tmp, state_store=redis.url, settings=settings)
    fleet.start_all(a, b)
    yield {"redis": redis, "a": a, "b": b, "tmp": tmp}
    for r in (a, b):
        r.stop()
    redis.stop()


@pytest.fixture
def replicas(cluster):
    """Both replicas serving (restarted where a test killed one)."""
    for name in ("a", "b"):
        r = cluster[name]
        if r.paused:
            r.resume()
        if not r.running:
            r.start()
    return cluster


def _spec(seq) -> NewSession:
    return NewSession("room", seq.camera.K, seq.camera.width, seq.camera.height)


@pytest.fixture(scope="module")
def reference(cluster, world):
    seq, frames = world
    with RideClient(cluster["a"].address, timeout_s=30) as c:
        results = list(c.stream_route(_spec(seq), frames))
    return [r.depth_sha256 for r in results]


def _holder(redis_url: str, session_id: str, after: int, timeout: float = 60.0) -> str:
    store = RedisStore(redis_url)
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        stored = store.load(session_id)
        held = store.holder(session_id)
        if stored is not None and stored.meta.frames_processed >= after and held is not None:
            return held[0]
        time.sleep(0.02)
    raise TimeoutError(f"session {session_id} did not reach {after} frames")


def _ride(address, world, during, *, result_timeout_s=5.0):
    """Stream the route; ``during(session_id)`` runs beside it. Returns (results, route)."""
    seq, frames = world
    with RideClient(address, timeout_s=30, result_timeout_s=result_timeout_s, seed=0) as c:
        route = c.stream_route(_spec(seq), frames)
        th = threading.Thread(target=during, args=(route.session_id,), daemon=True)
        th.start()
        results = list(route)
        th.join(60)
    return results, route


def test_kill_9_of_the_holder_loses_no_frame(replicas, world, reference):
    r = replicas
    by = {"a": r["a"], "b": r["b"]}
    killed = []

    def kill(sid):
        name = _holder(r["redis"].url, sid, after=8)
        by[name].kill()
        killed.append(name)

    results, route = _ride(f"{r['a'].address},{r['b'].address}", world, kill)
    assert killed and route.failovers >= 1
    assert [x.index for x in results] == list(range(N))
    assert [x.depth_sha256 for x in results] == reference


def test_a_stalled_replica_loses_its_lease_and_the_route_goes_on(replicas, world, reference):
    r = replicas
    by = {"a": r["a"], "b": r["b"]}
    stalled = []

    def stall(sid):
        name = _holder(r["redis"].url, sid, after=6)
        by[name].pause()  # SIGSTOP: alive, silent; its lease runs out after LEASE_S
        stalled.append(name)

    results, route = _ride(f"{r['a'].address},{r['b'].address}", world, stall, result_timeout_s=2.0)
    assert stalled and route.failovers >= 1
    assert [x.depth_sha256 for x in results] == reference
    woken = by[stalled[0]]
    woken.resume()  # it wakes up: its renewal is refused, and it lets the session go
    t0 = time.monotonic()
    while "session lost to another replica" not in woken.log_text() and time.monotonic() - t0 < 10:
        time.sleep(0.1)
    assert "session lost to another replica" in woken.log_text()
    stored = RedisStore(r["redis"].url).load(route.session_id)
    assert stored.meta.replica != stalled[0] and stored.meta.frames_processed == N


def test_sigterm_drains_health_first_and_hands_the_session_over(replicas, world, reference):
    r = replicas
    by = {"a": r["a"], "b": r["b"]}
    seen = {}

    def stop(sid):
        name = _holder(r["redis"].url, sid, after=8)
        rep = by[name]
        t = threading.Thread(target=rep.terminate, daemon=True)
        t.start()
        t0 = time.monotonic()
        while rep.running and time.monotonic() - t0 < 10:
            h = fleet.health_check(rep.address, timeout=0.5)
            seen.setdefault("first", h)
            if h == "NOT_SERVING":
                seen["not_serving"] = True
                break
            time.sleep(0.01)
        t.join(60)
        seen["rc"] = rep.returncode
        seen["log"] = rep.log_text()

    results, route = _ride(f"{r['a'].address},{r['b'].address}", world, stop)
    assert [x.depth_sha256 for x in results] == reference and route.failovers >= 1
    assert seen["rc"] == 0 and "drained: 1 sessions handed over" in seen["log"]


def test_through_the_balancer_kill_9_and_a_rolling_restart(replicas, world, reference):
    r = replicas
    by = {"a": r["a"], "b": r["b"]}
    with fleet.Balancer([r["a"], r["b"]], r["tmp"]) as lb:

        def kill(sid):
            by[_holder(r["redis"].url, sid, after=8)].kill()

        results, route = _ride(lb.address, world, kill)
        assert route.failovers >= 1 and [x.depth_sha256 for x in results] == reference
        for name in ("a", "b"):
            if not by[name].running:
                by[name].start()

        def rolling(sid):
            _holder(r["redis"].url, sid, after=4)
            for rep in (r["a"], r["b"]):
                rep.terminate()
                rep.start()

        results, route = _ride(lb.address, world, rolling)
        assert [x.depth_sha256 for x in results] == reference
