import numpy as np
import pytest

from ride.errors import InvalidInputError
from ride.geometry import make_K
from ride.validation import (
    MAX_IMAGE_SIDE_PX,
    MIN_IMAGE_SIDE_PX,
    TIMESTAMP_NS_MAX,
    TIMESTAMP_NS_MIN,
    check_shape,
    validate_depth,
    validate_frame,
    validate_frame_size,
    validate_K,
    validate_mask,
    validate_pose,
    validate_rgb,
    validate_timestamp_ns,
)


class TestCheckShape:
    def test_binds_named_axes(self):
        assert check_shape(np.zeros((5, 2)), "M, 2", "uv") == {"M": 5}
        dims = check_shape(np.zeros((4, 6, 3)), "H, W, 3", "image")
        assert dims == {"H": 4, "W": 6}
        assert check_shape(np.zeros((4, 6)), "H, W", "depth", dims) == dims

    def test_wildcard_and_scalar(self):
        assert check_shape(np.zeros((2, 7)), "*, 7", "x") == {}
        assert check_shape(np.float64(1.0), "", "s") == {}

    def test_wrong_rank_and_size_quote_both_shapes(self):
        with pytest.raises(InvalidInputError, match=r"uv must be \[M, 2\], got shape \(5, 3\)"):
            check_shape(np.zeros((5, 3)), "M, 2", "uv")
        with pytest.raises(InvalidInputError, match=r"z must be \[M\], got shape \(5, 1\)"):
            check_shape(np.zeros((5, 1)), "M", "z")

    def test_bound_axis_must_agree(self):
        with pytest.raises(InvalidInputError, match=r"z must be \[M\] = \[5\], got shape \(4,\)"):
            check_shape(np.zeros(4), "M", "z", {"M": 5})
        with pytest.raises(InvalidInputError, match=r"A must be \[N, N\], got shape \(3, 4\)"):
            check_shape(np.zeros((3, 4)), "N, N", "A")

    def test_non_array(self):
        with pytest.raises(InvalidInputError, match=r"uv must be an array \[M, 2\], got list"):
            check_shape([[1, 2]], "M, 2", "uv")

    def test_message_never_prints_the_array(self):
        with pytest.raises(InvalidInputError) as e:
            check_shape(np.arange(1000.0), "M, 2", "uv")
        assert "999" not in str(e.value)


class TestValidateRgb:
    def test_accepts_and_returns(self):
        img = np.zeros((16, 20, 3), np.uint8)
        assert validate_rgb(img) is img

    def test_rejects(self):
        with pytest.raises(InvalidInputError, match="uint8"):
            validate_rgb(np.zeros((16, 16, 3), np.float32))
        with pytest.raises(InvalidInputError, match=r"image must be \[H, W, 3\], got shape \(16, 16\)"):
            validate_rgb(np.zeros((16, 16), np.uint8))
        with pytest.raises(InvalidInputError, match="15x16; at least 16x16"):
            validate_rgb(np.zeros((16, 15, 3), np.uint8))
        with pytest.raises(InvalidInputError, match="query is 31x40; at least 32x32"):
            validate_rgb(np.zeros((40, 31, 3), np.uint8), "query", min_side_px=32)
        with pytest.raises(InvalidInputError, match="numpy array, got list"):
            validate_rgb([[0]])


class TestValidateMaskAndDepth:
    def test_mask(self):
        validate_mask(np.ones((3, 4), bool), (3, 4))
        with pytest.raises(InvalidInputError, match="bool numpy array, got uint8"):
            validate_mask(np.ones((3, 4), np.uint8), (3, 4))
        with pytest.raises(InvalidInputError, match=r"render_mask must be \[H, W\] = \[3, 4\], got shape \(4, 3\)"):
            validate_mask(np.ones((4, 3), bool), (3, 4), "render_mask")

    def test_depth(self):
        d = np.zeros((3, 4), np.float32)
        assert validate_depth(d, shape=(3, 4)) is d
        with pytest.raises(InvalidInputError, match="float numpy array"):
            validate_depth(np.zeros((3, 4), np.uint16))
        with pytest.raises(InvalidInputError, match=r"depth_gt must be \[H, W\] = \[3, 5\], got shape \(3, 4\)"):
            validate_depth(d, "depth_gt", shape=(3, 5))
        d[1, 2] = -0.5
        d[2, 0] = np.nan
        with pytest.raises(InvalidInputError, match=r"2 pixels are not, first \(1, 2\) = -0.5"):
            validate_depth(d)


