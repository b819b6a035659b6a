"""Helpers of the HTTP service tests: a real uvicorn server over a SessionManager, frame uploads
and comparison of a result's JSON with the runtime's own FrameResult."""

from __future__ import annotations

import json

import httpx
import numpy as np

from ride.config import ServerSettings
from ride.runtime.pipeline import FrameResult, QueryFrame
from service.codec import encode_image
from service.http_app import HttpServer, create_app
from service.http_models import decode_result_depth
from service.sessions import SessionManager


def start_http(
    manager: SessionManager,
    settings: ServerSettings | None = None,
    *,
    ready=lambda: True,
    demo=None,
) -> HttpServer:
    settings = settings or ServerSettings(
        max_sessions=manager.max_sessions, max_queued_frames=manager.max_queued_frames
    )
    app = create_app(manager, settings, runtime_ready=ready, demo=demo)
    return HttpServer(app, settings, host="127.0.0.1", port=0).start()


def create_body(seq, map_id: str = "room", **options) -> dict:
    c = seq.camera
    body = {"map_id": map_id, "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy, "width": c.width, "height": c.height}
    if options:
        body["options"] = options
    return body


def new_session(client: httpx.Client, seq, **options) -> str:
    r = client.post("/v1/sessions", json=create_body(seq, **options))
    assert r.status_code == 201, r.text
    return r.json()["session_id"]


def frame_parts(frame: QueryFrame, *, image_format: str = "png", image: bytes | None = None, **meta) -> dict:
    """httpx ``files=`` for POST /v1/sessions/{id}/frames."""
    body = {
        "T_cw_coarse": np.asarray(frame.T_cw_coarse, np.float64).ravel().tolist(),
        "timestamp_ns": frame.timestamp_ns,
        **meta,
    }
    data = encode_image(frame.image, image_format) if image is None else image
    return {
        "image": (f"frame.{image_format}", data, f"image/{image_format}"),
        "meta": (None, json.dumps(body), "application/json"),
    }


def post_frame(client: httpx.Client, sid: str, frame: QueryFrame, **kw) -> httpx.Response:
    return client.post(f"/v1/sessions/{sid}/frames", files=frame_parts(frame, **kw))


def assert_result(js: dict, ref: FrameResult, *, tol_m: float = 0.0) -> None:
    """A result's JSON equals the runtime's result: bitwise for float32, within tol_m for png16."""
    assert js["index"] == ref.index and js["timestamp_ns"] == ref.timestamp_ns and js["status"] == ref.status.value
    assert np.array_equal(np.asarray(js["T_cw"]).reshape(4, 4), ref.T_cw)
    depth, valid = decode_result_depth(js)
    assert depth.shape == ref.depth.shape and depth.dtype == np.float32
    if tol_m == 0:
        assert np.array_equal(depth, ref.depth) and np.array_equal(valid, ref.valid)
    else:
        assert not np.any(valid & ~ref.valid)
        assert np.abs(depth[valid] - ref.depth[valid]).max(initial=0.0) <= tol_m
        # only depth rounding to 0 mm or past 65.535 m may lose its mask bit
        lost = ref.valid & ~valid
        assert np.all((ref.depth[lost] < 0.0005) | (ref.depth[lost] > 65.535))
        assert np.array_equal(depth[~valid], np.zeros(int((~valid).sum()), np.float32))
    a = js["anchors"]
    assert np.array_equal(np.asarray(a["u"], np.float32), ref.anchors_uv[:, 0])
    assert np.array_equal(np.asarray(a["v"], np.float32), ref.anchors_uv[:, 1])
    assert np.array_equal(np.asarray(a["z"], np.float32), ref.anchors_z)
    assert np.array_equal(np.asarray(a["reliability"], np.float32), ref.anchors_reliability)
    assert js["alpha_global"] == ref.alpha_global and js["scale_initialised"] == ref.scale_initialised
    assert set(js["timings_ms"]) == set(ref.timings_ms) | {"queue"} and js["timings_ms"]["queue"] >= 0
    assert js["relocalized"] == ref.relocalized and js["pose_source"] == ref.pose_source
    assert set(js["cpu_ms"]) == set(ref.cpu_ms)  # CPU time differs run to run; the stages do not
    if ref.quality is not None:
        cov = np.asarray([np.nan if x is None else x for x in js["quality"]["covariance"]]).reshape(6, 6)
        assert np.array_equal(cov, np.asarray(ref.quality.covariance), equal_nan=True)
        assert js["quality"]["n_inliers"] == ref.quality.n_inliers
