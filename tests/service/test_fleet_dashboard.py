"""The fleet view: ``/v1/fleet/sessions`` (every live session in the state store, with the replica
holding its lease and the one that wrote last), ``.../{id}/frames`` and ``.../{id}/preview.png``,
owner-filtered with API keys; and the dashboard's Fleet tab end to end in headless Chromium over
two SessionManagers sharing one MemoryStore (two replicas), real frames through both."""

from __future__ import annotations

import inspect
import shutil
import time

import cv2
import httpx
import numpy as np
import pytest
from http_helpers import create_body, post_frame, start_http

from ride.config import ServerSettings
from service.auth import owner_id
from service.sessions import SessionManager
from service.store import FRAME_SERIES, MemoryStore, meta_for

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
KEY_A, KEY_B = "fleet-key-aaaa-0001", "fleet-key-bbbb-0002"
# the manager writes every session, its frame summaries and depth previews to its store
MANAGER_RECORDS = {"store", "replica_id"} <= set(inspect.signature(SessionManager.__init__).parameters)


def _png(width: int = 160, height: int = 120) -> bytes:
    img = np.zeros((height, width, 3), np.uint8)
    img[:, : width // 2] = (255, 80, 0)
    return cv2.imencode(".png", img)[1].tobytes()


def _summary(i: int, replica: str) -> dict:
    alpha = 0.01 * i
    return {
        "index": i,
        "timestamp_ns": 10**18 + i,
        "t": time.time(),
        "total_ms": 20.0 + i,
        "queue_ms": 0.5,
        "n_anchors": 100 + i,
        "alpha_global": alpha,
        "scale": float(np.exp(alpha)),
        "status": "OK",
        "pose_source": "reloc" if i % 8 == 0 else "track",
        "position": [0.1 * i, 0.0, 1.5],
        "replica": replica,
    }


def _put(store: MemoryStore, state, sid: str, owner: str | None, replica: str, n_frames: int, *, hold: bool = True):
    """A session in ``store`` as ``replica`` writes it: its state under its lease, ``n_frames``
    summaries and (when it has frames) a preview; the lease released unless ``hold``."""
    lease = store.acquire(sid, replica, ttl_s=60)
    meta = meta_for(state, session_id=sid, owner=owner, options={"frame_policy": "PROCESS_ALL"}, replica=replica)
    assert store.put(lease, meta, state, keep=2, ttl_s=60)
    for i in range(n_frames):
        store.record_frame(sid, _summary(i, replica), _png() if i == n_frames - 1 else None, ttl_s=60)
    if not hold:
        store.release(sid, lease)


@pytest.fixture
def fleet_app(runtime, seq):
    """One app whose manager has a MemoryStore attached as replica "a", with API keys; the store
    also holds sessions written by a replica "b"."""
    m = SessionManager(runtime, max_sessions=4)
    m.store, m.replica_id = MemoryStore(), "a"
    srv = start_http(m, ServerSettings(max_sessions=4, api_keys=(KEY_A, KEY_B)))
    yield m, srv
    srv.stop()


def test_fleet_endpoints_list_the_store_for_the_callers_key(fleet_app, runtime, seq):
    m, srv = fleet_app
    cam = seq.camera
    state = runtime.new_session("room", cam.K, cam.width, cam.height)
    _put(m.store, state, "s-a", owner_id(KEY_A), "a", 5)
    _put(m.store, state, "s-b", owner_id(KEY_A), "b", 3)
    _put(m.store, state, "s-free", owner_id(KEY_A), "b", 0, hold=False)
    _put(m.store, state, "s-other", owner_id(KEY_B), "b", 2)
    with httpx.Client(base_url=srv.url, headers={"x-api-key": KEY_A}, timeout=30) as c:
        js = c.get("/v1/fleet/sessions").json()
        assert js["replica"] == "a" and js["state_store"] == "memory"
        rows = {x["session_id"]: x for x in js["sessions"]}
        assert set(rows) == {"s-a", "s-b", "s-free"}  # not key B's session
        assert [rows[s]["holder"] for s in ("s-a", "s-b", "s-free")] == ["a", "b", None]
        assert [rows[s]["last_writer"] for s in ("s-a", "s-b", "s-free")] == ["a", "b", "b"]
        assert 0 < rows["s-a"]["holder_ttl_s"] <= 60 and rows["s-free"]["holder_ttl_s"] is None
        assert rows["s-a"]["map_id"] == "room" and rows["s-a"]["frames_processed"] == 0
        assert (rows["s-a"]["width"], rows["s-a"]["height"]) == (cam.width, cam.height)
        assert rows["s-a"]["last_timestamp_ns"] is None and rows["s-a"]["age_s"] >= 0

        frames = c.get("/v1/fleet/sessions/s-b/frames").json()
        assert frames["session_id"] == "s-b"
        assert [_strip_t(f) for f in frames["frames"]] == [_strip_t(_summary(i, "b")) for i in range(3)]
        assert [f["index"] for f in c.get("/v1/fleet/sessions/s-a/frames?limit=2").json()["frames"]] == [3, 4]
        for bad in ("0", str(FRAME_SERIES + 1), "x"):
            r = c.get(f"/v1/fleet/sessions/s-a/frames?limit={bad}")
            assert r.status_code == 400 and r.json()["code"] == "INVALID_ARGUMENT", r.text

        r = c.get("/v1/fleet/sessions/s-a/preview.png")
        assert r.status_code == 200 and r.headers["content-type"] == "image/png" and r.content == _png()
        r = c.get("/v1/fleet/sessions/s-free/preview.png")  # no frame yet: no preview
        assert r.status_code == 404 and r.json()["code"] == "NOT_FOUND"
        for path in (
            "/v1/fleet/sessions/s-other/frames",
            "/v1/fleet/sessions/s-other/preview.png",
            "/v1/fleet/sessions/nope/frames",
        ):
            r = c.get(path)  # another key's session is as unknown as one that does not exist
            assert r.status_code == 404 and r.json()["code"] == "NOT_FOUND", (path, r.text)
    with httpx.Client(base_url=srv.url, headers={"x-api-key": KEY_B}, timeout=30) as c:
        assert [x["session_id"] for x in c.get("/v1/fleet/sessions").json()["sessions"]] == ["s-other"]
        assert len(c.get("/v1/fleet/sessions/s-other/frames").json()["frames"]) == 2
    with httpx.Client(base_url=srv.url, timeout=30) as c:
        assert c.get("/v1/fleet/sessions").status_code == 401


def _strip_t(d: dict) -> dict:
    return {k: v for k, v in d.items() if k != "t"}


def test_non_finite_numbers_in_a_summary_are_null(fleet_app, runtime, seq):
    m, srv = fleet_app
    cam = seq.camera
    _put(m.store, runtime.new_session("room", cam.K, cam.width, cam.height), "s-nan", owner_id(KEY_A), "a", 0)
    m.store.record_frame(
        "s-nan", _summary(0, "a") | {"alpha_global": float("nan"), "scale": float("inf")}, None, ttl_s=60
    )
    with httpx.Client(base_url=srv.url, headers={"x-api-key": KEY_A}, timeout=30) as c:
        (f,) = c.get("/v1/fleet/sessions/s-nan/frames").json()["frames"]
        assert f["alpha_global"] is None and f["scale"] is None and f["n_anchors"] == 100


# ---- the Fleet view in Chromium over two replicas ------------------------------------------------


def _wait(cond, timeout_s: float, what: str):
    t_end = time.monotonic() + timeout_s
    while True:
        v = cond()
        if v:
            return v
        assert time.monotonic() < t_end, f"timed out waiting for {what}"
        time.sleep(0.1)


@pytest.fixture
def browser():
    if CHROMIUM is None or CHROMEDRIVER is None:
        pytest.skip("needs Debian packages chromium and chromium-driver (apt-get install -y chromium chromium-driver)")
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--window-size=1400,1100",
    ):
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=opts)  # the system chromedriver
    driver.set_page_load_timeout(60)
    yield driver
    driver.quit()


