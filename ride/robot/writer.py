"""RIDE's results in what ROS tools read: an ``.mcap`` file or a rosbag2 folder, and a TUM trajectory.

Per frame, stamped with the frame's timestamp (header and log time alike), ``RosResultWriter``
writes (topic names in ``OutputTopics``):

- ``/ride/depth`` ``sensor_msgs/Image``: ``32FC1`` metres with NaN where invalid (REP 118), or
  ``16UC1`` millimetres with 0 where invalid (``depth_encoding``), in the camera optical frame;
- ``/ride/image`` ``sensor_msgs/Image`` ``rgb8``: the (rectified) frame the depth belongs to;
- ``/ride/camera_info`` ``sensor_msgs/CameraInfo``: the rectified pinhole camera (D = 0, R = I,
  P = [K | 0]), for which depth and anchors hold;
- ``/ride/pose`` ``geometry_msgs/PoseWithCovarianceStamped``: the refined camera optical frame in
  the map frame (T_wc), with RIDE's 6×6 covariance in REP 103 order (ride.robot.conventions); all
  zeros (unknown) when the frame has none;
- ``/tf`` ``tf2_msgs/TFMessage``: the same pose as map → camera optical frame, so a 3D view places
  the depth and anchors (``publish_tf``);
- ``/ride/anchors`` ``sensor_msgs/PointCloud2``: float32 x, y, z (camera optical frame, m) and
  reliability η;
- ``/ride/status`` ``diagnostic_msgs/DiagnosticArray``: OK when the pose was refined and the
  scale is initialised, WARN otherwise, with the status, message and numbers as key/values.

``TumTrajectoryWriter`` writes ``timestamp tx ty tz qx qy qz qw`` of T_wc per line, what
``evo_ape tum`` reads.
"""

from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from ride.data.sequence import Camera
from ride.errors import ConfigError, InvalidInputError
from ride.geometry import invert_pose, unproject
from ride.robot.conventions import covariance_to_ros, matrix_to_ros_pose

DEPTH_ENCODINGS = ("32FC1", "16UC1")
STORAGES = ("mcap", "sqlite3")


@dataclass(frozen=True, slots=True, kw_only=True)
class OutputTopics:
    depth: str = "/ride/depth"
    image: str = "/ride/image"
    camera_info: str = "/ride/camera_info"
    pose: str = "/ride/pose"
    anchors: str = "/ride/anchors"
    status: str = "/ride/status"
    tf: str = "/tf"


@dataclass(frozen=True, slots=True, kw_only=True)
class WriterConfig:
    map_frame: str = "map"  # the world frame of the 3DGS map
    camera_frame: str = "camera_optical_frame"  # the (rectified) camera's optical frame
    depth_encoding: str = "32FC1"  # 32FC1 (m, NaN invalid) | 16UC1 (mm, 0 invalid)
    include_image: bool = True
    publish_tf: bool = True
    storage: str = "mcap"  # rosbag2 folder storage: mcap | sqlite3 (an .mcap path is always mcap)
    topics: OutputTopics = field(default_factory=OutputTopics)

    def __post_init__(self) -> None:
        if self.depth_encoding not in DEPTH_ENCODINGS:
            raise ConfigError(f"depth_encoding must be one of {DEPTH_ENCODINGS}, got {self.depth_encoding!r}")
        if self.storage not in STORAGES:
            raise ConfigError(f"storage must be one of {STORAGES}, got {self.storage!r}")


