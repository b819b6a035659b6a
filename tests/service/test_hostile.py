"""Hostile input against the real gRPC server, with its default limits:

- 40 idle StreamFrames calls that never send a frame: the default stream cap (2 × max_sessions =
  32) holds 32 of them, the other 8 are refused RESOURCE_EXHAUSTED, and health ``Check`` still
  answers SERVING fast (median of 10 checks < 100 ms: the median, because one check on a loaded
  2-core machine may be slow for reasons that are not the server's), CreateSession and
  GetServerStats still answer.
- forged snapshots through ResumeSession (crafted header fields; a signed snapshot with a wrong
  tag on a server with a snapshot secret): each refused INVALID_ARGUMENT / FAILED_PRECONDITION,
  and no session is left behind.
- a 16 MiB snapshot whose deflated member inflates to 16 GiB, sent to a ``ride serve``
  subprocess: refused, and the process's peak RSS during the call (VmHWM, reset just before it
  through /proc/PID/clear_refs) stays within what receiving 16 MiB of junk costs plus the bound
  ``ride.runtime.state._read_bounded`` puts on a state: width × height + STATE_SLACK_BYTES.

(``test_grpc_stream_limit.py`` covers the cap with a small ``max_streams`` and a freed slot;
``tests/runtime/test_state_bounds.py`` the snapshot parser in-process; here it is the server.)
"""

from __future__ import annotations

import io
import json
import os
import re
import signal
import statistics
import struct
import subprocess
import sys
import threading
import time
import zipfile
import zlib
from pathlib import Path

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from ride.runtime.state import STATE_SLACK_BYTES
from ride_client._gen import ride_pb2 as pb
from ride_client._gen.ride_pb2_grpc import RideStub
from service.grpc_server import ServerSettings, serve
from service.sessions import SIGNED_PREFIX
from service.wire import camera_from_K

REPO = Path(__file__).resolve().parents[2]
N_IDLE = 40
HEALTH_MEDIAN_S = 0.100
DEADLINE_S = 5.0
MiB = 2**20


def _wait(pred, timeout_s: float = 20.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def _create(stub: RideStub, seq) -> pb.SessionInfo:
    cam = seq.camera
    req = pb.CreateSessionRequest(map_id="room", camera=camera_from_K(cam.K, cam.width, cam.height))
    return stub.CreateSession(req, timeout=DEADLINE_S)


def _resume_code(stub: RideStub, state: bytes) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.RpcError) as e:
        stub.ResumeSession(pb.ResumeSessionRequest(state=state), timeout=60)
    return e.value.code(), e.value.details() or ""


# ---- (a) idle streams ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def default_server(runtime):
    """The server with its default limits (only the warm-up step skipped)."""
    srv = serve(runtime, port=0, settings=ServerSettings(warmup=False))
    yield srv
    srv.stop(grace_s=1)


def test_idle_streams_do_not_starve_health_or_unary_calls(default_server, seq):
    settings = ServerSettings()
    cap = settings.stream_limit
    assert cap == 32 < N_IDLE  # the default cap: 2 × max_sessions (16)
    address = f"127.0.0.1:{default_server.port}"
    stop = threading.Event()

    def idle():  # a client that opens a stream and never sends a frame
        stop.wait(120)
        return
        yield

    channels = [grpc.insecure_channel(address) for _ in range(N_IDLE)]
    try:
        held = [RideStub(ch).StreamFrames(idle()) for ch in channels[:cap]]
        _wait(lambda: default_server.servicer.streams_open == cap, what=f"{cap} open streams")
        refused = []
        for ch in channels[cap:]:
            with pytest.raises(grpc.RpcError) as e:
                next(RideStub(ch).StreamFrames(idle(), timeout=DEADLINE_S))
            refused.append(e.value.code())
        assert refused == [grpc.StatusCode.RESOURCE_EXHAUSTED] * (N_IDLE - cap)
        assert default_server.servicer.streams_open == cap and all(c.running() for c in held)

        with grpc.insecure_channel(address) as ch:
            health = health_pb2_grpc.HealthStub(ch)
            health.Check(health_pb2.HealthCheckRequest(), timeout=DEADLINE_S)  # connect first
            took = []
            for _ in range(10):
                t0 = time.perf_counter()
                r = health.Check(health_pb2.HealthCheckRequest(service="ride.v1.Ride"), timeout=DEADLINE_S)
                took.append(time.perf_counter() - t0)
                assert r.status == health_pb2.HealthCheckResponse.SERVING
            print(f"health Check with {cap} idle streams: median {statistics.median(took) * 1e3:.2f} ms")
            assert statistics.median(took) < HEALTH_MEDIAN_S, [f"{t * 1e3:.1f} ms" for t in took]

            stub = RideStub(ch)
            info = _create(stub, seq)
            stats = stub.GetServerStats(pb.GetServerStatsRequest(), timeout=DEADLINE_S)
            assert stats.sessions_live == 1 and stats.max_sessions == settings.max_sessions
            stub.CloseSession(pb.CloseSessionRequest(session_id=info.session_id), timeout=DEADLINE_S)
    finally:
        stop.set()
        for ch in channels:
            ch.close()
    _wait(lambda: default_server.servicer.streams_open == 0, what="the streams to end")


