"""The real gRPC server in-process on a free port over a real Runtime: results identical to
``runtime.step``, ordering, limits with retry hints, eviction, snapshot/resume, bad input,
a cancelled stream, health, reflection and the generated code."""

from __future__ import annotations

import shutil
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase

from ride_client._gen import ride_pb2 as pb
from service import gen_proto
from service.client import RemoteError, RideClient
from service.codec import DepthEncoding, encode_image
from service.grpc_server import ServerSettings, serve
from service.sessions import FramePolicy, SessionOptions, SessionStatus
from service.wire import frame_to_proto

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def server(runtime):
    # every session at relocalization phase 0, as the local reference route (Runtime.new_session)
    srv = serve(runtime, port=0, settings=ServerSettings(max_sessions=8, max_queued_frames=4, reloc_phases=False))
    yield srv
    srv.stop(grace_s=1)


@pytest.fixture
def client(server):
    with RideClient(f"127.0.0.1:{server.port}") as c:
        yield c


@pytest.fixture
def gated_server(gated, clock):
    srv = serve(
        lambda: gated,
        port=0,
        clock=clock,
        settings=ServerSettings(max_sessions=2, max_queued_frames=3, idle_timeout_s=30, warmup=False),
    )
    yield srv
    gated.gate.set()
    srv.stop(grace_s=1)


def _session(client, seq, **kw) -> str:
    cam = seq.camera
    return client.create_session("room", cam.K, cam.width, cam.height, **kw).session_id


def _code(e: pytest.ExceptionInfo) -> str:
    return e.value.code


def test_stream_equals_direct_steps_in_order(client, seq, frames, reference, same):
    sid = _session(client, seq)
    results = list(client.stream_frames(sid, frames))
    assert [r.index for r in results] == list(range(len(frames)))
    assert [r.timestamp_ns for r in results] == [f.timestamp_ns for f in frames]
    for r, ref in zip(results, reference):
        same(r, ref)
        assert r.dropped_before == 0 and r.timings_ms.keys() == ref.timings_ms.keys() | {"queue"}
        assert r.timings_ms["queue"] >= 0 and r.relocalized == ref.relocalized and r.pose_source == ref.pose_source
        assert r.cpu_ms.keys() == ref.cpu_ms.keys()
    assert results[-1].quality is not None and results[-1].quality.covariance.shape == (6, 6)
    assert np.array_equal(results[-1].quality.covariance, reference[-1].quality.covariance)
    info = client.get_session(sid)
    assert info.frames_processed == len(frames) and info.status is SessionStatus.ACTIVE
    client.close_session(sid)


def test_process_frame_png_and_uint16_mm(client, seq, frames, reference, same):
    sid = _session(client, seq)
    same(client.process_frame(sid, frames[0]), reference[0])
    same(client.process_frame(sid, frames[1], image_format="png"), reference[1])  # PNG is lossless
    mm = _session(client, seq, options=SessionOptions(FramePolicy.PROCESS_ALL, DepthEncoding.UINT16_MM))
    client.process_frame(mm, frames[0])
    r = client.process_frame(mm, frames[1])
    ref = reference[1]
    assert r.depth.dtype == np.float32 and np.array_equal(r.valid, ref.valid)
    assert np.abs(r.depth - ref.depth).max() <= 0.0005 + 1e-6  # rounded to the millimetre
    assert (r.depth[~r.valid] == 0).all()


def test_list_maps_and_health_and_reflection(client, server):
    maps = client.list_maps()
    assert [m.map_id for m in maps] == ["room"] and maps[0].n_gaussians > 1000
    health = health_pb2_grpc.HealthStub(client.channel)
    for name in ("", "ride.v1.Ride"):
        assert (
            health.Check(health_pb2.HealthCheckRequest(service=name)).status == health_pb2.HealthCheckResponse.SERVING
        )
    services = ProtoReflectionDescriptorDatabase(client.channel).get_services()
    assert "ride.v1.Ride" in services and "grpc.health.v1.Health" in services
    desc = ProtoReflectionDescriptorDatabase(client.channel).FindFileContainingSymbol("ride.v1.Ride")
    assert desc.name == "ride/v1/ride.proto"


