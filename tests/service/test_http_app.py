"""The HTTP app under a REAL uvicorn server on a free port over a real Runtime (the test client
only for a few extra cases): results identical to ``runtime.step``, ordering, errors as problem
details, 405 with Allow, the limits the schema states and the server enforces, links, limits with
Retry-After, readiness, metrics, settings, every kind of bad input (the session unharmed) and a
seeded fuzz run."""

from __future__ import annotations

import json
import threading
import time

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from http_helpers import assert_result, create_body, frame_parts, new_session, post_frame, start_http

from ride.config import ServerSettings, load_config
from ride.errors import ConfigError
from ride.reloc.matching.base import MIN_IMAGE_SIDE_PX as MIN_MATCH_SIDE_PX
from ride.runtime.pipeline import QueryFrame
from ride.validation import MAX_IMAGE_SIDE_PX
from service.http_app import create_app
from service.sessions import SessionManager


@pytest.fixture(scope="module")
def manager(runtime):
    # every route on the schedule of a route run alone, so results compare with direct steps
    m = SessionManager(runtime, max_sessions=8, max_queued_frames=4, reloc_phases=False).start()
    yield m
    m.stop()


@pytest.fixture(scope="module")
def server(manager):
    srv = start_http(manager, ServerSettings(max_sessions=8, max_queued_frames=4, max_message_mb=1.0))
    yield srv
    srv.stop()


@pytest.fixture
def client(server):
    with httpx.Client(base_url=server.url, timeout=60) as c:
        yield c


def _replace(frame: QueryFrame, **kw) -> QueryFrame:
    return QueryFrame(
        kw.get("image", frame.image),
        kw.get("T_cw_coarse", frame.T_cw_coarse),
        kw.get("timestamp_ns", frame.timestamp_ns),
    )


# ---- results and session operations -------------------------------------------------------------


def test_frames_equal_runtime_step_float32_in_order(client, seq, frames, reference):
    sid = new_session(client, seq)
    for f, ref in zip(frames, reference):
        r = post_frame(client, sid, f, depth_format="float32")
        assert r.status_code == 200, r.text
        js = r.json()
        assert js["depth"]["format"] == "float32" and js["valid_mask"]["format"] == "packbits"
        assert js["dropped_before"] == 0 and (js["width"], js["height"]) == (seq.camera.width, seq.camera.height)
        assert_result(js, ref)
    assert reference[-1].scale_initialised  # the comparison covered real metric depth
    info = client.get(f"/v1/sessions/{sid}").json()
    assert info["frames_processed"] == len(frames) and info["status"] == "ACTIVE"
    assert info["last_timestamp_ns"] == frames[-1].timestamp_ns
    assert client.delete(f"/v1/sessions/{sid}").json()["status"] == "CLOSED"


def test_png16_default_within_half_a_millimetre_and_png8_mask(client, seq, frames, reference):
    sid = new_session(client, seq)
    for i, (f, ref) in enumerate(zip(frames[:4], reference[:4])):
        js = post_frame(client, sid, f, **({"mask_format": "png8"} if i % 2 else {})).json()
        assert js["valid_mask"]["format"] == ("png8" if i % 2 else "packbits")
        assert js["depth"]["format"] == "png16"
        assert_result(js, ref, tol_m=0.0005)  # rounding to the nearest mm
    client.delete(f"/v1/sessions/{sid}")


def test_session_ops_and_maps(client, seq):
    maps = client.get("/v1/maps").json()
    assert [m["map_id"] for m in maps] == ["room"] and maps[0]["n_gaussians"] > 0
    r = client.post("/v1/sessions", json=create_body(seq, frame_policy="DROP_STALE", depth_encoding="FLOAT32_M"))
    assert r.status_code == 201
    info = r.json()
    assert info["options"] == {"frame_policy": "DROP_STALE", "depth_encoding": "FLOAT32_M"}
    assert info["camera"]["width"] == seq.camera.width and info["frames_processed"] == 0
    sid = info["session_id"]
    assert client.get(f"/v1/sessions/{sid}").json()["session_id"] == sid
    assert client.delete(f"/v1/sessions/{sid}").status_code == 200
    r = client.get(f"/v1/sessions/{sid}")
    assert r.status_code == 409 and r.json()["code"] == "FAILED_PRECONDITION" and "closed" in r.json()["detail"]


