"""Robot logs for tests, written with ``rosbags`` from real frames (a TUM sequence) and their
ground-truth poses, in the message types robot drivers publish.

The robot's TF tree is map → base_link (dynamic, per frame) → camera_link (static extrinsic) →
camera_color_optical_frame (static, the REP 103 optical rotation). map → base_link is derived from
the TUM ground truth T_wc of the optical frame, so the reader must recover T_wc exactly by composing
the chain.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from ride.eval.reloc_eval import perturb_pose
from ride.geometry import axis_angle_to_rotmat, invert_pose, make_pose
from ride.robot.conventions import T_BODY_OPTICAL, matrix_to_ros_pose

TS = get_typestore(Stores.ROS2_HUMBLE)
T = TS.types
OPTICAL = "camera_color_optical_frame"
# base_link → camera_link: 20 cm forward, 5 cm left, 1.1 m up, pitched down 10°
T_BASE_CAMLINK = make_pose(axis_angle_to_rotmat(np.array([0.0, np.deg2rad(10.0), 0.0])), np.array([0.2, 0.05, 1.1]))
T_BASE_OPTICAL = T_BASE_CAMLINK @ T_BODY_OPTICAL
PLUMB_BOB_D = np.array([-0.18, 0.06, 0.0012, -0.0009, -0.01])  # a wide-angle webcam's order of magnitude


@dataclass(frozen=True)
class LogOptions:
    compressed: bool = False  # CompressedImage jpeg instead of Image rgb8
    pose: str = "tf"  # tf | odom (Odometry map → base_link, extrinsics still on /tf_static)
    storage: str = "mcap"  # mcap | sqlite3 (rosbag2 folder) | file (one .mcap file)
    distort: bool = False  # apply PLUMB_BOB_D to the frames and publish it in CameraInfo
    depth: str | None = None  # None | 32FC1 | 16UC1: the sequence's depth on /camera/depth/image_rect_raw
    gt_topic: bool = False  # ground truth also as PoseStamped of the optical frame on /ground_truth/pose
    odom_every: int = 1  # Odometry on every k-th frame only (frames between are interpolated)
    drop_last_poses: int = 0  # no pose for the last n frames (they must be skipped)
    noise: tuple[float, float] = (0.0, 0.0)  # robot pose = ground truth moved by (m, deg), seeded per frame


def _header(t_ns: int, frame: str):
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000), frame_id=frame
    )


def _transform(parent: str, child: str, t_ns: int, T_pc: np.ndarray):
    p, q = matrix_to_ros_pose(T_pc)
    return T["geometry_msgs/msg/TransformStamped"](
        header=_header(t_ns, parent),
        child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=p[0], y=p[1], z=p[2]),
            rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        ),
    )


def _pose(T_pc: np.ndarray):
    p, q = matrix_to_ros_pose(T_pc)
    return T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
        orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
    )


def distort_image(img: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """What a camera with distortion D sees: for each distorted pixel, sample the pinhole image
    at its undistorted position (cv2.undistortPoints), by cv2.remap with Lanczos interpolation —
    a lens bends the light without blurring it, and a bilinear resampling here would blur the
    synthetic camera's frames, which no real camera's are."""
    H, W = img.shape[:2]
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2)
    und = cv2.undistortPoints(pts, K, D, P=K).reshape(H, W, 2).astype(np.float32)
    return cv2.remap(img, und[..., 0], und[..., 1], cv2.INTER_LANCZOS4, borderMode=cv2.BORDER_REFLECT)


def write_log(out: Path, seq, frames: list[int], opt: LogOptions = LogOptions()) -> Path:
    """Write ``frames`` of ``seq`` (a ride.data.sequence.Sequence) as a robot log at ``out``
    (a folder, or ``out.mcap`` for storage='file'). Returns the path to read."""
    folder = out if opt.storage != "file" else out.parent / (out.name + "_bag")
    plugin = StoragePlugin.SQLITE3 if opt.storage == "sqlite3" else StoragePlugin.MCAP
    cam = seq.camera
    K = cam.K
    D = PLUMB_BOB_D if opt.distort else np.zeros(5)
    with Writer(folder, version=9, storage_plugin=plugin) as w:
        img_topic = "/camera/color/image_raw" + ("/compressed" if opt.compressed else "")
        img_type = "sensor_msgs/msg/CompressedImage" if opt.compressed else "sensor_msgs/msg/Image"
        c_img = w.add_connection(img_topic, img_type, typestore=TS)
        c_info = w.add_connection("/camera/color/camera_info", "sensor_msgs/msg/CameraInfo", typestore=TS)
        c_static = w.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=TS)
        c_tf = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=TS)
        c_odom = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=TS) if opt.pose == "odom" else None
        c_gt = (
            w.add_connection("/ground_truth/pose", "geometry_msgs/msg/PoseStamped", typestore=TS)
            if opt.gt_topic
            else None
        )
        c_depth = (
            w.add_connection("/camera/depth/image_rect_raw", "sensor_msgs/msg/Image", typestore=TS)
            if opt.depth
            else None
        )

        def put(conn, msg, t_ns):
            w.write(conn, t_ns, TS.serialize_cdr(msg, conn.msgtype))

        t0 = int(round(seq[frames[0]].timestamp * 1e9))
        statics = [
            _transform("base_link", "camera_link", t0, T_BASE_CAMLINK),
            _transform("camera_link", OPTICAL, t0, T_BODY_OPTICAL),
        ]
        put(c_static, T["tf2_msgs/msg/TFMessage"](transforms=statics), t0)
        for k, i in enumerate(frames):
            t_ns = int(round(seq[i].timestamp * 1e9))
            T_wc_robot = seq[i].T_wc
            if opt.noise != (0.0, 0.0):
                T_cw = perturb_pose(seq[i].T_cw, *opt.noise, np.random.default_rng([7, i]))
                T_wc_robot = invert_pose(T_cw)
            T_map_base = T_wc_robot @ invert_pose(T_BASE_OPTICAL)
            has_pose = k < len(frames) - opt.drop_last_poses
            if has_pose and opt.pose == "tf":
                put(
                    c_tf,
                    T["tf2_msgs/msg/TFMessage"](transforms=[_transform("map", "base_link", t_ns, T_map_base)]),
                    t_ns,
                )
            if has_pose and opt.pose == "odom" and k % opt.odom_every == 0:
                odom = T["nav_msgs/msg/Odometry"](
                    header=_header(t_ns, "map"),
                    child_frame_id="base_link",
                    pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(T_map_base), covariance=np.zeros(36)),
                    twist=T["geometry_msgs/msg/TwistWithCovariance"](
                        twist=T["geometry_msgs/msg/Twist"](
                            linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                            angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                        ),
                        covariance=np.zeros(36),
                    ),
                )
                put(c_odom, odom, t_ns)
            if c_gt is not None:
                put(
                    c_gt, T["geometry_msgs/msg/PoseStamped"](header=_header(t_ns, "map"), pose=_pose(seq[i].T_wc)), t_ns
                )
            rgb = seq.load_rgb(i)
            if opt.distort:
                rgb = distort_image(rgb, K, D)
            h = _header(t_ns, OPTICAL)
            if opt.compressed:
                ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
                assert ok
                msg = T["sensor_msgs/msg/CompressedImage"](header=h, format="jpeg", data=buf.reshape(-1))
            else:
                msg = T["sensor_msgs/msg/Image"](
                    header=h,
                    height=cam.height,
                    width=cam.width,
                    encoding="rgb8",
                    is_bigendian=0,
                    step=cam.width * 3,
                    data=rgb.reshape(-1),
                )
            # drivers stamp the log a little after the exposure: the reader must use header stamps
            put(c_img, msg, t_ns + 3_000_000)
            info = T["sensor_msgs/msg/CameraInfo"](
                header=h,
                height=cam.height,
                width=cam.width,
                distortion_model="plumb_bob",
                d=D,
                k=K.reshape(9),
                r=np.eye(3).reshape(9),
                p=np.concatenate([K, np.zeros((3, 1))], 1).reshape(12),
                binning_x=0,
                binning_y=0,
                roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
            )
            put(c_info, info, t_ns + 3_000_000)
            if c_depth is not None:
                d = seq.load_depth(i)
                if opt.distort:
                    d = distort_image(d, K, D)
                if opt.depth == "32FC1":
                    a = np.where(d > 0, d, np.nan).astype("<f4")
                else:
                    a = np.round(d * 1000).astype("<u2")
                put(
                    c_depth,
                    T["sensor_msgs/msg/Image"](
                        header=_header(t_ns, OPTICAL),
                        height=cam.height,
                        width=cam.width,
                        encoding=opt.depth,
                        is_bigendian=0,
                        step=cam.width * a.itemsize,
                        data=a.view(np.uint8).reshape(-1),
                    ),
                    t_ns + 4_000_000,
                )
    if opt.storage == "file":
        (mcap,) = folder.glob("*.mcap")
        target = out.parent / (out.name + ".mcap")
        mcap.rename(target)
        return target
    return folder
