"""The real gRPC server with more idle streams than ``server.max_streams``: every stream past the
cap is answered RESOURCE_EXHAUSTED at once, and health checks, CreateSession and GetServerStats
still answer within a short deadline (the handler pool has room beyond the open streams). A
stream that goes away frees its slot."""

from __future__ import annotations

import threading
import time

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from ride.config import UNARY_RESERVE
from ride_client._gen import ride_pb2 as pb
from ride_client._gen.ride_pb2_grpc import RideStub as pb_stub
from service.client import RideClient
from service.grpc_server import ServerSettings, serve
from service.wire import camera_from_K, frame_to_proto

MAX_STREAMS = 3
DEADLINE_S = 3.0


@pytest.fixture(scope="module")
def server(runtime):
    settings = ServerSettings(max_sessions=2, max_queued_frames=2, max_streams=MAX_STREAMS, warmup=False)
    srv = serve(runtime, port=0, settings=settings)
    yield srv
    srv.stop(grace_s=1)


def _wait(pred, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def test_pool_defaults_leave_room_beyond_the_streams():
    s = ServerSettings()
    assert s.stream_limit == 2 * s.max_sessions and s.step_limit >= 1
    assert s.handler_threads == s.stream_limit + s.max_sessions * (s.max_queued_frames + 1) + UNARY_RESERVE
    assert ServerSettings(max_streams=5, max_workers=6).handler_threads == 6
    with pytest.raises(ValueError, match="must exceed max_streams"):
        ServerSettings(max_streams=5, max_workers=5)


def test_idle_streams_past_the_cap_are_refused_and_unary_calls_still_answer(server, seq, frames):
    address = f"127.0.0.1:{server.port}"
    stop = threading.Event()

    def idle():  # a client that opens a stream and never sends a frame
        stop.wait(60)
        return
        yield

    channels = [grpc.insecure_channel(address) for _ in range(MAX_STREAMS + 4)]
    try:
        open_calls = [pb_stub(ch).StreamFrames(idle()) for ch in channels[:MAX_STREAMS]]
        _wait(lambda: server.servicer.streams_open == MAX_STREAMS)
        for ch in channels[MAX_STREAMS:]:  # each one past the cap: refused right away
            t0 = time.monotonic()
            with pytest.raises(grpc.RpcError) as e:
                next(pb_stub(ch).StreamFrames(idle(), timeout=DEADLINE_S))
            assert e.value.code() is grpc.StatusCode.RESOURCE_EXHAUSTED, e.value
            assert f"max_streams={MAX_STREAMS}" in e.value.details()
            assert "retry-after-ms" in dict(e.value.trailing_metadata() or ())
            assert time.monotonic() - t0 < DEADLINE_S
        assert server.servicer.streams_open == MAX_STREAMS

        with grpc.insecure_channel(address) as ch:
            health = health_pb2_grpc.HealthStub(ch)
            for name in ("", "ride.v1.Ride"):
                r = health.Check(health_pb2.HealthCheckRequest(service=name), timeout=DEADLINE_S)
                assert r.status == health_pb2.HealthCheckResponse.SERVING
            cam = seq.camera
            info = pb_stub(ch).CreateSession(
                pb.CreateSessionRequest(map_id="room", camera=camera_from_K(cam.K, cam.width, cam.height)),
                timeout=DEADLINE_S,
            )
            stats = pb_stub(ch).GetServerStats(pb.GetServerStatsRequest(), timeout=DEADLINE_S)
            assert stats.sessions_live == 1
            result = pb_stub(ch).ProcessFrame(frame_to_proto(info.session_id, frames[0]), timeout=60)
            assert result.index == 0 and "queue" in result.timings_ms

            open_calls[0].cancel()  # a stream that goes away frees its slot
            _wait(lambda: server.servicer.streams_open == MAX_STREAMS - 1)
            with RideClient(address) as c:
                got = list(c.stream_frames(info.session_id, frames[1:3]))
                assert [r.index for r in got] == [1, 2]
                c.close_session(info.session_id)
    finally:
        stop.set()
        for ch in channels:
            ch.close()
    _wait(lambda: server.servicer.streams_open == 0)
