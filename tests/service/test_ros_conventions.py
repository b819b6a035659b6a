"""The ROS conventions both transports offer beside their own (docs/service.md): float depth with
NaN for invalid (REP 118), the camera pose in the map frame with a quaternion, and sessions of a
distorted camera whose frames the server undistorts. Real gRPC and HTTP servers over one real
runtime; the reference is the runtime stepped directly."""

from __future__ import annotations

import base64

import httpx
import numpy as np
import pytest

from ride.geometry import invert_pose, quat_to_rotmat
from ride.runtime.pipeline import QueryFrame
from service.client import RemoteError, RideClient
from service.codec import DepthEncoding
from service.grpc_server import ServerSettings, serve
from service.sessions import FramePolicy, SessionManager, SessionOptions
from tests.robot.robot_logs import PLUMB_BOB_D, distort_image
from tests.service.http_helpers import create_body, frame_parts, start_http


def _check_camera_pose(position, q_xyzw, T_cw):
    """position and quaternion x y z w are the camera in the map frame: T_cw inverted."""
    T_wc = invert_pose(T_cw)
    q = np.asarray(q_xyzw)
    assert abs(np.linalg.norm(q) - 1) < 1e-9 and q[3] >= 0
    np.testing.assert_allclose(position, T_wc[:3, 3], atol=1e-12)
    np.testing.assert_allclose(quat_to_rotmat(q[[3, 0, 1, 2]]), T_wc[:3, :3], atol=1e-9)


@pytest.fixture(scope="module")
def grpc_server(runtime):
    srv = serve(runtime, port=0, settings=ServerSettings(max_sessions=4, warmup=False, reloc_phases=False))
    yield srv
    srv.stop(grace_s=1)


def test_grpc_nan_depth_and_camera_pose(grpc_server, seq, frames, reference):
    cam = seq.camera
    with RideClient(f"127.0.0.1:{grpc_server.port}") as c:
        opts = SessionOptions(FramePolicy.PROCESS_ALL, DepthEncoding.FLOAT32_M_NAN)
        sid = c.create_session("room", cam.K, cam.width, cam.height, options=opts).session_id
        for r, ref in zip(c.stream_frames(sid, frames[:3]), reference[:3]):
            assert np.array_equal(r.T_cw, ref.T_cw) and not r.rectified
            _check_camera_pose(r.camera_position, r.camera_orientation_xyzw, r.T_cw)
            # NaN exactly where the runtime's depth is invalid; the decoded depth reads 0 there
            assert np.array_equal(r.valid, ref.valid) and np.array_equal(r.depth, ref.depth)


def test_grpc_distorted_camera_is_undistorted_by_the_server(grpc_server, runtime, seq, frames):
    """A session created with plumb_bob coefficients: the server undistorts each frame (the same
    result as the runtime's own distorted session), says so, and echoes the lens; a model with
    the wrong number of coefficients is INVALID_ARGUMENT naming it."""
    cam = seq.camera
    dist = [QueryFrame(distort_image(f.image, cam.K, PLUMB_BOB_D), f.T_cw_coarse, f.timestamp_ns) for f in frames[:3]]
    state = runtime.new_session(
        "room", cam.K, cam.width, cam.height, distortion_model="plumb_bob", distortion=PLUMB_BOB_D
    )
    want = []
    for f in dist:
        res, state = runtime.step(f, state)
        want.append(res)
    with RideClient(f"127.0.0.1:{grpc_server.port}") as c:
        info = c.create_session(
            "room", cam.K, cam.width, cam.height, distortion_model="plumb_bob", distortion=tuple(PLUMB_BOB_D)
        )
        assert info.distortion_model == "plumb_bob" and info.distortion == tuple(PLUMB_BOB_D)
        for r, ref in zip(c.stream_frames(info.session_id, dist), want):
            assert r.rectified and np.array_equal(r.T_cw, ref.T_cw) and np.array_equal(r.depth, ref.depth)
        with pytest.raises(RemoteError) as e:
            c.create_session("room", cam.K, cam.width, cam.height, distortion_model="plumb_bob", distortion=(0.1, 0.2))
        assert e.value.code == "INVALID_ARGUMENT" and "plumb_bob needs 5" in e.value.details


@pytest.fixture(scope="module")
def http(runtime):
    m = SessionManager(runtime, max_sessions=4, reloc_phases=False).start()
    srv = start_http(m)
    with httpx.Client(base_url=srv.url, timeout=60) as client:
        yield client
    srv.stop()
    m.stop()


def test_http_nan_depth_camera_pose_and_lens(http, seq, frames, reference):
    body = create_body(seq, depth_encoding="FLOAT32_M_NAN")
    r = http.post("/v1/sessions", json=body)
    assert r.status_code == 201 and r.json()["camera"]["distortion"] is None
    sid = r.json()["session_id"]
    js = http.post(f"/v1/sessions/{sid}/frames", files=frame_parts(frames[0])).json()
    assert js["depth"]["format"] == "float32_nan" and js["rectified"] is False
    raw = np.frombuffer(base64.b64decode(js["depth"]["data"]), "<f4").reshape(js["height"], js["width"])
    assert np.array_equal(np.isnan(raw), ~reference[0].valid)
    assert np.array_equal(raw[reference[0].valid], reference[0].depth[reference[0].valid])
    _check_camera_pose(js["camera_pose"]["position"], js["camera_pose"]["orientation_xyzw"], reference[0].T_cw)
    # a distorted camera: echoed, and its results rectified; a wrong coefficient count is a 400
    lens = {"model": "plumb_bob", "coefficients": PLUMB_BOB_D.tolist()}
    r = http.post("/v1/sessions", json=create_body(seq) | {"distortion": lens})
    assert r.status_code == 201 and r.json()["camera"]["distortion"] == lens
    f = frames[0]
    img = distort_image(f.image, seq.camera.K, PLUMB_BOB_D)
    js = http.post(
        f"/v1/sessions/{r.json()['session_id']}/frames",
        files=frame_parts(QueryFrame(img, f.T_cw_coarse, f.timestamp_ns)),
    )
    assert js.status_code == 200 and js.json()["rectified"] is True
    bad = http.post(
        "/v1/sessions", json=create_body(seq) | {"distortion": {"model": "plumb_bob", "coefficients": [0.1]}}
    )
    assert bad.status_code == 400 and bad.headers["content-type"].startswith("application/problem+json")
    assert "distortion" in bad.json()["detail"]