def test_session_cap_is_resource_exhausted_with_retry_after(gated_server, seq, clock):
    with RideClient(f"127.0.0.1:{gated_server.port}") as c:
        _session(c, seq)
        clock.t += 10
        _session(c, seq)
        with pytest.raises(RemoteError) as e:
            _session(c, seq)
    assert _code(e) == "RESOURCE_EXHAUSTED" and "max_sessions=2" in e.value.details
    assert e.value.retry_after_ms == 20_000  # the first session is evicted 30 s after its last use


def test_queue_cap_is_resource_exhausted_with_retry_after(gated_server, gated, seq, frames, reference, same):
    with RideClient(f"127.0.0.1:{gated_server.port}") as c:
        sid = _session(c, seq)
        c.process_frame(sid, frames[0])
        gated.gate.clear()
        boxes: list[dict] = []

        def send(f):
            box: dict = {}
            boxes.append(box)
            t = threading.Thread(target=lambda: box.update(r=c.process_frame(sid, f)), daemon=True)
            t.start()
            return t

        threads = [send(frames[1])]
        gated.wait_entered(2)
        for k, f in enumerate(frames[2:5], 1):  # one at a time: the queue keeps arrival order
            threads.append(send(f))
            while c.get_session(sid).queued_frames < k:
                time.sleep(0.01)
        with pytest.raises(RemoteError) as e:
            c.process_frame(sid, frames[5])
        assert _code(e) == "RESOURCE_EXHAUSTED" and "max_queued_frames=3" in e.value.details
        assert e.value.retry_after_ms is not None and e.value.retry_after_ms > 0
        gated.gate.set()
        for t in threads:
            t.join(60)
        for box, ref in zip(boxes, reference[1:5]):
            same(box["r"], ref)


def test_drop_stale_stream_reports_dropped_frames(gated_server, gated, seq, frames):
    with RideClient(f"127.0.0.1:{gated_server.port}") as c:
        sid = _session(c, seq, options=SessionOptions(FramePolicy.DROP_STALE, DepthEncoding.FLOAT32_M))
        first_answered = threading.Event()

        def wait_until(pred):
            deadline = time.monotonic() + 30
            while not pred(c.get_session(sid)) and time.monotonic() < deadline:
                time.sleep(0.01)

        def requests():
            yield frame_to_proto(sid, frames[0])
            first_answered.wait(30)
            gated.gate.clear()
            yield frame_to_proto(sid, frames[1])
            gated.wait_entered(2)  # frame 1 is in its step
            yield frame_to_proto(sid, frames[2])
            wait_until(lambda i: i.queued_frames == 1)
            yield frame_to_proto(sid, frames[3])  # drops frame 2
            wait_until(lambda i: i.frames_dropped == 1)
            gated.gate.set()

        got = []
        for m in c.stub.StreamFrames(requests()):
            got.append(m)
            first_answered.set()
    assert [(m.index, m.timestamp_ns, m.dropped_before) for m in got] == [
        (0, frames[0].timestamp_ns, 0),
        (1, frames[1].timestamp_ns, 0),
        (2, frames[3].timestamp_ns, 1),
    ]


def test_idle_eviction_is_not_found(gated_server, seq, frames, clock):
    with RideClient(f"127.0.0.1:{gated_server.port}") as c:
        sid = _session(c, seq)
        clock.t += 31
        with pytest.raises(RemoteError) as e:
            c.process_frame(sid, frames[0])
    assert _code(e) == "NOT_FOUND" and "evicted after 30 s idle" in e.value.details


def test_snapshot_close_resume_gives_identical_results(client, seq, frames, reference, same):
    sid = _session(client, seq)
    list(client.stream_frames(sid, frames[:3]))
    snap = client.snapshot(sid)
    client.close_session(sid)
    assert snap.frames_processed == 3
    info = client.resume(state=snap.state)
    assert info.session_id != sid and info.frames_processed == 3
    for r, ref in zip(client.stream_frames(info.session_id, frames[3:]), reference[3:]):
        same(r, ref)