def test_snapshot_resume_by_bytes_and_by_id(client, seq, frames, reference):
    sid = new_session(client, seq, depth_encoding="FLOAT32_M")
    for f in frames[:3]:
        assert post_frame(client, sid, f).status_code == 200
    snap = client.post(f"/v1/sessions/{sid}/snapshot")
    assert snap.status_code == 200 and snap.headers["content-type"] == "application/octet-stream"
    assert snap.headers["x-ride-frames-processed"] == "3"
    assert client.post(f"/v1/sessions/{sid}/resume").json()["frames_processed"] == 3
    r = client.post(
        "/v1/sessions:resume?depth_encoding=FLOAT32_M",
        content=snap.content,
        headers={"content-type": "application/octet-stream"},
    )
    assert r.status_code == 201, r.text
    new = r.json()["session_id"]
    assert new != sid and r.json()["frames_processed"] == 3
    for f, ref in zip(frames[3:5], reference[3:5]):
        assert_result(post_frame(client, new, f).json(), ref)  # float32 from the session's option
    bad = client.post("/v1/sessions:resume", content=b"not a snapshot")
    assert bad.status_code == 400 and "session state" in bad.json()["detail"]
    for s in (sid, new):
        client.delete(f"/v1/sessions/{s}")


def test_openapi_lists_routes(client):
    schema = client.get("/openapi.json").json()
    paths = schema["paths"]
    for path, methods in {
        "/v1/sessions": {"post"},
        "/v1/sessions/{session_id}": {"get", "delete"},
        "/v1/sessions/{session_id}/frames": {"post"},
        "/v1/sessions/{session_id}/snapshot": {"post"},
        "/v1/sessions/{session_id}/resume": {"post"},
        "/v1/sessions:resume": {"post"},
        "/v1/maps": {"get"},
        "/v1/info": {"get"},
        "/healthz": {"get"},
        "/readyz": {"get"},
        "/metrics": {"get"},
    }.items():
        assert methods <= set(paths[path]), path
    frame_body = paths["/v1/sessions/{session_id}/frames"]["post"]["requestBody"]["content"]
    assert "multipart/form-data" in frame_body
    assert "FrameResultOut" in schema["components"]["schemas"]


def test_dashboard_is_served(client):
    r = client.get("/")
    assert r.status_code == 200 and "depth-canvas" in r.text
    for f in ("app.js", "style.css"):
        assert client.get(f"/dashboard/{f}").status_code == 200
    assert "turbo" in client.get("/dashboard/app.js").text


# ---- the contract: problem details, Allow, the limits the schema states, links -------------------


def test_errors_are_problem_details_and_405_lists_the_allowed_methods(client):
    r = client.get("/v1/sessions/0123456789abcdef")
    assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
    assert r.json() == {
        "type": "about:blank",
        "title": "Not Found",
        "status": 404,
        "detail": "unknown session '0123456789abcdef'",
        "code": "NOT_FOUND",
    }
    for method, path, allow in (
        ("TRACE", "/v1/sessions/0123456789abcdef", "DELETE, GET"),
        ("PUT", "/v1/sessions", "POST"),
        ("DELETE", "/v1/maps", "GET"),
        ("OPTIONS", "/v1/sessions/0123456789abcdef/frames", "POST"),
        ("POST", "/healthz", "GET"),
        ("POST", "/dashboard/app.js", "GET, HEAD"),  # static files answer HEAD too
    ):
        r = client.request(method, path)
        assert r.status_code == 405 and r.headers.get("allow") == allow, (method, path, r.headers)
        assert r.headers["content-type"] == "application/problem+json"
        assert r.json()["code"] == "UNIMPLEMENTED" and r.json()["title"] == "Method Not Allowed"
        assert f"{method} is not a method of {path}; it serves {allow}" == r.json()["detail"]
    r = client.get("/v1/nowhere")
    assert r.status_code == 404 and r.json()["code"] == "NOT_FOUND" and "GET /v1/nowhere" in r.json()["detail"]


def _create(client, seq, **fields) -> httpx.Response:
    return client.post("/v1/sessions", json={**create_body(seq), **fields})


