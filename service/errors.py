"""Session errors and the one table mapping every RIDE error to a gRPC status and an HTTP code,
and the shape an error takes over HTTP (RFC 9457 problem details).

The names are gRPC status-code names (``grpc.StatusCode[name]``) so that this module, and an
HTTP app using it, need no grpc import.
"""

from __future__ import annotations

from dataclasses import dataclass
from http import HTTPStatus
from typing import Any

from ride.errors import ConfigError, IdentityMismatchError, InvalidInputError, ModelUnavailableError, RideError


class SessionNotFoundError(RideError):
    """Unknown or evicted session, or one owned by another API key (never told apart to a caller)."""


class MapNotFoundError(RideError):
    """A map id the runtime does not serve."""


class SessionClosedError(RideError):
    """A frame or call for a session that was closed (FAILED_PRECONDITION)."""


class SessionDetachedError(RideError):
    """A frame for a session whose stream's client went away: resume it by id first."""


class SessionBusyError(RideError):
    """A second stream on a session that already has one attached."""


class ResourceExhaustedError(RideError):
    """A limit was reached; ``retry_after_s`` is when trying again may succeed."""

    def __init__(self, message: str, retry_after_s: float):
        super().__init__(message)
        self.retry_after_s = float(retry_after_s)


class TooManySessionsError(ResourceExhaustedError):
    """The cap on live sessions is reached."""


class QueueFullError(ResourceExhaustedError):
    """The cap on queued frames of one session is reached (PROCESS_ALL)."""


class TooManyStreamsError(ResourceExhaustedError):
    """The cap on open StreamFrames calls of the replica is reached (``server.max_streams``)."""


class FrameDroppedError(RideError):
    """A frame dropped unprocessed under DROP_STALE because a newer one arrived (unary calls)."""


class NotReadyError(RideError):
    """The runtime is still loading or warming up."""


class RetryLaterError(RideError):
    """UNAVAILABLE for now; ``retry_after_s`` is when trying again (here or on another replica) may succeed."""

    def __init__(self, message: str, retry_after_s: float):
        super().__init__(message)
        self.retry_after_s = float(retry_after_s)


class SessionElsewhereError(RetryLaterError):
    """Another replica holds the session's lease (it steps the session, or it died and its lease
    has not expired yet): retry after ``retry_after_s``, here or where the session is."""


class DrainingError(RetryLaterError):
    """The replica is stopping: it takes no new session and hands its sessions to the others."""


class StoreUnavailableError(RetryLaterError):
    """The shared state store cannot be reached."""


@dataclass(frozen=True, slots=True)
class Status:
    grpc: str  # grpc.StatusCode name
    http: int


# Looked up along the exception's MRO, so subclasses inherit their parent's row.
STATUS_TABLE: dict[type[BaseException], Status] = {
    InvalidInputError: Status("INVALID_ARGUMENT", 400),
    ConfigError: Status("INVALID_ARGUMENT", 400),
    SessionNotFoundError: Status("NOT_FOUND", 404),
    MapNotFoundError: Status("NOT_FOUND", 404),
    SessionClosedError: Status("FAILED_PRECONDITION", 409),
    SessionDetachedError: Status("FAILED_PRECONDITION", 409),
    SessionBusyError: Status("FAILED_PRECONDITION", 409),
    IdentityMismatchError: Status("FAILED_PRECONDITION", 409),  # a snapshot from other weights or another map
    ResourceExhaustedError: Status("RESOURCE_EXHAUSTED", 429),
    FrameDroppedError: Status("ABORTED", 409),
    NotReadyError: Status("UNAVAILABLE", 503),
    RetryLaterError: Status("UNAVAILABLE", 503),
    ModelUnavailableError: Status("UNAVAILABLE", 503),
    RideError: Status("INTERNAL", 500),
}
INTERNAL = Status("INTERNAL", 500)


def status_of(error: BaseException) -> Status:
    """The row of ``STATUS_TABLE`` for an exception; INTERNAL for anything RIDE did not raise on purpose."""
    for cls in type(error).__mro__:
        if cls in STATUS_TABLE:
            return STATUS_TABLE[cls]
    return INTERNAL


PROBLEM_JSON = "application/problem+json"


def problem_details(code: str, http: int, detail: str) -> dict[str, Any]:
    """RFC 9457 problem details of an error: ``type`` about:blank (the HTTP status is the problem
    type), ``title`` the status phrase, ``status``, ``detail``, and the gRPC status name ``code``
    as an extension member."""
    return {"type": "about:blank", "title": HTTPStatus(http).phrase, "status": http, "detail": detail, "code": code}


def retry_after_of(error: BaseException) -> float | None:
    """How long the caller should wait before trying again, s (None: retrying will not help)."""
    if isinstance(error, (ResourceExhaustedError, RetryLaterError)):
        return error.retry_after_s
    if isinstance(error, NotReadyError):
        return 1.0
    return None
