"""ride_client against a real in-process server: a route's results equal the runtime's own, and a
connection cut mid-route (a TCP proxy in front of the live replica), a dead endpoint in the list
or a result deadline passing lead to a resume that delivers every frame's result exactly once,
with the depth bytes of an uninterrupted run.

Tests marked ``needs_replay`` need the server to answer a re-sent, already processed frame from
a kept state (FrameResult.replayed / durable_frames): they skip, saying so, against a server that
does not fill ``durable_frames``."""

from __future__ import annotations

import asyncio
import socket
import threading

import pytest

from ride_client import Frame, RemoteError, RideClient, SessionLostError
from ride_client.aio import AsyncRideClient


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _server_replays(server, new_session, frame: Frame) -> bool:
    """Whether the server reports durable_frames (and so replays re-sent frames)."""
    with RideClient(f"127.0.0.1:{server.port}") as c:
        route = c.stream_route(new_session, [frame])
        res = list(route)
        c.close_session(route.session_id)
    return res[0].durable_frames > 0


@pytest.fixture
def needs_replay(ride_server, new_session, route_frames):
    if not _server_replays(ride_server, new_session, route_frames[0]):
        pytest.skip("the server does not fill FrameResult.durable_frames / replay re-sent frames yet")


def test_route_equals_the_runtime_and_counts(ride_server, new_session, route_frames, reference_sha):
    with RideClient([f"127.0.0.1:{ride_server.port}"], timeout_s=10) as c:
        route = c.stream_route(new_session, route_frames)
        results = list(route)
        info = c.get_session(route.session_id)
        c.close_session(route.session_id)
    assert [r.index for r in results] == list(range(len(route_frames)))
    assert [r.timestamp_ns for r in results] == [f.timestamp_ns for f in route_frames]
    assert [r.depth_sha256 for r in results] == reference_sha  # the float32 bytes as the runtime made them
    assert all(r.depth.shape == (120, 160) and r.valid.shape == (120, 160) for r in results)
    assert route.failovers == 0 and c.frames_sent == len(route_frames) and c.resends == 0
    assert info.frames_processed == len(route_frames) and info.status == "ACTIVE"


def test_cut_connection_mid_route_resumes_exactly_once(proxy, new_session, route_frames, reference_sha):
    """The path to the replica breaks twice (after results 2 and 6); the client reconnects to
    the same replica, resumes and re-sends what it must."""
    with RideClient(f"127.0.0.1:{proxy.port}", result_timeout_s=10, seed=0) as c:
        route = c.stream_route(new_session, route_frames)
        got = []
        for r in route:
            got.append(r)
            if r.index in (2, 6):
                proxy.cut()
        c.close_session(route.session_id)
    assert [r.index for r in got] == list(range(len(route_frames)))
    assert [r.depth_sha256 for r in got] == reference_sha
    assert route.failovers == 2 and c.failovers == 2 and proxy.connections >= 3
    assert c.frames_sent == len(route_frames) + c.resends


def test_dead_endpoint_in_the_list_is_skipped(proxy, new_session, route_frames, reference_sha):
    """Endpoints [nothing listening, the replica]: creation moves on to the live one; after a cut
    the next endpoint refuses and the client comes back round to the live one."""
    dead = f"127.0.0.1:{_free_port()}"
    with RideClient(f"{dead},127.0.0.1:{proxy.port}", reconnect_timeout_s=20, seed=1) as c:
        route = c.stream_route(new_session, route_frames)
        got = []
        for r in route:
            got.append(r.depth_sha256)
            if r.index == 4:
                proxy.cut()
        c.close_session(route.session_id)
    assert got == reference_sha and route.failovers >= 1


def test_unknown_session_is_lost(ride_server, route_frames):
    with RideClient(f"127.0.0.1:{ride_server.port}") as c, pytest.raises(SessionLostError) as e:
        c.stream_route("no-such-session", route_frames)
    assert e.value.code == "NOT_FOUND"


def test_closed_session_ends_the_route(proxy, new_session, route_frames):
    """A session closed while its route runs is not resumed: the route raises."""
    with RideClient(f"127.0.0.1:{proxy.port}") as c:
        route = c.stream_route(new_session, route_frames)
        with pytest.raises(RemoteError) as e:
            for r in route:
                if r.index == 1:
                    c.close_session(route.session_id)
                    proxy.cut()
    assert e.value.code in ("FAILED_PRECONDITION", "NOT_FOUND")