def test_schema_states_the_limits_the_server_enforces(client, seq):
    schema = client.get("/openapi.json").json()
    models = schema["components"]["schemas"]
    create = models["CreateSessionIn"]["properties"]
    for side in ("width", "height"):
        assert (create[side]["type"], create[side]["minimum"], create[side]["maximum"]) == (
            "integer",
            MIN_MATCH_SIDE_PX,
            MAX_IMAGE_SIDE_PX,
        )
    assert create["fx"]["exclusiveMinimum"] == create["fy"]["exclusiveMinimum"] == 0
    assert create["map_id"]["enum"] == ["room"]  # the maps this replica serves
    meta = models["FrameMeta"]
    ts = meta["properties"]["timestamp_ns"]
    assert (ts["type"], ts["minimum"], ts["maximum"]) == ("integer", -(2**63), 2**63 - 1)
    pose = meta["properties"]["T_cw_coarse"]
    assert pose["minItems"] == pose["maxItems"] == 16 and meta["additionalProperties"] is False
    assert set(meta["required"]) == {"T_cw_coarse", "timestamp_ns"}
    upload = schema["paths"]["/v1/sessions/{session_id}/frames"]["post"]["requestBody"]
    form = upload["content"]["multipart/form-data"]
    assert upload["required"] and form["schema"]["required"] == ["image", "meta"]
    assert form["schema"]["properties"]["meta"] == {"$ref": "#/components/schemas/FrameMeta"}
    assert form["encoding"]["meta"]["contentType"] == "application/json"
    resume = schema["paths"]["/v1/sessions:resume"]["post"]
    assert resume["requestBody"]["required"] and "application/octet-stream" in resume["requestBody"]["content"]
    params = {p["name"]: p["schema"]["$ref"].rsplit("/", 1)[1] for p in resume["parameters"]}
    assert params == {"frame_policy": "FramePolicy", "depth_encoding": "DepthEncoding"}
    assert models["FramePolicy"]["enum"] == ["PROCESS_ALL", "DROP_STALE"]
    assert set(models["DepthEncoding"]["enum"]) == {"FLOAT32_M", "UINT16_MM", "FLOAT32_M_NAN"}
    ops = [op for path in schema["paths"].values() for op in path.values()]
    assert not any("422" in op["responses"] for op in ops)  # this app answers 400, never 422
    for op in ops:
        for status, response in op["responses"].items():
            if status >= "400":
                assert response["content"] == {
                    "application/problem+json": {"schema": {"$ref": "#/components/schemas/ProblemOut"}}
                }, (op["operationId"], status)
    assert "Retry-After" in schema["paths"]["/v1/sessions"]["post"]["responses"]["429"]["headers"]
    assert "1048576 bytes" in schema["paths"]["/v1/sessions"]["post"]["responses"]["413"]["description"]
    # each bound answers as the schema says: in, accepted; one past it, 400 naming the field and the limit
    for fields in (
        dict(width=MIN_MATCH_SIDE_PX, height=MIN_MATCH_SIDE_PX, cx=15.5, cy=15.5),
        dict(width=MAX_IMAGE_SIDE_PX, height=MAX_IMAGE_SIDE_PX),
        dict(width=160.0),  # a JSON Schema integer
        dict(fx=1e-300),
    ):
        r = _create(client, seq, **fields)
        assert r.status_code == 201, (fields, r.text)
        client.delete(f"/v1/sessions/{r.json()['session_id']}")
    for fields, clause in (
        (dict(width=0), f"width: Input should be greater than or equal to {MIN_MATCH_SIDE_PX}"),
        (dict(height=MIN_MATCH_SIDE_PX - 1), f"height: Input should be greater than or equal to {MIN_MATCH_SIDE_PX}"),
        (dict(width=MAX_IMAGE_SIDE_PX + 1), f"width: Input should be less than or equal to {MAX_IMAGE_SIDE_PX}"),
        (dict(width=100_000, height=100_000), f"height: Input should be less than or equal to {MAX_IMAGE_SIDE_PX}"),
        (dict(width="160"), "width: Input should be a valid integer"),
        (dict(width=160.5), "width: Input should be a valid integer"),
        (dict(width=True), "width: Input should be a valid integer"),
        (dict(fx=0.0), "fx: Input should be greater than 0"),
        (dict(fy=-525.0), "fy: Input should be greater than 0"),
        (dict(fx="525"), "fx: Input should be a valid number"),
        (dict(cx=9000.0), "cx: Input should be less than or equal to 8191.5"),
        (dict(cx=500.0), "principal point (500, 59.5) lies outside a 160x120 image"),
        (dict(map_id="nowhere"), "unknown map 'nowhere'"),
    ):
        r = _create(client, seq, **fields)
        assert r.status_code == (404 if "map_id" in fields else 400), (fields, r.text)
        assert clause in r.json()["detail"], (fields, r.json()["detail"])
    r = client.post("/v1/sessions:resume?frame_policy=SOMETIMES", content=b"x")
    assert r.status_code == 400 and "frame_policy" in r.json()["detail"] and "PROCESS_ALL" in r.json()["detail"]


