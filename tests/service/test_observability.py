"""Logs, traces and metrics of a replica (service/logs.py, service/tracing.py, service/metrics.py)
on real servers: JSON and text log lines with their fields, the access log of both transports,
per-frame spans with a child per stage and the client's trace context carried through both
transports (in-memory exporter), the metrics by their names checked by promtool, the Grafana
dashboard's queries, and ``ride serve`` with JSON logs and OTLP export as a real subprocess."""

from __future__ import annotations

import calendar
import dataclasses
import io
import json
import logging
import os
import re
import secrets
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import grpc
import httpx
import numpy as np
import pytest
from fastapi import FastAPI
from grpc_health.v1 import health_pb2, health_pb2_grpc
from http_helpers import frame_parts, new_session, post_frame, start_http
from opentelemetry.proto.collector.trace.v1.trace_service_pb2 import (
    ExportTraceServiceRequest,
    ExportTraceServiceResponse,
)
from opentelemetry.sdk.trace import TracerProvider
from opentelemetry.sdk.trace.export import SimpleSpanProcessor
from opentelemetry.sdk.trace.export.in_memory_span_exporter import InMemorySpanExporter

from ride.config import ServerSettings
from ride_client._gen import ride_pb2 as pb
from ride_client._gen import ride_pb2_grpc as pb_grpc
from service.grpc_server import serve
from service.http_app import HttpServer
from service.logs import JsonFormatter, TextFormatter
from service.metrics import STAGES
from service.sessions import SessionManager
from service.tracing import instrument_http_app, stage_layout, use_tracer_provider
from service.wire import frame_to_proto

REPO = Path(__file__).resolve().parents[2]
DASHBOARD = REPO / "docker" / "grafana" / "ride-dashboard.json"
RFC3339_UTC = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z$")
RELOC_PARTS = ("render", "match", "pnp")  # the stages inside reloc
ACCESS_WAIT_S = 10.0  # an access line is written when the call terminates, just after its answer


def _traceparent() -> tuple[str, str, str]:
    """(header, trace id, parent span id) of a fresh sampled W3C trace context."""
    trace_id, span_id = secrets.token_hex(16), secrets.token_hex(8)
    return f"00-{trace_id}-{span_id}-01", trace_id, span_id


def _trace_id(span) -> str:
    return f"{span.context.trace_id:032x}"


@pytest.fixture
def spans():
    """This module's spans recorded in memory for the test (SimpleSpanProcessor: at each end)."""
    exporter = InMemorySpanExporter()
    provider = TracerProvider()
    provider.add_span_processor(SimpleSpanProcessor(exporter))
    use_tracer_provider(provider)
    yield exporter
    use_tracer_provider(None)
    provider.shutdown()


