"""The HTTP contract beyond what FastAPI derives from the handlers: errors as RFC 9457 problem
details (media type, schema and headers per status), the multipart frame upload with its JSON
``meta`` part, the snapshot body of resume-by-bytes, and the links from a session a call returns
to the operations that take its id (what an OpenAPI client or fuzzer follows from one call to the
next). ``service.http_app`` declares each route's errors and links with these; ``openapi_schema``
finishes the schema FastAPI generates.

The limits the schema states come from the pydantic models of ``service.http_models``, which take
them from ``ride.validation``; the body limit comes from ``ServerSettings.max_message_bytes``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from ride.validation import MAX_IMAGE_SIDE_PX
from service.errors import PROBLEM_JSON
from service.http_models import FrameMeta, ProblemOut

SCHEMAS = "#/components/schemas/"
_DIGITS = {"type": "string", "pattern": "^[0-9]+$"}
RETRY_HEADERS = {
    "Retry-After": {
        "description": "whole seconds until a retry may succeed, at least 1",
        "required": True,
        "schema": _DIGITS,
    },
    "retry-after-ms": {"description": "the same in milliseconds", "required": True, "schema": _DIGITS},
}
ERROR_HEADERS: dict[int, dict[str, Any]] = {
    401: {"WWW-Authenticate": {"description": "Bearer", "required": True, "schema": {"type": "string"}}},
    429: RETRY_HEADERS,
    503: RETRY_HEADERS,
}
ERROR_DESCRIPTIONS = {
    400: "bad input, refused before anything changes: the detail names the field and the limit "
    "(malformed JSON or multipart too)",
    401: "the API key (x-api-key or Authorization: Bearer) is missing or not valid",
    404: "an unknown or evicted session, another API key's session, or an unknown map",
    409: "a closed session, a detached one (resume it first), a second stream on it; a frame dropped "
    "under DROP_STALE; a snapshot of other weights or another map",
    413: "a request body over {max_body_bytes} bytes (server.max_message_mb), refused before it is parsed",
    429: "a cap is reached (max_sessions, max_queued_frames); retry after Retry-After",
    503: "the runtime is still loading; retry after Retry-After",
}
# operations that take a session's id, by operationId
SESSION_OPERATIONS = {
    "GetSession": "get_session",
    "CloseSession": "close_session",
    "ProcessFrame": "process_frame",
    "SnapshotSession": "snapshot_session",
    "ResumeSession": "resume_session",
}


SNAPSHOT_HEADERS = {
    "x-ride-session-id": {"required": True, "schema": {"type": "string"}},
    "x-ride-frames-processed": {
        "description": "frames in the snapshot = index of the next frame",
        "required": True,
        "schema": _DIGITS,
    },
    "x-ride-last-timestamp-ns": {
        "description": "timestamp_ns of the last frame in the snapshot; empty before the first",
        "required": True,
        "schema": {"type": "string", "pattern": "^(-?[0-9]+)?$"},
    },
}
SNAPSHOT_LINKS = {
    "ResumeFromBytes": {
        "operationId": "resume_from_bytes",
        "requestBody": "$response.body",
        "description": "a new session continuing this snapshot",
    }
}
SNAPSHOT_BODY = {
    "required": True,
    "description": "the bytes of a snapshot (POST /v1/sessions/{session_id}/snapshot)",
    "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
}
FRAME_UPLOAD_BODY = {
    "required": True,
    "content": {
        "multipart/form-data": {
            "schema": {
                "type": "object",
                "required": ["image", "meta"],
                "properties": {
                    "image": {
                        "type": "string",
                        "format": "binary",
                        "description": "a JPEG or PNG file, 8-bit, of the session's width×height "
                        f"(an image claiming more than {MAX_IMAGE_SIDE_PX} px a side is refused before decoding)",
                    },
                    "meta": {"$ref": SCHEMAS + "FrameMeta"},
                },
            },
            "encoding": {
                "image": {"contentType": "image/png, image/jpeg"},
                "meta": {"contentType": "application/json"},
            },
        }
    },
}


def error_responses(statuses: Iterable[int], *, max_body_bytes: int) -> dict[int | str, dict[str, Any]]:
    """A route's ``responses=`` for the errors it can answer: problem details, with WWW-Authenticate
    on 401 and Retry-After / retry-after-ms on 429 and 503."""
    out: dict[int | str, dict[str, Any]] = {}
    for status in statuses:
        out[status] = {
            "description": ERROR_DESCRIPTIONS[status].format(max_body_bytes=max_body_bytes),
            "content": {PROBLEM_JSON: {"schema": {"$ref": SCHEMAS + "ProblemOut"}}},
        }
        if status in ERROR_HEADERS:
            out[status]["headers"] = ERROR_HEADERS[status]
    return out


def session_links() -> dict[str, Any]:
    """The links of a response carrying a session (``session_id``) to every operation on it."""
    return {
        name: {
            "operationId": op,
            "parameters": {"session_id": "$response.body#/session_id"},
            "description": "the session this call returned",
        }
        for name, op in SESSION_OPERATIONS.items()
    }


def openapi_schema(app: FastAPI, map_ids: list[str] | None = None) -> dict[str, Any]:
    """FastAPI's schema of ``app`` finished as the server behaves: problem details in place of
    FastAPI's 422 (which this app never answers), the frame upload's ``meta`` part as the JSON
    object it must be, and ``map_ids`` (the maps this replica serves) as the values of a new
    session's ``map_id``."""
    schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    for model in (ProblemOut, FrameMeta):
        components[model.__name__] = model.model_json_schema(ref_template=SCHEMAS + "{model}")
    if map_ids:
        create = components["CreateSessionIn"]
        create["properties"]["map_id"]["enum"] = sorted(map_ids)
        create["examples"] = [{**example, "map_id": min(map_ids)} for example in create.get("examples", [])]
    for name in ("HTTPValidationError", "ValidationError"):
        components.pop(name, None)
    for path in schema["paths"].values():
        for op in path.values():
            op.get("responses", {}).pop("422", None)
            if op.get("operationId") == "process_frame":
                body = op["requestBody"]["content"]["multipart/form-data"]["schema"]["$ref"]
                components.pop(body.removeprefix(SCHEMAS), None)
                op["requestBody"] = FRAME_UPLOAD_BODY
    return schema


def install(app: FastAPI, served_maps: Callable[[], list[str] | None]) -> None:
    """Serve ``openapi_schema(app, served_maps())`` at /openapi.json, built once the runtime is
    loaded (``served_maps()`` not None) and kept from then on."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        map_ids = served_maps()
        schema = openapi_schema(app, map_ids)
        if map_ids is not None:
            app.openapi_schema = schema
        return schema

    app.openapi = openapi
