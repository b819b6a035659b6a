"""A robot log (rosbag2 folder, ``.mcap`` file, or ROS 1 ``.bag``) read as a RIDE route.

``RobotLog(path, LogSpec(...))`` reads it with ``rosbags`` (no ROS install) and offers what
``ride.data.sequence.Sequence`` offers: ``len``, ``camera``, ``log[i]`` (``LogFrame``: index,
timestamp, timestamp_ns, ``T_cw``), ``load_rgb(i)``, ``load_depth(i)``, ``check_frames`` — plus
the ground truth when the log has one (``LogFrame.T_cw_gt``, ``load_depth``) and
``iter_frames()``, one pass in log order. ``log[i].T_cw`` is the robot's *coarse* pose (its own
localization), not ground truth: ``ground_truth()`` is the view whose ``T_cw`` is ground truth,
for the evaluation harness that perturbs ground truth itself (``ride eval``, ``run_route``).

- Frames: the image topic (``sensor_msgs/Image`` or ``CompressedImage``), header stamps.
- Camera: the first ``sensor_msgs/CameraInfo`` of the camera_info topic. Non-zero ``D``: every
  frame is rectified (``ride.robot.camera``) and ``camera`` is the rectified pinhole camera.
- Coarse pose (``PoseSpec``): an ``Odometry`` / ``PoseStamped`` / ``PoseWithCovarianceStamped``
  topic, or TF from ``map_frame`` to ``camera_frame`` (``/tf`` and ``/tf_static``, chains
  composed). A pose topic whose child frame is not the camera's is composed with TF from that
  frame to the camera frame when the log's TF connects them (odometry of ``base_link`` plus the
  static extrinsics). Axes: ``ride.robot.conventions`` (REP 103/105).
- Matching to image stamps: ``ride.robot.poses.PoseMatching``; frames without a pose are in
  ``skipped`` with the reason, not in the route.
- Topics and frames not given are detected when there is exactly one candidate; otherwise
  ``InvalidInputError`` lists what the log has.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from ride.data.sequence import Camera
from ride.errors import InvalidInputError, SequenceFormatError
from ride.geometry import invert_pose
from ride.robot.camera import CameraModel, Rectifier, make_rectifier
from ride.robot.conventions import optical_pose, resolve_camera_axes, ros_pose_to_matrix
from ride.robot.images import COMPRESSED, IMAGE, decode_depth, decode_rgb, is_depth_image
from ride.robot.poses import PoseMatching, PoseTrack, TfTree

log = logging.getLogger(__name__)

CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
POSE_TYPES = (
    "nav_msgs/msg/Odometry",
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "geometry_msgs/msg/TransformStamped",
)
TF_TOPICS = ("/tf", "/tf_static")


@dataclass(frozen=True, slots=True, kw_only=True)
class PoseSpec:
    """Where a camera pose comes from. ``source``: None = detect, ``"tf"``, or a pose topic."""

    source: str | None = None
    map_frame: str | None = None  # world (3DGS map) frame; default: the pose topic's header frame / the TF root
    camera_frame: str | None = None  # default: the image's header frame_id
    camera_axes: str = "auto"  # auto (REP 105 name) | optical | body (ride.robot.conventions)


@dataclass(frozen=True, slots=True, kw_only=True)
class LogSpec:
    """Which topics of a log make the route (None = detect), and how they are matched."""

    image_topic: str | None = None
    camera_info_topic: str | None = None
    pose: PoseSpec = PoseSpec()
    gt_pose: PoseSpec | None = None  # ground-truth pose (a second source); None = none
    gt_depth_topic: str | None = None  # None = the log's one depth Image topic if it has exactly one; "" = none
    matching: PoseMatching = PoseMatching()
    new_K: str = "same"  # rectified intrinsics of a distorted camera (ride.robot.camera)


@dataclass(frozen=True, slots=True)
class LogFrame:
    index: int
    timestamp: float  # seconds (header stamp)
    timestamp_ns: int
    T_cw: np.ndarray  # [4, 4] map → camera optical frame: the robot's coarse pose
    T_cw_gt: np.ndarray | None  # [4, 4] ground truth, None when the log has none for this frame
    pose_match: str  # exact | interpolated | nearest (ride.robot.poses)
    log_time_ns: int  # the message's time in the log (for seeking)
    depth_log_time_ns: int | None  # the associated depth message, None when there is none

    @property
    def T_wc(self) -> np.ndarray:
        return invert_pose(self.T_cw)


@dataclass(frozen=True, slots=True)
class SkippedFrame:
    timestamp_ns: int
    reason: str


@dataclass(slots=True)
class _PoseSource:
    """A resolved PoseSpec: poses of ``frame`` (axes ``axes``) in ``map_frame``."""

    description: str
    map_frame: str
    track: PoseTrack | None  # pose topic: T_map_frame; None = TF
    frame: str
    camera_frame: str
    axes: str
    extrinsic: tuple[str, str] | None = None  # TF (frame, camera_frame) composed after a pose topic

    def at(self, tf: TfTree, t_ns: int, matching: PoseMatching) -> tuple[np.ndarray | None, str]:
        """(T_cw [4, 4] of the optical frame, how matched / why not)."""
        if self.track is None:
            T, why = tf.lookup(self.map_frame, self.camera_frame, t_ns, matching)
        else:
            T, why = self.track.at(t_ns, matching)
            if T is not None and self.extrinsic is not None:
                T_e, why_e = tf.lookup(*self.extrinsic, t_ns, matching)
                T, why = (None, why_e) if T_e is None else (T @ T_e, why)
        if T is None:
            return None, f"{self.description}: {why}"
        return invert_pose(optical_pose(T, self.axes)), why if why != "ok" else "tf"


@dataclass(slots=True)
class _Topic:
    name: str
    msgtype: str
    count: int
    connections: list = field(default_factory=list)


class RobotLog:
    """A robot log as a RIDE route (module docstring). Close it (or use ``with``) when done."""

    def __init__(self, path: str | Path, spec: LogSpec = LogSpec()):
        self.root = Path(path)
        self.spec = spec
        if not self.root.exists():
            raise SequenceFormatError(f"{self.root}: no such log (a rosbag2 folder, .mcap or .bag file)")
        self._reader = AnyReader([self.root], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        try:
            self._reader.open()
        except Exception as e:  # noqa: BLE001 - rosbags raises its own error types per storage
            raise SequenceFormatError(f"{self.root}: cannot read as a robot log ({type(e).__name__}: {e})") from None
        try:
            self._build()
        except BaseException:
            self._reader.close()
            raise

    # --- the Sequence interface -------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> LogFrame:
        return self.frames[i]

    def __enter__(self) -> RobotLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._reader.close()

    def check_frames(self, frames) -> list[int]:
        idx = [int(i) for i in frames]
        bad = [i for i in idx if not 0 <= i < len(self.frames)]
        if bad:
            raise InvalidInputError(f"frames {bad[:5]} are outside the log's 0..{len(self.frames) - 1}")
        return idx

    def load_rgb(self, i: int) -> np.ndarray:
        """uint8 [H, W, 3] RGB, rectified when the camera is distorted."""
        f = self.frames[i]
        return self._rgb(*self._message(self._image, f.log_time_ns, f.timestamp_ns))

    def load_depth(self, i: int) -> np.ndarray:
        """float32 [H, W] metres, 0 = invalid: the depth topic's frame (rectified like the image)."""
        f = self.frames[i]
        if f.depth_log_time_ns is None:
            raise SequenceFormatError(f"{self.root}: frame {i} has no depth image within the tolerance")
        return self._depth(*self._message(self._depth_topic, f.depth_log_time_ns, None))

    def iter_frames(self, *, with_depth: bool = False) -> Iterator[tuple[LogFrame, np.ndarray, np.ndarray | None]]:
        """(frame, rgb, depth or None) of every frame in log order, in one pass over the image topic
        (depth, when asked for and present, is read beside each frame)."""
        by_time: dict[int, list[LogFrame]] = {}
        for f in self.frames:
            by_time.setdefault(f.log_time_ns, []).append(f)
        for conn, t, raw in self._reader.messages(connections=self._image.connections):
            if t not in by_time:
                continue
            msg = self._reader.deserialize(raw, conn.msgtype)
            f = next((f for f in by_time[t] if f.timestamp_ns == self._stamp(msg)), None)
            if f is None:
                continue
            depth = self.load_depth(f.index) if with_depth and f.depth_log_time_ns is not None else None
            yield f, self._rgb(msg, conn.msgtype), depth

    def ground_truth(self, *, require_depth: bool = True) -> GroundTruthRoute:
        """The frames with a ground-truth pose (and depth), as a Sequence whose ``T_cw`` is ground truth."""
        return GroundTruthRoute(self, require_depth=require_depth)

    @property
    def has_ground_truth(self) -> bool:
        return any(f.T_cw_gt is not None for f in self.frames)

    @property
    def has_depth(self) -> bool:
        return any(f.depth_log_time_ns is not None for f in self.frames)

    def describe(self) -> str:
        """The log's topics with types and counts, and its TF edges (for messages and `--help`)."""
        rows = [
            f"  {t.name}  [{t.msgtype}]  {t.count} messages"
            for t in sorted(self._topics.values(), key=lambda t: t.name)
        ]
        return (
            f"{self.root}: topics\n"
            + "\n".join(rows)
            + "\n TF:\n"
            + "\n".join("  " + r for r in self.tf.describe().splitlines())
        )

    # --- reading ---------------------------------------------------------------------------

    def _build(self) -> None:
        topics: dict[str, _Topic] = {}
        for c in self._reader.connections:
            t = topics.setdefault(c.topic, _Topic(c.topic, c.msgtype, 0))
            t.count += c.msgcount
            t.connections.append(c)
        self._topics = topics
        spec = self.spec
        self._image = self._pick_image_topic(spec.image_topic)
        self._info = self._pick_topic(
            spec.camera_info_topic, CAMERA_INFO, "camera_info", near=_namespace(self._image.name)
        )
        self._depth_topic = self._pick_depth_topic(spec.gt_depth_topic)
        self.tf = self._read_tf()
        self.camera_model = self._read_camera_info()
        self.rectifier: Rectifier | None = (
            make_rectifier(self.camera_model, spec.new_K) if self.camera_model.distorted else None
        )
        K = self.rectifier.K_rect if self.rectifier is not None else self.camera_model.K
        self.camera = Camera(
            float(K[0, 0]),
            float(K[1, 1]),
            float(K[0, 2]),
            float(K[1, 2]),
            self.camera_model.width,
            self.camera_model.height,
        )
        self.camera_frame = self.camera_model.frame_id
        images = self._stamps(self._image)
        if not images:
            raise SequenceFormatError(f"{self.root}: image topic {self._image.name} has no messages")
        self.pose_source = self._resolve(spec.pose, "pose", detect=spec.pose.source is None)
        self.gt_source = self._resolve(spec.gt_pose, "gt_pose", detect=False) if spec.gt_pose is not None else None
        depth = self._stamps(self._depth_topic) if self._depth_topic is not None else []
        d_stamps = np.array([s for s, _ in depth], np.int64)
        frames, skipped = [], []
        for stamp, log_t in images:
            T_cw, how = self.pose_source.at(self.tf, stamp, spec.matching)
            if T_cw is None:
                skipped.append(SkippedFrame(stamp, how))
                continue
            T_gt = self.gt_source.at(self.tf, stamp, spec.matching)[0] if self.gt_source is not None else None
            d_log = None
            if len(d_stamps):
                j = int(np.argmin(np.abs(d_stamps - stamp)))
                if abs(int(d_stamps[j]) - stamp) * 1e-9 <= spec.matching.max_dt_s:
                    d_log = depth[j][1]
            frames.append(LogFrame(len(frames), stamp * 1e-9, stamp, T_cw, T_gt, how, log_t, d_log))
        self.frames, self.skipped = frames, skipped
        if skipped:
            log.warning(
                "%s: %d of %d frames have no pose and are skipped (first: %s)",
                self.root,
                len(skipped),
                len(images),
                skipped[0].reason,
            )
        if not frames:
            raise SequenceFormatError(
                f"{self.root}: none of {len(images)} frames of {self._image.name} has a pose "
                f"({self.pose_source.description}); first: {skipped[0].reason}"
            )

    def _candidates(self, types: tuple[str, ...]) -> list[_Topic]:
        return [t for t in self._topics.values() if t.msgtype in types]

    def _first(self, topic: _Topic):
        for conn, _, raw in self._reader.messages(connections=topic.connections):
            return self._reader.deserialize(raw, conn.msgtype)
        raise SequenceFormatError(f"{self.root}: topic {topic.name} has no messages")

    def _named(self, name: str, types: tuple[str, ...], what: str) -> _Topic:
        t = self._topics.get(name)
        if t is None or t.msgtype not in types:
            found = f"has type {t.msgtype}" if t else "is not in the log"
            raise InvalidInputError(
                f"{what} topic {name!r} {found}; it must be {' or '.join(types)}.\n{self._listing()}"
            )
        return t

    def _listing(self) -> str:
        rows = [
            f"  {t.name}  [{t.msgtype}]  {t.count} messages"
            for t in sorted(self._topics.values(), key=lambda t: t.name)
        ]
        return f"{self.root} has these topics:\n" + "\n".join(rows)

    def _pick_image_topic(self, name: str | None) -> _Topic:
        if name is not None:
            return self._named(name, (IMAGE, COMPRESSED), "image")
        cands = [t for t in self._candidates((IMAGE, COMPRESSED)) if not self._is_depth(t)]
        if len(cands) != 1:
            raise InvalidInputError(
                f"cannot choose the image topic: {len(cands)} colour image topics "
                f"({', '.join(t.name for t in cands) or 'none'}); pass one (--image-topic).\n{self._listing()}"
            )
        return cands[0]

    def _pick_depth_topic(self, name: str | None) -> _Topic | None:
        if name == "":
            return None
        if name is not None:
            return self._named(name, (IMAGE,), "depth")
        cands = [t for t in self._candidates((IMAGE, COMPRESSED)) if t is not self._image and self._is_depth(t)]
        return cands[0] if len(cands) == 1 and cands[0].msgtype == IMAGE else None

    def _is_depth(self, topic: _Topic) -> bool:
        return topic.count > 0 and is_depth_image(self._first(topic), topic.msgtype)

    def _pick_topic(self, name: str | None, msgtype: str, what: str, *, near: str) -> _Topic:
        if name is not None:
            return self._named(name, (msgtype,), what)
        cands = self._candidates((msgtype,))
        if len(cands) > 1:  # image_transport: the camera_info beside the image, in its namespace
            cands = [t for t in cands if _namespace(t.name) == near] or cands
        if len(cands) != 1:
            raise InvalidInputError(
                f"cannot choose the {what} topic: {len(cands)} topics of type {msgtype} "
                f"({', '.join(t.name for t in cands) or 'none'}); pass one (--{what.replace('_', '-')}-topic).\n{self._listing()}"
            )
        return cands[0]

    def _read_camera_info(self) -> CameraModel:
        info = self._first(self._info)
        img = self._first(self._image)
        frame_id = (self.spec.pose.camera_frame or info.header.frame_id or img.header.frame_id).strip("/")
        if info.binning_x > 1 or info.binning_y > 1 or info.roi.width or info.roi.height:
            raise InvalidInputError(f"{self._info.name}: binning / ROI cameras are not supported")
        cam = CameraModel(
            K=np.asarray(info.k, np.float64).reshape(3, 3),
            D=np.asarray(info.d, np.float64),
            distortion_model=info.distortion_model,
            width=int(info.width),
            height=int(info.height),
            P=np.asarray(info.p, np.float64).reshape(3, 4),
            frame_id=frame_id,
        )
        H, W = decode_rgb(img, self._image.msgtype).shape[:2]
        if (W, H) != (cam.width, cam.height):
            raise InvalidInputError(
                f"{self._image.name} frames are {W}×{H} but {self._info.name} describes {cam.width}×{cam.height}"
            )
        return cam

    def _read_tf(self) -> TfTree:
        tf = TfTree()
        conns = [c for t in self._candidates((TF_MESSAGE,)) for c in t.connections]
        for conn, _, raw in self._reader.messages(connections=conns):
            msg = self._reader.deserialize(raw, conn.msgtype)
            static = conn.topic.endswith("tf_static")
            for tr in msg.transforms:
                T = ros_pose_to_matrix(tr.transform.translation, tr.transform.rotation)
                tf.add(tr.header.frame_id, tr.child_frame_id, _ns(tr.header.stamp), T, static=static)
        return tf

    def _stamps(self, topic: _Topic) -> list[tuple[int, int]]:
        """(header stamp ns, log time ns) of every message of ``topic``, sorted by stamp."""
        out = []
        for conn, t, raw in self._reader.messages(connections=topic.connections):
            out.append((self._stamp(self._reader.deserialize(raw, conn.msgtype)), t))
        return sorted(out)

    @staticmethod
    def _stamp(msg) -> int:
        return _ns(msg.header.stamp)

    def _resolve(self, spec: PoseSpec, what: str, *, detect: bool) -> _PoseSource:
        camera_frame = (spec.camera_frame or self.camera_frame).strip("/")
        source = spec.source
        if detect:
            cands = [t.name for t in self._candidates(POSE_TYPES)]
            tf_ok = camera_frame in self.tf.frames and self.tf.has_dynamic_edge(
                self.tf.root(camera_frame), camera_frame
            )
            options = cands + (["tf"] if tf_ok else [])
            if len(options) != 1:
                raise InvalidInputError(
                    f"cannot choose the pose source: {len(options)} candidates "
                    f"({', '.join(options) or 'none'}: pose topics of types {', '.join(POSE_TYPES)}, or TF to the "
                    f"camera frame {camera_frame!r}); pass one (--pose TOPIC or --pose tf).\n{self.describe()}"
                )
            source = options[0]
        if source == "tf":
            if camera_frame not in self.tf.frames:
                raise InvalidInputError(
                    f"{what}: camera frame {camera_frame!r} is not in the log's TF; its frames: "
                    f"{', '.join(self.tf.frames) or 'none'} (--camera-frame).\n{self.describe()}"
                )
            map_frame = (spec.map_frame or self.tf.root(camera_frame)).strip("/")
            if not self.tf.can_transform(map_frame, camera_frame):
                raise InvalidInputError(f"{what}: TF connects no {map_frame!r} to {camera_frame!r}.\n{self.describe()}")
            axes = resolve_camera_axes(spec.camera_axes, camera_frame)
            return _PoseSource(f"TF {map_frame} → {camera_frame}", map_frame, None, camera_frame, camera_frame, axes)
        topic = self._named(source, POSE_TYPES, what)
        samples, parent, child = [], None, None
        for conn, _, raw in self._reader.messages(connections=topic.connections):
            msg = self._reader.deserialize(raw, conn.msgtype)
            parent = msg.header.frame_id.strip("/")
            if topic.msgtype == "geometry_msgs/msg/TransformStamped":
                child, p = msg.child_frame_id.strip("/"), msg.transform
                T = ros_pose_to_matrix(p.translation, p.rotation)
            else:
                pose = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
                child = msg.child_frame_id.strip("/") if hasattr(msg, "child_frame_id") else None
                T = ros_pose_to_matrix(pose.position, pose.orientation)
            samples.append((self._stamp(msg), T))
        if not samples:
            raise SequenceFormatError(f"{self.root}: pose topic {source} has no messages")
        if spec.map_frame is not None and spec.map_frame.strip("/") != parent:
            raise InvalidInputError(f"{what}: {source} poses are in frame {parent!r}, not {spec.map_frame!r}")
        extrinsic = None
        frame = child
        if (
            child
            and child != camera_frame
            and camera_frame in self.tf.frames
            and self.tf.can_transform(child, camera_frame)
        ):
            extrinsic, frame = (child, camera_frame), camera_frame
        elif child and child != camera_frame:
            log.warning(
                "%s: %s poses %r, which TF does not connect to the camera frame %r: taken as the camera's",
                self.root,
                source,
                child,
                camera_frame,
            )
        axes = resolve_camera_axes(spec.camera_axes, frame if child else None)
        desc = f"{source} ({parent} → {child or '?'}{f' → {camera_frame} by TF' if extrinsic else ''})"
        return _PoseSource(
            desc, parent or "", PoseTrack.from_samples(samples), frame or "", camera_frame, axes, extrinsic
        )

    def _message(self, topic: _Topic | None, log_time_ns: int, stamp_ns: int | None):
        for conn, _, raw in self._reader.messages(
            connections=topic.connections, start=log_time_ns, stop=log_time_ns + 1
        ):
            msg = self._reader.deserialize(raw, conn.msgtype)
            if stamp_ns is None or self._stamp(msg) == stamp_ns:
                return msg, conn.msgtype
        raise SequenceFormatError(f"{self.root}: no {topic.name} message at log time {log_time_ns} ns")

    def _rgb(self, msg, msgtype: str) -> np.ndarray:
        rgb = decode_rgb(msg, msgtype)
        return self.rectifier.rectify(rgb) if self.rectifier is not None else rgb

    def _depth(self, msg, msgtype: str) -> np.ndarray:
        d = decode_depth(msg, msgtype)
        if d.shape != (self.camera.height, self.camera.width):
            raise InvalidInputError(
                f"depth frames are {d.shape[1]}×{d.shape[0]}, the image {self.camera.width}×{self.camera.height}: "
                "RIDE scores depth registered to the colour image"
            )
        return self.rectifier.rectify_depth(d) if self.rectifier is not None else d


