"""tests/fleet.py itself: Redis starts, answers PING and restarts on its port; nginx renders the
balancer template and passes gRPC health checks to two real ``ride serve`` replicas (memory
store), on to the other one when a replica is killed or stalled; a replica restarts on its port.
Skips naming the Debian package when redis-server or nginx is missing."""

from __future__ import annotations

import time

import pytest

from tests.fleet import Balancer, Replica, find_program, redis_server, render_template, start_all, synth_map

pytest.importorskip("grpc_health.v1", reason="the serve extra (grpcio-health-checking) is not installed")


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    return synth_map(tmp_path_factory.mktemp("fleet") / "world")


def test_redis_answers_ping_and_restarts_empty_on_the_same_port(tmp_path):
    r = redis_server(tmp_path)
    try:
        assert r.running and r.ping() and r.url == f"redis://127.0.0.1:{r.port}/0"
        with r.client() as c:
            c.set("ride:probe", b"1")
            assert c.get("ride:probe") == b"1"
        port, pid = r.port, r.pid
        r.restart()
        assert r.port == port and r.pid != pid and r.ping()
        with r.client() as c:
            assert c.get("ride:probe") is None  # no persistence: a restart loses every key
        r.kill()
        assert not r.running and not r.ping()
        r.start()
        assert r.ping()
    finally:
        r.stop()
    assert not r.ping()


def test_template_placeholders_are_all_filled():
    from tests.fleet import NGINX_TEMPLATE

    with pytest.raises(KeyError, match="UPSTREAMS"):
        render_template(NGINX_TEMPLATE.read_text(), {"LISTEN_PORT": 1, "HTTP_LISTEN_PORT": 2, "HTTP_UPSTREAMS": ""})
    text = render_template("a ${X} $host ${Y}", {"X": "1", "Y": "2"})
    assert text == "a 1 $host 2"  # nginx's own variables stay


def test_balancer_passes_health_checks_on_when_a_replica_dies_or_stalls(tmp_path, room):
    find_program("nginx", "nginx")
    a, b = Replica("a", {"room": room}, tmp_path), Replica("b", {"room": room}, tmp_path)
    lb = Balancer([a, b], tmp_path)
    try:
        start_all(a, b)
        assert a.health() == b.health() == "SERVING" and a.grpc_port != b.grpc_port
        check = lb.check()
        assert check.returncode == 0, check.stderr
        lb.start()
        for _ in range(4):
            assert lb.health() == "SERVING"
            assert lb.health("") == "SERVING"
        used = lb.upstreams_used("/grpc.health.v1.Health/Check")
        assert set(used) == {a.address, b.address}, used  # calls are balanced over both

        # a crash: connection refused, nginx passes the call to the other replica
        a.kill()
        assert a.returncode == -9 and b.running
        n = len(lb.upstreams_used())
        assert all(lb.health() == "SERVING" for _ in range(6))
        assert {u.split(",")[-1] for u in lb.upstreams_used()[n:]} == {b.address}

        # a restart on the same port, then a stalled replica (SIGSTOP): a check that reaches it
        # fails after 3 s (UNAVAILABLE, not retried: the body went out), nginx leaves it out
        # for its fail_timeout, and the next checks reach the replica that answers
        port = a.grpc_port
        a.start()
        assert a.grpc_port == port and a.starts == 2 and a.health() == "SERVING"
        time.sleep(2.5)  # a's fail_timeout (2 s) after the kill runs out
        b.pause()
        t0 = time.monotonic()
        statuses = [lb.health(timeout=10) for _ in range(3)]
        assert statuses.count("UNAVAILABLE") <= 1 and statuses[1:] == ["SERVING"] * 2, statuses
        assert time.monotonic() - t0 < 8
        assert b.health(timeout=1) == "DEADLINE_EXCEEDED"
        b.resume()
        assert b.health() == "SERVING"

        # the graceful stop: SIGTERM, exit 0
        assert b.terminate() == 0 and not b.running
        assert lb.health() == "SERVING"
    finally:
        lb.stop()
        for r in (a, b):
            r.stop()  # a paused replica is resumed first
    assert "health SERVING" in a.log_text() and a.log_path.parent.name == "replica-a"
