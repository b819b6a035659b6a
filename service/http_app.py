"""The HTTP half of the service: a FastAPI app over the SAME ``SessionManager`` as the gRPC server
(one runtime serves both), its dashboard, and a uvicorn server in a thread.

    app = create_app(manager, settings, runtime_ready=event)   # manager: a SessionManager or a getter
    server = HttpServer(app, settings, port=0).start()         # server.port, server.url, server.stop()

Routes (docs/service.md "HTTP API"; the schema is at /openapi.json): ``/v1/sessions`` (create),
``/v1/sessions/{id}`` (get, delete), ``/v1/sessions/{id}/frames`` (multipart ``image`` +
``meta`` JSON → result JSON), ``/v1/sessions/{id}/snapshot``, ``/v1/sessions/{id}/resume``,
``/v1/sessions:resume`` (snapshot bytes in the body), ``/v1/maps``, ``/v1/info`` (what the replica
serves, by sha256, and its load), ``/v1/fleet/sessions`` (every live session in the state store,
with ``.../{id}/frames`` and ``.../{id}/preview.png`` for the dashboard's Fleet view), ``/v1/demo...`` (with a demo route), ``/healthz``, ``/readyz``,
``/metrics`` and the dashboard at ``/``. The schema states the limits the server enforces, links a
returned session to the operations on it, and declares API-key security only when the server has
keys (``service.contract``).

Errors: RFC 9457 problem details (``application/problem+json``: ``type``, ``title``, ``status``,
``detail`` and the gRPC status name as ``code``) with the ``STATUS_TABLE`` HTTP code; 429 and 503
carry ``Retry-After`` (whole seconds) and ``retry-after-ms``; request validation problems are 400
(not FastAPI's 422), a body over ``settings.max_message_mb`` is 413 before it is parsed, a missing
or wrong API key is 401 (``WWW-Authenticate: Bearer``) before the body is read, a method a path
does not serve is 405 with ``Allow``.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from collections.abc import Callable
from contextlib import asynccontextmanager, contextmanager
from pathlib import Path
from typing import Any

import anyio.to_thread
import uvicorn
from fastapi import Depends, FastAPI, File, Form, Query, Request, Security, UploadFile
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.security import APIKeyHeader, HTTPBearer
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match, Mount

from ride.config import ServerSettings
from ride.errors import ConfigError, InvalidInputError, RideError
from service import contract
from service.auth import API_KEY_HEADER, ApiKeys
from service.codec import DepthEncoding, encode_image
from service.demo_route import DemoRoute
from service.errors import (
    INTERNAL,
    PROBLEM_JSON,
    NotReadyError,
    SessionNotFoundError,
    StoreUnavailableError,
    problem_details,
    retry_after_of,
    status_of,
)
from service.http_models import (
    CreateSessionIn,
    FleetFramesOut,
    FleetOut,
    FrameResultOut,
    InfoOut,
    MapOut,
    SessionOut,
    camera_distortion,
    camera_K,
    fleet_session_json,
    frame_from_parts,
    frame_summary_json,
    map_json,
    parse_meta,
    result_json,
    session_json,
    validation_message,
)
from service.metrics import CONTENT_TYPE, Metrics, default_metrics, observe_error, observe_frame, observe_rejection
from service.sessions import FramePolicy, SessionManager, SessionOptions
from service.store import FRAME_SERIES, SessionMeta, StateStore
from service.tracing import instrument_http_app

log = logging.getLogger(__name__)

DASHBOARD_DIR = Path(__file__).resolve().parent / "dashboard"
BODY_METHODS = {"POST", "PUT", "PATCH"}
DRAIN_MAX_BYTES = 64 * 2**20  # an oversized body up to this is read and discarded before the 413
HTTP_CODES = {400: "INVALID_ARGUMENT", 404: "NOT_FOUND", 405: "UNIMPLEMENTED", 413: "RESOURCE_EXHAUSTED"}


def problem_response(
    code: str, http: int, detail: str, retry_after_s: float | None = None, headers: dict[str, str] | None = None
) -> JSONResponse:
    """Problem details (RFC 9457) with the gRPC status name ``code``; ``retry_after_s`` adds
    ``Retry-After`` (whole seconds, at least 1), ``retry-after-ms`` and the member ``retry_after_s``."""
    body: dict[str, Any] = problem_details(code, http, detail)
    headers = dict(headers or {})
    if retry_after_s is not None:
        body["retry_after_s"] = retry_after_s
        headers["Retry-After"] = str(max(1, math.ceil(retry_after_s)))
        headers["retry-after-ms"] = str(math.ceil(retry_after_s * 1000))
    return JSONResponse(body, status_code=http, headers=headers, media_type=PROBLEM_JSON)


def error_response(error: BaseException) -> JSONResponse:
    """A RIDE error → its STATUS_TABLE code and message; anything else → 500 without details."""
    st = status_of(error)
    observe_error(error, transport="http")
    if st is INTERNAL or not isinstance(error, RideError):
        log.error("internal error", exc_info=error)
        return problem_response(INTERNAL.grpc, 500, f"internal error ({type(error).__name__}); see the server log")
    return problem_response(st.grpc, st.http, str(error), retry_after_of(error))


def allowed_methods(app: FastAPI, method: str, path: str) -> list[str]:
    """Every method some route of ``app`` serves at ``path`` (the ``Allow`` of a 405)."""
    scope = {"type": "http", "method": method, "path": path, "root_path": ""}
    methods: set[str] = set()
    for route in app.router.routes:
        if route.matches(scope)[0] is Match.NONE:
            continue
        if isinstance(route, Mount):  # the dashboard's static files
            methods |= {"GET", "HEAD"} if isinstance(route.app, StaticFiles) else set()
        else:
            methods |= set(getattr(route, "methods", None) or ())
    return sorted(methods)


class _Gate:
    """Pure ASGI middleware in front of the app, before any body is parsed: 401 for /v1 calls
    without an accepted API key (the owner id goes to ``scope["state"]["ride_owner"]``) and 413
    for a body over ``limit_bytes`` (Content-Length, or counted while buffering it — memory
    stays bounded by the limit)."""

    def __init__(self, app, *, keys: ApiKeys, limit_bytes: int):
        self.app = app
        self.keys = keys
        self.limit = limit_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        scope.setdefault("state", {})["ride_owner"] = None
        if self.keys and scope["path"].startswith("/v1/"):
            presented = headers.get(API_KEY_HEADER)
            auth = headers.get("authorization", "")
            if presented is None and auth[:7].lower() == "bearer ":
                presented = auth[7:].strip()
            owner = self.keys.match(presented)
            if owner is None:
                observe_rejection("unauthenticated", transport="http", code="UNAUTHENTICATED")
                why = "missing" if not presented else "not a valid key"
                resp = problem_response(
                    "UNAUTHENTICATED",
                    401,
                    f"API key ({API_KEY_HEADER} header or Authorization: Bearer) is {why}",
                    headers={"WWW-Authenticate": "Bearer"},
                )
                return await resp(scope, receive, send)
            scope["state"]["ride_owner"] = owner
        if scope["method"] not in BODY_METHODS:
            return await self.app(scope, receive, send)
        length = headers.get("content-length")
        if length is not None and length.isdigit() and int(length) > self.limit:
            return await self._too_large(int(length), scope, receive, send)
        chunks, size, more = [], 0, True
        while more:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                return
            chunks.append(msg.get("body", b""))
            size += len(chunks[-1])
            more = msg.get("more_body", False)
            if size > self.limit:
                return await self._too_large(size, scope, receive, send, more=more)
        body = b"".join(chunks)
        sent = False

        async def replay():
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        return await self.app(scope, replay, send)

    async def _too_large(self, size: int, scope, receive, send, *, more: bool = True):
        observe_rejection("upload_too_large", transport="http", code="RESOURCE_EXHAUSTED")
        resp = problem_response(
            "RESOURCE_EXHAUSTED",
            413,
            f"request body is at least {size} bytes; this server accepts at most {self.limit} (RIDE_MAX_MESSAGE_MB)",
        )
        # Read (and discard) the rest so that the client, still sending, gets the answer instead of
        # a connection reset; past DRAIN_MAX_BYTES the connection is closed instead.
        drained = 0
        while more and drained < DRAIN_MAX_BYTES:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                return
            drained += len(msg.get("body", b""))
            more = msg.get("more_body", False)
        if more:
            resp.headers["Connection"] = "close"
        await resp(scope, receive, send)


def _ready_fn(runtime_ready: threading.Event | Callable[[], bool]) -> Callable[[], bool]:
    return runtime_ready.is_set if isinstance(runtime_ready, threading.Event) else runtime_ready


def create_app(
    manager: SessionManager | Callable[[], SessionManager | None],
    settings: ServerSettings,
    *,
    runtime_ready: threading.Event | Callable[[], bool],
    demo: DemoRoute | None = None,
    metrics: Metrics | None = None,
) -> FastAPI:
    """The HTTP app over ``manager`` (or a getter returning None until the runtime is loaded).
    ``runtime_ready`` says when the models are loaded and warmed (``/readyz``). Its schema declares
    API-key security, and 401, only when ``settings.api_keys`` is not empty, and the demo routes
    only with a ``demo`` route."""
    keys = ApiKeys(settings.api_keys)  # ConfigError for a malformed key
    metrics = metrics or default_metrics()
    get_manager = manager if callable(manager) else (lambda: manager)
    ready = _ready_fn(runtime_ready)
    tracked: list[SessionManager] = []
    auth = (401,) if keys else ()

    def errors(*statuses: int) -> dict:
        return contract.error_responses((*statuses, *auth), max_body_bytes=settings.max_message_bytes)

    def manager_dep() -> SessionManager:
        m = get_manager() if ready() else None
        if m is None:
            raise NotReadyError("the runtime is still loading; retry when /readyz says ready")
        if not tracked:
            tracked.append(m)
            metrics.track_manager(m)
            m.record_frames = True  # the dashboard's Fleet view shows its frames
        return m

    if keys:

        def owner_dep(
            request: Request,
            _key: str | None = Security(APIKeyHeader(name=API_KEY_HEADER, auto_error=False)),
            _bearer: Any = Security(HTTPBearer(auto_error=False)),
        ) -> str | None:
            return request.scope["state"]["ride_owner"]  # set by _Gate after checking the key

    else:

        def owner_dep() -> str | None:
            return None

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        # blocking frame calls wait for their turn in a worker thread: room for every queued frame
        limiter = anyio.to_thread.current_default_thread_limiter()
        limiter.total_tokens = max(limiter.total_tokens, settings.max_sessions * (settings.max_queued_frames + 1) + 8)
        yield

    app = FastAPI(
        title="RIDE",
        version="1",
        lifespan=lifespan,
        description="Streaming dense metric depth: sessions over one runtime (docs/service.md).",
    )
    app.state.settings = settings

    def served_maps() -> list[str] | None:
        m = get_manager() if ready() else None
        return None if m is None else [x.map_id for x in m.list_maps()]

    contract.install(app, served_maps)

    @app.exception_handler(RideError)
    async def _ride_error(request: Request, e: RideError):
        return error_response(e)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, e: RequestValidationError):
        err = InvalidInputError(validation_message(e.errors()))
        return error_response(err)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, e: StarletteHTTPException):
        code = HTTP_CODES.get(e.status_code, "UNKNOWN")
        if e.status_code == 405:
            allow = allowed_methods(app, request.method, request.url.path)
            detail = f"{request.method} is not a method of {request.url.path}; it serves {', '.join(allow)}"
            return problem_response(code, 405, detail, headers={"Allow": ", ".join(allow)})
        if e.status_code == 404:
            detail = f"no route {request.method} {request.url.path} (the routes are in /openapi.json)"
            return problem_response(code, 404, detail)
        return problem_response(code, e.status_code, str(e.detail), headers=e.headers)

    @app.exception_handler(Exception)
    async def _internal(request: Request, e: Exception):
        return error_response(e)

    # ---- probes and metrics (no API key: load balancers and scrapers carry none) -------------

    @app.get("/healthz", tags=["probes"], operation_id="healthz", summary="the process is alive")
    def healthz() -> dict:
        return {"status": "alive"}

    @app.get(
        "/readyz",
        tags=["probes"],
        operation_id="readyz",
        summary="200 once the models are loaded and warmed, 503 before",
        responses=contract.error_responses([503], max_body_bytes=settings.max_message_bytes),
    )
    def readyz():
        if not ready() or get_manager() is None:
            return problem_response("UNAVAILABLE", 503, "the runtime is still loading", 1.0)
        return {"status": "ready"}

    @app.get(
        "/metrics",
        tags=["probes"],
        operation_id="metrics",
        summary="Prometheus text format",
        response_class=Response,
        responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}},
    )
    def metrics_route() -> Response:
        return Response(metrics.exposition(), media_type=CONTENT_TYPE)

    # ---- sessions ------------------------------------------------------------------------------

    @app.get(
        "/v1/maps", tags=["sessions"], operation_id="list_maps", response_model=list[MapOut], responses=errors(503)
    )
    def list_maps(m: SessionManager = Depends(manager_dep), owner: str | None = Depends(owner_dep)):
        return [map_json(x) for x in m.list_maps()]

    @app.get(
        "/v1/info",
        tags=["sessions"],
        operation_id="get_info",
        response_model=InfoOut,
        responses=errors(503),
        summary="what this replica serves (calibrator, prior, matcher and map sha256) and its load",
    )
    def info(m: SessionManager = Depends(manager_dep), owner: str | None = Depends(owner_dep)):
        return {"identity": m.runtime.identity.to_dict(), "sessions_live": len(m), "max_sessions": m.max_sessions}

    @app.post(
        "/v1/sessions",
        tags=["sessions"],
        operation_id="create_session",
        status_code=201,
        response_model=SessionOut,
        responses={201: {"links": contract.session_links()}, **errors(400, 404, 413, 429, 503)},
    )
    def create_session(
        req: CreateSessionIn, m: SessionManager = Depends(manager_dep), owner: str | None = Depends(owner_dep)
    ):
        model, D = camera_distortion(req)
        info = m.create(
            req.map_id,
            camera_K(req),
            req.width,
            req.height,
            options=req.options.to_options(),
            owner=owner,
            distortion_model=model,
            distortion=D,
        )
        return JSONResponse(session_json(info), status_code=201)

    @app.post(
        "/v1/sessions:resume",
        tags=["sessions"],
        operation_id="resume_from_bytes",
        status_code=201,
        response_model=SessionOut,
        responses={201: {"links": contract.session_links()}, **errors(400, 404, 409, 413, 429, 503)},
        openapi_extra={"requestBody": contract.SNAPSHOT_BODY},
        summary="a NEW session continuing a snapshot (the snapshot's bytes as the request body)",
    )
    async def resume_from_bytes(
        request: Request,
        frame_policy: FramePolicy = FramePolicy.PROCESS_ALL,
        depth_encoding: DepthEncoding = DepthEncoding.UINT16_MM,
        m: SessionManager = Depends(manager_dep),
        owner: str | None = Depends(owner_dep),
    ):
        data = await request.body()
        options = SessionOptions(frame_policy, depth_encoding)
        info = await anyio.to_thread.run_sync(lambda: m.resume_from_bytes(data, options=options, owner=owner))
        return JSONResponse(session_json(info), status_code=201)

    @app.get(
        "/v1/sessions/{session_id}",
        tags=["sessions"],
        operation_id="get_session",
        response_model=SessionOut,
        responses=errors(404, 409, 503),
    )
    def get_session(session_id: str, m: SessionManager = Depends(manager_dep), owner: str | None = Depends(owner_dep)):
        return session_json(m.get(session_id, owner=owner))

    @app.delete(
        "/v1/sessions/{session_id}",
        tags=["sessions"],
        operation_id="close_session",
        response_model=SessionOut,
        responses=errors(404, 409, 503),
    )
    def close_session(
        session_id: str, m: SessionManager = Depends(manager_dep), owner: str | None = Depends(owner_dep)
    ):
        return session_json(m.close(session_id, owner=owner))

    @app.post(
        "/v1/sessions/{session_id}/snapshot",
        tags=["sessions"],
        operation_id="snapshot_session",
        response_class=Response,
        responses={
            200: {
                "content": {"application/octet-stream": {}},  # OpenAPI 3.1: binary content has no schema
                "headers": contract.SNAPSHOT_HEADERS,
                "links": contract.SNAPSHOT_LINKS,
            },
            **errors(404, 409, 413, 503),
        },
        summary="the state after the last processed frame (application/octet-stream)",
    )
    def snapshot(session_id: str, m: SessionManager = Depends(manager_dep), owner: str | None = Depends(owner_dep)):
        s = m.snapshot(session_id, owner=owner)
        return Response(
            s.state,
            media_type="application/octet-stream",
            headers={
                "x-ride-session-id": s.session_id,
                "x-ride-frames-processed": str(s.frames_processed),
                "x-ride-last-timestamp-ns": str(s.last_timestamp_ns or ""),
            },
        )

    @app.post(
        "/v1/sessions/{session_id}/resume",
        tags=["sessions"],
        operation_id="resume_session",
        response_model=SessionOut,
        responses=errors(404, 409, 413, 503),
    )
    def resume(session_id: str, m: SessionManager = Depends(manager_dep), owner: str | None = Depends(owner_dep)):
        return session_json(m.resume(session_id, owner=owner))

    @app.post(
        "/v1/sessions/{session_id}/frames",
        tags=["frames"],
        operation_id="process_frame",
        response_model=FrameResultOut,
        responses=errors(400, 404, 409, 413, 429, 503),
        summary="process one frame in the session's order",
    )
    def process_frame(
        session_id: str,
        image: UploadFile = File(),
        meta: str = Form(description="FrameMeta as JSON"),
        m: SessionManager = Depends(manager_dep),
        owner: str | None = Depends(owner_dep),
    ):
        fm = parse_meta(meta)
        frame = frame_from_parts(image.file.read(), fm)
        outcome = m.process(session_id, frame, owner=owner)
        observe_frame(
            outcome.result,
            transport="http",
            dropped_before=outcome.dropped_before,
            queue_ms=outcome.queue_ms,
            metrics=metrics,
        )
        return JSONResponse(result_json(outcome, fm.depth_format, fm.mask_format))

    # ---- the fleet: every live session in the state store (the dashboard's Fleet view) ---------

    def store_dep(m: SessionManager = Depends(manager_dep)) -> StateStore | None:
        return getattr(m, "store", None)

    @contextmanager
    def reaching(store: StateStore | None):
        """An unreachable store (Redis down) is 503 with a retry hint, not a 500."""
        try:
            yield
        except getattr(store, "errors", ()) as e:
            raise StoreUnavailableError(f"the state store is unreachable ({e}); retry shortly", 1.0) from None

    def visible(store: StateStore | None, owner: str | None) -> list[SessionMeta]:
        """The store's live sessions this caller may see: with API keys only its own."""
        metas = [] if store is None else store.sessions()
        return [x for x in metas if x.owner == owner] if keys else metas

    def fleet_meta(store: StateStore | None, session_id: str, owner: str | None) -> SessionMeta:
        for x in visible(store, owner):
            if x.session_id == session_id:
                return x
        raise SessionNotFoundError(f"no live session {session_id[:64]!r} in the state store")

    @app.get(
        "/v1/fleet/sessions",
        tags=["fleet"],
        operation_id="fleet_sessions",
        response_model=FleetOut,
        responses=errors(503),
        summary="every live session of the fleet (the state store), the replica holding it and the last writer",
    )
    def fleet_sessions(
        m: SessionManager = Depends(manager_dep),
        store: StateStore | None = Depends(store_dep),
        owner: str | None = Depends(owner_dep),
    ):
        now = time.time()
        with reaching(store):
            rows = [fleet_session_json(x, store.holder(x.session_id), now) for x in visible(store, owner)]
        return {
            "replica": getattr(m, "replica_id", None),
            "state_store": "none" if store is None else store.description,
            "sessions": rows,
        }

    @app.get(
        "/v1/fleet/sessions/{session_id}/frames",
        tags=["fleet"],
        operation_id="fleet_frames",
        response_model=FleetFramesOut,
        responses=errors(400, 404, 503),
        summary="a live session's last frame summaries (latency, anchors, scale, pose), oldest first",
    )
    def fleet_frames(
        session_id: str,
        limit: int = Query(FRAME_SERIES, ge=1, le=FRAME_SERIES, description="at most this many, the newest"),
        store: StateStore | None = Depends(store_dep),
        owner: str | None = Depends(owner_dep),
    ):
        with reaching(store):
            fleet_meta(store, session_id, owner)
            frames = store.frames(session_id, limit)
        return {"session_id": session_id, "frames": [frame_summary_json(f) for f in frames]}

    @app.get(
        "/v1/fleet/sessions/{session_id}/preview.png",
        tags=["fleet"],
        operation_id="fleet_preview",
        response_class=Response,
        responses={200: {"content": {"image/png": {}}}, **errors(404, 503)},
        summary="a live session's latest depth preview (PNG, at most 160 px wide)",
    )
    def fleet_preview(
        session_id: str, store: StateStore | None = Depends(store_dep), owner: str | None = Depends(owner_dep)
    ):
        with reaching(store):
            fleet_meta(store, session_id, owner)
            png = store.preview(session_id)
        if not png:
            raise SessionNotFoundError(f"session {session_id} has no depth preview yet")
        return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})

    # ---- the dashboard's bundled route (in the schema only when there is one) ------------------

    def demo_dep() -> DemoRoute:
        if demo is None:
            raise SessionNotFoundError("this server has no demo route (start it with RIDE_DEMO=1 / --demo)")
        return demo

    last = len(demo) - 1 if demo is not None else 0

    def demo_index(i: int = PathParam(ge=0, le=last, description=f"frame index, 0..{last}")) -> int:
        return i

    on_demo = dict(tags=["demo"], include_in_schema=demo is not None)

    @app.get("/v1/demo", operation_id="demo_info", responses=errors(404), **on_demo)
    def demo_info(d: DemoRoute = Depends(demo_dep), owner: str | None = Depends(owner_dep)):
        return {"map_id": d.map_id, "n_frames": len(d), "camera": d.camera()}

    @app.get(
        "/v1/demo/frames/{i}",
        operation_id="demo_frame",
        responses=errors(400, 404),
        summary="frame i of the demo route: its coarse pose, timestamp and where its image is",
        **on_demo,
    )
    def demo_frame(
        i: int = Depends(demo_index), d: DemoRoute = Depends(demo_dep), owner: str | None = Depends(owner_dep)
    ):
        return {
            "index": i,
            "timestamp_ns": d.timestamp_ns(i),
            "timestamp_ns_text": str(d.timestamp_ns(i)),
            "T_cw_coarse": d.coarse_T_cw(i).ravel().tolist(),
            "image_url": f"/v1/demo/frames/{i}/image.png",
        }

    @app.get(
        "/v1/demo/frames/{i}/image.png",
        operation_id="demo_image",
        response_class=Response,
        responses={
            200: {"content": {"image/png": {}}},
            **errors(400, 404),
        },
        **on_demo,
    )
    def demo_image(
        i: int = Depends(demo_index), d: DemoRoute = Depends(demo_dep), owner: str | None = Depends(owner_dep)
    ):
        return Response(encode_image(d.image(i), "png"), media_type="image/png")

    # ---- the dashboard -------------------------------------------------------------------------

    @app.get("/", include_in_schema=False)
    def dashboard() -> FileResponse:
        return FileResponse(DASHBOARD_DIR / "index.html")

    app.mount("/dashboard", StaticFiles(directory=DASHBOARD_DIR), name="dashboard")

    app.add_middleware(_Gate, keys=keys, limit_bytes=settings.max_message_bytes)
    instrument_http_app(app)  # trace context + ride.access lines; outermost, so 401/413 are logged too
    return app