# ---- (b) forged snapshots -----------------------------------------------------------------------


def _members(data: bytes) -> dict[str, bytes]:
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        return {n: z.read(n) for n in z.namelist()}


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def _with_header(data: bytes, **changes) -> bytes:
    m = _members(data)
    header = json.loads(np.load(io.BytesIO(m["header.npy"])).tobytes()) | changes
    m["header.npy"] = _npy(np.frombuffer(json.dumps(header).encode(), np.uint8))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for n, b in m.items():
            z.writestr(n, b)
    return buf.getvalue()


def _fresh_snapshot(stub: RideStub, seq) -> bytes:
    """A real snapshot of this server (a new session's), the session closed again."""
    sid = _create(stub, seq).session_id
    snap = stub.SnapshotSession(pb.SnapshotSessionRequest(session_id=sid), timeout=DEADLINE_S)
    stub.CloseSession(pb.CloseSessionRequest(session_id=sid), timeout=DEADLINE_S)
    return snap.state


REFUSED = (grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.FAILED_PRECONDITION)


def test_forged_snapshot_headers_are_refused_and_leave_no_session(default_server, seq):
    with grpc.insecure_channel(f"127.0.0.1:{default_server.port}") as ch:
        stub = RideStub(ch)
        real = _fresh_snapshot(stub, seq)
        forged = {
            "last_timestamp_ns": {"last_timestamp_ns": "12"},
            "frame_index": {"frame_index": -5},
            "map_id": {"map_id": ["room"]},
        }
        for field, changes in forged.items():
            code, details = _resume_code(stub, _with_header(real, **changes))
            assert code in REFUSED and field in details, (field, code, details)
        stats = stub.GetServerStats(pb.GetServerStatsRequest(), timeout=DEADLINE_S)
        assert stats.sessions_live == 0
        # the refusals are about the bytes: the real snapshot resumes
        sid = stub.ResumeSession(pb.ResumeSessionRequest(state=real), timeout=60).session_id
        stub.CloseSession(pb.CloseSessionRequest(session_id=sid), timeout=DEADLINE_S)


def test_a_signed_snapshot_with_a_wrong_tag_is_refused(runtime, seq, tmp_path):
    secret = tmp_path / "snapshot.secret"
    secret.write_bytes(os.urandom(48))
    srv = serve(runtime, port=0, settings=ServerSettings(warmup=False, snapshot_secret_file=secret))
    try:
        with grpc.insecure_channel(f"127.0.0.1:{srv.port}") as ch:
            stub = RideStub(ch)
            signed = _fresh_snapshot(stub, seq)
            assert signed.startswith(SIGNED_PREFIX)
            n = len(SIGNED_PREFIX)
            wrong_tag = signed[:n] + bytes(b ^ 0x5A for b in signed[n : n + 32]) + signed[n + 32 :]
            cases = {
                "wrong tag": wrong_tag,
                "forged body under the real tag": signed[: n + 32] + _with_header(signed[n + 32 :], frame_index=7),
                "unsigned": signed[n + 32 :],
            }
            for what, data in cases.items():
                code, details = _resume_code(stub, data)
                assert code in REFUSED and "sign" in details, (what, code, details)
            stats = stub.GetServerStats(pb.GetServerStatsRequest(), timeout=DEADLINE_S)
            assert stats.sessions_live == 0
            sid = stub.ResumeSession(pb.ResumeSessionRequest(state=signed), timeout=60).session_id
            stub.CloseSession(pb.CloseSessionRequest(session_id=sid), timeout=DEADLINE_S)
    finally:
        srv.stop(grace_s=1)


# ---- (c) a 16 MiB inflation bomb against ``ride serve`` -----------------------------------------


def _zeros_deflate(n_bytes: int) -> tuple[bytes, int]:
    """A raw deflate stream of about ``n_bytes`` that inflates to about 1000 × as many zeros, made
    without compressing them all: one segment of 64 MiB of zeros ending in a full flush (byte
    aligned, no reference before it) repeated, then a final empty block. Returns (stream, inflated size)."""
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    seg = c.compress(bytes(64 * MiB)) + c.flush(zlib.Z_FULL_FLUSH)
    k = max(1, n_bytes // len(seg))
    return seg * k + b"\x03\x00", k * 64 * MiB


def _raw_zip(members: list[tuple[str, bytes, int, int, int]]) -> bytes:
    """A zip of (name, stored bytes, method, crc, declared uncompressed size) members, written by
    hand so that a member's declared size can be anything."""
    out, central = io.BytesIO(), io.BytesIO()
    for name, data, method, crc, usize in members:
        offset = out.tell()
        fields = (20, 0, method, 0, 0x21, crc, len(data), usize, len(name), 0)
        out.write(struct.pack("<IHHHHHIIIHH", 0x04034B50, *fields) + name.encode() + data)
        central.write(struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, *fields, 0, 0, 0, 0, offset) + name.encode())
    cd = central.getvalue()
    n = len(members)
    return out.getvalue() + cd + struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, n, n, len(cd), out.tell(), 0)