class _Access(logging.Handler):
    """The records of logger ride.access, for a test to wait on (they come from server threads)."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []
        self._cond = threading.Condition()

    def emit(self, record: logging.LogRecord) -> None:
        with self._cond:
            self.records.append(record)
            self._cond.notify_all()

    def wait_for(self, **fields) -> logging.LogRecord:
        def match():
            return next((r for r in self.records if all(getattr(r, k, None) == v for k, v in fields.items())), None)

        with self._cond:
            assert self._cond.wait_for(match, timeout=ACCESS_WAIT_S), (fields, [r.__dict__ for r in self.records])
            return match()


@pytest.fixture
def access():
    logger = logging.getLogger("ride.access")
    handler, level = _Access(), logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.DEBUG)
    yield handler
    logger.removeHandler(handler)
    logger.setLevel(level)


# ---- log lines ----------------------------------------------------------------------------------


def _format(formatter: logging.Formatter, emit) -> str:
    out = io.StringIO()
    handler = logging.StreamHandler(out)
    handler.setFormatter(formatter)
    logger = logging.getLogger("test.observability")
    logger.addHandler(handler)
    logger.setLevel(logging.DEBUG)
    logger.propagate = False
    try:
        emit(logger)
    finally:
        logger.removeHandler(handler)
        logger.setLevel(logging.NOTSET)
        logger.propagate = True
    return out.getvalue()


def test_json_line_has_time_level_logger_message_replica_and_extra_fields():
    t0 = time.time()
    text = _format(
        JsonFormatter(replica="replica-7"),
        lambda log: log.warning(
            "frame %d done",
            3,
            extra={"session_id": "ab12", "frame_index": 3, "alpha": np.float32(0.5), "timings_ms": {"total": 12.5}},
        ),
    )
    assert text.count("\n") == 1
    line = json.loads(text)
    assert list(line)[:5] == ["time", "level", "logger", "message", "replica"]
    assert RFC3339_UTC.match(line["time"]), line["time"]
    stamp = calendar.timegm(time.strptime(line["time"][:19], "%Y-%m-%dT%H:%M:%S"))
    assert abs(stamp - t0) < 2  # UTC, not local time
    assert line["level"] == "WARNING" and line["logger"] == "test.observability"
    assert line["message"] == "frame 3 done" and line["replica"] == "replica-7"
    assert line["session_id"] == "ab12" and line["frame_index"] == 3 and line["alpha"] == 0.5
    assert line["timings_ms"] == {"total": 12.5}
    assert "trace_id" not in line  # no trace context here


def test_json_line_carries_the_traceback_on_one_line():
    def emit(log):
        try:
            raise ZeroDivisionError("division by zero")
        except ZeroDivisionError:
            log.exception("internal error", extra={"session_id": "s1"})

    text = _format(JsonFormatter(), emit)
    assert text.count("\n") == 1
    line = json.loads(text)
    assert line["level"] == "ERROR" and "ZeroDivisionError" in line["exc"] and line["session_id"] == "s1"


def test_text_line_shows_the_extra_fields_compactly():
    text = _format(
        TextFormatter(),
        lambda log: log.info(
            "session created", extra={"session_id": "ab12", "map_id": "room", "timings_ms": {"total": 12.3456}}
        ),
    )
    assert text == "INFO test.observability: session created session_id=ab12 map_id=room timings_ms=total:12.35\n"
    assert _format(TextFormatter(), lambda log: log.info("plain")) == "INFO test.observability: plain\n"


def test_json_mode_wraps_everything_written_to_stdout_and_stderr():
    """gRPC's C core, a print, a warning and a thread's uncaught exception each become a record."""
    code = textwrap.dedent("""
        import logging, os, sys, threading, warnings
        from service.logs import configure_logging
        configure_logging("INFO", "json")
        logging.getLogger("service.sessions").info("session created", extra={"session_id": "s1"})
        os.write(2, b"E0520 12:34:56.789012   1234 add_port.cc:83] Failed to add port to server\\n")
        print("a plain print")
        warnings.warn("careful")
        t = threading.Thread(target=lambda: 1 / 0, name="worker")
        t.start(); t.join()
        logging.getLogger("late").debug("not shown: below INFO")
    """)
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == ""
    lines = [json.loads(x) for x in proc.stderr.splitlines()]
    assert all(RFC3339_UTC.match(x["time"]) and x["replica"] for x in lines)
    by_message = {x["message"]: x for x in lines}
    assert by_message["session created"]["session_id"] == "s1"
    core = by_message["Failed to add port to server"]
    assert core["level"] == "ERROR" and core["logger"] == "stderr" and core["source"] == "add_port.cc:83"
    assert by_message["a plain print"]["level"] == "WARNING"
    assert any(x["logger"] == "py.warnings" and "careful" in x["message"] for x in lines)
    uncaught = by_message["uncaught exception in thread worker"]
    assert uncaught["level"] == "CRITICAL" and "ZeroDivisionError" in uncaught["exc"]
    assert "not shown: below INFO" not in proc.stderr


# ---- frame spans --------------------------------------------------------------------------------


def test_stage_layout_in_turn():
    t = {"render": 1.0, "match": 2.0, "pnp": 1.0, "reloc": 4.5, "prior": 3.0, "flow": 2.0, "calibrator": 5.0}
    assert stage_layout({**t, "total": 15.0}) == [
        ("reloc", None, 0.0, 4.5),
        ("render", "reloc", 0.0, 1.0),
        ("match", "reloc", 1.0, 3.0),
        ("pnp", "reloc", 3.0, 4.0),
        ("prior", None, 4.5, 7.5),
        ("flow", None, 7.5, 9.5),
        ("calibrator", None, 10.0, 15.0),
    ]


def test_stage_layout_beside_the_pose_stage():
    # learned prior and flow beside a tracked pose: the calibrator starts when the longest ends
    assert stage_layout({"track": 2.0, "prior": 8.0, "flow": 6.0, "calibrator": 3.0, "total": 11.5}) == [
        ("track", None, 0.0, 2.0),
        ("prior", None, 0.0, 8.0),
        ("flow", None, 0.0, 6.0),
        ("calibrator", None, 8.5, 11.5),
    ]
    # a failed track, then reloc; the map prior after the pose, the flow beside
    assert stage_layout(
        {"track": 1.0, "render": 1.0, "match": 5.0, "pnp": 1.0, "reloc": 8.0, "prior": 3.0, "flow": 20.0}
        | {"calibrator": 10.0, "total": 32.0}
    ) == [
        ("track", None, 0.0, 1.0),
        ("reloc", None, 1.0, 9.0),
        ("render", "reloc", 1.0, 2.0),
        ("match", "reloc", 2.0, 7.0),
        ("pnp", "reloc", 7.0, 8.0),
        ("prior", None, 9.0, 12.0),
        ("flow", None, 0.0, 20.0),
        ("calibrator", None, 22.0, 32.0),
    ]


def _frame_spans(exporter: InMemorySpanExporter) -> list:
    return sorted(
        (s for s in exporter.get_finished_spans() if s.name == "ride.frame"),
        key=lambda s: s.attributes["ride.frame_index"],
    )


def _children(exporter: InMemorySpanExporter, parent) -> dict:
    return {
        s.name: s
        for s in exporter.get_finished_spans()
        if s.parent is not None and s.parent.span_id == parent.context.span_id
    }


def test_frame_spans_have_a_child_per_stage(runtime, seq, frames, spans):
    m = SessionManager(runtime, max_sessions=2, reloc_phases=False)
    cam = seq.camera
    info = m.create("room", cam.K, cam.width, cam.height)
    outcomes = [m.process(info.session_id, f) for f in frames[:4]]
    got = _frame_spans(spans)
    assert len(got) == 4
    assert {s.attributes["ride.pose_source"] for s in got} >= {"reloc", "track"}  # both kinds of pose stage
    for span, out in zip(got, outcomes):
        res, a = out.result, span.attributes
        assert span.parent is None  # no request around it here
        assert (a["ride.session_id"], a["ride.map_id"], a["ride.frame_index"]) == (info.session_id, "room", res.index)
        assert (a["ride.status"], a["ride.pose_source"], a["ride.relocalized"]) == (
            res.status.value,
            res.pose_source,
            res.relocalized,
        )
        assert a["ride.queue_ms"] == out.queue_ms
        assert (span.end_time - span.start_time) / 1e6 == pytest.approx(res.timings_ms["total"], abs=1e-5)
        children = _children(spans, span)
        assert set(children) == {f"ride.{k}" for k in res.timings_ms if k not in ("total", *RELOC_PARTS)}
        parts = _children(spans, children["ride.reloc"]) if "ride.reloc" in children else {}
        assert set(parts) == {f"ride.{k}" for k in RELOC_PARTS if k in res.timings_ms}
        for stage in {**children, **parts}.values():
            ms = res.timings_ms[stage.attributes["ride.stage"]]
            assert (stage.end_time - stage.start_time) / 1e6 == pytest.approx(ms, abs=1e-5)
            assert span.start_time <= stage.start_time and stage.end_time <= span.end_time + 1000  # ns rounding
            assert _trace_id(stage) == _trace_id(span)


# ---- trace context and access lines through both transports -------------------------------------


@pytest.fixture(scope="module")
def grpc_server(runtime):
    srv = serve(runtime, port=0, settings=ServerSettings(max_sessions=4, warmup=False, reloc_phases=False))
    yield srv
    srv.stop(grace_s=1)


def test_grpc_trace_context_comes_back_and_is_the_frames_trace(grpc_server, seq, frames, spans, access):
    header, trace_id, client_span = _traceparent()
    md = (("traceparent", header),)
    cam = seq.camera
    with grpc.insecure_channel(f"127.0.0.1:{grpc_server.port}") as ch:
        stub = pb_grpc.RideStub(ch)
        camera = pb.CameraIntrinsics(fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, width=cam.width, height=cam.height)
        info, call = stub.CreateSession.with_call(pb.CreateSessionRequest(map_id="room", camera=camera), metadata=md)
        answered = dict(call.initial_metadata())["traceparent"]
        assert answered.split("-")[1] == trace_id and answered.split("-")[2] != client_span  # the server's span
        sid = info.session_id
        _, call = stub.ProcessFrame.with_call(frame_to_proto(sid, frames[0]), metadata=md)
        assert dict(call.initial_metadata())["traceparent"].split("-")[1] == trace_id
        stream_header, stream_trace, _ = _traceparent()
        stream = stub.StreamFrames(
            iter([frame_to_proto(sid, f) for f in frames[1:3]]), metadata=(("traceparent", stream_header),)
        )
        assert [r.index for r in stream] == [1, 2]
        assert dict(stream.initial_metadata())["traceparent"].split("-")[1] == stream_trace
        with pytest.raises(grpc.RpcError) as e:
            stub.GetSession(pb.GetSessionRequest(session_id="no-such-session"), metadata=md)
        assert e.value.code() == grpc.StatusCode.NOT_FOUND
        stub.CloseSession(pb.CloseSessionRequest(session_id=sid))

    line = access.wait_for(method="/ride.v1.Ride/ProcessFrame")
    assert line.code == "OK" and line.levelno == logging.INFO and line.duration_ms > 0
    assert line.peer.startswith("ipv4:127.0.0.1:")
    assert access.wait_for(method="/ride.v1.Ride/StreamFrames").code == "OK"
    assert access.wait_for(method="/ride.v1.Ride/GetSession").code == "NOT_FOUND"
    assert access.wait_for(method="/ride.v1.Ride/CloseSession").code == "OK"

    by_index = {s.attributes["ride.frame_index"]: s for s in _frame_spans(spans)}
    assert sorted(by_index) == [0, 1, 2]
    server = {s.name: s for s in spans.get_finished_spans() if s.kind.name == "SERVER"}
    unary = server["ride.v1.Ride/ProcessFrame"]
    assert _trace_id(by_index[0]) == trace_id and by_index[0].parent.span_id == unary.context.span_id
    assert unary.parent.span_id == int(client_span, 16) and unary.parent.is_remote
    assert unary.attributes["rpc.method"] == "ProcessFrame" and unary.attributes["rpc.grpc.status_code"] == 0
    streamed = server["ride.v1.Ride/StreamFrames"]
    assert {_trace_id(by_index[i]) for i in (1, 2)} == {stream_trace}
    assert {by_index[i].parent.span_id for i in (1, 2)} == {streamed.context.span_id}
    assert server["ride.v1.Ride/GetSession"].status.status_code.name == "UNSET"  # NOT_FOUND: the client's error


def test_grpc_access_line_of_a_cancelled_stream_and_of_a_probe(grpc_server, seq, frames, access):
    cam = seq.camera
    release = threading.Event()

    def requests(sid):
        yield frame_to_proto(sid, frames[0])
        release.wait(timeout=60)  # the client sends nothing more until the test is done

    with grpc.insecure_channel(f"127.0.0.1:{grpc_server.port}") as ch:
        stub = pb_grpc.RideStub(ch)
        camera = pb.CameraIntrinsics(fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, width=cam.width, height=cam.height)
        sid = stub.CreateSession(pb.CreateSessionRequest(map_id="room", camera=camera)).session_id
        stream = stub.StreamFrames(requests(sid))
        try:
            assert next(stream).index == 0
            stream.cancel()
            line = access.wait_for(method="/ride.v1.Ride/StreamFrames", code="CANCELLED")
        finally:
            release.set()
        assert line.levelno == logging.INFO
        health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service="ride.v1.Ride"))
        probe = access.wait_for(method="/grpc.health.v1.Health/Check")
        assert probe.code == "OK" and probe.levelno == logging.DEBUG  # probes stay out of INFO


def test_grpc_calls_refused_for_their_api_key_are_logged(runtime, access):
    srv = serve(runtime, port=0, settings=ServerSettings(api_keys=("key-observed-1",), warmup=False))
    try:
        with grpc.insecure_channel(f"127.0.0.1:{srv.port}") as ch:
            with pytest.raises(grpc.RpcError) as e:
                pb_grpc.RideStub(ch).ListMaps(pb.ListMapsRequest())
            assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
            pb_grpc.RideStub(ch).ListMaps(pb.ListMapsRequest(), metadata=(("x-api-key", "key-observed-1"),))
        assert access.wait_for(method="/ride.v1.Ride/ListMaps", code="UNAUTHENTICATED").levelno == logging.INFO
        assert access.wait_for(method="/ride.v1.Ride/ListMaps", code="OK")
    finally:
        srv.stop(grace_s=1)


def _instrumented_app(manager: SessionManager, seq, frames) -> FastAPI:
    """A small app over a real SessionManager: one session, frame i of the route on POST."""
    app = FastAPI()
    cam = seq.camera
    session = {}

    @app.post("/sessions")
    def create():
        session["id"] = manager.create("room", cam.K, cam.width, cam.height).session_id
        return {"session_id": session["id"]}

    @app.post("/frames/{i}")
    def process(i: int):  # a sync endpoint: the step runs in a worker thread, like create_app's
        out = manager.process(session["id"], frames[i])
        return {"index": out.result.index}

    @app.get("/boom")
    def boom():
        raise RuntimeError("boom")

    return instrument_http_app(app)


def test_http_trace_context_comes_back_and_is_the_frames_trace(runtime, seq, frames, spans, access):
    m = SessionManager(runtime, max_sessions=2, reloc_phases=False)
    server = HttpServer(_instrumented_app(m, seq, frames), ServerSettings(), host="127.0.0.1", port=0).start()
    try:
        with httpx.Client(base_url=server.url, timeout=60) as c:
            header, trace_id, client_span = _traceparent()
            assert c.post("/sessions").status_code == 200
            r = c.post("/frames/0", headers={"traceparent": header})
            assert r.status_code == 200 and r.json() == {"index": 0}
            answered = r.headers["traceparent"]
            assert answered.split("-")[1] == trace_id and answered.split("-")[2] != client_span
            r = c.post("/frames/1")  # no context sent: the server starts a trace and says which
            assert r.status_code == 200
            started = r.headers["traceparent"].split("-")[1]
            assert started != trace_id
            assert c.get("/boom").status_code == 500
            assert c.get("/nowhere").status_code == 404
    finally:
        server.stop()

    line = access.wait_for(path="/frames/0")
    assert (line.method, line.status, line.levelno) == ("POST", 200, logging.INFO)
    assert line.duration_ms > 0 and line.client.startswith("127.0.0.1:")
    assert access.wait_for(path="/boom").status == 500
    assert access.wait_for(path="/nowhere").status == 404

    frame0, frame1 = _frame_spans(spans)
    assert _trace_id(frame0) == trace_id and _trace_id(frame1) == started
    request = {s.context.span_id: s for s in spans.get_finished_spans() if s.kind.name == "SERVER"}
    first = request[frame0.parent.span_id]
    assert first.name == "POST /frames/{i}" and first.attributes["http.route"] == "/frames/{i}"
    assert first.parent.span_id == int(client_span, 16) and first.attributes["http.response.status_code"] == 200
    assert request[frame1.parent.span_id].parent is None
    failed = next(s for s in request.values() if s.attributes["url.path"] == "/boom")
    assert failed.status.status_code.name == "ERROR" and failed.attributes["http.response.status_code"] == 500


def test_the_served_http_app_continues_the_trace_and_logs_each_request(runtime, seq, frames, spans, access):
    """The real app (create_app, instrumented there): a frame posted with a traceparent answers
    the same trace id, the frame's span belongs to it, and the request has its access line, as
    does a 404 for an unknown session."""
    m = SessionManager(runtime, max_sessions=2, reloc_phases=False).start()
    server = start_http(m)
    try:
        with httpx.Client(base_url=server.url, timeout=60) as c:
            sid = new_session(c, seq)
            header, trace_id, _ = _traceparent()
            r = c.post(f"/v1/sessions/{sid}/frames", files=frame_parts(frames[0]), headers={"traceparent": header})
            assert r.status_code == 200 and r.headers["traceparent"].split("-")[1] == trace_id
            assert c.get("/v1/sessions/nope").status_code == 404
        frame_spans = [sp for sp in spans.get_finished_spans() if sp.name == "ride.frame"]
        assert [_trace_id(sp) for sp in frame_spans] == [trace_id]
        assert access.wait_for(path=f"/v1/sessions/{sid}/frames").status == 200
        assert access.wait_for(path="/v1/sessions/nope").status == 404
    finally:
        server.stop()
        m.stop()


def test_without_a_tracer_provider_the_client_context_passes_through(runtime, seq, frames, access):
    """No exporter: nothing recorded, and the client's own context comes back unchanged."""
    m = SessionManager(runtime, max_sessions=2, reloc_phases=False)
    server = HttpServer(_instrumented_app(m, seq, frames), ServerSettings(), host="127.0.0.1", port=0).start()
    try:
        with httpx.Client(base_url=server.url, timeout=60) as c:
            header, _, _ = _traceparent()
            c.post("/sessions")
            assert c.post("/frames/0", headers={"traceparent": header}).headers["traceparent"] == header
            assert "traceparent" not in c.post("/frames/1").headers
    finally:
        server.stop()
    assert access.wait_for(path="/frames/1").status == 200


