"""The HTTP contract checked by a third-party OpenAPI fuzzer against the real app: schemathesis
(``st run --checks all``, phases examples, coverage, fuzzing and stateful) on a real uvicorn server
over a real SessionManager and Runtime, once without API keys and once with one (and the demo
route). No failure of any check; the stateful phase follows the schema's links from a session it
created to the operations on it. And both transports refuse the same sizes.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from http_helpers import create_body, start_http

from ride.config import ServerSettings
from ride.errors import InvalidInputError
from ride.validation import MAX_IMAGE_SIDE_PX
from service.demo_route import DemoRoute
from service.sessions import SessionManager

ST = Path(sys.executable).with_name("st")
HOOKS = Path(__file__).with_name("contract_hooks.py")
KEY = "contract-key-0001"
PHASES = ("examples", "coverage", "fuzzing", "stateful")
SEED = 20261224
# The stateful phase runs more scenarios than the others, each a chain of calls along the links
# the schema declares (none inferred).
# What the schema describes but no JSON Schema can constrain: a frame's image must decode to the
# session's size and its pose be rigid with a timestamp past the last one; a snapshot's bytes must
# be a snapshot of this runtime. A schema-valid upload may therefore get a 400, and only these
# two operations; every other check, and every other operation, is as strict as schemathesis makes it.
CONFIG = """
[cache]
enabled = false

[phases.stateful]
inference.algorithms = []  # only the links the schema declares

[phases.stateful.generation]
max-examples = 30

[[operations]]
include-operation-id = "process_frame"
checks.positive_data_acceptance.expected-statuses = ["2xx", "400", "404", "409", "429"]

