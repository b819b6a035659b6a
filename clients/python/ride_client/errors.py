"""Errors of the thin client: what the server answered, and what failover could not fix."""

from __future__ import annotations

import grpc

# trailing metadata the server sets on RESOURCE_EXHAUSTED and UNAVAILABLE when it knows how long to wait
RETRY_AFTER_MS = "retry-after-ms"
RETRY_PUSHBACK_MS = "grpc-retry-pushback-ms"


class RemoteError(Exception):
    """A call the server answered with a non-OK status.

    ``code`` is the ``grpc.StatusCode`` name (e.g. ``"NOT_FOUND"``), ``details`` the server's
    message, ``retry_after_ms`` the server's hint (``retry-after-ms``, else
    ``grpc-retry-pushback-ms``), None when it gave none."""

    def __init__(self, code: str, details: str, retry_after_ms: int | None = None):
        super().__init__(f"{code}: {details}" + (f" (retry after {retry_after_ms} ms)" if retry_after_ms else ""))
        self.code = code
        self.details = details
        self.retry_after_ms = retry_after_ms


class SessionLostError(RemoteError):
    """The session is gone (NOT_FOUND on resume: evicted, closed, or never known to the store)."""


class FailoverError(RemoteError):
    """Reconnecting did not succeed within the client's ``reconnect_timeout_s``; the last error's code."""


class ProtocolError(Exception):
    """The server answered out of the contract (e.g. a result index that is not the one expected)."""


def _int_or_none(v) -> int | None:
    try:
        return None if v is None else int(v)
    except (TypeError, ValueError):
        return None


def retry_hint_ms(trailing_metadata) -> int | None:
    """The server's wait hint in trailing metadata: ``retry-after-ms``, else ``grpc-retry-pushback-ms``."""
    md = dict(trailing_metadata or ())
    hint = _int_or_none(md.get(RETRY_AFTER_MS))
    return hint if hint is not None else _int_or_none(md.get(RETRY_PUSHBACK_MS))


def remote_error(e: grpc.RpcError, cls: type[RemoteError] = RemoteError) -> RemoteError:
    """A ``grpc.RpcError`` (sync or aio) as ``cls``: its code name, details and wait hint."""
    code = e.code() if callable(getattr(e, "code", None)) else None
    details = e.details() if callable(getattr(e, "details", None)) else str(e)
    trailing = e.trailing_metadata() if callable(getattr(e, "trailing_metadata", None)) else None
    return cls(code.name if code is not None else "UNKNOWN", details or "", retry_hint_ms(trailing))