class TestValidatePose:
    def test_accepts_rigid(self):
        T = validate_pose(np.eye(4, dtype=np.float32))
        assert T.dtype == np.float64

    def test_rejects(self):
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
        with pytest.raises(InvalidInputError, match="T_wc must be 4x4"):
            validate_pose(np.eye(3), "T_wc")
        bad = np.eye(4)
        bad[3, 0] = 1.0
        with pytest.raises(InvalidInputError, match="last row"):
            validate_pose(bad)


class TestValidateFrameSize:
    def test_accepts_the_bounds(self):
        assert validate_frame_size(np.int64(MIN_IMAGE_SIDE_PX), MAX_IMAGE_SIDE_PX) == (16, 8192)
        assert validate_frame_size(32, 32, min_side_px=32) == (32, 32)

    def test_rejects_naming_the_limits(self):
        for w, h in ((15, 16), (16, MAX_IMAGE_SIDE_PX + 1), (100_000, 100_000), (0, 0), (-16, 16)):
            with pytest.raises(
                InvalidInputError, match=rf"camera width and height must be integers in 16\.\.8192 px, got {w}x{h}"
            ):
                validate_frame_size(w, h, "camera")
        for w, h in ((16.0, 16), ("64", 64), (True, 64)):
            with pytest.raises(InvalidInputError, match="must be integers in 16..8192"):
                validate_frame_size(w, h)
        with pytest.raises(InvalidInputError, match=r"in 32\.\.8192 px, got 31x64"):
            validate_frame_size(31, 64, min_side_px=32)


class TestValidateTimestamp:
    def test_int64_range(self):
        assert (TIMESTAMP_NS_MIN, TIMESTAMP_NS_MAX) == (-(2**63), 2**63 - 1)
        for ts in (TIMESTAMP_NS_MIN, 0, TIMESTAMP_NS_MAX, np.int64(7)):
            assert validate_timestamp_ns(ts) == int(ts)
        for ts in (2**63, 2**70, -(2**63) - 1):
            with pytest.raises(InvalidInputError, match=rf"timestamp_ns {ts} is outside int64"):
                validate_timestamp_ns(ts)
        for ts in (1.0, "5", True, None):
            with pytest.raises(InvalidInputError, match="timestamp_ns must be an integer"):
                validate_timestamp_ns(ts)


class TestValidateK:
    def test_accepts(self):
        validate_K(make_K(525, 525, 319.5, 239.5), 640, 480)

    def test_rejects(self):
        with pytest.raises(InvalidInputError, match="principal point"):
            validate_K(make_K(525, 525, 319.5, 239.5), 160, 120)
        with pytest.raises(InvalidInputError, match="focal"):
            validate_K(make_K(-1, 525, 10, 10), 64, 48)
        skew = make_K(525, 525, 319.5, 239.5)
        skew[0, 1] = 0.3
        with pytest.raises(InvalidInputError, match="zero skew.*got skew 0.3"):
            validate_K(skew, 640, 480)
        with pytest.raises(InvalidInputError, match=r"finite 3x3.*\(2, 2\)"):
            validate_K(np.eye(2), 640, 480)


def test_validate_frame_checks_K_against_the_image():
    img = np.zeros((48, 64, 3), np.uint8)
    image, T, K = validate_frame(img, np.eye(4), make_K(50, 50, 31.5, 23.5))
    assert image is img and T.dtype == K.dtype == np.float64
    with pytest.raises(InvalidInputError, match="outside a 64x48 image"):
        validate_frame(img, np.eye(4), make_K(50, 50, 319.5, 239.5))