# ---- metrics ------------------------------------------------------------------------------------


def _metric(text: str, name: str, **labels) -> float:
    total = 0.0
    for line in text.splitlines():
        m = re.match(rf"^{name}(?:\{{(.*)\}})? (\S+)$", line)
        if m and all(f'{k}="{v}"' in (m.group(1) or "") for k, v in labels.items()):
            total += float(m.group(2))
    return total


@pytest.fixture(scope="module")
def http_server(runtime):
    m = SessionManager(runtime, max_sessions=4, max_queued_frames=4, reloc_phases=False).start()
    srv = start_http(m, ServerSettings(max_sessions=4, max_queued_frames=4))
    yield srv
    srv.stop()
    m.stop()


@pytest.fixture(scope="module")
def exposition(http_server, seq, frames) -> str:
    """/metrics of a live server after it processed frames (a relocalized and a tracked one)."""
    with httpx.Client(base_url=http_server.url, timeout=60) as c:
        sid = new_session(c, seq)
        for f in frames[:3]:
            assert post_frame(c, sid, f).status_code == 200
        r = c.get("/metrics")
    assert r.status_code == 200
    return r.text


def test_metrics_move_after_frames(http_server, seq, frames):
    with httpx.Client(base_url=http_server.url, timeout=60) as c:
        before = c.get("/metrics")
        assert before.status_code == 200 and before.headers["content-type"].startswith("text/plain")
        b = before.text
        sid = new_session(c, seq)
        live = _metric(c.get("/metrics").text, "ride_sessions_live", map="room")
        r = post_frame(c, sid, frames[0])
        assert r.status_code == 200
        timings = r.json()["timings_ms"]
        earlier = dataclasses.replace(frames[0], timestamp_ns=frames[0].timestamp_ns - 1)
        assert post_frame(c, sid, earlier).status_code == 400  # timestamp not increasing
        after = c.get("/metrics").text
        assert (
            _metric(after, "ride_frames_total", transport="http")
            == _metric(b, "ride_frames_total", transport="http") + 1
        )
        for name in ("ride_frame_seconds_count", "ride_queue_wait_seconds_count"):
            assert _metric(after, name) == _metric(b, name) + 1
        assert (
            abs(
                _metric(after, "ride_frame_seconds_sum") - _metric(b, "ride_frame_seconds_sum") - timings["total"] / 1e3
            )
            < 1e-6
        )
        ran = [s for s in STAGES if s in timings]
        assert {"render", "match", "pnp", "prior", "calibrator"} <= set(ran)  # the first frame relocalizes
        for stage in STAGES:
            moved = _metric(after, "ride_stage_seconds_count", stage=stage) - _metric(
                b, "ride_stage_seconds_count", stage=stage
            )
            assert moved == (1 if stage in ran else 0), stage
        for summed in ("reloc", "total", "queue"):  # not stages: a sum of stages, the step, the wait
            assert f'stage="{summed}"' not in after
        errors = {"transport": "http", "code": "INVALID_ARGUMENT"}
        assert _metric(after, "ride_errors_total", **errors) == _metric(b, "ride_errors_total", **errors) + 1
        assert live >= 1 and 'ride_sessions_live{map="room"}' in after
        assert _metric(after, "process_resident_memory_bytes") > 0 and "python_info{" in after
        assert "python_gc_collections_total{" in after
        c.delete(f"/v1/sessions/{sid}")
        assert _metric(c.get("/metrics").text, "ride_sessions_live", map="room") == live - 1


