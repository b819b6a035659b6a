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
from typing import Any, Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StrictInt, ValidationError

from ride.errors import InvalidInputError
from ride.geometry import make_K
from ride.runtime.pipeline import QueryFrame
from service.codec import DepthEncoding, decode_image, encode_depth, pack_mask, pose_from_values, unpack_mask
from service.sessions import FrameOutcome, FramePolicy, MapInfo, SessionInfo, SessionOptions

DepthFormat = Literal["png16", "float32"]
MaskFormat = Literal["packbits", "png8"]
DEFAULT_DEPTH_FORMAT = {DepthEncoding.UINT16_MM: "png16", DepthEncoding.FLOAT32_M: "float32"}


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


class CreateSessionIn(_Strict):
    """A new route on ``map_id`` for width×height frames with pinhole intrinsics in pixels."""

    map_id: str
    fx: float
    fy: float
    cx: float
    cy: float
    width: StrictInt
    height: StrictInt
    options: OptionsIn = Field(default_factory=OptionsIn)


class CameraOut(BaseModel):
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int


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
    """The ``meta`` part of ``POST /v1/sessions/{id}/frames`` (a JSON string)."""

    T_cw_coarse: list[float] = Field(description="16 numbers, row-major 4×4, world → camera, metres")
    timestamp_ns: StrictInt = Field(description="strictly increasing within the session")
    depth_format: DepthFormat | None = Field(
        None,
        description="png16 | float32; default from the session's "
        "depth_encoding (png16 unless the session asked for FLOAT32_M)",
    )
    mask_format: MaskFormat = "packbits"


class QualityOut(BaseModel):
    n_matches: int
    n_inliers: int
    inlier_ratio: float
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
    alpha_global: float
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
    width: int
    height: int
    depth: EncodedOut = Field(description="png16 (uint16 mm PNG) or float32 (raw little-endian metres), 0 = invalid")
    valid_mask: EncodedOut = Field(description="packbits (numpy.packbits, MSB first) or png8 (255 = valid)")


class ErrorOut(BaseModel):
    code: str = Field(description="gRPC status name of the error (service/errors.py STATUS_TABLE)")
    message: str
    retry_after_s: float | None = None


# ---- conversions -----------------------------------------------------------------------------


def _f(x: float | None) -> float | None:
    """JSON has no NaN/inf: non-finite numbers become null."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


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
    if fmt == "float32":
        depth_bytes, valid = encode_depth(r.depth, r.valid, DepthEncoding.FLOAT32_M)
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
        "width": W,
        "height": H,
        "depth": {"format": fmt, "data": _b64(depth_bytes)},
        "valid_mask": {"format": mask_format, "data": _b64(mask_bytes)},
    }


def decode_result_depth(js: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """A frame result's JSON → (depth [H, W] float32 m, valid [H, W] bool), for clients and tests."""
    W, H = js["width"], js["height"]
    data = base64.b64decode(js["depth"]["data"])
    if js["depth"]["format"] == "float32":
        depth = np.frombuffer(data, "<f4").reshape(H, W).astype(np.float32)
    else:
        mm = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        depth = (mm.astype(np.float32) / np.float32(1000.0)).astype(np.float32)
    mask = base64.b64decode(js["valid_mask"]["data"])
    if js["valid_mask"]["format"] == "png8":
        valid = cv2.imdecode(np.frombuffer(mask, np.uint8), cv2.IMREAD_UNCHANGED) > 0
    else:
        valid = unpack_mask(mask, W, H)
    return depth, valid