class HttpServer:
    """uvicorn serving ``app`` in a thread on a socket bound at construction (``port`` 0 = any
    free one), with TLS when ``settings`` has a certificate and key."""

    def __init__(self, app: FastAPI, settings: ServerSettings, *, host: str | None = None, port: int | None = None):
        self.host = host or settings.host
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        want = settings.http_port if port is None else port
        try:
            self.sock.bind((self.host, want or 0))
        except OSError as e:
            self.sock.close()
            raise ConfigError(f"cannot listen on {self.host}:{want} for HTTP ({e.strerror})") from None
        self.port = self.sock.getsockname()[1]
        self.tls = settings.tls
        config = uvicorn.Config(
            app,
            log_config=None,
            access_log=False,
            lifespan="on",
            timeout_graceful_shutdown=5,
            ssl_certfile=str(settings.tls_cert_file) if settings.tls else None,
            ssl_keyfile=str(settings.tls_key_file) if settings.tls else None,
        )
        self.server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._run, name="ride-http", daemon=True)
        self._error: BaseException | None = None

    @property
    def url(self) -> str:
        host = "localhost" if self.host in ("0.0.0.0", "::") else self.host
        return f"{'https' if self.tls else 'http'}://{host}:{self.port}"

    def _run(self) -> None:
        try:
            self.server.run(sockets=[self.sock])
        except BaseException as e:  # noqa: BLE001 - reported by start()
            self._error = e

    def start(self, timeout_s: float = 30.0) -> HttpServer:
        """Serve in the background; returns once uvicorn accepts connections."""
        self._thread.start()
        t_end = time.monotonic() + timeout_s
        while not self.server.started:
            if not self._thread.is_alive() or time.monotonic() > t_end:
                self.sock.close()
                raise ConfigError(
                    f"the HTTP server did not start on {self.host}:{self.port}: {self._error or 'timeout'}"
                )
            time.sleep(0.02)
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        self._thread.join(timeout=10)
        self.sock.close()


class HttpBeside:
    """The HTTP app started before the runtime loads (``/readyz`` 503, ``/v1`` 503) and made
    ready with ``attach(manager)`` once the gRPC server's manager is warm: one runtime, one
    ``SessionManager``, both transports."""

    def __init__(self, settings: ServerSettings, *, demo: DemoRoute | None = None):
        self.ready = threading.Event()
        self._manager: SessionManager | None = None
        app = create_app(lambda: self._manager, settings, runtime_ready=self.ready, demo=demo)
        self.server = HttpServer(app, settings).start()

    def attach(self, manager: SessionManager) -> None:
        self._manager = manager
        self.ready.set()

    def stop(self) -> None:
        self.ready.clear()
        self.server.stop()