def _stamp(T, t_ns: int):
    return T["builtin_interfaces/msg/Time"](sec=int(t_ns // 1_000_000_000), nanosec=int(t_ns % 1_000_000_000))


def depth_to_image_data(depth: np.ndarray, valid: np.ndarray, encoding: str) -> tuple[np.ndarray, int]:
    """depth [H, W] m + valid [H, W] → (Image.data uint8 [H·step], step) in ``encoding`` (little endian)."""
    if encoding == "32FC1":
        d = np.where(valid & (depth > 0), depth, np.nan).astype("<f4")
    else:
        mm = np.round(np.asarray(depth, np.float64) * 1000.0)
        d = np.where(valid & (mm > 0) & (mm <= 65535), mm, 0).astype("<u2")
    return np.ascontiguousarray(d).view(np.uint8).reshape(-1), d.shape[1] * d.itemsize


def anchors_cloud_data(K: np.ndarray, uv: np.ndarray, z: np.ndarray, reliability: np.ndarray) -> np.ndarray:
    """Anchors → PointCloud2 data [M·16] uint8: float32 x, y, z (camera optical frame, m), reliability."""
    p_c = unproject(K, np.asarray(uv, np.float64), np.asarray(z, np.float64)) if len(z) else np.zeros((0, 3))
    pts = np.zeros(len(z), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("reliability", "<f4")])
    pts["x"], pts["y"], pts["z"], pts["reliability"] = p_c[:, 0], p_c[:, 1], p_c[:, 2], reliability
    return pts.view(np.uint8).reshape(-1)


class RosResultWriter:
    """Writes results to ``path``: an ``.mcap`` file, or else a rosbag2 folder (``config.storage``).
    Use as a context manager, or call ``close``; the file is complete only after it."""

    def __init__(self, path: str | Path, camera: Camera, config: WriterConfig = WriterConfig(), *, map_id: str = ""):
        self.path = Path(path)
        self.camera = camera
        self.config = config
        self.map_id = map_id
        if self.path.exists():
            raise InvalidInputError(f"{self.path}: exists; RIDE does not overwrite a log")
        self._single_file = self.path.suffix == ".mcap"
        if self._single_file:  # rosbags writes a folder; its one .mcap (schemas included) is moved out on close
            self._tmp = Path(tempfile.mkdtemp(prefix=".ride_mcap_", dir=self.path.parent))
            folder, storage = self._tmp / "bag", StoragePlugin.MCAP
        else:
            self._tmp = None
            folder = self.path
            storage = StoragePlugin.MCAP if config.storage == "mcap" else StoragePlugin.SQLITE3
        self._ts = get_typestore(Stores.ROS2_HUMBLE)
        self._T = self._ts.types
        self._writer = Writer(folder, version=9, storage_plugin=storage)
        self._writer.open()
        self._folder = folder
        t = config.topics
        kinds = {
            t.depth: "sensor_msgs/msg/Image",
            t.camera_info: "sensor_msgs/msg/CameraInfo",
            t.pose: "geometry_msgs/msg/PoseWithCovarianceStamped",
            t.anchors: "sensor_msgs/msg/PointCloud2",
            t.status: "diagnostic_msgs/msg/DiagnosticArray",
        }
        if config.include_image:
            kinds[t.image] = "sensor_msgs/msg/Image"
        if config.publish_tf:
            kinds[t.tf] = "tf2_msgs/msg/TFMessage"
        self._conns = {name: self._writer.add_connection(name, mt, typestore=self._ts) for name, mt in kinds.items()}
        self.frames_written = 0

    def __enter__(self) -> RosResultWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _put(self, topic: str, msg, t_ns: int) -> None:
        conn = self._conns[topic]
        self._writer.write(conn, t_ns, self._ts.serialize_cdr(msg, conn.msgtype))

    def _header(self, t_ns: int, frame_id: str):
        return self._T["std_msgs/msg/Header"](stamp=_stamp(self._T, t_ns), frame_id=frame_id)

    def write(self, result, rgb: np.ndarray | None = None) -> None:
        """One frame's result (a ``ride.runtime.pipeline.FrameResult``, or one decoded off the wire)
        and, with ``include_image``, its uint8 [H, W, 3] RGB frame."""
        T, cfg, top = self._T, self.config, self.config.topics
        t_ns = int(result.timestamp_ns)
        cam = self.camera
        K = cam.K
        h_cam = self._header(t_ns, cfg.camera_frame)
        data, step = depth_to_image_data(result.depth, result.valid, cfg.depth_encoding)
        self._put(
            top.depth,
            T["sensor_msgs/msg/Image"](
                header=h_cam,
                height=cam.height,
                width=cam.width,
                encoding=cfg.depth_encoding,
                is_bigendian=0,
                step=step,
                data=data,
            ),
            t_ns,
        )
        if cfg.include_image and rgb is not None:
            img = np.ascontiguousarray(rgb, np.uint8)
            self._put(
                top.image,
                T["sensor_msgs/msg/Image"](
                    header=h_cam,
                    height=img.shape[0],
                    width=img.shape[1],
                    encoding="rgb8",
                    is_bigendian=0,
                    step=img.shape[1] * 3,
                    data=img.reshape(-1),
                ),
                t_ns,
            )
        P = np.concatenate([K, np.zeros((3, 1))], axis=1)
        roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        self._put(
            top.camera_info,
            T["sensor_msgs/msg/CameraInfo"](
                header=h_cam,
                height=cam.height,
                width=cam.width,
                distortion_model="plumb_bob",
                d=np.zeros(5),
                k=K.reshape(9).astype(np.float64),
                r=np.eye(3).reshape(9),
                p=P.reshape(12),
                binning_x=0,
                binning_y=0,
                roi=roi,
            ),
            t_ns,
        )
        T_wc = invert_pose(np.asarray(result.T_cw, np.float64))
        pos, q = matrix_to_ros_pose(T_wc)
        point = T["geometry_msgs/msg/Point"](x=float(pos[0]), y=float(pos[1]), z=float(pos[2]))
        quat = T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))
        quality = getattr(result, "quality", None)
        cov = covariance_to_ros(quality.covariance if quality is not None else None)
        self._put(
            top.pose,
            T["geometry_msgs/msg/PoseWithCovarianceStamped"](
                header=self._header(t_ns, cfg.map_frame),
                pose=T["geometry_msgs/msg/PoseWithCovariance"](
                    pose=T["geometry_msgs/msg/Pose"](position=point, orientation=quat), covariance=cov
                ),
            ),
            t_ns,
        )
        if cfg.publish_tf:
            tr = T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=point.x, y=point.y, z=point.z), rotation=quat
            )
            ts = T["geometry_msgs/msg/TransformStamped"](
                header=self._header(t_ns, cfg.map_frame), child_frame_id=cfg.camera_frame, transform=tr
            )
            self._put(top.tf, T["tf2_msgs/msg/TFMessage"](transforms=[ts]), t_ns)
        fields = [
            T["sensor_msgs/msg/PointField"](name=n, offset=4 * k, datatype=7, count=1)  # 7 = FLOAT32
            for k, n in enumerate(("x", "y", "z", "reliability"))
        ]
        n = len(result.anchors_z)
        self._put(
            top.anchors,
            T["sensor_msgs/msg/PointCloud2"](
                header=h_cam,
                height=1,
                width=n,
                fields=fields,
                is_bigendian=False,
                point_step=16,
                row_step=16 * n,
                data=anchors_cloud_data(K, result.anchors_uv, result.anchors_z, result.anchors_reliability),
                is_dense=True,
            ),
            t_ns,
        )
        self._put(top.status, self._diagnostics(result, t_ns), t_ns)
        self.frames_written += 1

    def _diagnostics(self, result, t_ns: int):
        T = self._T
        status = getattr(result.status, "value", str(result.status))
        ok = status == "OK" and bool(result.scale_initialised)
        valid = np.asarray(result.valid)
        values = {
            "status": status,
            "pose_source": str(getattr(result, "pose_source", "")),
            "anchors": str(len(result.anchors_z)),
            "valid_fraction": f"{float(valid.mean()) if valid.size else 0.0:.4f}",
            "scale_initialised": str(bool(result.scale_initialised)).lower(),
            "alpha_global": f"{float(result.alpha_global):.6f}",
            "total_ms": f"{float((result.timings_ms or {}).get('total', float('nan'))):.2f}",
            "frame_index": str(int(result.index)),
        }
        st = T["diagnostic_msgs/msg/DiagnosticStatus"](
            level=0 if ok else 1,
            name="ride/frame",
            message=str(result.message or status),
            hardware_id=self.map_id,
            values=[T["diagnostic_msgs/msg/KeyValue"](key=k, value=v) for k, v in values.items()],
        )
        return T["diagnostic_msgs/msg/DiagnosticArray"](
            header=self._header(t_ns, self.config.camera_frame), status=[st]
        )

    def close(self) -> None:
        if self._writer is None:
            return
        self._writer.close()
        self._writer = None
        if self._single_file:
            (mcap,) = self._folder.glob("*.mcap")
            shutil.move(str(mcap), self.path)
            shutil.rmtree(self._tmp)


class TumTrajectoryWriter:
    """``timestamp tx ty tz qx qy qz qw`` lines of T_wc (TUM RGB-D / evo ``tum`` format)."""

    def __init__(self, path: str | Path, comment: str = "RIDE refined camera poses (camera-to-world)"):
        self.path = Path(path)
        self._f = self.path.open("w")
        self._f.write(f"# {comment}\n# timestamp tx ty tz qx qy qz qw\n")

    def __enter__(self) -> TumTrajectoryWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def write(self, timestamp_ns: int, T_cw: np.ndarray) -> None:
        t, q = matrix_to_ros_pose(invert_pose(np.asarray(T_cw, np.float64)))
        s = f"{timestamp_ns // 1_000_000_000}.{timestamp_ns % 1_000_000_000:09d}"
        self._f.write(s + " " + " ".join(f"{v:.9f}" for v in (*t, *q)) + "\n")

    def close(self) -> None:
        self._f.close()
