"""Identity over both transports: ListMaps, the server stats and GET /v1/info report what the
replica serves, and a snapshot made by a runtime with another map or another calibrator is
refused (gRPC FAILED_PRECONDITION, HTTP 409) by name, with no session registered."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import httpx
import onnx
import pytest
from http_helpers import start_http

from ride.calibrate.calibrator import MANIFEST_NAME, ONNX_NAME
from ride.onnx_session import file_sha256
from ride.render.gaussians import GaussianMap
from ride.runtime.identity import SHORT_HASH
from ride.runtime.pipeline import PACKAGED_CALIBRATOR, Runtime
from service.client import RemoteError, RideClient
from service.grpc_server import ServerSettings, serve
from service.sessions import SessionManager


@pytest.fixture(scope="module")
def other_calibrator(tmp_path_factory) -> Path:
    """The packaged calibrator re-saved with another doc_string (other bytes, same graph) and its
    manifest pinning the new sha256."""
    d = tmp_path_factory.mktemp("calibrator") / "calibrator"
    shutil.copytree(PACKAGED_CALIBRATOR, d)
    model = onnx.load(str(d / ONNX_NAME))
    model.doc_string = "another export of the RIDE calibrator (test)"
    onnx.save(model, str(d / ONNX_NAME))
    manifest = json.loads((d / MANIFEST_NAME).read_text())
    manifest["onnx_sha256"] = file_sha256(d / ONNX_NAME)
    (d / MANIFEST_NAME).write_text(json.dumps(manifest))
    return d


@pytest.fixture(scope="module")
def foreign(runtime, seq, frames, other_calibrator) -> dict[str, tuple[Runtime, bytes]]:
    """Per differing part ("map", "calibrator"): the other runtime and a snapshot it made after 2 frames."""
    gmap = runtime.maps["room"]
    opacities = gmap.opacities.copy()
    opacities[0] = 0.5 * opacities[0] + 0.25
    others = {
        "map": Runtime(
            {"room": GaussianMap(gmap.means, gmap.scales, gmap.quats, opacities, gmap.sh)}, prior="map", threads=1
        ),
        "calibrator": Runtime({"room": gmap}, prior="map", calibrator_dir=other_calibrator, threads=1),
    }
    out = {}
    cam = seq.camera
    for part, rt in others.items():
        state = rt.new_session("room", cam.K, cam.width, cam.height)
        for f in frames[:2]:
            _, state = rt.step(f, state)
        out[part] = (rt, state.to_bytes())
    return out


def _expected(part: str, snapshot_rt: Runtime, here: Runtime) -> str:
    """The phrase the refusal must carry for ``part``: both short hashes."""

    def sha(rt: Runtime) -> str:
        return (rt.identity.maps[0].sha256 if part == "map" else rt.identity.calibrator.sha256)[:SHORT_HASH]

    return f"{part} {sha(snapshot_rt)} (snapshot) vs {sha(here)} (this runtime)"


@pytest.fixture(scope="module")
def grpc_server(runtime):
    srv = serve(runtime, port=0, settings=ServerSettings(max_sessions=4, warmup=False))
    yield srv
    srv.stop(grace_s=1)


def test_grpc_reports_identity_and_refuses_foreign_snapshots(grpc_server, runtime, foreign, seq, frames):
    ident = runtime.identity
    with RideClient(f"127.0.0.1:{grpc_server.port}") as c:
        (m,) = c.list_maps()
        assert (m.map_id, m.sha256, m.n_gaussians) == ("room", ident.maps[0].sha256, ident.maps[0].n_gaussians)
        stats = c.server_stats()
        assert stats["identity"] == ident  # every field, through the proto (optional fields absent → None)
        live = stats["sessions_live"]
        for part, (rt, blob) in foreign.items():
            with pytest.raises(RemoteError) as e:
                c.resume(state=blob)
            assert e.value.code == "FAILED_PRECONDITION"
            assert _expected(part, rt, runtime) in e.value.details, e.value.details
            assert c.server_stats()["sessions_live"] == live and len(grpc_server.manager) == live
        # the refusal is about the snapshot, not resuming as such: this runtime's own snapshot resumes
        cam = seq.camera
        own = c.create_session("room", cam.K, cam.width, cam.height).session_id
        c.process_frame(own, frames[0])
        resumed = c.resume(state=c.snapshot(own).state)
        assert resumed.frames_processed == 1 and c.server_stats()["sessions_live"] == live + 2
        for sid in (own, resumed.session_id):
            c.close_session(sid)


@pytest.fixture(scope="module")
def http_server(runtime):
    manager = SessionManager(runtime, max_sessions=4).start()
    srv = start_http(manager, ServerSettings(max_sessions=4, max_queued_frames=4))
    yield srv, manager
    srv.stop()
    manager.stop()


def test_http_reports_identity_and_refuses_foreign_snapshots(http_server, runtime, foreign):
    srv, manager = http_server
    with httpx.Client(base_url=srv.url, timeout=60) as c:
        info = c.get("/v1/info")
        assert info.status_code == 200, info.text
        assert info.json()["identity"] == runtime.identity.to_dict()
        assert info.json()["sessions_live"] == 0 and info.json()["max_sessions"] == 4
        (m,) = c.get("/v1/maps").json()
        assert m["sha256"] == runtime.identity.maps[0].sha256
        for part, (rt, blob) in foreign.items():
            r = c.post("/v1/sessions:resume", content=blob, headers={"content-type": "application/octet-stream"})
            assert r.status_code == 409, r.text
            assert r.json()["code"] == "FAILED_PRECONDITION"
            assert _expected(part, rt, runtime) in r.json()["detail"]
            assert len(manager) == 0 and c.get("/v1/info").json()["sessions_live"] == 0