def test_timestamps_outside_int64_are_refused_and_int64_max_is_served(client, seq, frames):
    sid = new_session(client, seq)
    for ts, clause in (
        (2**63, f"less than or equal to {2**63 - 1}"),
        (2**70, f"less than or equal to {2**63 - 1}"),
        (-(2**63) - 1, f"greater than or equal to {-(2**63)}"),
        (1.5, "a valid integer"),
        ("7", "a valid integer"),
    ):
        r = post_frame(client, sid, frames[0], timestamp_ns=ts)
        assert r.status_code == 400 and f"meta: timestamp_ns: Input should be {clause}" in r.json()["detail"], r.text
    assert client.get(f"/v1/sessions/{sid}").json()["frames_processed"] == 0
    r = post_frame(client, sid, frames[0], timestamp_ns=2**63 - 1)
    assert r.status_code == 200 and r.json()["timestamp_ns"] == 2**63 - 1
    assert client.get(f"/v1/sessions/{sid}").json()["last_timestamp_ns"] == 2**63 - 1
    snap = client.post(f"/v1/sessions/{sid}/snapshot")
    assert snap.status_code == 200 and snap.headers["x-ride-last-timestamp-ns"] == str(2**63 - 1)
    client.delete(f"/v1/sessions/{sid}")


def test_links_lead_from_a_returned_session_to_the_operations_on_it(client, seq, frames):
    schema = client.get("/openapi.json").json()
    ops = {op["operationId"]: path for path, item in schema["paths"].items() for op in item.values()}
    on_session = {"get_session", "close_session", "process_frame", "snapshot_session", "resume_session"}
    for path in ("/v1/sessions", "/v1/sessions:resume"):
        links = schema["paths"][path]["post"]["responses"]["201"]["links"]
        assert {link["operationId"] for link in links.values()} == on_session, path
        for link in links.values():
            assert "{session_id}" in ops[link["operationId"]]
            assert link["parameters"] == {"session_id": "$response.body#/session_id"}
    (snapshot_link,) = schema["paths"]["/v1/sessions/{session_id}/snapshot"]["post"]["responses"]["200"][
        "links"
    ].values()
    assert snapshot_link == {
        "operationId": "resume_from_bytes",
        "requestBody": "$response.body",
        "description": "a new session continuing this snapshot",
    }
    # followed by hand, each link gives what it promises
    created = _create(client, seq).json()
    sid = created["session_id"]  # $response.body#/session_id
    assert client.get(f"/v1/sessions/{sid}").status_code == 200
    assert post_frame(client, sid, frames[0]).status_code == 200
    snap = client.post(f"/v1/sessions/{sid}/snapshot")
    assert snap.status_code == 200
    assert client.post(f"/v1/sessions/{sid}/resume").status_code == 200
    resumed = client.post("/v1/sessions:resume", content=snap.content)  # requestBody: $response.body
    assert resumed.status_code == 201 and resumed.json()["frames_processed"] == 1
    for s in (sid, resumed.json()["session_id"]):
        assert client.delete(f"/v1/sessions/{s}").status_code == 200


# ---- limits, readiness, metrics, settings -------------------------------------------------------


@pytest.fixture
def gated_http(gated):
    m = SessionManager(gated, max_sessions=2, max_queued_frames=2, idle_timeout_s=30).start()
    srv = start_http(m)
    yield m, srv
    gated.gate.set()
    srv.stop()
    m.stop()


