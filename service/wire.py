"""Protobuf messages (``clients/python/ride_client/_gen``) ↔ RIDE values, for the gRPC server and the client.
Decoding of untrusted fields goes through ``service.codec`` (InvalidInputError naming the field)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ride.errors import InvalidInputError
from ride.geometry import make_K
from ride.reloc import RelocStatus
from ride.reloc.pnp import PoseQuality
from ride.robot.conventions import camera_pose
from ride.runtime.identity import CalibratorIdentity, MapIdentity, MatcherIdentity, PriorIdentity, ServedIdentity
from ride.runtime.pipeline import QueryFrame
from ride_client._gen import ride_pb2 as pb
from service.codec import (
    DepthEncoding,
    decode_depth,
    decode_image,
    encode_depth,
    encode_image,
    pack_mask,
    pose_from_values,
    raw_rgb,
    unpack_mask,
)
from service.sessions import FrameOutcome, FramePolicy, MapInfo, SessionInfo, SessionOptions, SessionStatus


def options_from_proto(msg: pb.SessionOptions) -> SessionOptions:
    try:  # proto3 enums are open: an unknown number arrives as is, and Name() raises ValueError
        policy = pb.FramePolicy.Name(msg.frame_policy) if msg.frame_policy else FramePolicy.PROCESS_ALL.value
        enc = pb.DepthEncoding.Name(msg.depth_encoding) if msg.depth_encoding else DepthEncoding.FLOAT32_M.value
        return SessionOptions(FramePolicy(policy), DepthEncoding(enc))
    except ValueError:
        raise InvalidInputError(
            f"unknown session options frame_policy={msg.frame_policy} depth_encoding={msg.depth_encoding}"
        ) from None


def options_to_proto(o: SessionOptions) -> pb.SessionOptions:
    return pb.SessionOptions(
        frame_policy=pb.FramePolicy.Value(o.frame_policy.value),
        depth_encoding=pb.DepthEncoding.Value(o.depth_encoding.value),
    )


def camera_to_K(cam: pb.CameraIntrinsics) -> tuple[np.ndarray, int, int]:
    """(K [3, 3] px, width, height) of a request's camera (size and K checked by the runtime's
    ``new_session``, the same checks as over HTTP)."""
    return make_K(cam.fx, cam.fy, cam.cx, cam.cy), int(cam.width), int(cam.height)


def camera_distortion(cam: pb.CameraIntrinsics) -> tuple[str, np.ndarray | None]:
    """(distortion_model, coefficients or None) of a request's camera, checked by the runtime's
    ``new_session`` (ride.robot.camera: the model's name and its number of coefficients)."""
    D = np.asarray(cam.distortion, np.float64) if len(cam.distortion) else None
    return cam.distortion_model, D


def camera_from_K(
    K: np.ndarray, width: int, height: int, distortion_model: str = "", distortion: tuple[float, ...] = ()
) -> pb.CameraIntrinsics:
    return pb.CameraIntrinsics(
        fx=float(K[0, 0]),
        fy=float(K[1, 1]),
        cx=float(K[0, 2]),
        cy=float(K[1, 2]),
        width=width,
        height=height,
        distortion_model=distortion_model,
        distortion=list(distortion),
    )


def info_to_proto(i: SessionInfo) -> pb.SessionInfo:
    return pb.SessionInfo(
        session_id=i.session_id,
        map_id=i.map_id,
        camera=camera_from_K(i.K, i.width, i.height, i.distortion_model, i.distortion),
        options=options_to_proto(i.options),
        status=pb.SessionStatus.Value(i.status.value),
        frames_processed=i.frames_processed,
        frames_dropped=i.frames_dropped,
        last_timestamp_ns=i.last_timestamp_ns or 0,
        queued_frames=i.queued_frames,
        idle_s=i.idle_s,
        idle_timeout_s=i.idle_timeout_s,
        state_bytes=i.state_bytes,
        replica=i.replica,
        durable_frames=i.durable_frames,
    )


def info_from_proto(m: pb.SessionInfo) -> SessionInfo:
    K, w, h = camera_to_K(m.camera)
    model, D = camera_distortion(m.camera)
    return SessionInfo(
        m.session_id,
        m.map_id,
        K,
        w,
        h,
        options_from_proto(m.options),
        SessionStatus(pb.SessionStatus.Name(m.status)),
        m.frames_processed,
        m.frames_dropped,
        m.last_timestamp_ns or None,
        m.queued_frames,
        m.idle_s,
        m.idle_timeout_s,
        m.state_bytes,
        model if D is not None else "",
        () if D is None else tuple(map(float, D)),
        m.replica,
        m.durable_frames,
    )


def map_to_proto(m: MapInfo) -> pb.MapInfo:
    return pb.MapInfo(
        map_id=m.map_id, n_gaussians=m.n_gaussians, bounds_min=m.bounds_min, bounds_max=m.bounds_max, sha256=m.sha256
    )


def map_from_proto(m: pb.MapInfo) -> MapInfo:
    return MapInfo(m.map_id, m.n_gaussians, tuple(m.bounds_min), tuple(m.bounds_max), m.sha256)


def identity_to_proto(i: ServedIdentity) -> pb.ServedIdentity:
    c, p, m = i.calibrator, i.prior, i.matcher
    return pb.ServedIdentity(
        calibrator=pb.CalibratorIdentity(sha256=c.sha256, manifest_version=c.manifest_version),
        prior=pb.PriorIdentity(spec=p.spec, name=p.name, kind=p.kind, sha256=p.sha256),
        matcher=pb.MatcherIdentity(name=m.name, sha256=m.sha256, library=m.library),
        maps=[pb.MapIdentity(map_id=x.map_id, sha256=x.sha256, n_gaussians=x.n_gaussians) for x in i.maps],
    )


def identity_from_proto(msg: pb.ServedIdentity) -> ServedIdentity:
    def opt(m, name: str) -> str | None:  # proto3 optional: absent → None
        return getattr(m, name) if m.HasField(name) else None

    c, p, m = msg.calibrator, msg.prior, msg.matcher
    return ServedIdentity(
        calibrator=CalibratorIdentity(sha256=c.sha256, manifest_version=c.manifest_version),
        prior=PriorIdentity(spec=p.spec, name=p.name, kind=p.kind, sha256=opt(p, "sha256")),
        matcher=MatcherIdentity(name=m.name, sha256=opt(m, "sha256"), library=opt(m, "library")),
        maps=tuple(MapIdentity(map_id=x.map_id, sha256=x.sha256, n_gaussians=x.n_gaussians) for x in msg.maps),
    )


def frame_from_proto(msg: pb.Frame) -> QueryFrame:
    """A wire frame → QueryFrame; the runtime's ``check_frame`` validates it against the session."""
    kind = msg.WhichOneof("image")
    if kind == "encoded":
        image = decode_image(msg.encoded)
    elif kind == "raw":
        image = raw_rgb(msg.raw.rgb, msg.raw.width, msg.raw.height)
    else:
        raise InvalidInputError("frame has no image (set encoded or raw)")
    return QueryFrame(image, pose_from_values(msg.T_cw_coarse, "T_cw_coarse"), int(msg.timestamp_ns))


def frame_to_proto(session_id: str, frame: QueryFrame, image_format: str = "raw") -> pb.Frame:
    """A QueryFrame → wire frame with the image raw (``"raw"``) or as ``"png"`` / ``"jpeg"`` bytes."""
    msg = pb.Frame(
        session_id=session_id,
        T_cw_coarse=np.asarray(frame.T_cw_coarse, np.float64).ravel().tolist(),
        timestamp_ns=frame.timestamp_ns,
    )
    if image_format == "raw":
        H, W = frame.image.shape[:2]
        msg.raw.CopyFrom(pb.RawImage(rgb=np.ascontiguousarray(frame.image).tobytes(), width=W, height=H))
    else:
        msg.encoded = encode_image(frame.image, image_format)
    return msg


def outcome_to_proto(o: FrameOutcome) -> pb.FrameResult:
    r = o.result
    H, W = r.depth.shape
    depth_bytes, valid = encode_depth(r.depth, r.valid, o.options.depth_encoding)
    msg = pb.FrameResult(
        index=r.index,
        timestamp_ns=r.timestamp_ns,
        T_cw=r.T_cw.ravel().tolist(),
        status=pb.FrameStatus.Value(r.status.value),
        message=r.message,
        anchors_u=r.anchors_uv[:, 0].tolist(),
        anchors_v=r.anchors_uv[:, 1].tolist(),
        anchors_z=r.anchors_z.tolist(),
        anchors_reliability=r.anchors_reliability.tolist(),
        depth_encoding=pb.DepthEncoding.Value(o.options.depth_encoding.value),
        depth=depth_bytes,
        valid_mask=pack_mask(valid),
        width=W,
        height=H,
        alpha_global=r.alpha_global,
        scale_initialised=r.scale_initialised,
        flow_used=r.flow_used,
        timings_ms=o.timings_ms,
        dropped_before=o.dropped_before,
        relocalized=bool(r.relocalized),
        pose_source=r.pose_source,
        cpu_ms=r.cpu_ms,
        rectified=r.rectified,
        durable_frames=o.durable_frames,
        replayed=o.replayed,
    )
    position, orientation = camera_pose(r.T_cw)
    msg.camera_pose.CopyFrom(pb.CameraPose(position=position, orientation_xyzw=orientation))
    if r.alpha_obs is not None:
        msg.alpha_obs = r.alpha_obs
    if r.quality is not None:
        q = r.quality
        msg.quality.CopyFrom(
            pb.PoseQuality(
                n_matches=q.n_matches,
                n_inliers=q.n_inliers,
                inlier_ratio=q.inlier_ratio,
                reproj_err_px_mean=q.reproj_err_px_mean,
                covariance=np.asarray(q.covariance, np.float64).ravel().tolist(),
            )
        )
    return msg


@dataclass(frozen=True, slots=True)
class RemoteResult:
    """A frame result as the client receives it. Depth is float32 metres whatever the wire
    encoding (UINT16_MM arrives rounded to 1 mm)."""

    index: int
    timestamp_ns: int
    T_cw: np.ndarray  # [4, 4] refined world → camera
    status: RelocStatus
    message: str
    quality: PoseQuality | None  # covariance [6, 6], REP-103 order
    anchors_uv: np.ndarray  # [M, 2] float32 px
    anchors_z: np.ndarray  # [M] float32 m
    anchors_reliability: np.ndarray  # [M] float32 in [0, 1]
    depth: np.ndarray  # [H, W] float32 m, 0 = invalid
    valid: np.ndarray  # [H, W] bool
    alpha_global: float
    scale_initialised: bool
    alpha_obs: float | None
    flow_used: bool
    timings_ms: dict[str, float]  # the stages, total (the step) and queue (arrival → step start)
    dropped_before: int
    relocalized: bool | None = None  # None: the server did not say (it predates the field)
    pose_source: str | None = None  # reloc | track | given | coarse; None from older servers
    cpu_ms: dict[str, float] = field(default_factory=dict)  # thread CPU per stage, empty from older servers
    # the camera in the map frame, ROS style: position [3] m and quaternion x y z w [4]; None from
    # older servers
    camera_position: np.ndarray | None = None
    camera_orientation_xyzw: np.ndarray | None = None
    rectified: bool = False  # the frame was undistorted (a session with lens distortion)


def result_from_proto(m: pb.FrameResult) -> RemoteResult:
    enc = DepthEncoding(pb.DepthEncoding.Name(m.depth_encoding))
    q = m.quality if m.HasField("quality") else None
    return RemoteResult(
        index=m.index,
        timestamp_ns=m.timestamp_ns,
        T_cw=np.asarray(m.T_cw, np.float64).reshape(4, 4),
        status=RelocStatus(pb.FrameStatus.Name(m.status)),
        message=m.message,
        quality=None
        if q is None
        else PoseQuality(
            q.n_matches,
            q.n_inliers,
            q.inlier_ratio,
            q.reproj_err_px_mean,
            np.asarray(q.covariance, np.float64).reshape(6, 6),
        ),
        anchors_uv=np.stack([np.asarray(m.anchors_u, np.float32), np.asarray(m.anchors_v, np.float32)], 1),
        anchors_z=np.asarray(m.anchors_z, np.float32),
        anchors_reliability=np.asarray(m.anchors_reliability, np.float32),
        depth=decode_depth(m.depth, enc, m.width, m.height),
        valid=unpack_mask(m.valid_mask, m.width, m.height),
        alpha_global=m.alpha_global,
        scale_initialised=m.scale_initialised,
        alpha_obs=m.alpha_obs if m.HasField("alpha_obs") else None,
        flow_used=m.flow_used,
        timings_ms=dict(m.timings_ms),
        dropped_before=m.dropped_before,
        relocalized=m.relocalized if m.HasField("relocalized") else None,
        pose_source=m.pose_source or None,
        cpu_ms=dict(m.cpu_ms),
        camera_position=np.asarray(m.camera_pose.position, np.float64) if m.HasField("camera_pose") else None,
        camera_orientation_xyzw=np.asarray(m.camera_pose.orientation_xyzw, np.float64)
        if m.HasField("camera_pose")
        else None,
        rectified=m.rectified,
    )
