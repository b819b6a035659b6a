"""Thin Python client of the RIDE service (ride.v1.Ride over gRPC): numpy in, numpy out, and a
route that rides through replica failures (``RideClient.stream_route``). Needs only grpcio,
protobuf and numpy."""

from ride_client.client import NewSession, RideClient, RouteStream, parse_endpoints
from ride_client.errors import FailoverError, ProtocolError, RemoteError, SessionLostError
from ride_client.frames import Frame
from ride_client.results import PoseQuality, Result, SessionInfo, result_from_proto
from ride_client.route import Route

__all__ = [
    "FailoverError",
    "Frame",
    "NewSession",
    "PoseQuality",
    "ProtocolError",
    "RemoteError",
    "Result",
    "RideClient",
    "Route",
    "RouteStream",
    "SessionInfo",
    "SessionLostError",
    "parse_endpoints",
    "result_from_proto",
]