def _bad_frames(frames, seq):
    """(name, wire frame builder, status code, message part) — each wrong in one way."""
    f = frames[1]
    tilted = f.T_cw_coarse.copy()
    tilted[0, 0] *= 1.1
    small = encode_image(f.image[:60, :80], "png")
    return [
        (
            "undecodable",
            lambda s: pb.Frame(
                session_id=s, encoded=b"\x89PNG garbage", T_cw_coarse=f.T_cw_coarse.ravel(), timestamp_ns=f.timestamp_ns
            ),
            "INVALID_ARGUMENT",
            "not a decodable",
        ),
        (
            "truncated raw",
            lambda s: pb.Frame(
                session_id=s,
                raw=pb.RawImage(rgb=f.image.tobytes()[:-5], width=160, height=120),
                T_cw_coarse=f.T_cw_coarse.ravel(),
                timestamp_ns=f.timestamp_ns,
            ),
            "INVALID_ARGUMENT",
            "160x120 RGB needs 57600",
        ),
        (
            "wrong size",
            lambda s: pb.Frame(
                session_id=s, encoded=small, T_cw_coarse=f.T_cw_coarse.ravel(), timestamp_ns=f.timestamp_ns
            ),
            "INVALID_ARGUMENT",
            "session's frames are 160x120",
        ),
        (
            "nan pose",
            lambda s: frame_to_proto(s, replace(f, T_cw_coarse=np.full((4, 4), np.nan))),
            "INVALID_ARGUMENT",
            "non-finite",
        ),
        (
            "15 pose values",
            lambda s: pb.Frame(
                session_id=s, raw=frame_to_proto(s, f).raw, T_cw_coarse=[0.0] * 15, timestamp_ns=f.timestamp_ns
            ),
            "INVALID_ARGUMENT",
            "16 values",
        ),
        (
            "non-orthonormal",
            lambda s: frame_to_proto(s, replace(f, T_cw_coarse=tilted)),
            "INVALID_ARGUMENT",
            "not orthonormal",
        ),
        (
            "time backwards",
            lambda s: frame_to_proto(s, replace(f, timestamp_ns=frames[0].timestamp_ns - 1)),
            "INVALID_ARGUMENT",
            "does not increase",
        ),
        (
            "no image",
            lambda s: pb.Frame(session_id=s, T_cw_coarse=f.T_cw_coarse.ravel(), timestamp_ns=1),
            "INVALID_ARGUMENT",
            "no image",
        ),
        ("unknown session", lambda s: frame_to_proto("feedbeef", f), "NOT_FOUND", "unknown session 'feedbeef'"),
    ]


def test_bad_input_gets_its_status_and_loses_nothing(client, seq, frames, reference, same):
    sid = _session(client, seq)
    same(client.process_frame(sid, frames[0]), reference[0])
    for name, build, code, msg in _bad_frames(frames, seq):
        with pytest.raises(grpc.RpcError) as e:
            client.stub.ProcessFrame(build(sid), timeout=30)
        assert (e.value.code().name, name) == (code, name) and msg in e.value.details(), e.value.details()
        with pytest.raises(grpc.RpcError) as e:  # the same frame as a stream's first
            list(client.stub.StreamFrames(iter([build(sid)]), timeout=30))
        assert (e.value.code().name, name) == (code, name) and msg in e.value.details(), e.value.details()
    for r, ref in zip(client.stream_frames(sid, frames[1:4]), reference[1:4]):
        same(r, ref)


def test_bad_frame_in_a_stream_ends_it_after_the_good_ones(client, seq, frames, reference, same):
    sid = _session(client, seq)
    good = frame_to_proto(sid, frames[0])
    bad = pb.Frame(
        session_id=sid,
        encoded=b"not an image",
        T_cw_coarse=frames[1].T_cw_coarse.ravel(),
        timestamp_ns=frames[1].timestamp_ns,
    )
    call = client.stub.StreamFrames(iter([good, bad, frame_to_proto(sid, frames[1])]))
    got = []
    with pytest.raises(grpc.RpcError) as e:
        for m in call:
            got.append(m)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "not a decodable" in e.value.details()
    assert [m.index for m in got] == [0]
    info = client.get_session(sid)
    assert info.status is SessionStatus.ACTIVE and info.frames_processed == 1 and info.queued_frames == 0
    for r, ref in zip(client.stream_frames(sid, frames[1:3]), reference[1:3]):
        same(r, ref)