def test_stream_route_continues_an_existing_session(ride_server, new_session, route_frames, reference_sha):
    """By id: the session is resumed and numbered from its frames_processed on."""
    with RideClient(f"127.0.0.1:{ride_server.port}") as c:
        first = c.stream_route(new_session, route_frames[:4])
        a = list(first)
        b = list(c.stream_route(first.session_id, route_frames[4:]))
        c.close_session(first.session_id)
    assert [r.index for r in a + b] == list(range(len(route_frames)))
    assert [r.depth_sha256 for r in a + b] == reference_sha


def test_answer_lost_after_the_step_is_replayed(
    needs_replay, gated_server, proxy_to, new_session, route_frames, reference_sha
):
    """The connection breaks while frame 3 is being stepped: the step completes, the state holds
    4 frames, the client has 3 results. Frame 3 is re-sent and answered again (replayed, or
    stepped if the resume came first), with the depth of an uninterrupted run; every index once."""
    g = gated_server.gated
    g.hold_step = 4
    p = proxy_to(gated_server.port)
    with RideClient(f"127.0.0.1:{p.port}", result_timeout_s=20) as c:
        route = c.stream_route(new_session, route_frames)
        got = []
        for r in route:
            got.append(r)
            if r.index == 2:
                g.wait_entered(4)
                p.cut()
                threading.Timer(0.2, g.gate.set).start()
        c.close_session(route.session_id)
    assert [r.index for r in got] == list(range(len(route_frames)))
    assert [r.depth_sha256 for r in got] == reference_sha
    assert route.failovers >= 1 and route.resends >= 1 and route.route.replayed >= 1


def test_result_deadline_triggers_failover(needs_replay, gated_server, new_session, route_frames, reference_sha):
    """Frame 3's step takes 2 s, past the 0.5 s result deadline: the client gives the stream up,
    resumes and re-sends; once the step is done the route goes on, each result once."""
    g = gated_server.gated
    g.hold_step = 4
    with RideClient(f"127.0.0.1:{gated_server.port}", result_timeout_s=0.5, reconnect_timeout_s=30) as c:
        route = c.stream_route(new_session, route_frames)
        got = []
        for r in route:
            got.append(r)
            if r.index == 2:
                threading.Timer(2.0, g.gate.set).start()
        c.close_session(route.session_id)
    assert [r.depth_sha256 for r in got] == reference_sha
    assert route.failovers >= 1 and route.resends >= 1 and route.route.replayed >= 1


def test_aio_route_through_a_cut(proxy, new_session, route_frames, reference_sha):
    async def main():
        async with AsyncRideClient([f"127.0.0.1:{proxy.port}"], result_timeout_s=10) as c:
            route = await c.stream_route(new_session, route_frames)
            got = []
            async for r in route:
                got.append(r)
                if r.index == 3:
                    proxy.cut()
            await c.close_session(route.session_id)
            return route, got

    route, got = asyncio.run(main())
    assert [r.index for r in got] == list(range(len(route_frames)))
    assert [r.depth_sha256 for r in got] == reference_sha
    assert route.failovers == 1


def test_api_key_travels_and_a_missing_one_is_not_retried(client_runtime, new_session, route_frames, reference_sha):
    import ride_client.client
    from service.auth import API_KEY_HEADER
    from service.grpc_server import ServerSettings, serve

    assert ride_client.client.API_KEY_HEADER == API_KEY_HEADER
    key = "client-test-key-0123"
    srv = serve(client_runtime, port=0, settings=ServerSettings(api_keys=(key,), warmup=False, reloc_phases=False))
    try:
        with RideClient(f"127.0.0.1:{srv.port}", api_key=key) as c:
            route = c.stream_route(new_session, route_frames[:2])
            assert [r.depth_sha256 for r in route] == reference_sha[:2]
        with RideClient(f"127.0.0.1:{srv.port}", reconnect_timeout_s=30) as c, pytest.raises(RemoteError) as e:
            c.stream_route(new_session, route_frames[:2])
        assert e.value.code == "UNAUTHENTICATED" and c.failovers == 0
    finally:
        srv.stop(grace_s=1)
