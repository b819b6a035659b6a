"""API keys and TLS on the real gRPC server (service/auth.py): keys off/on, a missing or wrong
key is UNAUTHENTICATED, another key's session is NOT_FOUND, health stays open; TLS with a
self-signed certificate made here: a TLS client works and a plaintext client does not."""

from __future__ import annotations

import datetime
import ipaddress

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from ride.errors import ConfigError
from service.auth import ApiKeys, owner_id, server_credentials
from service.client import RemoteError, RideClient
from service.grpc_server import ServerSettings, serve

KEY_A, KEY_B = "key-a-0123456789", "key-b-9876543210"


def _session(client, seq) -> str:
    cam = seq.camera
    return client.create_session("room", cam.K, cam.width, cam.height).session_id


@pytest.fixture(scope="module")
def keyed_server(runtime):
    srv = serve(runtime, port=0, settings=ServerSettings(max_sessions=4, api_keys=(KEY_A, KEY_B), warmup=False))
    yield srv
    srv.stop(grace_s=1)


def test_api_keys_match_in_constant_time_and_record_no_key():
    keys = ApiKeys([KEY_A, KEY_B])
    assert keys.match(KEY_A) == owner_id(KEY_A) != keys.match(KEY_B)
    assert keys.match(None) is None and keys.match("") is None and keys.match(KEY_A + "x") is None
    assert KEY_A not in owner_id(KEY_A) and owner_id(KEY_A).startswith("key-")
    assert not ApiKeys([])
    with pytest.raises(ConfigError, match=">= 8 printable"):
        ApiKeys(["short"])
    with pytest.raises(ValueError, match="must be set together"):
        ServerSettings(tls_cert_file="cert.pem")


def test_without_keys_every_caller_is_the_same_owner(runtime, seq, frames, reference, same):
    srv = serve(runtime, port=0, settings=ServerSettings(max_sessions=2, warmup=False))
    try:
        with (
            RideClient(f"127.0.0.1:{srv.port}") as plain,
            RideClient(f"127.0.0.1:{srv.port}", api_key=KEY_A) as keyed,
        ):  # a key is ignored without keys
            sid = _session(plain, seq)
            same(keyed.process_frame(sid, frames[0]), reference[0])
            assert plain.get_session(sid).frames_processed == 1
    finally:
        srv.stop(grace_s=1)


@pytest.mark.parametrize("key", [None, "wrong-key-000000"])
def test_missing_or_wrong_key_is_unauthenticated_on_every_rpc(keyed_server, seq, frames, key):
    with RideClient(f"127.0.0.1:{keyed_server.port}", api_key=key) as c:
        calls = [
            c.list_maps,
            lambda: _session(c, seq),
            lambda: c.get_session("nope"),
            c.server_stats,
            lambda: c.process_frame("nope", frames[0]),
            lambda: list(c.stream_frames("nope", frames[:2])),
        ]
        for call in calls:
            with pytest.raises(RemoteError) as e:
                call()
            assert e.value.code == "UNAUTHENTICATED" and "x-api-key" in e.value.details and "Bearer" in e.value.details
        # health stays open for probes that carry no key
        health = health_pb2_grpc.HealthStub(c.channel)
        assert (
            health.Check(health_pb2.HealthCheckRequest(service="ride.v1.Ride")).status
            == health_pb2.HealthCheckResponse.SERVING
        )


def test_a_key_as_authorization_bearer_is_the_same_owner(keyed_server, seq):
    """``authorization: Bearer KEY`` (what gateways and most clients send) works like
    ``x-api-key`` and names the same owner; a wrong bearer token or another scheme does not."""
    from ride_client._gen import ride_pb2, ride_pb2_grpc

    addr = f"127.0.0.1:{keyed_server.port}"
    with RideClient(addr, api_key=KEY_A) as a:
        sid = _session(a, seq)
        stub = ride_pb2_grpc.RideStub(a.channel)
        req = ride_pb2.GetSessionRequest(session_id=sid)
        for scheme in ("Bearer", "bearer"):
            got = stub.GetSession(req, metadata=(("authorization", f"{scheme} {KEY_A}"),), timeout=10)
            assert got.session_id == sid  # the key's own session: the same owner as x-api-key
        with pytest.raises(grpc.RpcError) as e:  # the other key's bearer token: not its session
            stub.GetSession(req, metadata=(("authorization", f"Bearer {KEY_B}"),), timeout=10)
        assert e.value.code() == grpc.StatusCode.NOT_FOUND
        for bad in ("Bearer wrong-key-000000", f"Basic {KEY_A}", KEY_A):
            with pytest.raises(grpc.RpcError) as e:
                stub.ListMaps(ride_pb2.ListMapsRequest(), metadata=(("authorization", bad),), timeout=10)
            assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED, bad
        a.close_session(sid)