@pytest.fixture
def two_replicas(runtime):
    """Two SessionManagers over one MemoryStore, "replica-a" behind the HTTP app, "replica-b" beside it."""
    if not MANAGER_RECORDS:
        pytest.skip("SessionManager does not write sessions and frame summaries to a state store yet")
    store = MemoryStore()
    # leases long enough that no renewal tick (every third of it) lets an idle session go mid-test
    kw = {"lease_ttl_s": 3600.0} if "lease_ttl_s" in inspect.signature(SessionManager.__init__).parameters else {}
    a = SessionManager(runtime, max_sessions=4, store=store, replica_id="replica-a", **kw).start()
    b = SessionManager(runtime, max_sessions=4, store=store, replica_id="replica-b", **kw).start()
    b.record_frames = True  # as the HTTP app beside replica-b would set it
    srv = start_http(a, ServerSettings(max_sessions=4))
    yield a, b, srv
    srv.stop()
    a.stop()
    b.stop()


def _fresh(fn, tries: int = 20):
    """``fn()``, again when an element it touched went stale: the table is rendered again every
    second, so an element found just before may be gone."""
    from selenium.common.exceptions import StaleElementReferenceException

    for _ in range(tries - 1):
        try:
            return fn()
        except StaleElementReferenceException:
            time.sleep(0.05)
    return fn()


