"""ride.robot.camera and ride.robot.conventions: undistorting real frames that a synthetic
plumb_bob distortion bent gives the originals back; the REP 103 optical rotation; covariance."""

from __future__ import annotations

import numpy as np
import pytest

from ride.data.sequence import Sequence
from ride.errors import InvalidInputError
from ride.geometry import quat_to_rotmat
from ride.robot.camera import CameraModel, make_rectifier
from ride.robot.conventions import (
    Q_BODY_OPTICAL_XYZW,
    R_BODY_OPTICAL,
    covariance_to_ros,
    resolve_camera_axes,
)
from ride.robot.log import RobotLog
from tests.robot.robot_logs import PLUMB_BOB_D, LogOptions, distort_image, write_log
from tests.shared_paths import shared_path

# Interior = the frame without a 10 % border (where the distorted image saw outside the sensor)
BORDER = 0.1
# Distort then undistort = two bilinear resamplings of real texture: a mean of ~1 grey level
MEAN_ABS_TOL = 2.0


@pytest.fixture(scope="module")
def icl() -> Sequence:
    return Sequence(shared_path("data", "icl_livingroom1"))


def _interior(a: np.ndarray) -> np.ndarray:
    H, W = a.shape[:2]
    return a[int(BORDER * H) : int((1 - BORDER) * H), int(BORDER * W) : int((1 - BORDER) * W)]


def test_rectify_undoes_plumb_bob(icl):
    K = icl.camera.K
    cam = CameraModel(K=K, D=PLUMB_BOB_D, distortion_model="plumb_bob", width=640, height=480)
    rect = make_rectifier(cam)
    assert np.array_equal(rect.K_rect, K)  # new_K="same"
    for i in (0, 5):
        orig = icl.load_rgb(i)
        dist = distort_image(orig, K, PLUMB_BOB_D)
        before = np.abs(_interior(dist).astype(np.float64) - _interior(orig)).mean()
        after = np.abs(_interior(rect.rectify(dist)).astype(np.float64) - _interior(orig)).mean()
        assert after < MEAN_ABS_TOL < before  # the distortion is visible, and undone


def test_log_with_distortion_is_rectified(icl, tmp_path):
    path = write_log(tmp_path / "dist", icl, [0, 1, 2], LogOptions(distort=True, depth="32FC1"))
    with RobotLog(path) as log:
        assert log.rectifier is not None and log.camera_model.distorted
        assert log.camera.K.tolist() == icl.camera.K.tolist()
        rgb = log.load_rgb(1)
        assert np.abs(_interior(rgb).astype(np.float64) - _interior(icl.load_rgb(1))).mean() < MEAN_ABS_TOL
        d, gt = _interior(log.load_depth(1)), _interior(icl.load_depth(1))
        m = (d > 0) & (gt > 0)
        # nearest-neighbour twice: depth edges move by a pixel, the surfaces stay (median 1 mm)
        assert m.mean() > 0.99 and np.median(np.abs(d[m] - gt[m])) < 1e-3


def test_alpha0_and_fisheye():
    K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
    cam = CameraModel(K=K, D=PLUMB_BOB_D, distortion_model="plumb_bob", width=320, height=240)
    K0 = make_rectifier(cam, "alpha0").K_rect
    assert K0[0, 0] != K[0, 0]  # barrel distortion: alpha=0 zooms in so that every pixel is valid
    img = np.full((240, 320, 3), 200, np.uint8)
    assert (make_rectifier(cam, "alpha0").rectify(img) > 0).all()
    fish = CameraModel(
        K=K, D=np.array([0.05, -0.01, 0.002, 0.0]), distortion_model="equidistant", width=320, height=240
    )
    out = make_rectifier(fish).rectify(img)
    assert out.shape == img.shape and (out[100:140, 140:180] == 200).all()


def test_camera_model_rejects_bad_input():
    K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
    with pytest.raises(InvalidInputError, match="plumb_bob needs 5"):
        CameraModel(K=K, D=np.ones(4), distortion_model="plumb_bob", width=320, height=240)
    with pytest.raises(InvalidInputError, match="'kannala' is not supported"):
        CameraModel(K=K, D=np.ones(4), distortion_model="kannala", width=320, height=240)
    with pytest.raises(InvalidInputError, match="skew"):
        CameraModel(K=K + [[0, 1, 0], [0, 0, 0], [0, 0, 0]], D=np.zeros(5), distortion_model="", width=320, height=240)


def test_optical_rotation_is_the_ros_driver_quaternion():
    x, y, z, w = Q_BODY_OPTICAL_XYZW
    assert np.allclose(quat_to_rotmat(np.array([w, x, y, z])), R_BODY_OPTICAL, atol=1e-15)
    # optical z (forward) is body x; optical x (right) is −body y; optical y (down) is −body z
    assert R_BODY_OPTICAL[:, 2].tolist() == [1, 0, 0] and R_BODY_OPTICAL[:, 0].tolist() == [0, -1, 0]
    assert resolve_camera_axes("auto", "/cam/color_optical_frame") == "optical"
    assert resolve_camera_axes("auto", "camera_link") == "body"
    with pytest.raises(InvalidInputError, match="names no child frame"):
        resolve_camera_axes("auto", None)


def test_covariance_to_ros():
    c = np.diag([1.0, 2, 3, 4, 5, 6])
    c[0, 3] = c[3, 0] = 0.5
    out = covariance_to_ros(c)
    assert out.shape == (36,) and out[0] == 1 and out[21] == 4 and out[3] == 0.5 and out[18] == 0.5
    assert not covariance_to_ros(None).any() and not covariance_to_ros(np.full((6, 6), np.inf)).any()


def test_image_encodings():
    from types import SimpleNamespace

    from ride.robot.images import IMAGE, decode_depth, decode_rgb

    rgb = np.random.default_rng(0).integers(0, 256, (4, 5, 3), dtype=np.uint8)

    def msg(a, enc, pad=0, big=0):
        rows = a.reshape(a.shape[0], -1).view(np.uint8)
        rows = np.concatenate([rows, np.zeros((a.shape[0], pad), np.uint8)], 1)
        return SimpleNamespace(
            height=a.shape[0],
            width=a.shape[1],
            encoding=enc,
            step=rows.shape[1],
            is_bigendian=big,
            data=rows.reshape(-1),
        )

    assert np.array_equal(decode_rgb(msg(rgb, "rgb8", pad=3), IMAGE), rgb)  # step padding honoured
    assert np.array_equal(decode_rgb(msg(np.ascontiguousarray(rgb[..., ::-1]), "bgr8"), IMAGE), rgb)
    grey = rgb[..., 0].copy()
    assert np.array_equal(decode_rgb(msg(grey, "mono8"), IMAGE), np.repeat(grey[..., None], 3, 2))
    mm = np.array([[0, 1000], [2500, 65535]], "<u2")
    assert decode_depth(msg(mm, "16UC1"), IMAGE).tolist() == [[0, 1.0], [2.5, np.float32(65.535)]]
    assert decode_depth(msg(mm.astype(">u2"), "16UC1", big=1), IMAGE)[1, 0] == np.float32(2.5)
    m = np.array([[np.nan, 1.5], [-1.0, np.inf]], "<f4")
    assert decode_depth(msg(m, "32FC1"), IMAGE).tolist() == [[0, 1.5], [0, 0]]  # REP 118 invalids → 0
    with pytest.raises(InvalidInputError, match="depth encoding"):
        decode_rgb(msg(m, "32FC1"), IMAGE)
