"""API keys and TLS of the HTTP app, against real uvicorn servers on free ports, and the API-key
security its schema declares only with keys; and ``ride serve --http-port`` starting the HTTP app
beside gRPC over the same sessions."""

from __future__ import annotations

import datetime
import ipaddress
import os
import re
import signal
import ssl
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from http_helpers import create_body, new_session, post_frame, start_http

from ride.config import ServerSettings
from service.http_app import create_app
from service.sessions import SessionManager

REPO = Path(__file__).resolve().parents[2]
KEY_A, KEY_B = "alpha-key-0001", "bravo-key-0002"


@pytest.fixture(scope="module")
def manager(runtime):
    m = SessionManager(runtime, max_sessions=8, max_queued_frames=4).start()
    yield m
    m.stop()


def test_api_keys_401_and_sessions_belong_to_their_key(manager, seq, frames):
    srv = start_http(manager, ServerSettings(api_keys=[KEY_A, KEY_B]))
    try:
        with httpx.Client(base_url=srv.url, timeout=60) as c:
            r = c.get("/v1/maps")
            assert r.status_code == 401 and r.json()["code"] == "UNAUTHENTICATED" and "missing" in r.json()["detail"]
            assert r.headers["www-authenticate"] == "Bearer" and r.headers["content-type"] == "application/problem+json"
            assert (r.json()["type"], r.json()["title"], r.json()["status"]) == ("about:blank", "Unauthorized", 401)
            r = c.get("/v1/maps", headers={"x-api-key": "wrong-key-9999"})
            assert r.status_code == 401 and "not a valid key" in r.json()["detail"]
            # an unauthenticated upload is refused before its body is parsed
            r = c.post("/v1/sessions/x/frames", content=b"junk", headers={"content-type": "multipart/form-data"})
            assert r.status_code == 401
            # probes, metrics and the dashboard's static files need no key
            for path in ("/healthz", "/readyz", "/metrics", "/", "/dashboard/app.js"):
                assert c.get(path).status_code == 200, path

            a = {"x-api-key": KEY_A}
            b = {"authorization": f"Bearer {KEY_B}"}
            assert c.get("/v1/maps", headers=b).status_code == 200
            c.headers.update(a)
            sid = new_session(c, seq)
            assert post_frame(c, sid, frames[0]).status_code == 200
            c.headers.pop("x-api-key")
            # the other key: the same 404 as an unknown id, for every operation
            for method, path in (
                ("GET", f"/v1/sessions/{sid}"),
                ("DELETE", f"/v1/sessions/{sid}"),
                ("POST", f"/v1/sessions/{sid}/snapshot"),
                ("POST", f"/v1/sessions/{sid}/resume"),
            ):
                r = c.request(method, path, headers=b)
                assert r.status_code == 404 and r.json()["detail"] == f"unknown session {sid!r}", (method, path)
            c.headers.update(b)
            r = post_frame(c, sid, frames[1])
            assert r.status_code == 404
            c.headers.pop("authorization")
            # the owner goes on where it was
            c.headers.update(a)
            assert c.get(f"/v1/sessions/{sid}").json()["frames_processed"] == 1
            assert post_frame(c, sid, frames[1]).json()["index"] == 1
            assert c.delete(f"/v1/sessions/{sid}").status_code == 200
    finally:
        srv.stop()


def test_openapi_declares_api_key_security_only_with_keys(manager):
    """Without keys no operation asks for one (nor answers 401); with keys every /v1 operation
    accepts either scheme, and the probes stay open."""
    for keys in ((), (KEY_A,)):
        app = create_app(manager, ServerSettings(api_keys=keys), runtime_ready=lambda: True)
        schema = TestClient(app).get("/openapi.json").json()
        ops = [(path, op) for path, item in schema["paths"].items() for op in item.values()]
        v1 = [op for path, op in ops if path.startswith("/v1/")]
        probes = [op for path, op in ops if path in ("/healthz", "/readyz", "/metrics")]
        assert len(v1) == 12 and len(probes) == 3 and len(ops) == 15
        assert not any("security" in op or "401" in op["responses"] for op in probes)
        schemes = schema["components"].get("securitySchemes")
        if not keys:
            assert schemes is None
            assert not any("security" in op or "401" in op["responses"] for op in v1)
            continue
        assert schemes == {
            "APIKeyHeader": {"type": "apiKey", "in": "header", "name": "x-api-key"},
            "HTTPBearer": {"type": "http", "scheme": "bearer"},
        }
        for op in v1:
            assert op["security"] == [{"APIKeyHeader": []}, {"HTTPBearer": []}], op["operationId"]
            assert op["responses"]["401"]["headers"]["WWW-Authenticate"]["required"] is True