def test_the_fleet_view_lists_both_replicas_and_watches_a_session(browser, two_replicas, seq, frames, tmp_path):
    from selenium.webdriver.common.by import By

    a, b, srv = two_replicas
    n_a, n_b = 3, 5
    with httpx.Client(base_url=srv.url, timeout=120) as c:
        r = c.post("/v1/sessions", json=create_body(seq))
        assert r.status_code == 201, r.text
        sid_a = r.json()["session_id"]
        for f in frames[:n_a]:  # through the HTTP app: replica-a steps them
            assert post_frame(c, sid_a, f).status_code == 200
    cam = seq.camera
    sid_b = b.create("room", cam.K, cam.width, cam.height).session_id
    for f in frames[:n_b]:  # replica-b steps its own session
        b.process(sid_b, f)
    _wait(lambda: len(a.store.frames(sid_a)) == n_a and len(a.store.frames(sid_b)) == n_b, 30, "the summaries")
    _wait(lambda: a.store.preview(sid_b), 30, "replica-b's preview")

    browser.get(srv.url + "/")
    by_id = lambda i: browser.find_element(By.ID, i)  # noqa: E731
    _wait(lambda: by_id("ready").text == "ready", 30, "/readyz")
    by_id("tab-fleet").click()
    row = lambda sid: browser.find_elements(By.CSS_SELECTOR, f'#fleet-rows tr[data-session-id="{sid}"]')  # noqa: E731
    _wait(lambda: row(sid_a) and row(sid_b), 30, "both sessions in the table")
    assert by_id("session-view").is_displayed() is False and by_id("fleet-view").is_displayed()
    cells = _fresh(
        lambda: {sid: [td.text for td in row(sid)[0].find_elements(By.TAG_NAME, "td")] for sid in (sid_a, sid_b)}
    )
    assert cells[sid_a][:5] == [sid_a, "room", "replica-a", "replica-a", str(n_a)], cells
    assert cells[sid_b][:5] == [sid_b, "room", "replica-b", "replica-b", str(n_b)], cells
    assert "2 sessions" in by_id("fleet-summary").text and "answered by replica-a" in by_id("fleet-summary").text

    _fresh(lambda: row(sid_b)[0].click())
    _wait(
        lambda: browser.execute_script("return document.getElementById('fleet-preview').naturalWidth") > 0,
        30,
        "the depth preview",
    )
    for plot in ("plot-latency", "plot-anchors", "plot-scale"):
        _wait(lambda p=plot: by_id(p).get_attribute("data-points") == str(n_b), 30, f"{plot} with {n_b} points")
    last = a.store.frames(sid_b)[-1]
    assert (
        by_id("watch-frame").text.startswith(f"{n_b - 1}: {last['status']}")
        and "replica-b" in by_id("watch-frame").text
    )
    assert by_id("watch-holder").text == "replica-b"
    assert by_id("watch-anchors").text == str(last["n_anchors"])
    assert by_id("watch-position").text.split() == [f"{x:.3f}" for x in last["position"]]
    assert by_id("watch-scale").text.startswith(f"{last['scale']:.4f}")
    width = browser.execute_script("return document.getElementById('fleet-preview').naturalWidth")
    assert 0 < width <= 160
    # the plot is drawn: its canvas has pixels of the line's colour
    png = browser.get_screenshot_as_png()
    (tmp_path / "fleet.png").write_bytes(png)  # kept by pytest for a look when this fails
    shot = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    r = by_id("plot-latency").rect
    region = shot[int(r["y"]) : int(r["y"] + r["height"]), int(r["x"]) : int(r["x"] + r["width"])]
    line = np.all(np.abs(region.astype(int) - (165, 111, 74)) <= 40, axis=2)  # #4a6fa5 in BGR
    assert line.sum() > 50, line.sum()

    # the other session: its own points; the existing session view is still there
    _fresh(lambda: row(sid_a)[0].click())
    _wait(lambda: by_id("plot-anchors").get_attribute("data-points") == str(n_a), 30, f"{n_a} points of {sid_a}")
    assert by_id("fleet-error").text == ""
    by_id("tab-session").click()
    assert by_id("session-view").is_displayed() and not by_id("fleet-view").is_displayed()
