import dataclasses

import cv2
import numpy as np
import pytest
import skimage.data

from ride.data.sequence import Sequence
from ride.errors import ConfigError, InvalidInputError
from ride.flow import (
    FlowConfig,
    FlowResult,
    align_history,
    compute_flow,
    detect_cut,
    evaluate_flow_on_sequence,
    flow_from_depth,
    in_bounds,
    resize_flow,
    spearman,
    warp,
    warp_reference,
)
from ride.geometry import invert_pose, make_K, make_pose
from tests.shared_paths import shared_path

SHIFT = (3.0, -2.0)  # frame t = frame t−1 moved right by 3 px and up by 2 px


@pytest.fixture(scope="module")
def photo():
    """A real photo (scikit-image's astronaut, bundled with the package) at 320×240."""
    return cv2.resize(skimage.data.astronaut(), (320, 240), interpolation=cv2.INTER_AREA)


@pytest.fixture(scope="module")
def shifted(photo):
    M = np.float32([[1, 0, SHIFT[0]], [0, 1, SHIFT[1]]])
    image_t = cv2.warpAffine(photo, M, (photo.shape[1], photo.shape[0]))  # I_t(x, y) = I_prev(x−3, y+2)
    return image_t, photo, compute_flow(image_t, photo)


@pytest.fixture(scope="module")
def icl():
    return Sequence(shared_path("data", "icl_livingroom1"))


def _result(backward, confidence=None):
    """A hand-made FlowResult with the given b_t (other fields consistent but trivial)."""
    H, W = backward.shape[:2]
    m = in_bounds(backward)
    c = m.astype(np.float32) if confidence is None else confidence.astype(np.float32)
    z = np.zeros((H, W), np.float32)
    return FlowResult(
        backward=backward.astype(np.float32),
        forward=-backward.astype(np.float32),
        fb_error=z,
        uncertainty=z,
        in_bounds=m,
        confidence=c,
    )


class TestFlowConfig:
    def test_defaults_valid_and_frozen(self):
        cfg = FlowConfig()
        assert cfg.preset == "medium" and cfg.compute_scale == 1.0
        with pytest.raises(dataclasses.FrozenInstanceError):
            cfg.preset = "fast"

    @pytest.mark.parametrize(
        "kw",
        [
            {"preset": "slow"},
            {"compute_scale": 0.0},
            {"compute_scale": 1.5},
            {"fb_scale_px": 0},
            {"uncertainty_scale_px": -1},
            {"uncertainty_grad_px": -0.1},
            {"uncertainty_window_px": 14},
            {"photo_highpass_px": 0},
            {"confident_min": 1.2},
            {"cut_min_confident_frac": -0.1},
        ],
    )
    def test_rejects(self, kw):
        with pytest.raises(ConfigError, match=next(iter(kw))):
            FlowConfig(**kw)


class TestComputeFlowValidation:
    def test_shape_mismatch_quotes_shapes(self, photo):
        with pytest.raises(InvalidInputError, match=r"\(240, 320, 3\).*\(120, 160, 3\)"):
            compute_flow(photo, photo[:120, :160].copy())

    def test_bad_dtype(self, photo):
        with pytest.raises(InvalidInputError, match="uint8"):
            compute_flow(photo.astype(np.float32), photo)


class TestKnownTranslation:
    def test_sign_convention(self, shifted):
        # b_t maps a pixel of frame t to where it is in frame t−1: u + b_t(u); here u − (3, −2)
        _, _, r = shifted
        inner = (slice(10, -10), slice(10, -10))
        b = np.median(r.backward[inner].reshape(-1, 2), axis=0)
        f = np.median(r.forward[inner].reshape(-1, 2), axis=0)
        np.testing.assert_allclose(b, [-SHIFT[0], -SHIFT[1]], atol=0.05)
        np.testing.assert_allclose(f, [SHIFT[0], SHIFT[1]], atol=0.05)
        # DIS is sub-pixel on a textured photo: 99 % of inner pixels within 0.5 px
        assert np.percentile(np.abs(r.backward[inner] - [-SHIFT[0], -SHIFT[1]]), 99) < 0.5

    def test_sampling_frame_prev_at_u_plus_b_gives_frame_t(self, shifted):
        image_t, image_prev, r = shifted
        gray = [cv2.cvtColor(i, cv2.COLOR_RGB2GRAY).astype(np.float32) for i in (image_t, image_prev)]
        resid = np.abs(gray[0] - warp(gray[1], r.backward))[10:-10, 10:-10]
        assert np.median(resid) < 2.0  # grey levels; a wrong sign would give the photo's gradient × 7 px

    def test_fb_error_small_inside(self, shifted):
        _, _, r = shifted
        assert np.median(r.fb_error[10:-10, 10:-10]) < 0.1

    def test_in_bounds_false_in_uncovered_border(self, shifted):
        _, _, r = shifted
        H, W = r.in_bounds.shape
        assert not r.in_bounds[:, :3].any()  # x − 3 < 0
        assert not r.in_bounds[H - 2 :, :].any()  # y + 2 > H − 1
        assert r.in_bounds[: H - 4, 5:].mean() > 0.99
        assert r.confidence[:, :3].max() == 0.0

    def test_outputs_finite_typed_bounded(self, shifted):
        _, _, r = shifted
        for a in (r.backward, r.forward, r.fb_error, r.uncertainty, r.confidence):
            assert a.dtype == np.float32 and np.all(np.isfinite(a))
        assert r.in_bounds.dtype == bool
        assert r.uncertainty.min() >= 0
        assert 0.0 <= r.confidence.min() and r.confidence.max() <= 1.0
        assert r.confidence[10:-10, 10:-10].mean() > 0.9

    def test_reduced_compute_scale_keeps_vector_scale(self, shifted):
        image_t, image_prev, _ = shifted
        r = compute_flow(image_t, image_prev, FlowConfig(compute_scale=0.5))
        b = np.median(r.backward[10:-10, 10:-10].reshape(-1, 2), axis=0)
        np.testing.assert_allclose(b, [-SHIFT[0], -SHIFT[1]], atol=0.1)  # flow at half size, ×2 on return