def _self_signed(tmp: Path) -> tuple[Path, Path]:
    from cryptography import x509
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
    cert_file, key_file = tmp / "cert.pem", tmp / "key.pem"
    cert_file.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_file.write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    return cert_file, key_file


def test_tls_with_a_self_signed_certificate(manager, seq, frames, tmp_path):
    cert, key = _self_signed(tmp_path)
    srv = start_http(manager, ServerSettings(tls_cert_file=cert, tls_key_file=key, api_keys=[KEY_A]))
    try:
        assert srv.url.startswith("https://127.0.0.1:")
        with httpx.Client(
            base_url=srv.url,
            verify=ssl.create_default_context(cafile=str(cert)),
            timeout=60,
            headers={"x-api-key": KEY_A},
        ) as c:
            assert c.get("/readyz").status_code == 200
            sid = new_session(c, seq)
            assert post_frame(c, sid, frames[0]).json()["index"] == 0
            c.delete(f"/v1/sessions/{sid}")
        with pytest.raises(httpx.ConnectError):  # the certificate is not trusted by default
            httpx.get(f"{srv.url}/healthz", timeout=10)
        with pytest.raises(httpx.HTTPError):  # plaintext HTTP to the TLS port
            httpx.get(f"http://127.0.0.1:{srv.port}/healthz", timeout=10)
    finally:
        srv.stop()


def test_settings_reject_half_a_tls_pair(tmp_path):
    cert, _ = _self_signed(tmp_path)
    with pytest.raises(ValueError, match="tls_cert_file and tls_key_file must be set together"):
        ServerSettings(tls_cert_file=cert)


def test_ride_serve_with_http_port_shares_sessions_with_grpc(seq, frames):
    """``serve_main --http-port 0``: HTTP beside gRPC over one SessionManager (a session created
    over HTTP is visible over gRPC), /readyz 200 once warm, clean stop on SIGINT."""
    from service.client import RideClient

    env = {k: v for k, v in os.environ.items() if not k.startswith("RIDE_")}
    env["RIDE_MAX_SESSIONS"] = "3"  # from the environment
    code = "import sys; from service.main import serve_main; sys.exit(serve_main(sys.argv[1:]))"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-c",
            code,
            "--map",
            f"room={Path(seq.root) / 'map.ply'}",
            "--grpc-port",
            "0",
            "--http-port",
            "0",
            "--threads",
            "1",
        ],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        lines = []
        http_url = grpc_port = None
        for line in proc.stdout:
            lines.append(line)
            if m := re.search(r"on 127\.0\.0\.1:(\d+) \(gRPC", line):
                grpc_port = int(m.group(1))
            if m := re.search(r"HTTP on (http://\S+)", line):
                http_url = m.group(1)
                break
        assert http_url and grpc_port, "".join(lines)
        with httpx.Client(base_url=http_url, timeout=60) as c:
            assert c.get("/readyz").status_code == 200
            sid = new_session(c, seq)
            assert post_frame(c, sid, frames[0]).json()["index"] == 0
            with RideClient(f"127.0.0.1:{grpc_port}") as g:
                assert g.get_session(sid).frames_processed == 1  # the same manager
                assert g.process_frame(sid, frames[1]).index == 1
            assert c.get(f"/v1/sessions/{sid}").json()["frames_processed"] == 2
            metrics = c.get("/metrics").text  # one registry: the gRPC frame counts here too
            for transport in ("grpc", "http"):
                counts = [
                    float(line.split()[-1])
                    for line in metrics.splitlines()
                    if line.startswith("ride_frames_total{") and f'transport="{transport}"' in line
                ]
                assert sum(counts) == 1.0, (transport, metrics[:2000])
            new_session(c, seq), new_session(c, seq)
            r = c.post("/v1/sessions", json=create_body(seq))
            assert r.status_code == 429 and "max_sessions=3" in r.json()["detail"]  # RIDE_MAX_SESSIONS
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=120)  # generous: a loaded 2-core CI machine exits slowly
    assert proc.returncode == 0, "".join(lines) + out