def test_a_session_belongs_to_the_key_that_created_it(keyed_server, seq, frames, reference, same):
    addr = f"127.0.0.1:{keyed_server.port}"
    with RideClient(addr, api_key=KEY_A) as a, RideClient(addr, api_key=KEY_B) as b:
        sid = _session(a, seq)
        calls = [
            lambda: b.get_session(sid),
            lambda: b.process_frame(sid, frames[0]),
            lambda: b.snapshot(sid),
            lambda: list(b.stream_frames(sid, frames[:1])),
            lambda: b.resume(sid),
            lambda: b.close_session(sid),
        ]
        for call in calls:
            with pytest.raises(RemoteError) as e:
                call()
            assert e.value.code == "NOT_FOUND" and sid in e.value.details
        # the owner's session is untouched by all that: the route gives the direct results
        for r, ref in zip(a.stream_frames(sid, frames[:3]), reference[:3]):
            same(r, ref)
        assert a.get_session(sid).frames_processed == 3
        assert a.server_stats()["sessions_live"] >= 1
        a.close_session(sid)


# --- TLS --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def self_signed(tmp_path_factory):
    """A self-signed certificate for localhost / 127.0.0.1 (PEM files)."""
    x509 = pytest.importorskip("cryptography.x509")
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "localhost")])
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(
            x509.SubjectAlternativeName([x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
            critical=False,
        )
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(key, hashes.SHA256())
    )
    d = tmp_path_factory.mktemp("tls")
    (d / "cert.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    (d / "key.pem").write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    return d / "cert.pem", d / "key.pem"


def test_tls_client_works_and_a_plaintext_client_fails(runtime, seq, frames, reference, same, self_signed):
    cert, key = self_signed
    srv = serve(
        runtime,
        port=0,
        settings=ServerSettings(
            max_sessions=2, warmup=False, api_keys=(KEY_A,), tls_cert_file=str(cert), tls_key_file=str(key)
        ),
    )
    try:
        addr = f"127.0.0.1:{srv.port}"
        with RideClient(addr, api_key=KEY_A, root_certificates=cert.read_bytes()) as c:
            sid = _session(c, seq)
            same(c.process_frame(sid, frames[0]), reference[0])
            c.close_session(sid)
        with RideClient(addr, api_key=KEY_A, timeout_s=5) as plain:
            with pytest.raises(RemoteError) as e:
                plain.list_maps()
            assert e.value.code == "UNAVAILABLE"
        with RideClient(addr, api_key=KEY_A, tls=True, timeout_s=5) as untrusted:  # system roots: cert unknown
            with pytest.raises(RemoteError) as e:
                untrusted.list_maps()
            assert e.value.code == "UNAVAILABLE"
    finally:
        srv.stop(grace_s=1)


def test_tls_settings_name_the_problem(tmp_path, self_signed):
    cert, key = self_signed
    assert server_credentials(None, None) is None
    assert isinstance(server_credentials(cert, key), grpc.ServerCredentials)
    with pytest.raises(ConfigError, match="both tls_cert_file and tls_key_file"):
        server_credentials(cert, None)
    with pytest.raises(ConfigError, match="tls_key_file: cannot read"):
        server_credentials(cert, tmp_path / "missing.pem")
    (tmp_path / "junk.pem").write_text("not a certificate")
    with pytest.raises(ConfigError, match="tls_cert_file: .* is not PEM"):
        server_credentials(tmp_path / "junk.pem", key)


def test_ride_serve_takes_keys_from_the_environment_and_tls_from_flags(seq, self_signed):
    """``ride serve`` as a subprocess: RIDE_API_KEYS from the environment, --tls-cert/--tls-key."""
    import os
    import re
    import signal
    import subprocess
    import sys
    from pathlib import Path

    cert, key = self_signed
    repo = Path(__file__).resolve().parents[2]
    env = {k: v for k, v in os.environ.items() if not k.upper().startswith("RIDE_")}
    env["RIDE_API_KEYS"] = f"{KEY_A},{KEY_B}"
    cmd = [
        sys.executable,
        "-m",
        "ride.cli",
        "serve",
        "--map",
        f"room={Path(seq.root) / 'map.ply'}",
        "--grpc-port",
        "0",
        "--threads",
        "1",
        "--tls-cert",
        str(cert),
        "--tls-key",
        str(key),
    ]
    proc = subprocess.Popen(cmd, cwd=repo, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        m = re.search(r"on 127\.0\.0\.1:(\d+) \(gRPC, health SERVING, TLS, 2 API keys\)", line)
        assert m, (line, proc.stderr.read() if proc.poll() is not None else "")
        addr = f"127.0.0.1:{m.group(1)}"
        with RideClient(addr, api_key=KEY_B, root_certificates=cert.read_bytes()) as c:
            assert [x.map_id for x in c.list_maps()] == ["room"]
        with RideClient(addr, root_certificates=cert.read_bytes()) as c:
            with pytest.raises(RemoteError) as e:
                c.list_maps()
            assert e.value.code == "UNAUTHENTICATED"
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=120) == 0  # generous: a loaded 2-core CI machine exits slowly