def test_oversized_message_is_refused_and_the_session_unharmed(server, seq, frames, reference, same):
    with RideClient(f"127.0.0.1:{server.port}", max_message_bytes=64 * 2**20) as c:
        sid = _session(c, seq)
        big = pb.Frame(
            session_id=sid,
            raw=pb.RawImage(rgb=bytes(17 * 2**20), width=1, height=1),
            T_cw_coarse=frames[0].T_cw_coarse.ravel(),
            timestamp_ns=frames[0].timestamp_ns,
        )
        with pytest.raises(grpc.RpcError) as e:
            c.stub.ProcessFrame(big, timeout=30)
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        same(c.process_frame(sid, frames[0]), reference[0])


def test_unknown_map_bad_camera_and_frame_after_close(client, seq, frames):
    cam = seq.camera
    with pytest.raises(RemoteError) as e:
        client.create_session("nope", cam.K, cam.width, cam.height)
    assert _code(e) == "NOT_FOUND" and "unknown map 'nope'" in e.value.details
    K = cam.K.copy()
    K[0, 2] = 500.0
    with pytest.raises(RemoteError) as e:
        client.create_session("room", K, cam.width, cam.height)
    assert _code(e) == "INVALID_ARGUMENT" and "principal point" in e.value.details
    sid = _session(client, seq)
    client.close_session(sid)
    with pytest.raises(RemoteError) as e:
        client.process_frame(sid, frames[0])
    assert _code(e) == "FAILED_PRECONDITION" and "was closed" in e.value.details
    with pytest.raises(RemoteError) as e:
        list(client.stream_frames(sid, frames[:1]))
    assert _code(e) == "FAILED_PRECONDITION"


def test_cancelled_stream_detaches_and_the_session_resumes_identically(
    gated_server, gated, seq, frames, reference, same
):
    with RideClient(f"127.0.0.1:{gated_server.port}") as c:
        sid = _session(c, seq)
        first_answered = threading.Event()

        def requests():
            yield frame_to_proto(sid, frames[0])
            first_answered.wait(30)
            gated.gate.clear()
            for f in frames[1:4]:
                yield frame_to_proto(sid, f)
            time.sleep(60)  # keep the stream open until the client cancels it

        call = c.stub.StreamFrames(requests())
        first = next(call)
        assert first.index == 0
        first_answered.set()
        gated.wait_entered(2)  # frame 1 is in its step, 2 and 3 wait in the queue
        while c.get_session(sid).queued_frames < 2:
            time.sleep(0.01)
        call.cancel()
        deadline = time.monotonic() + 30
        while c.get_session(sid).status is not SessionStatus.DETACHED and time.monotonic() < deadline:
            time.sleep(0.01)
        info = c.get_session(sid)
        assert info.status is SessionStatus.DETACHED and info.queued_frames == 0
        gated.gate.set()
        while c.get_session(sid).frames_processed < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)
        assert gated.entered == 2 and c.get_session(sid).frames_processed == 2  # frames 2 and 3 never ran
        with pytest.raises(RemoteError) as e:
            c.process_frame(sid, frames[2])
        assert _code(e) == "FAILED_PRECONDITION" and "ResumeSession" in e.value.details
        assert c.resume(sid).status is SessionStatus.ACTIVE
        for r, ref in zip(c.stream_frames(sid, frames[2:5]), reference[2:5]):
            same(r, ref)


def test_generated_code_is_not_stale(tmp_path, monkeypatch):
    out = subprocess.run(
        [sys.executable, "-m", "service.gen_proto", "--check"], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    stale = tmp_path / "_gen"
    shutil.copytree(gen_proto.GEN_DIR, stale)
    (stale / "ride_pb2_grpc.py").write_text((stale / "ride_pb2_grpc.py").read_text() + "# edited\n")
    monkeypatch.setattr(gen_proto, "GEN_DIR", stale)
    assert gen_proto.check() == ["ride_pb2_grpc.py"]
