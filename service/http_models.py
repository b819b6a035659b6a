"""JSON shapes of the HTTP API (pydantic models, published in the OpenAPI schema) and their
conversion from and to RIDE values. Untrusted input is decoded here or in ``service.codec``
(``InvalidInputError`` naming the field); the frame itself is checked by the runtime.

Depth in a frame result (ROS conventions, 0 = invalid), chosen per frame by ``depth_format``:

- ``png16``: base64 of a 16-bit greyscale PNG, millimetres, rounded to the nearest mm; depth that
  rounds to 0 or beyond 65.535 m is 0 and its mask bit cleared (``service.codec.encode_depth``).
- ``float32``: base64 of H·W little-endian float32 metres, row-major — bit-identical to the runtime.

Valid mask, chosen by ``mask_format``: ``packbits`` (default; base64 of ceil(H·W/8) bytes,
row-major, most significant bit first = ``numpy.packbits``, as over gRPC) or ``png8`` (base64 of
an 8-bit greyscale PNG, 255 = valid, 0 = invalid).
"""

from __future__ import annotations

import base64
import json
import math
from typing import Annotated, Any, Literal

import cv2
import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, StrictInt, ValidationError, create_model

from ride.errors import InvalidInputError
from ride.geometry import make_K
from ride.reloc.matching.base import MIN_IMAGE_SIDE_PX as MIN_MATCH_SIDE_PX
from ride.robot.camera import DISTORTION_MODELS, MAX_DISTORTION_COEF
from ride.robot.conventions import camera_pose
from ride.runtime.pipeline import QueryFrame
from ride.validation import MAX_IMAGE_SIDE_PX, TIMESTAMP_NS_MAX, TIMESTAMP_NS_MIN
from service.codec import DepthEncoding, decode_image, encode_depth, pack_mask, pose_from_values, unpack_mask
from service.sessions import FrameOutcome, FramePolicy, MapInfo, SessionInfo, SessionOptions

DepthFormat = Literal["png16", "float32", "float32_nan"]
MaskFormat = Literal["packbits", "png8"]
DEFAULT_DEPTH_FORMAT = {
    DepthEncoding.UINT16_MM: "png16",
    DepthEncoding.FLOAT32_M: "float32",
    DepthEncoding.FLOAT32_M_NAN: "float32_nan",
}


def _json_integer(value: Any) -> Any:
    """JSON Schema's integer: 3 and 3.0 alike (a float with no fractional part), never a string or bool."""
    return int(value) if isinstance(value, float) and value.is_integer() else value


# The limits of ride.validation as schema constraints: pydantic checks them and the OpenAPI schema
# states them. Numbers are strict (a JSON string or boolean is not a number) and finite. A session's
# frames are matched against renders of its map, so a side is at least the matcher's minimum.
FrameSidePx = Annotated[StrictInt, Field(ge=MIN_MATCH_SIDE_PX, le=MAX_IMAGE_SIDE_PX), BeforeValidator(_json_integer)]
FocalPx = Annotated[float, Field(strict=True, gt=0, allow_inf_nan=False)]
# the principal point lies within the image: -0.5 ≤ cx ≤ width − 0.5 (checked against the size by the runtime)
PrincipalPx = Annotated[float, Field(strict=True, ge=-0.5, le=MAX_IMAGE_SIDE_PX - 0.5, allow_inf_nan=False)]
TimestampNs = Annotated[StrictInt, Field(ge=TIMESTAMP_NS_MIN, le=TIMESTAMP_NS_MAX), BeforeValidator(_json_integer)]
PoseValues = Annotated[
    list[Annotated[float, Field(strict=True, allow_inf_nan=False)]], Field(min_length=16, max_length=16)
]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class OptionsIn(_Strict):
    frame_policy: FramePolicy = Field(FramePolicy.PROCESS_ALL, description="PROCESS_ALL or DROP_STALE")
    depth_encoding: DepthEncoding = Field(
        DepthEncoding.UINT16_MM,
        description="default depth of this session's frame results: UINT16_MM → png16, FLOAT32_M → float32",
    )

    def to_options(self) -> SessionOptions:
        return SessionOptions(self.frame_policy, self.depth_encoding)


Coefficient = Annotated[float, Field(strict=True, ge=-MAX_DISTORTION_COEF, le=MAX_DISTORTION_COEF, allow_inf_nan=False)]


def _lens(model: str, n: int, doc: str) -> type[BaseModel]:
    """The distortion of one ROS CameraInfo model: its name and exactly its coefficients."""
    return create_model(
        f"Lens_{model}",
        __base__=_Strict,
        __doc__=doc,
        model=(Literal[model], Field(description="CameraInfo.distortion_model")),  # type: ignore[valid-type]
        coefficients=(list[Coefficient], Field(min_length=n, max_length=n, description=f"{n} numbers, CameraInfo.d")),
    )


