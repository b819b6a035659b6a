from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class FramePolicy(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    FRAME_POLICY_UNSPECIFIED: _ClassVar[FramePolicy]
    PROCESS_ALL: _ClassVar[FramePolicy]
    DROP_STALE: _ClassVar[FramePolicy]

class DepthEncoding(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    DEPTH_ENCODING_UNSPECIFIED: _ClassVar[DepthEncoding]
    FLOAT32_M: _ClassVar[DepthEncoding]
    UINT16_MM: _ClassVar[DepthEncoding]
    FLOAT32_M_NAN: _ClassVar[DepthEncoding]

class FrameStatus(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    FRAME_STATUS_UNSPECIFIED: _ClassVar[FrameStatus]
    OK: _ClassVar[FrameStatus]
    TOO_FEW_MATCHES: _ClassVar[FrameStatus]
    TOO_FEW_INLIERS: _ClassVar[FrameStatus]
    PNP_FAILED: _ClassVar[FrameStatus]
    IMPLAUSIBLE_JUMP: _ClassVar[FrameStatus]
    DEGENERATE: _ClassVar[FrameStatus]

class SessionStatus(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    SESSION_STATUS_UNSPECIFIED: _ClassVar[SessionStatus]
    ACTIVE: _ClassVar[SessionStatus]
    DETACHED: _ClassVar[SessionStatus]
    CLOSED: _ClassVar[SessionStatus]
FRAME_POLICY_UNSPECIFIED: FramePolicy
PROCESS_ALL: FramePolicy
DROP_STALE: FramePolicy
DEPTH_ENCODING_UNSPECIFIED: DepthEncoding
FLOAT32_M: DepthEncoding
UINT16_MM: DepthEncoding
FLOAT32_M_NAN: DepthEncoding
FRAME_STATUS_UNSPECIFIED: FrameStatus
OK: FrameStatus
TOO_FEW_MATCHES: FrameStatus
TOO_FEW_INLIERS: FrameStatus
PNP_FAILED: FrameStatus
IMPLAUSIBLE_JUMP: FrameStatus
DEGENERATE: FrameStatus
SESSION_STATUS_UNSPECIFIED: SessionStatus
ACTIVE: SessionStatus
DETACHED: SessionStatus
CLOSED: SessionStatus

class CameraIntrinsics(_message.Message):
    __slots__ = ("fx", "fy", "cx", "cy", "width", "height", "distortion_model", "distortion")
    FX_FIELD_NUMBER: _ClassVar[int]
    FY_FIELD_NUMBER: _ClassVar[int]
    CX_FIELD_NUMBER: _ClassVar[int]
    CY_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    DISTORTION_MODEL_FIELD_NUMBER: _ClassVar[int]
    DISTORTION_FIELD_NUMBER: _ClassVar[int]
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion_model: str
    distortion: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, fx: _Optional[float] = ..., fy: _Optional[float] = ..., cx: _Optional[float] = ..., cy: _Optional[float] = ..., width: _Optional[int] = ..., height: _Optional[int] = ..., distortion_model: _Optional[str] = ..., distortion: _Optional[_Iterable[float]] = ...) -> None: ...

class SessionOptions(_message.Message):
    __slots__ = ("frame_policy", "depth_encoding")
    FRAME_POLICY_FIELD_NUMBER: _ClassVar[int]
    DEPTH_ENCODING_FIELD_NUMBER: _ClassVar[int]
    frame_policy: FramePolicy
    depth_encoding: DepthEncoding
    def __init__(self, frame_policy: _Optional[_Union[FramePolicy, str]] = ..., depth_encoding: _Optional[_Union[DepthEncoding, str]] = ...) -> None: ...

class CreateSessionRequest(_message.Message):
    __slots__ = ("map_id", "camera", "options")
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    CAMERA_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    map_id: str
    camera: CameraIntrinsics
    options: SessionOptions
    def __init__(self, map_id: _Optional[str] = ..., camera: _Optional[_Union[CameraIntrinsics, _Mapping]] = ..., options: _Optional[_Union[SessionOptions, _Mapping]] = ...) -> None: ...

class SessionInfo(_message.Message):
    __slots__ = ("session_id", "map_id", "camera", "options", "status", "frames_processed", "frames_dropped", "last_timestamp_ns", "queued_frames", "idle_s", "idle_timeout_s", "state_bytes", "replica", "durable_frames")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    CAMERA_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    FRAMES_PROCESSED_FIELD_NUMBER: _ClassVar[int]
    FRAMES_DROPPED_FIELD_NUMBER: _ClassVar[int]
    LAST_TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    QUEUED_FRAMES_FIELD_NUMBER: _ClassVar[int]
    IDLE_S_FIELD_NUMBER: _ClassVar[int]
    IDLE_TIMEOUT_S_FIELD_NUMBER: _ClassVar[int]
    STATE_BYTES_FIELD_NUMBER: _ClassVar[int]
    REPLICA_FIELD_NUMBER: _ClassVar[int]
    DURABLE_FRAMES_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    map_id: str
    camera: CameraIntrinsics
    options: SessionOptions
    status: SessionStatus
    frames_processed: int
    frames_dropped: int
    last_timestamp_ns: int
    queued_frames: int
    idle_s: float
    idle_timeout_s: float
    state_bytes: int
    replica: str
    durable_frames: int
    def __init__(self, session_id: _Optional[str] = ..., map_id: _Optional[str] = ..., camera: _Optional[_Union[CameraIntrinsics, _Mapping]] = ..., options: _Optional[_Union[SessionOptions, _Mapping]] = ..., status: _Optional[_Union[SessionStatus, str]] = ..., frames_processed: _Optional[int] = ..., frames_dropped: _Optional[int] = ..., last_timestamp_ns: _Optional[int] = ..., queued_frames: _Optional[int] = ..., idle_s: _Optional[float] = ..., idle_timeout_s: _Optional[float] = ..., state_bytes: _Optional[int] = ..., replica: _Optional[str] = ..., durable_frames: _Optional[int] = ...) -> None: ...

class RawImage(_message.Message):
    __slots__ = ("rgb", "width", "height")
    RGB_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    rgb: bytes
    width: int
    height: int
    def __init__(self, rgb: _Optional[bytes] = ..., width: _Optional[int] = ..., height: _Optional[int] = ...) -> None: ...

class Frame(_message.Message):
    __slots__ = ("session_id", "encoded", "raw", "T_cw_coarse", "timestamp_ns")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    ENCODED_FIELD_NUMBER: _ClassVar[int]
    RAW_FIELD_NUMBER: _ClassVar[int]
    T_CW_COARSE_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    encoded: bytes
    raw: RawImage
    T_cw_coarse: _containers.RepeatedScalarFieldContainer[float]
    timestamp_ns: int
    def __init__(self, session_id: _Optional[str] = ..., encoded: _Optional[bytes] = ..., raw: _Optional[_Union[RawImage, _Mapping]] = ..., T_cw_coarse: _Optional[_Iterable[float]] = ..., timestamp_ns: _Optional[int] = ...) -> None: ...

class CameraPose(_message.Message):
    __slots__ = ("position", "orientation_xyzw")
    POSITION_FIELD_NUMBER: _ClassVar[int]
    ORIENTATION_XYZW_FIELD_NUMBER: _ClassVar[int]
    position: _containers.RepeatedScalarFieldContainer[float]
    orientation_xyzw: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, position: _Optional[_Iterable[float]] = ..., orientation_xyzw: _Optional[_Iterable[float]] = ...) -> None: ...

class PoseQuality(_message.Message):
    __slots__ = ("n_matches", "n_inliers", "inlier_ratio", "reproj_err_px_mean", "covariance")
    N_MATCHES_FIELD_NUMBER: _ClassVar[int]
    N_INLIERS_FIELD_NUMBER: _ClassVar[int]
    INLIER_RATIO_FIELD_NUMBER: _ClassVar[int]
    REPROJ_ERR_PX_MEAN_FIELD_NUMBER: _ClassVar[int]
    COVARIANCE_FIELD_NUMBER: _ClassVar[int]
    n_matches: int
    n_inliers: int
    inlier_ratio: float
    reproj_err_px_mean: float
    covariance: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, n_matches: _Optional[int] = ..., n_inliers: _Optional[int] = ..., inlier_ratio: _Optional[float] = ..., reproj_err_px_mean: _Optional[float] = ..., covariance: _Optional[_Iterable[float]] = ...) -> None: ...

class FrameResult(_message.Message):
    __slots__ = ("index", "timestamp_ns", "T_cw", "status", "message", "quality", "anchors_u", "anchors_v", "anchors_z", "anchors_reliability", "depth_encoding", "depth", "valid_mask", "width", "height", "alpha_global", "scale_initialised", "alpha_obs", "flow_used", "timings_ms", "dropped_before", "relocalized", "pose_source", "cpu_ms", "camera_pose", "rectified", "durable_frames", "replayed")
    class TimingsMsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    class CpuMsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    INDEX_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    T_CW_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    QUALITY_FIELD_NUMBER: _ClassVar[int]
    ANCHORS_U_FIELD_NUMBER: _ClassVar[int]
    ANCHORS_V_FIELD_NUMBER: _ClassVar[int]
    ANCHORS_Z_FIELD_NUMBER: _ClassVar[int]
    ANCHORS_RELIABILITY_FIELD_NUMBER: _ClassVar[int]
    DEPTH_ENCODING_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    VALID_MASK_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    ALPHA_GLOBAL_FIELD_NUMBER: _ClassVar[int]
    SCALE_INITIALISED_FIELD_NUMBER: _ClassVar[int]
    ALPHA_OBS_FIELD_NUMBER: _ClassVar[int]
    FLOW_USED_FIELD_NUMBER: _ClassVar[int]
    TIMINGS_MS_FIELD_NUMBER: _ClassVar[int]
    DROPPED_BEFORE_FIELD_NUMBER: _ClassVar[int]
    RELOCALIZED_FIELD_NUMBER: _ClassVar[int]
    POSE_SOURCE_FIELD_NUMBER: _ClassVar[int]
    CPU_MS_FIELD_NUMBER: _ClassVar[int]
    CAMERA_POSE_FIELD_NUMBER: _ClassVar[int]
    RECTIFIED_FIELD_NUMBER: _ClassVar[int]
    DURABLE_FRAMES_FIELD_NUMBER: _ClassVar[int]
    REPLAYED_FIELD_NUMBER: _ClassVar[int]
    index: int
    timestamp_ns: int
    T_cw: _containers.RepeatedScalarFieldContainer[float]
    status: FrameStatus
    message: str
    quality: PoseQuality
    anchors_u: _containers.RepeatedScalarFieldContainer[float]
    anchors_v: _containers.RepeatedScalarFieldContainer[float]
    anchors_z: _containers.RepeatedScalarFieldContainer[float]
    anchors_reliability: _containers.RepeatedScalarFieldContainer[float]
    depth_encoding: DepthEncoding
    depth: bytes
    valid_mask: bytes
    width: int
    height: int
    alpha_global: float
    scale_initialised: bool
    alpha_obs: float
    flow_used: bool
    timings_ms: _containers.ScalarMap[str, float]
    dropped_before: int
    relocalized: bool
    pose_source: str
    cpu_ms: _containers.ScalarMap[str, float]
    camera_pose: CameraPose
    rectified: bool
    durable_frames: int
    replayed: bool
    def __init__(self, index: _Optional[int] = ..., timestamp_ns: _Optional[int] = ..., T_cw: _Optional[_Iterable[float]] = ..., status: _Optional[_Union[FrameStatus, str]] = ..., message: _Optional[str] = ..., quality: _Optional[_Union[PoseQuality, _Mapping]] = ..., anchors_u: _Optional[_Iterable[float]] = ..., anchors_v: _Optional[_Iterable[float]] = ..., anchors_z: _Optional[_Iterable[float]] = ..., anchors_reliability: _Optional[_Iterable[float]] = ..., depth_encoding: _Optional[_Union[DepthEncoding, str]] = ..., depth: _Optional[bytes] = ..., valid_mask: _Optional[bytes] = ..., width: _Optional[int] = ..., height: _Optional[int] = ..., alpha_global: _Optional[float] = ..., scale_initialised: _Optional[bool] = ..., alpha_obs: _Optional[float] = ..., flow_used: _Optional[bool] = ..., timings_ms: _Optional[_Mapping[str, float]] = ..., dropped_before: _Optional[int] = ..., relocalized: _Optional[bool] = ..., pose_source: _Optional[str] = ..., cpu_ms: _Optional[_Mapping[str, float]] = ..., camera_pose: _Optional[_Union[CameraPose, _Mapping]] = ..., rectified: _Optional[bool] = ..., durable_frames: _Optional[int] = ..., replayed: _Optional[bool] = ...) -> None: ...

class GetSessionRequest(_message.Message):
    __slots__ = ("session_id",)
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    def __init__(self, session_id: _Optional[str] = ...) -> None: ...

class CloseSessionRequest(_message.Message):
    __slots__ = ("session_id",)
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    def __init__(self, session_id: _Optional[str] = ...) -> None: ...

class ListMapsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class MapInfo(_message.Message):
    __slots__ = ("map_id", "n_gaussians", "bounds_min", "bounds_max", "sha256")
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    N_GAUSSIANS_FIELD_NUMBER: _ClassVar[int]
    BOUNDS_MIN_FIELD_NUMBER: _ClassVar[int]
    BOUNDS_MAX_FIELD_NUMBER: _ClassVar[int]
    SHA256_FIELD_NUMBER: _ClassVar[int]
    map_id: str
    n_gaussians: int
    bounds_min: _containers.RepeatedScalarFieldContainer[float]
    bounds_max: _containers.RepeatedScalarFieldContainer[float]
    sha256: str
    def __init__(self, map_id: _Optional[str] = ..., n_gaussians: _Optional[int] = ..., bounds_min: _Optional[_Iterable[float]] = ..., bounds_max: _Optional[_Iterable[float]] = ..., sha256: _Optional[str] = ...) -> None: ...

class ListMapsResponse(_message.Message):
    __slots__ = ("maps",)
    MAPS_FIELD_NUMBER: _ClassVar[int]
    maps: _containers.RepeatedCompositeFieldContainer[MapInfo]
    def __init__(self, maps: _Optional[_Iterable[_Union[MapInfo, _Mapping]]] = ...) -> None: ...

class SnapshotSessionRequest(_message.Message):
    __slots__ = ("session_id",)
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    def __init__(self, session_id: _Optional[str] = ...) -> None: ...

class SessionSnapshot(_message.Message):
    __slots__ = ("session_id", "frames_processed", "last_timestamp_ns", "state")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    FRAMES_PROCESSED_FIELD_NUMBER: _ClassVar[int]
    LAST_TIMESTAMP_NS_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    frames_processed: int
    last_timestamp_ns: int
    state: bytes
    def __init__(self, session_id: _Optional[str] = ..., frames_processed: _Optional[int] = ..., last_timestamp_ns: _Optional[int] = ..., state: _Optional[bytes] = ...) -> None: ...

class ResumeSessionRequest(_message.Message):
    __slots__ = ("session_id", "state", "options")
    SESSION_ID_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    OPTIONS_FIELD_NUMBER: _ClassVar[int]
    session_id: str
    state: bytes
    options: SessionOptions
    def __init__(self, session_id: _Optional[str] = ..., state: _Optional[bytes] = ..., options: _Optional[_Union[SessionOptions, _Mapping]] = ...) -> None: ...

class GetServerStatsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ServerStats(_message.Message):
    __slots__ = ("rss_bytes", "peak_rss_bytes", "sessions_live", "max_sessions", "uptime_s", "identity", "replica_id", "state_store", "draining")
    RSS_BYTES_FIELD_NUMBER: _ClassVar[int]
    PEAK_RSS_BYTES_FIELD_NUMBER: _ClassVar[int]
    SESSIONS_LIVE_FIELD_NUMBER: _ClassVar[int]
    MAX_SESSIONS_FIELD_NUMBER: _ClassVar[int]
    UPTIME_S_FIELD_NUMBER: _ClassVar[int]
    IDENTITY_FIELD_NUMBER: _ClassVar[int]
    REPLICA_ID_FIELD_NUMBER: _ClassVar[int]
    STATE_STORE_FIELD_NUMBER: _ClassVar[int]
    DRAINING_FIELD_NUMBER: _ClassVar[int]
    rss_bytes: int
    peak_rss_bytes: int
    sessions_live: int
    max_sessions: int
    uptime_s: float
    identity: ServedIdentity
    replica_id: str
    state_store: str
    draining: bool
    def __init__(self, rss_bytes: _Optional[int] = ..., peak_rss_bytes: _Optional[int] = ..., sessions_live: _Optional[int] = ..., max_sessions: _Optional[int] = ..., uptime_s: _Optional[float] = ..., identity: _Optional[_Union[ServedIdentity, _Mapping]] = ..., replica_id: _Optional[str] = ..., state_store: _Optional[str] = ..., draining: _Optional[bool] = ...) -> None: ...

class ServedIdentity(_message.Message):
    __slots__ = ("calibrator", "prior", "matcher", "maps")
    CALIBRATOR_FIELD_NUMBER: _ClassVar[int]
    PRIOR_FIELD_NUMBER: _ClassVar[int]
    MATCHER_FIELD_NUMBER: _ClassVar[int]
    MAPS_FIELD_NUMBER: _ClassVar[int]
    calibrator: CalibratorIdentity
    prior: PriorIdentity
    matcher: MatcherIdentity
    maps: _containers.RepeatedCompositeFieldContainer[MapIdentity]
    def __init__(self, calibrator: _Optional[_Union[CalibratorIdentity, _Mapping]] = ..., prior: _Optional[_Union[PriorIdentity, _Mapping]] = ..., matcher: _Optional[_Union[MatcherIdentity, _Mapping]] = ..., maps: _Optional[_Iterable[_Union[MapIdentity, _Mapping]]] = ...) -> None: ...

class CalibratorIdentity(_message.Message):
    __slots__ = ("sha256", "manifest_version")
    SHA256_FIELD_NUMBER: _ClassVar[int]
    MANIFEST_VERSION_FIELD_NUMBER: _ClassVar[int]
    sha256: str
    manifest_version: int
    def __init__(self, sha256: _Optional[str] = ..., manifest_version: _Optional[int] = ...) -> None: ...

class PriorIdentity(_message.Message):
    __slots__ = ("spec", "name", "kind", "sha256")
    SPEC_FIELD_NUMBER: _ClassVar[int]
    NAME_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    SHA256_FIELD_NUMBER: _ClassVar[int]
    spec: str
    name: str
    kind: str
    sha256: str
    def __init__(self, spec: _Optional[str] = ..., name: _Optional[str] = ..., kind: _Optional[str] = ..., sha256: _Optional[str] = ...) -> None: ...

class MatcherIdentity(_message.Message):
    __slots__ = ("name", "sha256", "library")
    NAME_FIELD_NUMBER: _ClassVar[int]
    SHA256_FIELD_NUMBER: _ClassVar[int]
    LIBRARY_FIELD_NUMBER: _ClassVar[int]
    name: str
    sha256: str
    library: str
    def __init__(self, name: _Optional[str] = ..., sha256: _Optional[str] = ..., library: _Optional[str] = ...) -> None: ...

class MapIdentity(_message.Message):
    __slots__ = ("map_id", "sha256", "n_gaussians")
    MAP_ID_FIELD_NUMBER: _ClassVar[int]
    SHA256_FIELD_NUMBER: _ClassVar[int]
    N_GAUSSIANS_FIELD_NUMBER: _ClassVar[int]
    map_id: str
    sha256: str
    n_gaussians: int
    def __init__(self, map_id: _Optional[str] = ..., sha256: _Optional[str] = ..., n_gaussians: _Optional[int] = ...) -> None: ...