class GroundTruthRoute:
    """The frames of a log that have ground truth, as a ``Sequence`` whose ``T_cw`` is ground truth."""

    def __init__(self, log_: RobotLog, *, require_depth: bool = True):
        self.log = log_
        self.root = log_.root
        self.camera = log_.camera
        keep = [
            f for f in log_.frames if f.T_cw_gt is not None and (f.depth_log_time_ns is not None or not require_depth)
        ]
        if not keep:
            raise SequenceFormatError(
                f"{log_.root}: no frame has a ground-truth pose{' and depth' if require_depth else ''}"
            )
        self._source = [f.index for f in keep]
        self.frames = [replace(f, index=i, T_cw=f.T_cw_gt) for i, f in enumerate(keep)]

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> LogFrame:
        return self.frames[i]

    def check_frames(self, frames) -> list[int]:
        idx = [int(i) for i in frames]
        bad = [i for i in idx if not 0 <= i < len(self.frames)]
        if bad:
            raise InvalidInputError(f"frames {bad[:5]} are outside the ground-truth frames 0..{len(self.frames) - 1}")
        return idx

    def load_rgb(self, i: int) -> np.ndarray:
        return self.log.load_rgb(self._source[i])

    def load_depth(self, i: int) -> np.ndarray:
        return self.log.load_depth(self._source[i])