# one variant per model, its coefficient count from ride.robot.camera.DISTORTION_MODELS (the
# rational model as ROS cameras publish it: 8 coefficients)
LensIn = Annotated[
    _lens("plumb_bob", DISTORTION_MODELS["plumb_bob"][0], "k1 k2 p1 p2 k3")
    | _lens("rational_polynomial", 8, "k1 k2 p1 p2 k3 k4 k5 k6")
    | _lens("equidistant", DISTORTION_MODELS["equidistant"][0], "k1 k2 k3 k4 (fisheye)"),
    Field(discriminator="model"),
]


class CreateSessionIn(_Strict):
    """A new route on ``map_id`` for width×height frames with pinhole intrinsics in pixels."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {"map_id": "room", "fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5, "width": 640, "height": 480}
            ]
        }
    )

    map_id: str = Field(description="one of GET /v1/maps")
    fx: FocalPx
    fy: FocalPx
    cx: PrincipalPx = Field(description="px, within the image: -0.5 ≤ cx ≤ width − 0.5")
    cy: PrincipalPx = Field(description="px, within the image: -0.5 ≤ cy ≤ height − 0.5")
    width: FrameSidePx
    height: FrameSidePx
    distortion: LensIn | None = Field(
        None,
        description="lens distortion as ROS CameraInfo states it; frames are then undistorted to fx fy cx cy "
        "and every result is in that rectified camera (rectified: true)",
    )
    options: OptionsIn = Field(default_factory=OptionsIn)


class LensOut(BaseModel):
    model: str
    coefficients: list[float]


class CameraOut(BaseModel):
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: LensOut | None = Field(description="null: a pinhole camera")


class CameraPoseOut(BaseModel):
    position: list[float] = Field(description="x y z, metres: the camera in the map frame")
    orientation_xyzw: list[float] = Field(description="unit quaternion x y z w (w ≥ 0), ROS geometry_msgs/Pose")


class OptionsOut(BaseModel):
    frame_policy: FramePolicy
    depth_encoding: DepthEncoding


class SessionOut(BaseModel):
    session_id: str
    map_id: str
    camera: CameraOut
    options: OptionsOut
    status: str = Field(description="ACTIVE | DETACHED | CLOSED")
    frames_processed: int = Field(description="= index of the next frame")
    frames_dropped: int
    last_timestamp_ns: int | None
    queued_frames: int
    idle_s: float
    idle_timeout_s: float
    state_bytes: int
    replica: str = Field(description="the replica that answered: it serves the session (server.replica_id)")
    durable_frames: int = Field(ge=0, description="frames folded into the state the state store holds")


class MapOut(BaseModel):
    map_id: str
    n_gaussians: int
    bounds_min: tuple[float, float, float]
    bounds_max: tuple[float, float, float]
    sha256: str = Field(description="of the map's Gaussians: the same content gives the same hash")


class CalibratorIdentityOut(BaseModel):
    sha256: str = Field(description="of calibrator.onnx")
    manifest_version: int


class PriorIdentityOut(BaseModel):
    spec: str = Field(description='as configured: "fastdepth", "onnx:PATH", "map", "simulated:SEED"')
    name: str
    kind: Literal["learned", "map", "simulated"]
    sha256: str | None = Field(description="of a learned prior's model file; null for map / simulated")


class MatcherIdentityOut(BaseModel):
    name: str
    sha256: str | None = Field(description="of its weights; null for SIFT / ORB")
    library: str | None = Field(description='e.g. "opencv 4.11.0" for SIFT / ORB; null otherwise')


class MapIdentityOut(BaseModel):
    map_id: str
    sha256: str
    n_gaussians: int


class IdentityOut(BaseModel):
    """What this replica serves, by sha256; a snapshot resumes only where all of it matches."""

    calibrator: CalibratorIdentityOut
    prior: PriorIdentityOut
    matcher: MatcherIdentityOut
    maps: list[MapIdentityOut]


class InfoOut(BaseModel):
    identity: IdentityOut
    sessions_live: int = Field(description="ACTIVE + DETACHED")
    max_sessions: int


class FrameMeta(_Strict):
    """The ``meta`` part of ``POST /v1/sessions/{id}/frames``: a JSON object."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [{"T_cw_coarse": [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1], "timestamp_ns": 1}]
        }
    )

    T_cw_coarse: PoseValues = Field(
        description="16 numbers, row-major 4×4, world → camera, metres: a rotation (orthonormal, det +1), "
        "a translation and the last row 0 0 0 1"
    )
    timestamp_ns: TimestampNs = Field(description="int64, strictly increasing within the session")
    depth_format: DepthFormat | None = Field(
        None,
        description="png16 | float32; default from the session's "
        "depth_encoding (png16 unless the session asked for FLOAT32_M)",
    )
    mask_format: MaskFormat = "packbits"


