"""ride.robot.log on real ICL frames written as robot logs (tests/robot/robot_logs.py): the reader
recovers every frame's T_cw equal to the TUM ground truth, in each message type, storage and pose
source a robot uses; topics are detected, and an ambiguous log is answered with its topics."""

from __future__ import annotations

import numpy as np
import pytest

from ride.data.sequence import Sequence
from ride.errors import InvalidInputError
from ride.geometry import pose_error
from ride.robot.log import LogSpec, PoseSpec, RobotLog
from ride.robot.poses import PoseMatching
from tests.robot.robot_logs import LogOptions, write_log
from tests.shared_paths import shared_path

N = 10
# T_cw from TUM text (float64) → quaternion (rosbags float64 CDR) → matrices composed along
# map → base_link → camera_link → optical: a few ulps of 1 (rotation) and of ~3 m (translation)
POSE_TOL = 1e-9


@pytest.fixture(scope="module")
def icl() -> Sequence:
    return Sequence(shared_path("data", "icl_livingroom1"))


@pytest.fixture(scope="module")
def logs(icl, tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")

    def make(name: str, opt: LogOptions):
        return write_log(d / name, icl, list(range(N)), opt)

    return make


def _max_pose_diff(log: RobotLog, seq: Sequence) -> float:
    return max(float(np.abs(f.T_cw - seq[f.index].T_cw).max()) for f in log.frames)


@pytest.mark.parametrize(
    "opt",
    [
        LogOptions(),  # Image rgb8, TF, rosbag2 folder with mcap storage
        LogOptions(compressed=True, storage="file"),  # CompressedImage jpeg, one .mcap file
        LogOptions(pose="odom", storage="sqlite3"),  # Odometry of base_link + static extrinsics, sqlite3
    ],
    ids=["image-tf-rosbag2mcap", "jpeg-tf-mcapfile", "image-odom-sqlite3"],
)
def test_reader_recovers_ground_truth_poses(icl, logs, opt):
    path = logs(f"{opt.compressed}{opt.pose}{opt.storage}", opt)
    with RobotLog(path) as log:  # every topic and the pose source detected
        assert len(log) == N and not log.skipped
        assert [f.timestamp_ns for f in log.frames] == [int(round(icl[i].timestamp * 1e9)) for i in range(N)]
        assert _max_pose_diff(log, icl) < POSE_TOL
        assert log.camera.K.tolist() == icl.camera.K.tolist() and log.rectifier is None
        assert log.camera_frame == "camera_color_optical_frame"
        rgb = log.load_rgb(4)
        assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
        diff = np.abs(rgb.astype(np.int16) - icl.load_rgb(4)).mean()
        # raw rgb8 is the frame itself; JPEG at quality 95 stays within ~1.5 grey levels on average
        assert diff == 0 if not opt.compressed else diff < 1.5
        streamed = [(f.index, img) for f, img, _ in log.iter_frames()]
        assert [i for i, _ in streamed] == list(range(N)) and np.array_equal(streamed[4][1], rgb)


def test_interpolation_and_skipped_frames(icl, logs):
    # odometry on every other frame, none for the last: odd frames are interpolated, the last skipped
    path = logs("odom_sparse", LogOptions(pose="odom", odom_every=2, drop_last_poses=1))
    with RobotLog(path) as log:
        assert len(log) == N - 1 and len(log.skipped) == 1
        assert "nearest pose 33.3 ms away (tolerance 20.0 ms)" in log.skipped[0].reason
        assert [f.pose_match for f in log.frames] == ["exact", "interpolated"] * 4 + ["exact"]
        for f in log.frames:
            t, r = pose_error(f.T_cw, icl[f.index].T_cw)
            if f.pose_match == "exact":
                assert t < 1e-9 and r < 1e-6
            else:  # the midpoint of a smooth 30 Hz route: interpolation error of a millimetre
                assert t < 2e-3 and r < 0.2
    with RobotLog(path, LogSpec(matching=PoseMatching(method="nearest", max_dt_s=0.02))) as log:
        assert len(log) == 5  # nearest: poses 33 ms away are out of tolerance


def test_ground_truth_and_depth_from_the_log(icl, logs):
    path = logs("gt", LogOptions(noise=(0.05, 2.0), gt_topic=True, depth="16UC1"))
    spec = LogSpec(pose=PoseSpec(source="tf"), gt_pose=PoseSpec(source="/ground_truth/pose", camera_axes="optical"))
    with RobotLog(path, spec) as log:
        assert log.has_ground_truth and log.has_depth
        for f in log.frames:
            assert np.abs(f.T_cw_gt - icl[f.index].T_cw).max() < POSE_TOL
            t, r = pose_error(f.T_cw, f.T_cw_gt)  # the robot's own pose: 5 cm / 2° off, as written
            assert abs(t - 0.05) < 1e-6 and abs(r - 2.0) < 1e-4
        d = log.load_depth(2)  # 16UC1 mm → m: within half a millimetre of the 1/5000 m PNG
        assert np.abs(d - icl.load_depth(2)).max() <= 0.5e-3 + 1e-6
        gt = log.ground_truth()
        assert (
            len(gt) == N
            and np.array_equal(gt[3].T_cw, log[3].T_cw_gt)
            and np.array_equal(gt.load_rgb(3), log.load_rgb(3))
        )


def test_ambiguous_pose_source_lists_the_log(logs):
    path = logs("ambiguous", LogOptions(gt_topic=True))  # TF and a PoseStamped: two candidates
    with pytest.raises(InvalidInputError) as e:
        RobotLog(path)
    msg = str(e.value)
    assert "cannot choose the pose source: 2 candidates (/ground_truth/pose, tf" in msg
    for topic in ("/camera/color/image_raw  [sensor_msgs/msg/Image]", "/tf_static  [tf2_msgs/msg/TFMessage]"):
        assert topic in msg
    assert "map → base_link (10 transforms)" in msg and "camera_link → camera_color_optical_frame (static)" in msg


def test_named_topic_errors(logs):
    path = logs("names", LogOptions())
    with pytest.raises(InvalidInputError, match=r"image topic '/nope' is not in the log.*\n.*has these topics"):
        RobotLog(path, LogSpec(image_topic="/nope"))
    with pytest.raises(InvalidInputError, match="camera frame 'cam_x' is not in the log's TF"):
        RobotLog(path, LogSpec(pose=PoseSpec(source="tf", camera_frame="cam_x")))


def test_body_axes_flag(icl, logs):
    # TF to camera_link (a body frame, x forward) with the optical rotation applied = the optical pose
    path = logs("body", LogOptions())
    with RobotLog(path, LogSpec(pose=PoseSpec(source="tf", camera_frame="camera_link"))) as log:
        assert _max_pose_diff(log, icl) < POSE_TOL
    with RobotLog(path, LogSpec(pose=PoseSpec(source="tf", camera_frame="camera_link", camera_axes="optical"))) as log:
        assert pose_error(log[0].T_cw, icl[0].T_cw)[1] > 90  # taken as optical: the REP 103 rotation is missing