class TestDeterminism:
    def test_same_pair_same_result_after_other_calls(self, shifted, photo):
        # the per-thread DIS object is a buffer cache: an earlier pair must not seed a later one
        image_t, image_prev, r0 = shifted
        compute_flow(photo[::-1].copy(), photo)
        compute_flow(image_t, image_prev, FlowConfig(preset="fast"))
        r1 = compute_flow(image_t, image_prev)
        np.testing.assert_array_equal(r0.backward, r1.backward)
        np.testing.assert_array_equal(r0.confidence, r1.confidence)


class TestIdenticalAndCut:
    def test_identical_images(self, photo):
        r = compute_flow(photo, photo)
        assert np.abs(r.backward).max() < 1e-3 and np.abs(r.forward).max() < 1e-3
        assert r.confidence.mean() > 0.99
        assert not detect_cut(r)

    def test_unrelated_images_are_a_cut(self, photo):
        other = cv2.resize(skimage.data.chelsea(), (320, 240), interpolation=cv2.INTER_AREA)
        r = compute_flow(other, photo)
        assert r.confident_frac(FlowConfig().confident_min) < 0.05
        assert detect_cut(r)

    def test_threshold_is_the_config_field(self, shifted):
        _, _, r = shifted
        assert not detect_cut(r, FlowConfig())
        assert detect_cut(r, FlowConfig(cut_min_confident_frac=1.0))