def _ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _namespace(topic: str) -> str:
    """image_transport namespace: /cam/color/image_raw/compressed → /cam/color."""
    parts = topic.rstrip("/").split("/")
    if parts and parts[-1] in ("compressed", "compressedDepth", "theora"):
        parts = parts[:-1]
    return "/".join(parts[:-1])


def describe_log(path: str | Path) -> str:
    """A log's topics (types, message counts) and TF edges, without choosing any of them."""
    with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as r:
        counts: dict[tuple[str, str], int] = {}
        for c in r.connections:
            counts[(c.topic, c.msgtype)] = counts.get((c.topic, c.msgtype), 0) + c.msgcount
        tf = TfTree()
        for conn, _, raw in r.messages(connections=[c for c in r.connections if c.msgtype == TF_MESSAGE]):
            for tr in r.deserialize(raw, conn.msgtype).transforms:
                T = ros_pose_to_matrix(tr.transform.translation, tr.transform.rotation)
                static = conn.topic.endswith("tf_static")
                tf.add(tr.header.frame_id, tr.child_frame_id, _ns(tr.header.stamp), T, static=static)
    rows = [f"  {t}  [{m}]  {n} messages" for (t, m), n in sorted(counts.items())]
    return f"{path}: topics\n" + "\n".join(rows) + "\n TF:\n" + "\n".join("  " + x for x in tf.describe().splitlines())
