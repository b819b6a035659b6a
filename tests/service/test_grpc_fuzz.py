"""Fuzz-style bad input at every RPC of the real gRPC server: seeded random bytes sent as
serialized requests (a raw channel with identity serializers), truncated and bit-flipped valid
messages, and valid messages with junk field values (huge or zero sizes, wrong byte lengths, NaN
and non-rigid poses, timestamps going back). Each call must end with a proper status within its
deadline — never a hang, never INTERNAL — the server stays SERVING, leaks no session, still
shuts down promptly, and a session that saw junk between its frames, like a fresh one, gives the
direct results. (Bytes that are not the request message are INVALID_ARGUMENT: the server parses
requests itself, see service/grpc_server.py ``add_servicer``.)"""

from __future__ import annotations

import math
import struct

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from ride.errors import InvalidInputError
from ride_client._gen import ride_pb2 as pb
from service.client import RideClient
from service.codec import MAX_FRAME_SIDE_PX, decode_image, encode_image, image_header_size
from service.grpc_server import ServerSettings, serve
from service.wire import frame_to_proto

METHODS = {m.name: m for m in pb.DESCRIPTOR.services_by_name["Ride"].methods}
DEADLINE_S = 20.0
# What a bad request may be answered with; INTERNAL (a crash) or DEADLINE_EXCEEDED (a hang) never.
EXPECTED = {"INVALID_ARGUMENT", "NOT_FOUND", "FAILED_PRECONDITION", "RESOURCE_EXHAUSTED", "ABORTED"}


@pytest.fixture(scope="module")
def server(runtime):
    srv = serve(
        runtime,
        port=0,
        # every session at relocalization phase 0, as the local reference route
        settings=ServerSettings(
            max_sessions=6, max_queued_frames=4, warmup=False, max_message_mb=4.0, reloc_phases=False
        ),
    )
    yield srv
    # a stream whose first message did not parse once left its RPC unfinished and stop() hung
    srv.health.enter_graceful_shutdown()
    assert srv.server.stop(1).wait(30), "server did not shut down within 30 s"
    srv.manager.stop()


@pytest.fixture(scope="module")
def raw(server):
    ch = grpc.insecure_channel(f"127.0.0.1:{server.port}")
    yield ch
    ch.close()


def _call(raw: grpc.Channel, method: str, payloads: list[bytes]) -> str:
    """Send identity-serialized ``payloads`` to ``method``; the status name it ended with. A
    session that a mutated CreateSession happened to create is closed again."""
    path = f"/ride.v1.Ride/{method}"
    try:
        if METHODS[method].client_streaming:
            call = raw.stream_stream(path, request_serializer=None, response_deserializer=None)
            for _ in call(iter(payloads), timeout=DEADLINE_S):
                pass
        else:
            out = raw.unary_unary(path, request_serializer=None, response_deserializer=None)(
                payloads[0], timeout=DEADLINE_S
            )
            if method in ("CreateSession", "ResumeSession"):
                sid = pb.SessionInfo.FromString(out).session_id
                close = pb.CloseSessionRequest(session_id=sid).SerializeToString()
                raw.unary_unary("/ride.v1.Ride/CloseSession", request_serializer=None, response_deserializer=None)(
                    close, timeout=DEADLINE_S
                )
        return "OK"
    except grpc.RpcError as e:
        code = e.code().name
        assert code in EXPECTED, (method, code, e.details())
        assert e.details(), (method, code)  # a message says what was wrong
        return code