def test_promtool_accepts_the_exposition_of_a_live_server(exposition):
    promtool = shutil.which("promtool")
    if promtool is None:
        pytest.skip("promtool not installed (Debian package prometheus)")
    assert "ride_frame_seconds_count" in exposition and "ride_stage_seconds_bucket" in exposition
    proc = subprocess.run([promtool, "check", "metrics"], input=exposition, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.strip() == "" and proc.stderr.strip() == ""  # no lint warning either


# ---- the Grafana dashboard ----------------------------------------------------------------------


def _dashboard_exprs() -> list[str]:
    dash = json.loads(DASHBOARD.read_text())
    return [t["expr"] for p in dash["panels"] for t in p["targets"]]


def test_dashboard_queries_name_only_exported_metrics(exposition):
    exported = {m.group(1) for m in re.finditer(r"^([a-zA-Z_:][a-zA-Z0-9_:]*)(?:\{| )", exposition, re.M)}
    for name, kind in re.findall(r"^# TYPE (\S+) (\S+)$", exposition, re.M):  # families without samples yet
        exported |= {name} | ({f"{name}_bucket", f"{name}_sum", f"{name}_count"} if kind == "histogram" else set())
    queried = {
        name for expr in _dashboard_exprs() for name in re.findall(r"\b((?:ride|process|python)_[a-z_]+)\b", expr)
    }
    assert queried - exported == set()
    for needed in (
        "ride_frames_total",
        "ride_frame_seconds_bucket",
        "ride_stage_seconds_sum",
        "ride_queue_wait_seconds_bucket",
        "ride_sessions_live",
        "ride_errors_total",
        "ride_rejections_total",
        "process_cpu_seconds_total",
        "process_resident_memory_bytes",
    ):
        assert needed in queried, needed
    dash = json.loads(DASHBOARD.read_text())
    assert {p["datasource"]["uid"] for p in dash["panels"]} == {"${datasource}"}
    assert len({p["id"] for p in dash["panels"]}) == len(dash["panels"])


def test_dashboard_queries_are_valid_promql(tmp_path):
    promtool = shutil.which("promtool")
    if promtool is None:
        pytest.skip("promtool not installed (Debian package prometheus)")
    lines = ["groups:", "  - name: dashboard", "    rules:"]
    for i, expr in enumerate(_dashboard_exprs()):  # Grafana's variables as Prometheus would see them
        expr = expr.replace("$__rate_interval", "1m").replace("$instance", ".*")
        lines += [f"      - record: dashboard:query{i}", f"        expr: {json.dumps(expr)}"]
    rules = tmp_path / "dashboard.rules.yml"
    rules.write_text("\n".join(lines) + "\n")
    proc = subprocess.run([promtool, "check", "rules", str(rules)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and f"SUCCESS: {len(_dashboard_exprs())} rules found" in proc.stdout, (
        proc.stdout + proc.stderr
    )


# ---- ride serve with JSON logs and OTLP export, as a real process -------------------------------


class _OtlpReceiver(ThreadingHTTPServer):
    """The receiving end of OTLP/HTTP (protobuf): keeps every span it is sent."""

    def __init__(self):
        self.spans: list = []
        receiver = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):
                body = self.rfile.read(int(self.headers["Content-Length"]))
                req = ExportTraceServiceRequest.FromString(body)
                receiver.spans += [s for rs in req.resource_spans for ss in rs.scope_spans for s in ss.spans]
                answer = ExportTraceServiceResponse().SerializeToString()
                self.send_response(200)
                self.send_header("Content-Type", "application/x-protobuf")
                self.send_header("Content-Length", str(len(answer)))
                self.end_headers()
                self.wfile.write(answer)

            def log_message(self, *args):
                pass

        super().__init__(("127.0.0.1", 0), Handler)


def _read_lines(stream, into: list[str]) -> threading.Thread:
    t = threading.Thread(target=lambda: into.extend(iter(stream.readline, "")), daemon=True)
    t.start()
    return t


def test_serve_with_json_logs_and_otlp_export(seq, tmp_path, capsys):
    from service.main import replay_main

    receiver = _OtlpReceiver()
    threading.Thread(target=receiver.serve_forever, daemon=True).start()
    serve_argv = ["--map", f"room={Path(seq.root) / 'map.ply'}", "--prior", "map", "--grpc-port", "0"]
    serve_argv += ["--http-port", "0", "--threads", "1", "--max-sessions", "2"]
    env = os.environ | {
        "RIDE_LOG_FORMAT": "json",
        "RIDE_LOG_LEVEL": "DEBUG",
        "RIDE_OTLP_ENDPOINT": f"http://127.0.0.1:{receiver.server_port}/v1/traces",
    }
    proc = subprocess.Popen(  # `ride serve`, through the ride command's entry points
        [sys.executable, "-m", "ride.cli", "serve", *serve_argv],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    out, err = [], []
    readers = [_read_lines(proc.stdout, out), _read_lines(proc.stderr, err)]
    try:
        t_end = time.monotonic() + 180
        port = None
        while port is None and time.monotonic() < t_end and proc.poll() is None:
            port = next((json.loads(x).get("grpc_port") for x in list(err) if '"grpc_port"' in x), None)
            time.sleep(0.1)
        assert port, "".join(err)
        replay_json = tmp_path / "replay.json"
        argv = [str(seq.root), "--server", f"127.0.0.1:{port}", "--map", "room", "--every", "2", "--quiet"]
        assert replay_main([*argv, "--json", str(replay_json)]) == 0
        assert "replayed 4 of 4 frames" in capsys.readouterr().out
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=120) == 0
        for r in readers:
            r.join(timeout=10)
        receiver.shutdown()
    sid = json.loads(replay_json.read_text())["session_id"]

    assert out == []  # everything on stderr
    lines = [json.loads(x) for x in err]  # every line is JSON
    assert all({"time", "level", "logger", "message", "replica"} <= x.keys() for x in lines)
    assert any(x["logger"].startswith("uvicorn") for x in lines)  # uvicorn's own lines too
    frames = [x for x in lines if x["logger"] == "service.sessions" and x["message"] == "frame"]
    assert [x["frame_index"] for x in frames] == [0, 1, 2, 3]
    assert all(x["session_id"] == sid and x["level"] == "DEBUG" and x["status"] for x in frames)
    assert all("total" in x["timings_ms"] and "queue" in x["timings_ms"] for x in frames)
    created = [x for x in lines if x["message"] == "session created"]
    closed = [x for x in lines if x["message"] == "session closed"]
    assert [x["session_id"] for x in created + closed] == [sid, sid] and created[0]["map_id"] == "room"
    calls = {x["method"]: x for x in lines if x["logger"] == "ride.access"}
    for method in ("CreateSession", "StreamFrames", "CloseSession"):
        call = calls[f"/ride.v1.Ride/{method}"]
        assert call["code"] == "OK" and call["level"] == "INFO" and call["peer"].startswith("ipv4:127.0.0.1:")

    # the spans reached the collector at shutdown: the stream, its frames and their stages
    stream = next(s for s in receiver.spans if s.name == "ride.v1.Ride/StreamFrames")
    frame_spans = [s for s in receiver.spans if s.name == "ride.frame"]
    assert len(frame_spans) == 4 and {s.parent_span_id for s in frame_spans} == {stream.span_id}
    assert {x["trace_id"] for x in frames} == {stream.trace_id.hex()}  # logs and traces correlate
    ids = {s.span_id for s in frame_spans}
    stages = [s for s in receiver.spans if s.parent_span_id in ids]
    assert {s.name for s in stages} >= {"ride.reloc", "ride.prior", "ride.calibrator"}