class QualityOut(BaseModel):
    n_matches: int
    n_inliers: int
    inlier_ratio: float | None
    reproj_err_px_mean: float | None
    covariance: list[float | None] = Field(
        description="6×6 row-major, REP-103 order x y z rx ry rz (m, rad) of the camera pose in the world"
    )


class AnchorsOut(BaseModel):
    u: list[float]
    v: list[float]
    z: list[float] = Field(description="metres")
    reliability: list[float]


class EncodedOut(BaseModel):
    format: str
    data: str = Field(description="base64")


class FrameResultOut(BaseModel):
    index: int
    timestamp_ns: int
    T_cw: list[float] = Field(description="refined, 16 numbers row-major, world → camera (coarse when status ≠ OK)")
    status: str = Field(
        description="OK | TOO_FEW_MATCHES | TOO_FEW_INLIERS | PNP_FAILED | IMPLAUSIBLE_JUMP | DEGENERATE"
    )
    message: str
    quality: QualityOut | None
    anchors: AnchorsOut
    alpha_global: float | None = Field(description="null when not finite (JSON has no NaN/inf)")
    alpha_obs: float | None
    scale_initialised: bool = Field(description="depth is all 0 until the first scale observation")
    flow_used: bool
    timings_ms: dict[str, float] = Field(
        description="ms per stage (render, match, pnp, reloc, prior, flow, calibrator, total = the step) "
        "and queue: the frame's arrival to the start of its step"
    )
    dropped_before: int
    relocalized: bool = Field(description="this frame ran render + match + PnP against the map")
    pose_source: str = Field(description="where T_cw came from: reloc | track | given | coarse")
    cpu_ms: dict[str, float] = Field(description="thread CPU time per stage, ms (the keys of timings_ms but queue)")
    camera_pose: CameraPoseOut = Field(description="the camera in the map frame, ROS style (REP 103): T_cw inverted")
    rectified: bool = Field(
        description="the frame was undistorted: pose, anchors and depth are in the rectified camera"
    )
    durable_frames: int = Field(
        ge=0,
        description="frames of the session folded into the state the state store holds: keep every frame with "
        "index >= this to re-send after a failover",
    )
    replayed: bool = Field(
        description="a re-sent frame (a processed timestamp, the same frame) answered again; the state is unchanged"
    )
    width: int
    height: int
    depth: EncodedOut = Field(
        description="png16 (uint16 mm PNG) or float32 (raw little-endian metres), 0 = invalid; float32_nan: "
        "the same with NaN = invalid (ROS REP 118)"
    )
    valid_mask: EncodedOut = Field(description="packbits (numpy.packbits, MSB first) or png8 (255 = valid)")


class ProblemOut(BaseModel):
    """An error as RFC 9457 problem details (``application/problem+json``)."""

    type: Literal["about:blank"] = Field(description="the HTTP status is the problem type; code refines it")
    title: str = Field(description="the HTTP status phrase")
    status: int = Field(description="the HTTP status code")
    detail: str = Field(description="what is wrong, naming the field and the limit")
    code: str = Field(description="gRPC status name of the error (service/errors.py STATUS_TABLE)")
    retry_after_s: float | None = Field(None, description="429 and 503: seconds until a retry may succeed")


class FleetSessionOut(BaseModel):
    """A live session of the fleet as the state store has it (``GET /v1/fleet/sessions``)."""

    session_id: str
    map_id: str | None
    width: int = Field(description="frame width, px (0 when the store does not say)")
    height: int = Field(description="frame height, px (0 when the store does not say)")
    frames_processed: int = Field(description="frames folded into the state the store holds")
    last_timestamp_ns: int | None
    last_timestamp_ns_text: str | None = Field(description="the same as digits (JavaScript loses int64 precision)")
    updated_at: float = Field(description="unix time of the store's last write for it, s")
    age_s: float = Field(description="seconds since that write")
    holder: str | None = Field(description="the replica holding its lease (stepping it); null when free")
    holder_ttl_s: float | None = Field(description="seconds until that lease expires unless renewed")
    last_writer: str = Field(description="the replica that wrote its state last")