class TestWarp:
    def test_hand_computed_values(self):
        x = np.arange(12, dtype=np.float32).reshape(3, 4)  # x[i, j] = 4i + j
        flow = np.zeros((3, 4, 2), np.float32)
        flow[0, 0] = (0.25, 0.5)  # samples (0.25, 0.5): 4·0.5 + 0.25 = 2.25
        flow[1, 1] = (1.0, 1.0)  # integer step to (2, 2): 10
        flow[2, 3] = (0.5, 0.0)  # (3.5, 2): half the tap at x = 4 is outside → 0.5 · 11
        flow[0, 1] = (-1.5, 0.0)  # (−0.5, 0): half of x[0, 0] = 0 → 0
        flow[1, 0] = (-0.5, -0.5)  # (−0.5, 0.5): taps (0,0),(0,1) inside with weight 0.25 each → 1
        flow[2, 2] = (10.0, 0.0)  # far outside → 0
        out = warp(x, flow)
        assert out[0, 0] == pytest.approx(2.25)
        assert out[1, 1] == pytest.approx(10.0)
        assert out[2, 3] == pytest.approx(5.5)
        assert out[0, 1] == pytest.approx(0.0)
        assert out[1, 0] == pytest.approx(0.25 * 0 + 0.25 * 4)
        assert out[2, 2] == 0.0
        assert out[0, 2] == x[0, 2]  # zero flow is the identity

    def test_matches_cv2_remap(self, photo):
        rng = np.random.default_rng(0)
        img = cv2.cvtColor(photo, cv2.COLOR_RGB2GRAY).astype(np.float32)
        H, W = img.shape
        flow = rng.uniform(-6, 6, (H, W, 2)).astype(np.float32)
        v, u = np.mgrid[0:H, 0:W].astype(np.float32)
        ref = cv2.remap(
            img, u + flow[..., 0], v + flow[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )
        # cv2.remap quantises bilinear weights to 1/32 px: |Δ| ≤ (1/64 px) · |∇I| ≤ 255/64 · 2
        assert np.abs(warp(img, flow) - ref).max() < 8.0
        assert np.median(np.abs(warp(img, flow) - ref)) < 0.5

    def test_parity_with_reference_channel_first(self):
        rng = np.random.default_rng(1)
        x = rng.normal(size=(5, 17, 23)).astype(np.float32)
        flow = rng.uniform(-30, 30, (17, 23, 2)).astype(np.float32)  # many samples fall outside
        np.testing.assert_allclose(warp(x, flow), warp_reference(x, flow), atol=1e-5)
        assert warp(x, flow).shape == (5, 17, 23) and warp(x[0], flow).shape == (17, 23)
        np.testing.assert_allclose(warp(x, flow)[2], warp(x[2], flow), atol=1e-6)

    def test_rejects_mismatched_shapes(self):
        with pytest.raises(InvalidInputError, match=r"\(4, 5\)"):
            warp(np.zeros((3, 4, 4)), np.zeros((4, 5, 2), np.float32))
        with pytest.raises(InvalidInputError, match="non-finite"):
            warp(np.zeros((4, 5)), np.full((4, 5, 2), np.nan, np.float32))


class TestResizeFlow:
    def test_constant_flow_scales_vectors(self):
        flow = np.broadcast_to(np.float32([2.0, -4.0]), (8, 8, 2)).copy()
        np.testing.assert_allclose(resize_flow(flow, 4, 4), np.broadcast_to([1.0, -2.0], (4, 4, 2)))
        np.testing.assert_allclose(resize_flow(flow, 16, 4), np.broadcast_to([1.0, -8.0], (16, 4, 2)))

    def test_pixel_centre_convention(self):
        # b_x(u) = u px at width 8. Halving: new pixel u' covers old pixels 2u', 2u'+1 (centre
        # 2u' + 0.5 = (u' + 0.5)·2 − 0.5), so b_x' = 0.5 · (2u' + 0.5) = u' + 0.25.
        u = np.arange(8, dtype=np.float32)
        flow = np.zeros((8, 8, 2), np.float32)
        flow[..., 0] = u[None, :]
        small = resize_flow(flow, 4, 4)
        np.testing.assert_allclose(small[0, :, 0], np.arange(4) + 0.25, atol=1e-6)
        np.testing.assert_allclose(small[..., 1], 0.0)

    def test_a_translation_stays_the_same_motion(self):
        # u + b(u) at full size maps to s(u + b + 0.5) − 0.5 at the small size
        flow = np.broadcast_to(np.float32([6.0, 2.0]), (40, 60, 2)).copy()
        small = resize_flow(flow, 10, 15)
        np.testing.assert_allclose(small, np.broadcast_to([1.5, 0.5], (10, 15, 2)), atol=1e-6)

    def test_rejects_bad_input(self):
        with pytest.raises(InvalidInputError):
            resize_flow(np.zeros((4, 4, 3), np.float32), 2, 2)
        with pytest.raises(InvalidInputError):
            resize_flow(np.zeros((4, 4, 2), np.float32), 0, 2)


class TestAlignHistory:
    def test_missing_flow_zeros_history(self):
        H_prev = np.ones((8, 6, 5), np.float32)
        out = align_history(H_prev, None)
        assert out.shape == (8, 6, 5) and out.dtype == np.float32 and not out.any()

    def test_full_resolution_is_c_mb_B(self):
        rng = np.random.default_rng(2)
        H_prev = rng.normal(size=(3, 12, 16)).astype(np.float32)
        b = rng.uniform(-3, 3, (12, 16, 2)).astype(np.float32)
        c = rng.uniform(0, 1, (12, 16)).astype(np.float32)
        res = _result(b, c)
        expected = c * in_bounds(b) * warp_reference(H_prev, b)
        np.testing.assert_allclose(align_history(H_prev, res), expected, atol=1e-5)

    def test_feature_resolution_translation(self):
        # 8 px right at 64×48 is 2 cells at 16×12 (scale 1/4): H̃(u) = H(u − (2, 0)) ... with b = −8
        b = np.broadcast_to(np.float32([-8.0, 0.0]), (48, 64, 2)).copy()
        res = _result(b)
        H_prev = np.random.default_rng(3).normal(size=(4, 12, 16)).astype(np.float32)
        out = align_history(H_prev, res)
        np.testing.assert_allclose(out[:, :, 2:], H_prev[:, :, :-2], atol=1e-6)
        assert not out[:, :, :2].any()  # u − 2 < 0: out of bounds at the feature resolution

    def test_rejects_bad_layout(self):
        with pytest.raises(InvalidInputError, match=r"\[C, h, w\]"):
            align_history(np.zeros((12, 16)), None)


class TestFlowFromDepth:
    def test_identity_is_zero(self):
        K = make_K(50.0, 50.0, 15.5, 11.5)
        b, valid = flow_from_depth(np.full((24, 32), 2.0, np.float32), K, np.eye(4), np.eye(4))
        assert valid.all() and np.abs(b).max() < 1e-5

    def test_sideways_translation(self):
        # camera t at the origin, camera t−1 0.1 m to the right: a point at z = 2 m appears
        # fx · 0.1 / 2 = 2.5 px further left in t−1
        K = make_K(50.0, 50.0, 15.5, 11.5)
        T_cw_prev = invert_pose(make_pose(np.eye(3), [0.1, 0.0, 0.0]))
        b, valid = flow_from_depth(np.full((24, 32), 2.0, np.float32), K, T_cw_prev, np.eye(4))
        np.testing.assert_allclose(b[valid], np.broadcast_to([-2.5, 0.0], b[valid].shape), atol=1e-5)
        assert not valid[:, :2].any() and valid[:, 3:].all()  # u − 2.5 < 0 leaves the frame

    def test_occlusion_and_invalid_depth(self):
        K = make_K(50.0, 50.0, 15.5, 11.5)
        depth = np.full((24, 32), 2.0, np.float32)
        depth[0, 0] = 0.0
        depth_prev = depth.copy()
        depth_prev[10, 10] = 1.0  # something nearer hides pixel (10, 10) in t−1
        _, valid = flow_from_depth(depth, K, np.eye(4), np.eye(4), depth_prev)
        assert not valid[0, 0] and not valid[10, 10] and valid.sum() == 24 * 32 - 2


class TestSpearman:
    def test_known_values(self):
        a = np.array([1.0, 2.0, 3.0, 4.0])
        assert spearman(a, a**3) == pytest.approx(1.0)
        assert spearman(a, -a) == pytest.approx(-1.0)


class TestICL:
    """Real consecutive frames of ICL living room 1 against the true flow from depth and poses."""

    def test_close_pair_accuracy_and_confidence(self, icl):
        r = evaluate_flow_on_sequence(icl, [(110, 109)])
        assert r["epe_median_px"] < 1.0  # measured 0.17 px (docs/RESULTS.md: 0.21 px over 11 pairs)
        # the top-confidence half of the pixels has a smaller true error than the bottom half
        assert r["epe_mean_top_conf_half_px"] < r["epe_mean_bottom_conf_half_px"]
        assert r["spearman_U_err"] > 0.2  # U_t correlates positively with the true error
        assert r["spearman_c_err"] < -0.2  # and c_t negatively

    def test_wider_pair_reported(self, icl, record_property):
        r = evaluate_flow_on_sequence(icl, [(110, 105)])
        record_property("icl_110_105_epe_median_px", r["epe_median_px"])
        assert r["epe_median_px"] < 2.0  # measured 0.35 px (docs/RESULTS.md: 0.53 px over 11 pairs)
        assert r["epe_mean_top_conf_half_px"] < r["epe_mean_bottom_conf_half_px"]
        assert r["spearman_U_err"] > 0.2

    def test_true_flow_sign_matches_dis(self, icl):
        # an independent check of the convention on real motion: the true b_t from depth and
        # T_cw(t−1) @ T_wc(t) and DIS's b_t agree, and −b_t does not
        t, p = 110, 105
        b_true, valid = flow_from_depth(icl.load_depth(t), icl.camera.K, icl[p].T_cw, icl[t].T_wc, icl.load_depth(p))
        b = compute_flow(icl.load_rgb(t), icl.load_rgb(p)).backward
        assert np.median(np.abs(b_true[valid]).sum(axis=1)) > 3.0  # the pair really moves
        assert np.median(np.linalg.norm(b - b_true, axis=2)[valid]) < 1.0
        assert np.median(np.linalg.norm(b + b_true, axis=2)[valid]) > 3.0


def test_kernel_releases_the_gil():
    from ride.flow import optical

    assert optical._warp_kernel.targetoptions.get("nogil") is True


def test_two_threads_compute_what_one_computes(photo):
    """compute_flow from two threads at once (DIS per thread, the warp kernel without the GIL)
    gives each exactly its serial result."""
    import threading

    M = [np.float32([[1, 0, dx], [0, 1, dy]]) for dx, dy in ((3.0, -2.0), (-1.5, 2.5))]
    pairs = [(cv2.warpAffine(photo, m, (photo.shape[1], photo.shape[0])), photo) for m in M]
    serial = [compute_flow(a, b) for a, b in pairs]
    out: dict[int, list] = {0: [], 1: []}
    barrier = threading.Barrier(2)

    def worker(k):
        barrier.wait()
        for _ in range(5):
            out[k].append(compute_flow(*pairs[k]))

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for k in range(2):
        assert len(out[k]) == 5
        for got in out[k]:
            for f in dataclasses.fields(FlowResult):
                assert getattr(got, f.name).tobytes() == getattr(serial[k], f.name).tobytes(), f.name