def test_caps_answer_429_with_retry_after(gated_http, gated, seq, frames):
    m, srv = gated_http
    with httpx.Client(base_url=srv.url, timeout=60) as c:
        sid = new_session(c, seq)
        new_session(c, seq)
        r = c.post("/v1/sessions", json=create_body(seq))
        assert r.status_code == 429 and r.headers["content-type"] == "application/problem+json"
        problem = r.json()
        assert problem["code"] == "RESOURCE_EXHAUSTED" and problem["status"] == 429
        assert problem["title"] == "Too Many Requests" and problem["type"] == "about:blank"
        assert "max_sessions=2" in problem["detail"] and problem["retry_after_s"] > 0
        assert int(r.headers["Retry-After"]) >= 1 and int(r.headers["retry-after-ms"]) >= 0

        gated.gate.clear()
        results: dict[int, httpx.Response] = {}

        def send(i: int) -> None:
            with httpx.Client(base_url=srv.url, timeout=60) as ci:
                results[i] = post_frame(ci, sid, frames[i])

        threads = []
        for i in range(3):  # frame 0 runs (held at the gate), 1 and 2 wait in the queue
            threads.append(threading.Thread(target=send, args=(i,)))
            threads[-1].start()
            if i == 0:
                gated.wait_entered(1)
            else:
                _wait(lambda i=i: m.get(sid).queued_frames == i)
        r = post_frame(c, sid, frames[3])
        assert r.status_code == 429 and "max_queued_frames=2" in r.json()["detail"]
        assert "Retry-After" in r.headers and "retry-after-ms" in r.headers
        gated.gate.set()
        for t in threads:
            t.join(timeout=60)
        assert [results[i].json()["index"] for i in range(3)] == [0, 1, 2]  # in order, none lost
        assert post_frame(c, sid, frames[3]).json()["index"] == 3


def _wait(cond, timeout_s: float = 30.0) -> None:
    t_end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < t_end, "condition not reached"
        time.sleep(0.01)


def test_readyz_before_and_after_ready(manager):
    ready = threading.Event()
    app = create_app(lambda: manager if ready.is_set() else None, ServerSettings(), runtime_ready=ready)
    with TestClient(app) as c:
        assert c.get("/healthz").status_code == 200
        r = c.get("/readyz")
        assert r.status_code == 503 and r.headers["Retry-After"] == "1"
        r = c.get("/v1/maps")
        assert r.status_code == 503 and r.json()["code"] == "UNAVAILABLE"
        ready.set()
        assert c.get("/readyz").status_code == 200 and c.get("/readyz").json() == {"status": "ready"}
        assert c.get("/v1/maps").status_code == 200


def test_unknown_ride_env_var_is_rejected(monkeypatch):
    monkeypatch.setenv("RIDE_MAX_SESION", "3")
    with pytest.raises(ConfigError, match=r"RIDE_MAX_SESION; did you mean 'RIDE_MAX_SESSIONS'\?"):
        load_config()
    monkeypatch.delenv("RIDE_MAX_SESION")
    monkeypatch.setenv("RIDE_MAX_SESSIONS", "0")
    with pytest.raises(
        ConfigError,
        match=r"server.max_sessions \(env RIDE_MAX_SESSIONS\): Input should be greater "
        r"than or equal to 1",
    ):
        load_config()
    monkeypatch.setenv("RIDE_MAX_SESSIONS", "3")
    monkeypatch.setenv("RIDE_API_KEYS", "key-one-123,key-two-456")
    s = load_config(flags={"server.http_port": 0}).server
    assert s.max_sessions == 3 and s.api_keys == ("key-one-123", "key-two-456") and s.http_port == 0


# ---- bad input: the right code and message, the session unharmed ---------------------------------