class FleetOut(BaseModel):
    replica: str | None = Field(description="the replica answering this call")
    state_store: str = Field(description='"memory" or the Redis URL without its password')
    sessions: list[FleetSessionOut] = Field(description="most recently updated first")


class FrameSummaryOut(BaseModel):
    """One frame as the dashboard plots it (the store keeps the last 300 per session)."""

    model_config = ConfigDict(extra="allow")

    index: int
    timestamp_ns: int | None = None
    t: float | None = Field(None, description="unix time of the result, s")
    total_ms: float | None = Field(None, description="the step, ms")
    queue_ms: float | None = Field(None, description="arrival → start of the step, ms")
    n_anchors: int | None = None
    alpha_global: float | None = None
    scale: float | None = Field(None, description="exp(alpha_global)")
    status: str | None = None
    pose_source: str | None = None
    position: list[float | None] | None = Field(None, description="camera position in the map, m (x, y, z)")
    replica: str | None = Field(None, description="the replica that stepped it")


class FleetFramesOut(BaseModel):
    session_id: str
    frames: list[FrameSummaryOut] = Field(description="oldest first")


# ---- conversions -----------------------------------------------------------------------------


def _f(x: float | None) -> float | None:
    """JSON has no NaN/inf: non-finite numbers become null."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _finite(v: Any) -> Any:
    """``v`` with every non-finite float, also inside lists and dicts, as None (JSON has no NaN)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, list | tuple):
        return [_finite(x) for x in v]
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    return v


def fleet_session_json(meta: Any, holder: tuple[str, float] | None, now: float) -> dict[str, Any]:
    """A ``service.store.SessionMeta`` and its lease holder → ``FleetSessionOut``."""
    ts = meta.last_timestamp_ns
    return {
        "session_id": meta.session_id,
        "map_id": meta.map_id,
        "width": meta.width,
        "height": meta.height,
        "frames_processed": meta.frames_processed,
        "last_timestamp_ns": ts,
        "last_timestamp_ns_text": None if ts is None else str(ts),
        "updated_at": meta.updated_at,
        "age_s": max(now - meta.updated_at, 0.0),
        "holder": None if holder is None else holder[0],
        "holder_ttl_s": None if holder is None else _f(holder[1]),
        "last_writer": meta.replica,
    }


def frame_summary_json(summary: dict[str, Any]) -> dict[str, Any]:
    """A stored frame summary as JSON (non-finite numbers → null)."""
    return _finite(dict(summary))


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def session_json(i: SessionInfo) -> dict[str, Any]:
    K = i.K
    return {
        "session_id": i.session_id,
        "map_id": i.map_id,
        "camera": {
            "fx": float(K[0, 0]),
            "fy": float(K[1, 1]),
            "cx": float(K[0, 2]),
            "cy": float(K[1, 2]),
            "width": i.width,
            "height": i.height,
            "distortion": {"model": i.distortion_model, "coefficients": list(i.distortion)} if i.distortion else None,
        },
        "options": {"frame_policy": i.options.frame_policy.value, "depth_encoding": i.options.depth_encoding.value},
        "status": i.status.value,
        "frames_processed": i.frames_processed,
        "frames_dropped": i.frames_dropped,
        "last_timestamp_ns": i.last_timestamp_ns,
        "queued_frames": i.queued_frames,
        "idle_s": i.idle_s,
        "idle_timeout_s": i.idle_timeout_s,
        "state_bytes": i.state_bytes,
        "replica": i.replica,
        "durable_frames": i.durable_frames,
    }


def map_json(m: MapInfo) -> dict[str, Any]:
    return {
        "map_id": m.map_id,
        "n_gaussians": m.n_gaussians,
        "bounds_min": list(m.bounds_min),
        "bounds_max": list(m.bounds_max),
        "sha256": m.sha256,
    }


def camera_K(req: CreateSessionIn) -> np.ndarray:
    """[3, 3] px (validated against the size by the runtime)."""
    return make_K(req.fx, req.fy, req.cx, req.cy)


def camera_distortion(req: CreateSessionIn) -> tuple[str, np.ndarray | None]:
    """(distortion_model, coefficients) of a request, ("", None) for a pinhole camera."""
    lens = req.distortion
    return ("", None) if lens is None else (lens.model, np.asarray(lens.coefficients, np.float64))


def parse_meta(text: str | bytes) -> FrameMeta:
    """The ``meta`` form part → FrameMeta; InvalidInputError naming the bad field."""
    try:
        raw = json.loads(text)
    except (ValueError, UnicodeDecodeError) as e:
        raise InvalidInputError(f"meta is not JSON ({e})") from None
    if not isinstance(raw, dict):
        raise InvalidInputError(f"meta must be a JSON object, got {type(raw).__name__}")
    try:
        return FrameMeta.model_validate(raw)
    except ValidationError as e:
        raise InvalidInputError("meta: " + validation_message(e.errors())) from None