[[operations]]
include-operation-id = "resume_from_bytes"
checks.positive_data_acceptance.expected-statuses = ["2xx", "400", "404", "409", "429"]
"""
# steps the stateful phase must take along the schema's own links: (operation, link name)
LINKED = {
    ("POST /v1/sessions/{session_id}/frames", "ProcessFrame"),
    ("POST /v1/sessions/{session_id}/snapshot", "SnapshotSession"),
}


def _schemathesis(url: str, out: Path, headers: dict[str, str]) -> tuple[subprocess.CompletedProcess, dict, Path]:
    """``st run`` against ``url``, bounded (10 examples an operation, 30 stateful scenarios, one
    worker, a fixed seed, nothing kept between runs); (the process, its JSON report, its NDJSON
    events file)."""
    config = out / "schemathesis.toml"
    config.write_text(CONFIG)
    cmd = [str(ST), "--config-file", str(config), "run", f"{url}/openapi.json", "--checks", "all"]
    cmd += ["--phases", ",".join(PHASES), "--max-examples", "10", "--seed", str(SEED), "--workers", "1"]
    cmd += ["--generation-database", "none", "--request-timeout", "30", "--no-color"]
    cmd += ["--report", "json,ndjson", "--report-dir", str(out)]
    for name, value in headers.items():
        cmd += ["--header", f"{name}: {value}"]
    env = {**os.environ, "SCHEMATHESIS_HOOKS": str(HOOKS)}
    proc = subprocess.run(cmd, cwd=out, env=env, capture_output=True, text=True, timeout=300)
    (report,) = out.glob("json-*.json")
    (events,) = out.glob("ndjson-*.ndjson")
    return proc, json.loads(report.read_text()), events


def _stateful_links(events: Path) -> dict[tuple[str, str], list[int]]:
    """(operation, link name) → the statuses the server answered, for every step of the stateful
    phase that followed a link the schema declares (not one schemathesis inferred)."""
    followed: dict[tuple[str, str], list[int]] = defaultdict(list)
    for line in events.read_text().splitlines():
        scenario = json.loads(line).get("ScenarioFinished")
        if scenario is None or scenario["phase"] != "stateful":
            continue
        recorder = scenario["recorder"]
        for case_id, case in recorder.get("cases", {}).items():
            transition = case.get("transition")
            if not case["is_transition_applied"] or transition is None or transition["is_inferred"]:
                continue
            value = case["value"]
            link = transition["id"].split(" -> ")[1].split("] ")[1]  # "SRC -> [201] NAME -> DST"
            status = recorder["interactions"][case_id]["response"]["status_code"]
            followed[(f"{value['method']} {value['path']}", link)].append(status)
    return followed


@pytest.mark.parametrize(
    "keys, with_demo", [((), False), ((KEY,), True)], ids=["without-keys", "with-api-key-and-demo-route"]
)
def test_schemathesis_finds_no_failure_and_follows_the_links(runtime, seq, tmp_path, keys, with_demo):
    m = SessionManager(runtime, max_sessions=512, max_queued_frames=4).start()  # room for every session it creates
    settings = ServerSettings(max_sessions=512, max_queued_frames=4, api_keys=keys)
    srv = start_http(m, settings, demo=DemoRoute(seq, map_id="room") if with_demo else None)
    try:
        proc, report, events = _schemathesis(srv.url, tmp_path, {"x-api-key": KEY} if keys else {})
    finally:
        srv.stop()
        m.stop()
    log = proc.stdout[-8000:] + proc.stderr[-2000:]
    assert report["failures"] == [] and report["errors"] == [], log
    assert proc.returncode == 0, log
    assert {p: report["phases"][p]["status"] for p in PHASES} == dict.fromkeys(PHASES, "success"), log
    n_operations = 18 if with_demo else 15  # the three demo routes are in the schema only with a demo route
    assert report["operations"]["tested"] == report["operations"]["total"] == n_operations, report["operations"]
    followed = _stateful_links(events)
    assert LINKED <= set(followed), sorted(followed)
    snapshots = followed[("POST /v1/sessions/{session_id}/snapshot", "SnapshotSession")]
    assert any(s == 200 for s in snapshots), snapshots  # frames may get 400: see CONFIG


def test_http_and_grpc_refuse_the_same_frame_sizes(runtime, seq):
    """The size cap holds over both transports: a session a pixel too large is INVALID_ARGUMENT
    over gRPC (``Runtime.new_session``, the check every transport reaches) and 400 over HTTP (the
    schema's bound, the same constant), each naming the limit; the largest allowed is accepted."""
    import httpx

    from service.client import RemoteError, RideClient
    from service.grpc_server import serve

    m = SessionManager(runtime, max_sessions=4).start()
    http = start_http(m, ServerSettings(max_sessions=4))
    grpc_srv = serve(runtime, port=0, settings=ServerSettings(max_sessions=4, warmup=False))
    cam = seq.camera
    try:
        with httpx.Client(base_url=http.url, timeout=60) as c, RideClient(f"127.0.0.1:{grpc_srv.port}") as g:
            big = MAX_IMAGE_SIDE_PX + 1
            with pytest.raises(RemoteError) as e:
                g.create_session("room", cam.K, big, big)
            assert e.value.code == "INVALID_ARGUMENT"
            assert f"..{MAX_IMAGE_SIDE_PX} px, got {big}x{big}" in e.value.details
            with pytest.raises(InvalidInputError, match=f"..{MAX_IMAGE_SIDE_PX} px, got {big}x{big}"):
                m.create("room", cam.K, big, big)
            r = c.post("/v1/sessions", json={**create_body(seq), "width": big, "height": big})
            assert r.status_code == 400 and f"less than or equal to {MAX_IMAGE_SIDE_PX}" in r.json()["detail"]
            K = np.array([[500.0, 0, 100], [0, 500.0, 100], [0, 0, 1]])
            info = g.create_session("room", K, MAX_IMAGE_SIDE_PX, MAX_IMAGE_SIDE_PX)
            assert (info.width, info.height) == (MAX_IMAGE_SIDE_PX, MAX_IMAGE_SIDE_PX)
            g.close_session(info.session_id)
    finally:
        grpc_srv.stop(grace_s=1)
        http.stop()
        m.stop()
