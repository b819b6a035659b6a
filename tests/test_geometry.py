import numpy as np
import pytest

from ride.errors import InvalidInputError
from ride.geometry import (axis_angle_to_rotmat, compose, invert_pose, look_at, make_K, make_pose,
                           pose_error, project, quat_to_rotmat, rotmat_to_quat, scale_intrinsics,
                           transform_points, unproject, unproject_depth, validate_K, validate_pose)


def random_pose(rng):
    return make_pose(axis_angle_to_rotmat(rng.normal(size=3)), rng.normal(size=3))


class TestQuaternion:
    def test_known_values(self):
        # 90° about z: x → y
        q = np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
        np.testing.assert_allclose(quat_to_rotmat(q), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
        np.testing.assert_allclose(quat_to_rotmat([1, 0, 0, 0]), np.eye(3))

    def test_unnormalised_input_is_normalised(self):
        np.testing.assert_allclose(quat_to_rotmat([2, 0, 0, 0]), np.eye(3))

    def test_round_trip(self):
        rng = np.random.default_rng(0)
        q = rng.normal(size=(200, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        q *= np.sign(q[:, :1])
        np.testing.assert_allclose(rotmat_to_quat(quat_to_rotmat(q)), q, atol=1e-10)

    def test_rotation_by_pi_round_trip(self):
        for axis in np.eye(3):
            R = axis_angle_to_rotmat(axis * np.pi)
            np.testing.assert_allclose(quat_to_rotmat(rotmat_to_quat(R)), R, atol=1e-10)

    def test_zero_quaternion_rejected(self):
        with pytest.raises(InvalidInputError, match="zero"):
            quat_to_rotmat([0, 0, 0, 0])


class TestPoses:
    def test_invert_and_compose(self):
        rng = np.random.default_rng(1)
        T_cw = random_pose(rng)
        np.testing.assert_allclose(compose(T_cw, invert_pose(T_cw)), np.eye(4), atol=1e-12)
        np.testing.assert_allclose(invert_pose(T_cw), np.linalg.inv(T_cw), atol=1e-12)
        p_w = rng.normal(size=(10, 3))
        np.testing.assert_allclose(transform_points(invert_pose(T_cw), transform_points(T_cw, p_w)), p_w, atol=1e-12)

    def test_pose_error_known_values(self):
        T = make_pose(np.eye(3), [0, 0, 0])
        # camera moved 0.3 m along world x and rotated 10° about its y axis
        R = axis_angle_to_rotmat([0, np.radians(10), 0])
        T_wc = make_pose(R, [0.3, 0, 0])
        dt, dr = pose_error(invert_pose(T_wc), T)
        assert dt == pytest.approx(0.3, abs=1e-12)
        assert dr == pytest.approx(10.0, abs=1e-9)

    def test_validate_pose(self):
        validate_pose(np.eye(4))
        bad = np.eye(4)
        bad[0, 0] = 1.1
        with pytest.raises(InvalidInputError, match="orthonormal"):
            validate_pose(bad)
        bad = np.eye(4)
        bad[1, 3] = np.nan
        with pytest.raises(InvalidInputError, match="non-finite"):
            validate_pose(bad)
        refl = np.diag([1.0, 1.0, -1.0, 1.0])
        with pytest.raises(InvalidInputError, match="det"):
            validate_pose(refl)
        with pytest.raises(InvalidInputError, match="4x4"):
            validate_pose(np.eye(3))

    def test_look_at_axes(self):
        T_cw = look_at([0, 0, 1], [2, 0, 1], up=[0, 0, 1])
        # the target is straight ahead, world up is image up (−y), world −y is image right (+x)
        p = transform_points(T_cw, np.array([[2.0, 0, 1], [1, 0, 2], [1, -1, 1]]))
        np.testing.assert_allclose(p[0], [0, 0, 2], atol=1e-12)
        assert p[1, 1] < 0 and p[2, 0] > 0


class TestProjection:
    def test_known_value(self):
        K = make_K(500, 400, 320, 240)
        uv, z = project(K, np.array([[0.2, -0.1, 2.0]]))
        np.testing.assert_allclose(uv, [[370, 220]])
        np.testing.assert_allclose(z, [2.0])

    def test_round_trip(self):
        rng = np.random.default_rng(2)
        K = make_K(525, 525, 319.5, 239.5)
        p = rng.uniform([-1, -1, 0.5], [1, 1, 5], size=(100, 3))
        uv, z = project(K, p)
        np.testing.assert_allclose(unproject(K, uv, z), p, atol=1e-12)

    def test_behind_camera_is_nan(self):
        uv, _ = project(make_K(1, 1, 0, 0), np.array([[0, 0, -1.0]]))
        assert np.isnan(uv).all()

    def test_unproject_depth_pixel_centres(self):
        K = make_K(100, 100, 1.0, 0.5)
        pts = unproject_depth(K, np.full((2, 3), 2.0))
        # pixel (row 0, col 1) centre is (u, v) = (1, 0): 0.5 px above the principal point
        np.testing.assert_allclose(pts[0, 1], [0, -0.01, 2.0])

    def test_scale_intrinsics_pixel_centres(self):
        K = make_K(525, 525, 319.5, 239.5)
        K2 = scale_intrinsics(K, 0.5)
        # the image centre stays the image centre: (640/2 − 0.5) → (320/2 − 0.5)
        np.testing.assert_allclose(K2, make_K(262.5, 262.5, 159.5, 119.5))
        # a 3D point projects to u' = s (u + 0.5) − 0.5
        p = np.array([[0.3, 0.2, 2.0]])
        uv, _ = project(K, p)
        uv2, _ = project(K2, p)
        np.testing.assert_allclose(uv2, 0.5 * (uv + 0.5) - 0.5)

    def test_validate_K(self):
        validate_K(make_K(525, 525, 319.5, 239.5), 640, 480)
        with pytest.raises(InvalidInputError, match="principal point"):
            validate_K(make_K(525, 525, 319.5, 239.5), 160, 120)
        with pytest.raises(InvalidInputError, match="focal"):
            validate_K(make_K(-1, 525, 10, 10), 64, 48)
