"""Results out: ``FrameResult`` and ``SessionInfo`` messages decoded to numpy and plain values."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from ride_client._gen import ride_pb2 as pb


@dataclass(frozen=True, slots=True)
class PoseQuality:
    n_matches: int
    n_inliers: int
    inlier_ratio: float
    reproj_err_px_mean: float
    covariance: np.ndarray  # [6, 6] camera pose in the world, REP-103 order x y z rx ry rz


@dataclass(frozen=True, slots=True)
class Result:
    """One frame's result. ``depth`` is float32 metres with 0 = invalid whatever the wire encoding
    (UINT16_MM arrives rounded to 1 mm, FLOAT32_M_NAN's NaN becomes 0); ``depth_sha256`` is the
    sha256 (hex) of the depth bytes exactly as received, before decoding."""

    index: int
    timestamp_ns: int
    T_cw: np.ndarray  # [4, 4] refined world → camera (the coarse pose when status != "OK")
    status: str  # FrameStatus name: OK, TOO_FEW_MATCHES, ...
    message: str
    quality: PoseQuality | None
    anchors_uv: np.ndarray  # [M, 2] float32 px
    anchors_z: np.ndarray  # [M] float32 m
    anchors_reliability: np.ndarray  # [M] float32 in [0, 1]
    depth: np.ndarray  # [H, W] float32 m, 0 = invalid
    valid: np.ndarray  # [H, W] bool
    depth_encoding: str  # FLOAT32_M | UINT16_MM | FLOAT32_M_NAN
    depth_sha256: str
    width: int
    height: int
    alpha_global: float
    scale_initialised: bool
    alpha_obs: float | None
    flow_used: bool
    timings_ms: dict[str, float]
    dropped_before: int
    durable_frames: int  # frames of the session the state store holds now
    replayed: bool  # answered again for a re-sent frame (the same result as the first time)
    relocalized: bool | None = None  # None: the server did not say
    pose_source: str | None = None  # reloc | track | given | coarse; None from older servers
    cpu_ms: dict[str, float] = field(default_factory=dict)
    camera_position: np.ndarray | None = None  # [3] m, the camera in the map frame (REP 103)
    camera_orientation_xyzw: np.ndarray | None = None  # [4]
    rectified: bool = False


def decode_depth(data: bytes, encoding: str, width: int, height: int) -> np.ndarray:
    """Depth bytes → [H, W] float32 metres, 0 = invalid."""
    n = width * height
    if encoding in ("FLOAT32_M", "DEPTH_ENCODING_UNSPECIFIED", "FLOAT32_M_NAN"):
        if len(data) != 4 * n:
            raise ValueError(f"depth has {len(data)} bytes, expected {4 * n} for {width}x{height} float32")
        d = np.frombuffer(data, "<f4").reshape(height, width).astype(np.float32)
        return np.nan_to_num(d, nan=0.0) if encoding == "FLOAT32_M_NAN" else d
    if encoding == "UINT16_MM":
        if len(data) != 2 * n:
            raise ValueError(f"depth has {len(data)} bytes, expected {2 * n} for {width}x{height} uint16")
        mm = np.frombuffer(data, "<u2").reshape(height, width).astype(np.float32)
        return (mm / np.float32(1000.0)).astype(np.float32)
    raise ValueError(f"unknown depth encoding {encoding!r}")


def unpack_mask(data: bytes, width: int, height: int) -> np.ndarray:
    """Packed bits (numpy.packbits, most significant bit first) → [H, W] bool."""
    n = width * height
    if len(data) != (n + 7) // 8:
        raise ValueError(f"valid_mask has {len(data)} bytes, expected {(n + 7) // 8} for {width}x{height}")
    return np.unpackbits(np.frombuffer(data, np.uint8), count=n).astype(bool).reshape(height, width)


def result_from_proto(m: pb.FrameResult) -> Result:
    enc = pb.DepthEncoding.Name(m.depth_encoding)
    q = m.quality if m.HasField("quality") else None
    has_pose = m.HasField("camera_pose")
    return Result(
        index=int(m.index),
        timestamp_ns=int(m.timestamp_ns),
        T_cw=np.asarray(m.T_cw, np.float64).reshape(4, 4),
        status=pb.FrameStatus.Name(m.status),
        message=m.message,
        quality=None
        if q is None
        else PoseQuality(
            q.n_matches, q.n_inliers, q.inlier_ratio, q.reproj_err_px_mean, np.asarray(q.covariance).reshape(6, 6)
        ),
        anchors_uv=np.stack([np.asarray(m.anchors_u, np.float32), np.asarray(m.anchors_v, np.float32)], 1),
        anchors_z=np.asarray(m.anchors_z, np.float32),
        anchors_reliability=np.asarray(m.anchors_reliability, np.float32),
        depth=decode_depth(m.depth, enc, m.width, m.height),
        valid=unpack_mask(m.valid_mask, m.width, m.height),
        depth_encoding="FLOAT32_M" if enc == "DEPTH_ENCODING_UNSPECIFIED" else enc,
        depth_sha256=hashlib.sha256(m.depth).hexdigest(),
        width=int(m.width),
        height=int(m.height),
        alpha_global=m.alpha_global,
        scale_initialised=m.scale_initialised,
        alpha_obs=m.alpha_obs if m.HasField("alpha_obs") else None,
        flow_used=m.flow_used,
        timings_ms=dict(m.timings_ms),
        dropped_before=int(m.dropped_before),
        durable_frames=int(m.durable_frames),
        replayed=m.replayed,
        relocalized=m.relocalized if m.HasField("relocalized") else None,
        pose_source=m.pose_source or None,
        cpu_ms=dict(m.cpu_ms),
        camera_position=np.asarray(m.camera_pose.position, np.float64) if has_pose else None,
        camera_orientation_xyzw=np.asarray(m.camera_pose.orientation_xyzw, np.float64) if has_pose else None,
        rectified=m.rectified,
    )


@dataclass(frozen=True, slots=True)
class SessionInfo:
    """Where a session stands (``SessionInfo``): ``replica`` holds its lease now, ``frames_processed``
    = the index of the next frame, ``durable_frames`` = the frames the state store holds."""

    session_id: str
    map_id: str
    status: str  # ACTIVE | DETACHED | CLOSED
    frames_processed: int
    durable_frames: int
    replica: str
    last_timestamp_ns: int | None
    frames_dropped: int
    width: int
    height: int
    K: np.ndarray  # [3, 3] px
    depth_encoding: str
    frame_policy: str


def info_from_proto(m: pb.SessionInfo) -> SessionInfo:
    c = m.camera
    return SessionInfo(
        session_id=m.session_id,
        map_id=m.map_id,
        status=pb.SessionStatus.Name(m.status),
        frames_processed=int(m.frames_processed),
        durable_frames=int(m.durable_frames),
        replica=m.replica,
        last_timestamp_ns=int(m.last_timestamp_ns) or None,
        frames_dropped=int(m.frames_dropped),
        width=int(c.width),
        height=int(c.height),
        K=np.array([[c.fx, 0.0, c.cx], [0.0, c.fy, c.cy], [0.0, 0.0, 1.0]]),
        depth_encoding=pb.DepthEncoding.Name(m.options.depth_encoding or pb.FLOAT32_M),
        frame_policy=pb.FramePolicy.Name(m.options.frame_policy or pb.PROCESS_ALL),
    )
