"""``ride loadtest`` against the real gRPC server in-process: more sessions than the server's cap
→ the extra one is rejected cleanly (RESOURCE_EXHAUSTED with a retry hint, never an error), the
served one streams at the asked rate with latency percentiles, the server's memory is reported,
and every session is closed afterwards."""

from __future__ import annotations

import json

import pytest

from ride.cli import main
from ride.errors import ConfigError
from service.client import RideClient
from service.grpc_server import ServerSettings, serve
from service.loadtest import load_frames, run_loadtest


@pytest.fixture(scope="module")
def server(runtime):
    srv = serve(runtime, port=0, settings=ServerSettings(max_sessions=1, idle_timeout_s=60, warmup=False))
    yield srv
    srv.stop(grace_s=1)


@pytest.mark.slow
def test_loadtest_cli_reports_latency_fps_rejections_and_memory(server, seq, tmp_path, capsys):
    out = tmp_path / "lt.json"
    rc = main(
        [
            "loadtest",
            "--server",
            f"127.0.0.1:{server.port}",
            "--sessions",
            "2",
            "--fps",
            "3",
            "--duration",
            "4",
            "--seq",
            str(seq.root),
            "--json",
            str(out),
        ]
    )
    printed = capsys.readouterr().out
    assert rc == 0, printed
    assert "latency send->result: p50" in printed and "server RSS" in printed
    assert "server queue wait: p50" in printed and "server compute: p50" in printed and "relocalized: " in printed
    res = json.loads(out.read_text())
    assert res["config"]["sessions"] == 2 and res["config"]["frame_size"] == [seq.camera.width, seq.camera.height]
    assert res["errors"] == {"total": 0, "codes": {}, "hung_sessions": []}
    # one session served, the other refused at the cap each time it tried (after the server's hint)
    assert res["sessions_served"] == 1 and res["rejections"]["sessions_never_served"] == 1
    assert res["rejections"]["total"] >= 1 and set(res["rejections"]["codes"]) == {"RESOURCE_EXHAUSTED"}
    assert res["rejections"]["retry_after_ms"] and min(res["rejections"]["retry_after_ms"]) > 0
    served = next(p for p in res["per_session"] if p["session_id"])
    # at most 3 fps x 4 s were scheduled; a busy machine sends fewer (late), never more, and all are answered
    assert 3 <= served["sent"] <= 13 and served["results"] == served["sent"] and served["unanswered"] == 0
    assert 0.5 < served["achieved_fps"] < 3.5 and served["late"] <= served["sent"]
    lat = res["latency_ms"]
    assert 0 < lat["p50"] <= lat["p95"] <= lat["p99"] <= lat["max"] and lat["n"] == served["results"]
    # the server's own account of each frame: its wait before the step and the step itself
    q, comp = res["queue_ms"], res["compute_ms"]
    assert 0 <= q["p50"] <= q["p95"] <= q["p99"] <= q["max"] and q["n"] == served["results"]
    assert 0 < comp["p50"] <= comp["p95"] <= comp["p99"] <= comp["max"] and comp["n"] == served["results"]
    assert comp["p50"] < lat["p50"]  # send → result also counts the transfers and the wait
    assert res["relocalized"]["n"] == served["results"] and 0 <= res["relocalized"]["share"] <= 1
    assert served["queue_ms"]["n"] == served["compute_ms"]["n"] == served["results"]
    assert res["server"]["rss_mb_max"] > 50 and res["server"]["sessions_live_max"] == 1
    assert res["server"]["sessions_live_end"] == 0  # the load test closed what it opened
    assert res["load_average"]["max_1min"] >= 0 and "environment" in res


def test_loadtest_refuses_bad_arguments_and_unknown_maps(server, seq):
    frames = load_frames(seq)
    assert len(frames) == 2 * len(seq) - 2  # forward and back, no jump
    make = lambda: RideClient(f"127.0.0.1:{server.port}")  # noqa: E731
    with pytest.raises(ConfigError, match="not served"):
        run_loadtest(make, sessions=1, fps=1, duration_s=1, frames=frames, camera=seq.camera, map_id="nope")
    with pytest.raises(ConfigError, match="sessions >= 1"):
        run_loadtest(make, sessions=0, fps=1, duration_s=1, frames=frames, camera=seq.camera)
