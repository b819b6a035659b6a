"""Optional API keys and TLS for the gRPC server (docs/service.md, "Access").

Keys: a client sends its key in the gRPC metadata ``x-api-key`` or as ``authorization: Bearer
KEY`` (what most clients and gateways send; ``x-api-key`` wins when both are present). With keys
configured, every
``ride.v1.Ride`` call without a key or with an unknown one is answered UNAUTHENTICATED by a
server interceptor before its request is even parsed; the health service stays open (load
balancer and Kubernetes probes carry no key). A session belongs to the key that created it:
``owner_of`` names the key's owner (a digest, so that logs and session records never hold the
key itself) and ``SessionManager`` answers any other owner NOT_FOUND. Without keys every caller
is owner None, as before.

TLS: ``server_credentials`` reads a PEM certificate chain and its private key for
``grpc.ssl_server_credentials``; without them the port is plaintext.
"""

from __future__ import annotations

import hashlib
import hmac
from collections.abc import Callable, Iterable
from pathlib import Path

import grpc

from ride.errors import ConfigError

API_KEY_HEADER = "x-api-key"  # gRPC metadata keys are lower case
PROTECTED_PREFIX = "/ride.v1.Ride/"
MIN_KEY_CHARS = 8


def owner_id(key: str) -> str:
    """The identity a session records for an API key: a short SHA-256 digest, never the key."""
    return "key-" + hashlib.sha256(key.encode()).hexdigest()[:16]


class ApiKeys:
    """The configured keys; ``match`` compares in constant time against each of them."""

    def __init__(self, keys: Iterable[str]):
        self.keys = tuple(dict.fromkeys(k.strip() for k in keys))
        for k in self.keys:
            if len(k) < MIN_KEY_CHARS or any(c.isspace() or not c.isprintable() for c in k):
                raise ConfigError(
                    f"an API key must be >= {MIN_KEY_CHARS} printable characters without spaces "
                    f"(got one of {len(k)} characters)"
                )
        self._digests = [hashlib.sha256(k.encode()).digest() for k in self.keys]

    def __bool__(self) -> bool:
        return bool(self.keys)

    def match(self, presented: str | None) -> str | None:
        """The owner id of ``presented`` if it is a configured key, else None."""
        if not presented:
            return None
        d = hashlib.sha256(presented.encode()).digest()
        hit = False
        for ref in self._digests:  # no early exit: the time does not tell which key matched
            hit |= hmac.compare_digest(d, ref)
        return owner_id(presented) if hit else None


AUTHORIZATION = "authorization"
BEARER = "bearer "
KEY_SOURCES = f"{API_KEY_HEADER!r} or 'authorization: Bearer'"


def _presented_key(metadata: Iterable[tuple[str, str | bytes]] | None) -> str | None:
    """The key a call presents: ``x-api-key``, else the token of ``authorization: Bearer``."""
    bearer = None
    for k, v in metadata or ():
        v = v.decode(errors="replace") if isinstance(v, bytes) else v
        if k == API_KEY_HEADER:
            return v
        if k == AUTHORIZATION and bearer is None and v[: len(BEARER)].lower() == BEARER:
            bearer = v[len(BEARER) :].strip()
    return bearer


def _deny(handler: grpc.RpcMethodHandler, message: str) -> grpc.RpcMethodHandler:
    """A handler of the same shape as ``handler`` that answers UNAUTHENTICATED without parsing
    the request (no deserializer: junk from an unauthenticated caller is never decoded)."""

    def abort(request, context: grpc.ServicerContext):
        context.abort(grpc.StatusCode.UNAUTHENTICATED, message)

    if handler.request_streaming and handler.response_streaming:
        return grpc.stream_stream_rpc_method_handler(abort)
    if handler.request_streaming:
        return grpc.stream_unary_rpc_method_handler(abort)
    if handler.response_streaming:
        return grpc.unary_stream_rpc_method_handler(abort)
    return grpc.unary_unary_rpc_method_handler(abort)


class ApiKeyInterceptor(grpc.ServerInterceptor):
    """UNAUTHENTICATED for a ``ride.v1.Ride`` call whose key (``x-api-key`` or ``authorization:
    Bearer``) is missing or unknown."""

    def __init__(self, keys: ApiKeys):
        self.keys = keys

    def intercept_service(self, continuation, handler_call_details: grpc.HandlerCallDetails):
        handler = continuation(handler_call_details)
        if handler is None or not handler_call_details.method.startswith(PROTECTED_PREFIX):
            return handler
        presented = _presented_key(handler_call_details.invocation_metadata)
        if self.keys.match(presented) is None:
            why = "missing" if not presented else "not a valid key"
            return _deny(handler, f"API key (metadata {KEY_SOURCES}) is {why}")
        return handler


def owner_of_for(keys: ApiKeys) -> Callable[[grpc.ServicerContext], str | None]:
    """The servicer's ``owner_of``: the caller's owner id (None when no keys are configured)."""
    if not keys:
        return lambda context: None

    def owner_of(context: grpc.ServicerContext) -> str | None:
        owner = keys.match(_presented_key(context.invocation_metadata()))
        if owner is None:  # the interceptor lets no such call through; never fall back to "no owner"
            context.abort(grpc.StatusCode.UNAUTHENTICATED, f"API key (metadata {KEY_SOURCES}) is missing or invalid")
        return owner

    return owner_of


def server_credentials(cert_file: str | Path | None, key_file: str | Path | None) -> grpc.ServerCredentials | None:
    """TLS credentials from a PEM certificate (chain) and its private key; None when neither is
    given. ConfigError naming the setting when only one is given or a file cannot be read."""
    if cert_file is None and key_file is None:
        return None
    if cert_file is None or key_file is None:
        raise ConfigError(
            "TLS needs both tls_cert_file and tls_key_file (got only "
            f"{'tls_cert_file' if cert_file else 'tls_key_file'})"
        )
    pems = []
    for name, path in (("tls_cert_file", cert_file), ("tls_key_file", key_file)):
        try:
            data = Path(path).read_bytes()
        except OSError as e:
            raise ConfigError(f"{name}: cannot read {path}: {e.strerror}") from None
        if b"-----BEGIN " not in data:
            raise ConfigError(f"{name}: {path} is not PEM")
        pems.append(data)
    cert, key = pems
    return grpc.ssl_server_credentials([(key, cert)])