def test_each_bad_input_is_answered_and_harms_nothing(client, server, seq, frames, reference):
    sid = new_session(client, seq, depth_encoding="FLOAT32_M")
    assert_result(post_frame(client, sid, frames[0]).json(), reference[0])
    f = frames[1]
    T_nan = f.T_cw_coarse.copy()
    T_nan[0, 3] = np.nan
    T_skew = f.T_cw_coarse.copy()
    T_skew[:3, :3] *= 1.1
    png = frame_parts(f)["image"][1]
    small = QueryFrame(frames[1].image[:64, :80].copy(), f.T_cw_coarse, f.timestamp_ns)
    cases = [
        (dict(image=b"\x89PNG not really an image"), 400, "JPEG/PNG"),
        (dict(image=png[: len(png) // 2]), 400, "image"),
        (dict(image=b""), 400, "empty"),
        ("small", 400, "the session's frames are"),
        ("nan", 400, "T_cw_coarse"),
        ("skew", 400, "T_cw_coarse"),
        ("backwards", 400, "does not increase"),
        (dict(depth_format="exr"), 400, "depth_format"),
    ]
    for case, code, text in cases:
        if case == "small":
            r = post_frame(client, sid, small)
        elif case == "nan":
            r = post_frame(client, sid, _replace(f, T_cw_coarse=T_nan))
        elif case == "skew":
            r = post_frame(client, sid, _replace(f, T_cw_coarse=T_skew))
        elif case == "backwards":
            r = post_frame(client, sid, _replace(f, timestamp_ns=frames[0].timestamp_ns))
        else:
            r = post_frame(client, sid, f, **case)
        assert r.status_code == code and r.json()["code"] == "INVALID_ARGUMENT", (case, r.text)
        assert text in r.json()["detail"], (case, r.json()["detail"])
    # malformed requests
    r = client.post(f"/v1/sessions/{sid}/frames", files={"image": ("a.png", png, "image/png")})
    assert r.status_code == 400 and "meta" in r.json()["detail"]
    r = client.post(f"/v1/sessions/{sid}/frames", files={"image": ("a.png", png), "meta": (None, "{not json")})
    assert r.status_code == 400 and "meta is not JSON" in r.json()["detail"]
    r = client.post(
        f"/v1/sessions/{sid}/frames",
        files={"image": ("a.png", png), "meta": (None, json.dumps({"T_cw_coarse": [1.0] * 16}))},
    )
    assert r.status_code == 400 and "timestamp_ns" in r.json()["detail"]
    r = client.post(f"/v1/sessions/{sid}/frames", files=frame_parts(f, T_cw_coarse=[1.0] * 15))
    assert r.status_code == 400 and "T_cw_coarse" in r.json()["detail"] and "16 items" in r.json()["detail"]
    r = client.post("/v1/sessions", json={**create_body(seq), "fx": "wide"})
    assert r.status_code == 400 and "fx" in r.json()["detail"]
    r = client.post("/v1/sessions", json={**create_body(seq), "focal": 3})
    assert r.status_code == 400 and "focal" in r.json()["detail"]
    # unknown session / map, oversized upload
    r = post_frame(client, "0123456789abcdef", f)
    assert r.status_code == 404 and r.json()["code"] == "NOT_FOUND" and "unknown session" in r.json()["detail"]
    r = client.post("/v1/sessions", json=create_body(seq, map_id="nowhere"))
    assert r.status_code == 404 and "unknown map 'nowhere'" in r.json()["detail"]
    big = np.random.default_rng(0).integers(0, 255, 1_200_000, np.uint8).tobytes()  # > max_message_mb = 1
    r = client.post(f"/v1/sessions/{sid}/frames", files=frame_parts(f, image=big))
    assert r.status_code == 413 and "at most 1048576" in r.json()["detail"]

    def chunks():  # no Content-Length: counted while buffering
        for _ in range(20):
            yield big[:100_000]

    r = client.post(f"/v1/sessions/{sid}/frames", content=chunks(), headers={"content-type": "multipart/form-data"})
    assert r.status_code == 413 and r.json()["code"] == "RESOURCE_EXHAUSTED"
    # frame after close (another session: ours goes on)
    other = new_session(client, seq)
    client.delete(f"/v1/sessions/{other}")
    r = post_frame(client, other, frames[0])
    assert r.status_code == 409 and r.json()["code"] == "FAILED_PRECONDITION" and "was closed" in r.json()["detail"]
    # the session is exactly where it was: the rest of the route matches the direct steps
    assert client.get(f"/v1/sessions/{sid}").json()["frames_processed"] == 1
    for fr, ref in zip(frames[1:], reference[1:]):
        assert_result(post_frame(client, sid, fr).json(), ref)
    client.delete(f"/v1/sessions/{sid}")


def test_fuzz_random_and_truncated_payloads_then_identical_results(client, server, seq, frames, reference):
    """Seeded junk at every route (random bytes, truncated multipart bodies and JSON, junk
    headers); never a 5xx, never a dropped connection; then a normal session is unharmed."""
    rng = np.random.default_rng(20261214)
    sid = new_session(client, seq, depth_encoding="FLOAT32_M")
    assert_result(post_frame(client, sid, frames[0]).json(), reference[0])
    # frame 1's image with frame 0's timestamp: even a payload that survives the junk is refused
    # (400, timestamp not increasing), so no fuzz case can move the session on
    stale = _replace(frames[1], timestamp_ns=frames[0].timestamp_ns)
    good = httpx.Request("POST", f"{server.url}/v1/sessions/{sid}/frames", files=frame_parts(stale))
    good_body = good.read()
    ctype = good.headers["content-type"]
    png = frame_parts(stale)["image"][1]
    meta_ok = json.loads(frame_parts(stale)["meta"][1])
    codes: dict[int, int] = {}
    for k in range(120):
        kind = k % 6
        if kind == 0:  # the real multipart body cut anywhere
            r = client.post(
                f"/v1/sessions/{sid}/frames",
                content=good_body[: int(rng.integers(0, len(good_body)))],
                headers={"content-type": ctype},
            )
        elif kind == 1:  # random bytes, random content type
            body = rng.integers(0, 256, int(rng.integers(0, 4000)), np.uint8).tobytes()
            ct = ["multipart/form-data; boundary=x", "application/json", "application/octet-stream", ctype][k % 4]
            path = [f"/v1/sessions/{sid}/frames", "/v1/sessions", "/v1/sessions:resume"][int(rng.integers(0, 3))]
            r = client.post(path, content=body, headers={"content-type": ct})
        elif kind == 2:  # the good body with random bytes flipped
            b = bytearray(good_body)
            for j in rng.integers(0, len(b), int(rng.integers(1, 50))):
                b[j] = int(rng.integers(0, 256))
            r = client.post(f"/v1/sessions/{sid}/frames", content=bytes(b), headers={"content-type": ctype})
        elif kind == 3:  # meta with random fields and values
            meta = dict(meta_ok)
            key = ["T_cw_coarse", "timestamp_ns", "depth_format", "mask_format", "extra"][int(rng.integers(0, 5))]
            meta[key] = [None, "x", -1, 1e308, [1.0] * int(rng.integers(0, 20)), {"a": 1}, True][
                int(rng.integers(0, 7))
            ]
            text = json.dumps(meta)
            text = text[: int(rng.integers(1, len(text) + 1))]
            r = client.post(f"/v1/sessions/{sid}/frames", files={"image": ("a.png", png), "meta": (None, text)})
        elif kind == 4:  # a truncated or random image with a valid meta (but an old timestamp half the time)
            img = png[: int(rng.integers(0, len(png)))] if k % 2 else rng.integers(0, 256, 500, np.uint8).tobytes()
            r = client.post(
                f"/v1/sessions/{sid}/frames", files={"image": ("a.png", img), "meta": (None, json.dumps(meta_ok))}
            )
        else:  # junk JSON to session creation and junk ids
            body = create_body(seq)
            body[list(body)[int(rng.integers(0, len(body)))]] = [None, -5, 1e9, "x", [], float("inf")][
                int(rng.integers(0, 6))
            ]
            r = client.post(
                "/v1/sessions",
                content=json.dumps(body)[: int(rng.integers(1, 200))],
                headers={"content-type": "application/json"},
            )
            junk = "".join(rng.choice(list("0123456789abcdefXYZ_-"), int(rng.integers(1, 40))))
            assert client.get(f"/v1/sessions/{junk}").status_code == 404
        codes[r.status_code] = codes.get(r.status_code, 0) + 1
        assert r.status_code < 500, (k, r.status_code, r.text[:300])
        if r.status_code == 201:  # a fuzzed create that happened to be valid: clean up
            client.delete(f"/v1/sessions/{r.json()['session_id']}")
        assert r.status_code != 200, (k, r.text[:200])  # see ``stale``
    assert codes.get(400, 0) > 50, codes
    assert client.get("/healthz").status_code == 200
    for fr, ref in zip(frames[1:], reference[1:]):
        assert_result(post_frame(client, sid, fr).json(), ref)
    client.delete(f"/v1/sessions/{sid}")


def test_a_re_posted_frame_is_answered_again_with_the_same_depth(client, seq, frames, reference):
    sid = new_session(client, seq, depth_encoding="FLOAT32_M")
    first = post_frame(client, sid, frames[0]).json()
    assert first["replayed"] is False and first["durable_frames"] == 1  # the memory store: at once
    again = post_frame(client, sid, frames[0]).json()  # its answer was lost: the client posts it again
    assert again["replayed"] is True and again["depth"] == first["depth"] and again["index"] == 0
    assert_result(post_frame(client, sid, frames[1]).json(), reference[1])
    info = client.get(f"/v1/sessions/{sid}").json()
    assert info["frames_processed"] == 2 and info["durable_frames"] == 2 and info["replica"]
    client.delete(f"/v1/sessions/{sid}")