def _valid_messages(seq, frames, sid: str) -> dict[str, bytes]:
    cam = seq.camera
    camera = pb.CameraIntrinsics(
        fx=cam.K[0, 0], fy=cam.K[1, 1], cx=cam.K[0, 2], cy=cam.K[1, 2], width=cam.width, height=cam.height
    )
    frame = frame_to_proto(sid, frames[0], "raw").SerializeToString()
    return {
        "CreateSession": pb.CreateSessionRequest(map_id="room", camera=camera).SerializeToString(),
        "StreamFrames": frame,
        "ProcessFrame": frame,
        "GetSession": pb.GetSessionRequest(session_id=sid).SerializeToString(),
        "CloseSession": pb.CloseSessionRequest(session_id="no-such-session").SerializeToString(),
        "ListMaps": b"",
        "GetServerStats": b"",
        "SnapshotSession": pb.SnapshotSessionRequest(session_id=sid).SerializeToString(),
        "ResumeSession": pb.ResumeSessionRequest(state=b"RIDE" * 64).SerializeToString(),
    }


def _mutants(rng: np.random.Generator, valid: bytes, n: int) -> list[bytes]:
    """Random bytes, truncations and bit flips of ``valid``."""
    out = [rng.bytes(int(rng.integers(1, 64))), rng.bytes(int(rng.integers(64, 4096)))]
    while len(out) < n:
        kind = rng.integers(3)
        if kind == 0 or not valid:
            out.append(rng.bytes(int(rng.integers(0, 2048))))
        elif kind == 1:
            out.append(valid[: int(rng.integers(0, len(valid)))])
        else:
            b = bytearray(valid)
            for j in rng.integers(0, len(b), size=int(rng.integers(1, 8))):
                b[j] ^= 1 << int(rng.integers(8))
            out.append(bytes(b))
    return out