def validation_message(errors: list[dict]) -> str:
    """pydantic's errors → one clause per problem (at most 5), naming the field, never quoting
    the input (it may be large)."""
    return "; ".join(f"{'.'.join(map(str, err['loc'])) or 'body'}: {err['msg']}" for err in errors[:5])


def frame_from_parts(image_bytes: bytes, meta: FrameMeta) -> QueryFrame:
    """Upload parts → QueryFrame (the runtime's ``check_frame`` validates it against the session)."""
    image = decode_image(image_bytes)
    return QueryFrame(image, pose_from_values(meta.T_cw_coarse, "T_cw_coarse"), int(meta.timestamp_ns))


def result_json(
    o: FrameOutcome, depth_format: DepthFormat | None = None, mask_format: MaskFormat = "packbits"
) -> dict[str, Any]:
    """A processed frame → the JSON of FrameResultOut."""
    r = o.result
    H, W = r.depth.shape
    fmt = depth_format or DEFAULT_DEPTH_FORMAT[o.options.depth_encoding]
    if fmt in ("float32", "float32_nan"):
        enc = DepthEncoding.FLOAT32_M if fmt == "float32" else DepthEncoding.FLOAT32_M_NAN
        depth_bytes, valid = encode_depth(r.depth, r.valid, enc)
    else:
        mm_bytes, valid = encode_depth(r.depth, r.valid, DepthEncoding.UINT16_MM)
        ok, buf = cv2.imencode(".png", np.frombuffer(mm_bytes, "<u2").reshape(H, W))
        depth_bytes = buf.tobytes()
    if mask_format == "png8":
        ok, buf = cv2.imencode(".png", valid.astype(np.uint8) * np.uint8(255))
        mask_bytes = buf.tobytes()
    else:
        mask_bytes = pack_mask(valid)
    q = r.quality
    return {
        "index": r.index,
        "timestamp_ns": r.timestamp_ns,
        "T_cw": [float(x) for x in r.T_cw.ravel()],
        "status": r.status.value,
        "message": r.message,
        "quality": None
        if q is None
        else {
            "n_matches": int(q.n_matches),
            "n_inliers": int(q.n_inliers),
            "inlier_ratio": _f(q.inlier_ratio),
            "reproj_err_px_mean": _f(q.reproj_err_px_mean),
            "covariance": [_f(x) for x in np.asarray(q.covariance, np.float64).ravel()],
        },
        "anchors": {
            "u": r.anchors_uv[:, 0].tolist(),
            "v": r.anchors_uv[:, 1].tolist(),
            "z": r.anchors_z.tolist(),
            "reliability": r.anchors_reliability.tolist(),
        },
        "alpha_global": _f(r.alpha_global),
        "alpha_obs": _f(r.alpha_obs),
        "scale_initialised": r.scale_initialised,
        "flow_used": r.flow_used,
        "timings_ms": o.timings_ms,
        "dropped_before": o.dropped_before,
        "relocalized": bool(r.relocalized),
        "pose_source": r.pose_source,
        "cpu_ms": {k: float(v) for k, v in r.cpu_ms.items()},
        "camera_pose": dict(zip(("position", "orientation_xyzw"), camera_pose(r.T_cw))),
        "rectified": bool(r.rectified),
        "durable_frames": int(o.durable_frames),
        "replayed": bool(o.replayed),
        "width": W,
        "height": H,
        "depth": {"format": fmt, "data": _b64(depth_bytes)},
        "valid_mask": {"format": mask_format, "data": _b64(mask_bytes)},
    }


def decode_result_depth(js: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """A frame result's JSON → (depth [H, W] float32 m, valid [H, W] bool), for clients and tests."""
    W, H = js["width"], js["height"]
    data = base64.b64decode(js["depth"]["data"])
    if js["depth"]["format"] in ("float32", "float32_nan"):
        depth = np.nan_to_num(np.frombuffer(data, "<f4").reshape(H, W).astype(np.float32), nan=0.0)
    else:
        mm = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        depth = (mm.astype(np.float32) / np.float32(1000.0)).astype(np.float32)
    mask = base64.b64decode(js["valid_mask"]["data"])
    if js["valid_mask"]["format"] == "png8":
        valid = cv2.imdecode(np.frombuffer(mask, np.uint8), cv2.IMREAD_UNCHANGED) > 0
    else:
        valid = unpack_mask(mask, W, H)
    return depth, valid