def _bomb(real: bytes, size: int, *, declared: int) -> tuple[bytes, int]:
    """``real``'s members plus a ``prev_image.npy`` of about ``size`` deflated bytes (its npy
    header and 16 GiB of zeros) declaring ``declared`` bytes uncompressed; (bytes, inflated size)."""
    header = io.BytesIO()
    npy_n = declared - 128
    np.lib.format.write_array_header_1_0(header, {"descr": "|u1", "fortran_order": False, "shape": (npy_n,)})
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    head = c.compress(header.getvalue()) + c.flush(zlib.Z_FULL_FLUSH)
    body, inflated = _zeros_deflate(size - len(head) - len(real) - 4096)
    members = [(n, b, zipfile.ZIP_STORED, zlib.crc32(b), len(b)) for n, b in _members(real).items()]
    members.append(("prev_image.npy", head + body, zipfile.ZIP_DEFLATED, 0, declared))
    return _raw_zip(members), inflated


def _status_kb(pid: int, key: str) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
    raise AssertionError(f"no {key} in /proc/{pid}/status")


def _peak_during(pid: int, call) -> tuple[int, int, object]:
    """(RSS before, VmHWM during, the call's result): the peak is reset first (clear_refs 5)."""
    time.sleep(0.2)
    with open(f"/proc/{pid}/clear_refs", "w") as f:
        f.write("5")
    before = _status_kb(pid, "VmRSS")
    out = call()
    return before, _status_kb(pid, "VmHWM"), out


@pytest.fixture(scope="module")
def ride_serve(seq):
    """``ride serve`` as a subprocess, with room for a 16 MiB snapshot in one message."""
    env = {k: v for k, v in os.environ.items() if not k.upper().startswith("RIDE_")}
    cmd = [sys.executable, "-m", "ride.cli", "serve", "--map", f"room={Path(seq.root) / 'map.ply'}"]
    cmd += ["--grpc-port", "0", "--threads", "1", "--prior", "map", "--max-message-mb", "24"]
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        m = re.search(r"on 127\.0\.0\.1:(\d+) \(gRPC, health SERVING", line)
        assert m, (line, proc.stderr.read() if proc.poll() is not None else "")
        yield proc, f"127.0.0.1:{m.group(1)}"
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=120) == 0


def test_a_16_mib_inflation_bomb_is_refused_within_the_state_bound(ride_serve, seq):
    proc, address = ride_serve
    opts = [("grpc.max_send_message_length", 32 * MiB), ("grpc.max_receive_message_length", 32 * MiB)]
    W, H = seq.camera.width, seq.camera.height
    bound = W * H + STATE_SLACK_BYTES  # what _read_bounded lets a WxH state declare in all
    with grpc.insecure_channel(address, options=opts) as ch:
        stub = RideStub(ch)
        real = _fresh_snapshot(stub, seq)
        honest, inflated = _bomb(real, 16 * MiB, declared=2**32 - 2)  # declares (nearly) 4 GiB
        lying, _ = _bomb(real, 16 * MiB, declared=MiB)  # declares 1 MiB, inflates to 16 GiB
        assert 15 * MiB < len(honest) <= 16 * MiB and inflated >= 15 * 2**30
        junk = np.random.default_rng(0).integers(0, 256, len(honest), np.uint8).tobytes()

        # what receiving and refusing 16 MiB costs by itself (not a zip: refused at once)
        before, peak, (code, details) = _peak_during(proc.pid, lambda: _resume_code(stub, junk))
        assert code is grpc.StatusCode.INVALID_ARGUMENT and "cannot be decoded" in details, details
        message_cost = max(peak - before, 0)

        for what, data, expect in (
            ("declares 4 GiB", honest, f"a {W}x{H} session holds at most {bound}"),
            ("declares 1 MiB", lying, "prev_image"),
        ):
            t0 = time.monotonic()
            before, peak, (code, details) = _peak_during(proc.pid, lambda d=data: _resume_code(stub, d))
            assert code in REFUSED and expect in details, (what, code, details)
            assert time.monotonic() - t0 < 30, what  # not 16 GiB inflated
            rise = peak - before
            print(f"{what}: peak RSS +{rise / MiB:.1f} MiB (16 MiB of junk: +{message_cost / MiB:.1f} MiB): {details}")
            assert rise <= message_cost + bound, (
                f"{what}: peak RSS rose {rise / MiB:.1f} MiB; a 16 MiB message costs "
                f"{message_cost / MiB:.1f} MiB and a {W}x{H} state is bounded by {bound / MiB:.1f} MiB"
            )
        stats = stub.GetServerStats(pb.GetServerStatsRequest(), timeout=DEADLINE_S)
        assert stats.sessions_live == 0 and stats.rss_bytes > 0
        health = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(), timeout=DEADLINE_S)
        assert health.status == health_pb2.HealthCheckResponse.SERVING