def _junk_frames(rng: np.random.Generator, sid: str, good, W: int, H: int) -> list[pb.Frame]:
    """Well-formed Frame messages whose values are wrong."""
    T = list(np.asarray(good.T_cw_coarse, np.float64).ravel())
    img = np.ascontiguousarray(good.image).tobytes()
    ts = good.timestamp_ns
    nan_T = list(T)
    nan_T[int(rng.integers(16))] = math.nan
    skew = list(T)
    skew[0] *= 1.5  # not a rotation
    bomb = bytearray(encode_image(good.image, "png"))
    bomb[16:24] = struct.pack(">II", 30000, 30000)  # a small file claiming 2.7 GB of pixels
    return [
        pb.Frame(session_id=sid, encoded=bytes(bomb), T_cw_coarse=T, timestamp_ns=ts),
        pb.Frame(
            session_id=sid, raw=pb.RawImage(rgb=img, width=2**32 - 1, height=2**32 - 1), T_cw_coarse=T, timestamp_ns=ts
        ),
        pb.Frame(session_id=sid, raw=pb.RawImage(rgb=b"", width=W, height=H), T_cw_coarse=T, timestamp_ns=ts),
        pb.Frame(session_id=sid, raw=pb.RawImage(rgb=img[:-1], width=W, height=H), T_cw_coarse=T, timestamp_ns=ts),
        pb.Frame(session_id=sid, raw=pb.RawImage(rgb=img, width=H, height=W), T_cw_coarse=T, timestamp_ns=ts),
        pb.Frame(session_id=sid, raw=pb.RawImage(rgb=img, width=0, height=0), T_cw_coarse=T, timestamp_ns=ts),
        pb.Frame(session_id=sid, encoded=rng.bytes(300), T_cw_coarse=T, timestamp_ns=ts),
        pb.Frame(session_id=sid, encoded=encode_image(good.image[: H // 2], "png"), T_cw_coarse=T, timestamp_ns=ts),
        pb.Frame(session_id=sid, encoded=encode_image(good.image, "png")[:200], T_cw_coarse=T, timestamp_ns=ts),
        pb.Frame(session_id=sid, raw=pb.RawImage(rgb=img, width=W, height=H), T_cw_coarse=nan_T, timestamp_ns=ts),
        pb.Frame(
            session_id=sid, raw=pb.RawImage(rgb=img, width=W, height=H), T_cw_coarse=[math.inf] * 16, timestamp_ns=ts
        ),
        pb.Frame(session_id=sid, raw=pb.RawImage(rgb=img, width=W, height=H), T_cw_coarse=T[:15], timestamp_ns=ts),
        pb.Frame(session_id=sid, raw=pb.RawImage(rgb=img, width=W, height=H), T_cw_coarse=skew, timestamp_ns=ts),
        pb.Frame(session_id=sid, raw=pb.RawImage(rgb=img, width=W, height=H), T_cw_coarse=T, timestamp_ns=-(2**63)),
        pb.Frame(session_id=sid, T_cw_coarse=T, timestamp_ns=ts),  # no image at all
        pb.Frame(session_id="", raw=pb.RawImage(rgb=img, width=W, height=H), T_cw_coarse=T, timestamp_ns=ts),
    ]


def _junk_sessions(rng: np.random.Generator, seq) -> list[pb.CreateSessionRequest]:
    cam = seq.camera
    fx, cx, cy = float(cam.K[0, 0]), float(cam.K[0, 2]), float(cam.K[1, 2])
    W, H = cam.width, cam.height
    bad = [
        dict(fx=math.nan, fy=fx, cx=cx, cy=cy, width=W, height=H),
        dict(fx=-fx, fy=fx, cx=cx, cy=cy, width=W, height=H),
        dict(fx=fx, fy=fx, cx=cx, cy=cy, width=0, height=0),
        dict(fx=fx, fy=fx, cx=cx, cy=cy, width=2**32 - 1, height=2**32 - 1),
        dict(fx=fx, fy=fx, cx=1e12, cy=-1e12, width=W, height=H),
        dict(fx=math.inf, fy=0.0, cx=cx, cy=cy, width=W, height=H),
        dict(
            fx=float(rng.normal()),
            fy=float(rng.normal()),
            cx=float(rng.normal()),
            cy=float(rng.normal()),
            width=int(rng.integers(0, 16)),
            height=int(rng.integers(0, 16)),
        ),
    ]
    reqs = [pb.CreateSessionRequest(map_id="room", camera=pb.CameraIntrinsics(**c)) for c in bad]
    reqs += [
        pb.CreateSessionRequest(map_id="room"),  # no camera
        pb.CreateSessionRequest(map_id="\x00" * 3 + "room", camera=pb.CameraIntrinsics(**bad[0])),
        pb.CreateSessionRequest(
            map_id="room",
            camera=pb.CameraIntrinsics(fx=fx, fy=fx, cx=cx, cy=cy, width=W, height=H),
            options=pb.SessionOptions(frame_policy=77, depth_encoding=-5),
        ),
    ]
    return reqs


@pytest.mark.slow
def test_junk_at_every_rpc_gets_a_status_and_loses_nothing(server, raw, seq, frames, reference, same):
    rng = np.random.default_rng(20261214)
    cam = seq.camera
    addr = f"127.0.0.1:{server.port}"
    with RideClient(addr) as client:
        baseline_live = client.server_stats()["sessions_live"]
        # a session that sees junk between its good frames
        victim = client.create_session("room", cam.K, cam.width, cam.height).session_id
        same(client.process_frame(victim, frames[0]), reference[0])

        # random and mutated bytes go to a decoy (a flipped bit may leave a valid frame: it may step)
        decoy = client.create_session("room", cam.K, cam.width, cam.height).session_id
        seen: dict[str, set[str]] = {}
        valid = _valid_messages(seq, frames, decoy)
        for method in METHODS:
            for payload in _mutants(rng, valid[method], 24):
                code = _call(
                    raw,
                    method,
                    [payload] if not METHODS[method].client_streaming else [payload] * int(rng.integers(1, 4)),
                )
                seen.setdefault(method, set()).add(code)
        client.close_session(decoy)
        # streams: a valid first frame of a throwaway session, then junk (truncated / random)
        for _ in range(6):
            tmp = client.create_session("room", cam.K, cam.width, cam.height).session_id
            first = frame_to_proto(tmp, frames[0], "raw").SerializeToString()
            tail = _mutants(rng, first, 3)
            code = _call(raw, "StreamFrames", [first, *tail])
            assert code in {"INVALID_ARGUMENT", "OK"}, code
            client.close_session(tmp)

        # well-formed requests with junk values: the right status each
        for req in _junk_sessions(rng, seq):
            assert _call(raw, "CreateSession", [req.SerializeToString()]) in {"INVALID_ARGUMENT", "NOT_FOUND"}, req
        for k, msg in enumerate(_junk_frames(rng, victim, frames[1], cam.width, cam.height)):
            code = _call(raw, "ProcessFrame", [msg.SerializeToString()])
            assert code in {"INVALID_ARGUMENT", "NOT_FOUND"}, (k, code)
            # in a stream too: results before it, then the status (the victim stays ACTIVE, unchanged)
            code = _call(raw, "StreamFrames", [msg.SerializeToString()])
            assert code in {"INVALID_ARGUMENT", "NOT_FOUND"}, (k, code)
        # oversized (past the 4 MiB limit): refused by gRPC before RIDE sees it
        big = pb.Frame(session_id=victim, encoded=rng.bytes(5 * 2**20)).SerializeToString()
        assert _call(raw, "ProcessFrame", [big]) == "RESOURCE_EXHAUSTED"

        # every RPC met its junk and answered; bytes that are not the message say so
        assert set(seen) == set(METHODS) and all(
            "INVALID_ARGUMENT" in v for k, v in seen.items() if k not in ("ListMaps", "GetServerStats")
        ), seen
        with pytest.raises(grpc.RpcError) as e:
            raw.unary_unary("/ride.v1.Ride/GetSession", request_serializer=None, response_deserializer=None)(
                b"\xff\xff\xff", timeout=DEADLINE_S
            )
        assert (
            e.value.code() is grpc.StatusCode.INVALID_ARGUMENT
            and "not a valid ride.v1.GetSessionRequest" in e.value.details()
        )
        # the server is up and serving, and the junk left no session behind
        health = health_pb2_grpc.HealthStub(client.channel)
        assert (
            health.Check(health_pb2.HealthCheckRequest(service="ride.v1.Ride")).status
            == health_pb2.HealthCheckResponse.SERVING
        )
        assert client.get_session(victim).frames_processed == 1
        assert client.server_stats()["sessions_live"] == baseline_live + 1

        # the victim carries on exactly as a session that never saw junk
        for r, ref in zip(client.stream_frames(victim, frames[1:]), reference[1:]):
            same(r, ref)
        client.close_session(victim)
        # and a fresh session after all that gives the direct results
        fresh = client.create_session("room", cam.K, cam.width, cam.height).session_id
        for r, ref in zip(client.stream_frames(fresh, frames), reference):
            same(r, ref)
        client.close_session(fresh)
        assert client.server_stats()["sessions_live"] == baseline_live


def test_image_size_is_read_from_the_header_before_decoding():
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (21, 37, 3), dtype=np.uint8)
    for fmt in ("png", "jpeg"):
        data = encode_image(img, fmt)
        assert image_header_size(data) == (37, 21)
        assert image_header_size(data[:6]) is None
        assert decode_image(data).shape == (21, 37, 3)
    assert image_header_size(b"BM" + bytes(60)) is None  # BMP and anything else: not accepted
    with pytest.raises(InvalidInputError, match="not a decodable JPEG/PNG"):
        decode_image(b"BM" + bytes(60))
    bomb = bytearray(encode_image(img, "png"))
    bomb[16:24] = struct.pack(">II", MAX_FRAME_SIDE_PX + 1, 10)
    with pytest.raises(InvalidInputError, match=f"each side must be 1..{MAX_FRAME_SIDE_PX}"):
        decode_image(bytes(bomb))
