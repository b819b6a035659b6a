"""Python client of ``ride.v1.Ride``: numpy in, numpy out.

    client = RideClient("localhost:50051")
    info = client.create_session("room", K, 640, 480)
    for res in client.stream_frames(info.session_id, frames):   # frames: iterable of QueryFrame
        res.T_cw, res.depth, res.valid                            # [4, 4], [H, W] float32 m, [H, W] bool

With API keys and TLS: ``RideClient(address, api_key="...", root_certificates=pem_bytes)``
(``root_certificates`` = the PEM of the CA or self-signed certificate to trust; ``tls=True``
alone trusts the system's roots).

Failures raise ``RemoteError`` (a ``ride_client.RemoteError`` and a ``RideError``) with the gRPC
status name and the server's ``retry_after_ms`` hint where it gave one (RESOURCE_EXHAUSTED,
UNAVAILABLE).

This client speaks RIDE's own types (QueryFrame, SessionInfo, RemoteResult) to one address. The
thin client ``ride_client`` (clients/python: only grpcio, protobuf, numpy) has the route that rides
through replica failures, ``ride_client.RideClient.stream_route``; ``ride replay`` uses it.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import grpc
import numpy as np

from ride.errors import RideError
from ride.runtime.pipeline import QueryFrame
from ride_client import errors as client_errors
from ride_client._gen import ride_pb2 as pb
from ride_client._gen import ride_pb2_grpc as pb_grpc
from ride_client.client import auth_metadata
from service.sessions import MapInfo, SessionInfo, SessionOptions, Snapshot
from service.wire import (
    RemoteResult,
    camera_from_K,
    frame_to_proto,
    identity_from_proto,
    info_from_proto,
    map_from_proto,
    options_to_proto,
    result_from_proto,
)

DEFAULT_MAX_MESSAGE_BYTES = 16 * 2**20


class RemoteError(client_errors.RemoteError, RideError):
    """A call the server answered with a non-OK status: ``code`` (grpc.StatusCode name, e.g.
    "RESOURCE_EXHAUSTED"), ``details``, ``retry_after_ms`` (None when the server gave no hint)."""


def _remote_error(e: grpc.RpcError) -> RemoteError:
    return client_errors.remote_error(e, RemoteError)


class RideClient:
    """One channel to a RIDE server; ``timeout_s`` bounds every unary call (None = no deadline).
    ``api_key`` travels as metadata ``x-api-key`` on every call; ``root_certificates`` (PEM
    bytes) or ``tls=True`` make the channel TLS; ``tls_server_name`` overrides the name the
    server's certificate is checked against (e.g. an IP address dialled, a DNS name in the cert)."""

    def __init__(
        self,
        address: str,
        *,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        timeout_s: float | None = 60.0,
        api_key: str | None = None,
        root_certificates: bytes | None = None,
        tls: bool = False,
        tls_server_name: str | None = None,
    ):
        options = [
            ("grpc.max_receive_message_length", max_message_bytes),
            ("grpc.max_send_message_length", max_message_bytes),
        ]
        if tls_server_name:
            options.append(("grpc.ssl_target_name_override", tls_server_name))
        if tls or root_certificates is not None:
            creds = grpc.ssl_channel_credentials(root_certificates=root_certificates)
            self.channel = grpc.secure_channel(address, creds, options=options)
        else:
            self.channel = grpc.insecure_channel(address, options=options)
        self.stub = pb_grpc.RideStub(self.channel)
        self.timeout_s = timeout_s
        self.metadata = auth_metadata(api_key) or None

    def close(self) -> None:
        self.channel.close()

    def __enter__(self) -> RideClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _call(self, method: str, request):
        try:
            return getattr(self.stub, method)(request, timeout=self.timeout_s, metadata=self.metadata)
        except grpc.RpcError as e:
            raise _remote_error(e) from None

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        """Block until the channel connects (the server answers once its runtime is warm)."""
        grpc.channel_ready_future(self.channel).result(timeout=timeout_s)

    def list_maps(self) -> list[MapInfo]:
        return [map_from_proto(m) for m in self._call("ListMaps", pb.ListMapsRequest()).maps]

    def create_session(
        self,
        map_id: str,
        K: np.ndarray,
        width: int,
        height: int,
        *,
        options: SessionOptions = SessionOptions(),
        distortion_model: str = "",
        distortion: tuple[float, ...] = (),
    ) -> SessionInfo:
        """A new route; ``K`` [3, 3] px for width×height frames, with the lens distortion ROS
        CameraInfo states (``distortion_model``, ``distortion``: the server undistorts every
        frame and answers in the rectified camera)."""
        req = pb.CreateSessionRequest(
            map_id=map_id,
            camera=camera_from_K(np.asarray(K, np.float64), width, height, distortion_model, tuple(distortion)),
            options=options_to_proto(options),
        )
        return info_from_proto(self._call("CreateSession", req))

    def get_session(self, session_id: str) -> SessionInfo:
        return info_from_proto(self._call("GetSession", pb.GetSessionRequest(session_id=session_id)))

    def close_session(self, session_id: str) -> SessionInfo:
        return info_from_proto(self._call("CloseSession", pb.CloseSessionRequest(session_id=session_id)))

    def process_frame(self, session_id: str, frame: QueryFrame, *, image_format: str = "raw") -> RemoteResult:
        """One frame; ``image_format`` "raw" | "png" | "jpeg" is how the image travels."""
        return result_from_proto(self._call("ProcessFrame", frame_to_proto(session_id, frame, image_format)))

    def stream_frames(
        self,
        session_id: str,
        frames: Iterable[QueryFrame],
        *,
        image_format: str = "raw",
    ) -> Iterator[RemoteResult]:
        """Stream ``frames`` and yield their results in order (fewer under DROP_STALE: see
        ``dropped_before``). Closing the iterator early cancels the stream."""
        call = self.stub.StreamFrames(
            (frame_to_proto(session_id, f, image_format) for f in frames), metadata=self.metadata
        )
        try:
            for msg in call:
                yield result_from_proto(msg)
        except grpc.RpcError as e:
            raise _remote_error(e) from None
        finally:
            call.cancel()  # no-op after a normal end; stops the server's work when the caller stops early

    def snapshot(self, session_id: str) -> Snapshot:
        m = self._call("SnapshotSession", pb.SnapshotSessionRequest(session_id=session_id))
        return Snapshot(m.session_id, m.frames_processed, m.last_timestamp_ns or None, m.state)

    def server_stats(self) -> dict:
        """The server's memory, load and what it serves (``GetServerStats``): rss_bytes,
        peak_rss_bytes, sessions_live, max_sessions, uptime_s, identity (a ServedIdentity)."""
        m = self._call("GetServerStats", pb.GetServerStatsRequest())
        return {
            "rss_bytes": m.rss_bytes,
            "peak_rss_bytes": m.peak_rss_bytes,
            "sessions_live": m.sessions_live,
            "max_sessions": m.max_sessions,
            "uptime_s": m.uptime_s,
            "identity": identity_from_proto(m.identity),
        }

    def resume(
        self, session_id: str | None = None, *, state: bytes | None = None, options: SessionOptions = SessionOptions()
    ) -> SessionInfo:
        """Attach a live session by id, or start a new one from ``state`` (snapshot bytes)."""
        if (session_id is None) == (state is None):
            raise ValueError("resume needs exactly one of session_id and state")
        req = (
            pb.ResumeSessionRequest(session_id=session_id)
            if state is None
            else pb.ResumeSessionRequest(state=state, options=options_to_proto(options))
        )
        return info_from_proto(self._call("ResumeSession", req))
