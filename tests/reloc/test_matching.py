"""Tests of the query ↔ render matchers (ride.reloc.matching) on real images.

Images: the scikit-image ``coffee`` photo (ships in the wheel) resized to 640×480, matched with
a mild perspective warp of itself (known homography); and consecutive frames of the ICL-NUIM
living room (../shared, skipped when absent), checked against their ground-truth poses and depth.

Bounds: the warp test asks ≥ 90% of matches within 2 px (measured 94-100% for every matcher
after LK refinement, full size and 320 px detection; 39-80% for raw XFeat, whose keypoints sit
on its 8×8 cells). The ICL test asks a median reprojection error < 3 px
(measured 0.3-0.65 px) and ≥ 80% of matches within 3 px (measured 93-99%): mismatches on
ICL's repeated, low-texture surfaces and depth looked up at the nearest pixel on depth edges
leave a tail.
"""

from __future__ import annotations

import socket
import subprocess
import sys

import cv2
import numpy as np
import pytest

from ride.errors import ConfigError, InvalidInputError
from ride.geometry import make_K, project, scale_intrinsics, transform_points, unproject
from ride.reloc.matching import MATCHER_NAMES, Matcher, MatcherConfig, Matches, make_matcher
from ride.reloc.matching.base import detection_size, in_mask, local_contrast, to_full_res
from ride.synth.textures import load_photo
from tests.shared_paths import REPO, shared_path

H, W = 480, 640
# A mild homography (≈ 4° roll, 4% zoom, a little keystone, a non-integer shift): maps query px → render px.
HOMOGRAPHY = (
    np.array([[1, 0, 3.3], [0, 1, -2.6], [0, 0, 1]])
    @ np.vstack([cv2.getRotationMatrix2D(((W - 1) / 2, (H - 1) / 2), 4.0, 1.04), [0, 0, 1]])
    @ np.array([[1, 0, 0], [0, 1, 0], [2e-5, -3e-5, 1]])
)


def apply_h(Hm: np.ndarray, uv: np.ndarray) -> np.ndarray:
    p = np.c_[uv, np.ones(len(uv))] @ Hm.T
    return p[:, :2] / p[:, 2:]


@pytest.fixture(scope="module")
def photo() -> np.ndarray:
    img = np.round(load_photo("coffee") * 255).astype(np.uint8)
    return cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)


@pytest.fixture(scope="module")
def warped(photo) -> tuple[np.ndarray, np.ndarray]:
    """The photo seen through HOMOGRAPHY, and its mask (True where the warp has content)."""
    img = cv2.warpPerspective(photo, HOMOGRAPHY, (W, H), flags=cv2.INTER_LINEAR)
    mask = cv2.warpPerspective(np.full((H, W), 255, np.uint8), HOMOGRAPHY, (W, H), flags=cv2.INTER_NEAREST) == 255
    return img, mask


@pytest.fixture(scope="module")
def matchers() -> dict[str, Matcher]:
    return {name: make_matcher(name) for name in MATCHER_NAMES}


@pytest.fixture(scope="module")
def icl():
    from ride.data.sequence import Sequence

    return Sequence(shared_path("data", "icl_livingroom1"))


def warp_errors(m: Matches) -> np.ndarray:
    return np.linalg.norm(apply_h(HOMOGRAPHY, m.uv_query.astype(np.float64)) - m.uv_render, axis=1)


class TestMakeMatcher:
    @pytest.mark.parametrize("name", MATCHER_NAMES)
    def test_builds_each_name(self, matchers, name):
        m = matchers[name]
        assert isinstance(m, Matcher)
        assert m.name == name

    @pytest.mark.parametrize(
        "typo, hint",
        [("xfeat_lightglue", "xfeat_lighterglue"), ("sfit", "sift"), ("xfeat-mnn", "xfeat_mnn"), ("ORB", None)],
    )
    def test_unknown_name_suggests(self, typo, hint):
        with pytest.raises(ConfigError, match="unknown matcher") as e:
            make_matcher(typo)
        if hint:
            assert f"did you mean {hint!r}" in str(e.value)
        assert "sift" in str(e.value)  # the known names are listed

    def test_sift_needs_no_torch(self):
        code = (
            "import sys, numpy as np\nfrom ride.reloc.matching import make_matcher\n"
            "m = make_matcher('sift'); m.match(np.zeros((64, 64, 3), np.uint8), np.zeros((64, 64, 3), np.uint8))\n"
            "assert 'torch' not in sys.modules\n"
        )
        subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO, timeout=120)


class TestMatcherConfig:
    def test_defaults_are_valid(self):
        c = MatcherConfig()
        assert c.resize_max_px == 480 and c.refine_lk

    @pytest.mark.parametrize(
        "kw",
        [
            dict(max_keypoints=0),
            dict(resize_max_px=16),
            dict(sift_ratio=0.0),
            dict(orb_ratio=1.5),
            dict(xfeat_top_k=4),
            dict(xfeat_detection_threshold=1.0),
            dict(xfeat_min_cossim=1.0),
            dict(lighterglue_min_score=-0.1),
            dict(torch_threads=0),
            dict(onnx_threads=0),
            dict(onnx_threads=1.5),
            dict(lk_window_px=10),
            dict(lk_max_shift_px=0.0),
            dict(lk_contrast_px=-1.0),
            dict(lk_contrast_px=float("nan")),
        ],
    )
    def test_rejects_bad_values(self, kw):
        with pytest.raises(ConfigError, match=next(iter(kw))):
            MatcherConfig(**kw)

    def test_frozen(self):
        with pytest.raises(AttributeError):
            MatcherConfig().sift_ratio = 0.5  # type: ignore[misc]


class TestCoordinates:
    def test_detection_size(self):
        assert detection_size(480, 640, None) == (480, 640)
        assert detection_size(480, 640, 320) == (240, 320)
        assert detection_size(480, 640, 1000) == (480, 640)  # never upsamples
        assert detection_size(480, 640, 320, 32) == (256, 320)  # 240 / 32 = 7.5 rounds to 8 blocks
        assert detection_size(240, 320, None, 32) == (224, 320)  # full size floors to the block

    def test_to_full_res_inverts_scale_intrinsics(self):
        # A point seen by K at full size and by scale_intrinsics(K) at reduced size maps back exactly.
        K = make_K(525.0, 520.0, 319.5, 239.5)
        p_c = np.array([[0.3, -0.2, 2.0], [-1.0, 0.7, 4.0], [0.0, 0.0, 1.0]])
        sx, sy = 320 / 640, 256 / 480
        uv_full, _ = project(K, p_c)
        uv_small, _ = project(scale_intrinsics(K, sx, sy), p_c)
        np.testing.assert_allclose(to_full_res(uv_small, sx, sy), uv_full, atol=1e-9)
        # hand value: pixel 0 at half size covers full pixels 0 and 1, centre 0.5
        np.testing.assert_allclose(to_full_res(np.array([[0.0, 0.0]]), 0.5, 0.5), [[0.5, 0.5]])

    def test_in_mask(self):
        mask = np.array([[True, False, True], [False, True, True]])
        uv = np.array(
            [
                [0.0, 0.0],
                [1.2, 0.4],
                [2.4, 1.0],
                [0.4, 1.3],
                [-0.6, 0.0],
                [3.0, 0.0],
                [np.nan, 0.0],
                [np.inf, 1.0],
                [-0.4, -0.4],
            ]
        )
        np.testing.assert_array_equal(in_mask(uv, mask, 2, 3), [1, 0, 1, 0, 0, 0, 0, 0, 1])
        np.testing.assert_array_equal(in_mask(uv, None, 2, 3), [1, 1, 1, 1, 0, 0, 0, 0, 1])


class TestValidation:
    @pytest.mark.parametrize("name", MATCHER_NAMES)
    @pytest.mark.parametrize("case", ["float", "gray", "rgba", "size", "mask_dtype", "mask_shape", "tiny", "list"])
    def test_bad_inputs_raise(self, matchers, photo, name, case):
        q, r, mask = photo, photo.copy(), None
        if case == "float":
            q = photo.astype(np.float32) / 255
        elif case == "gray":
            q = photo[..., 0]
        elif case == "rgba":
            q = np.dstack([photo, photo[..., :1]])
        elif case == "size":
            r = photo[:-8]
        elif case == "mask_dtype":
            mask = np.ones((H, W), np.uint8)
        elif case == "mask_shape":
            mask = np.ones((H, W - 1), bool)
        elif case == "tiny":
            q, r = photo[:16, :16], photo[:16, :16]
        elif case == "list":
            q = photo.tolist()
        with pytest.raises(InvalidInputError):
            matchers[name].match(q, r, mask)


class TestWarp:
    @pytest.mark.parametrize("name", MATCHER_NAMES)
    def test_output_contract(self, matchers, photo, warped, name):
        m = matchers[name].match(photo, *warped)
        M = len(m)
        assert M >= 50
        assert m.uv_query.shape == (M, 2) and m.uv_render.shape == (M, 2) and m.scores.shape == (M,)
        assert m.uv_query.dtype == m.uv_render.dtype == m.scores.dtype == np.float32
        assert np.all(np.isfinite(m.uv_query)) and np.all(np.isfinite(m.uv_render))
        assert np.all((m.scores >= 0) & (m.scores <= 1))
        assert np.all(np.diff(m.scores) <= 0)  # best first
        for uv in (m.uv_query, m.uv_render):
            assert np.all((uv >= -0.5) & (uv < [W - 0.5, H - 0.5]))

    @pytest.mark.parametrize("name", MATCHER_NAMES)
    @pytest.mark.parametrize("kw", [{}, {"resize_max_px": 320}], ids=["full", "320px"])
    def test_recovers_homography(self, matchers, photo, warped, name, kw):
        matcher = matchers[name] if not kw else make_matcher(name, MatcherConfig(**kw))
        m = matcher.match(photo, *warped)
        e = warp_errors(m)
        assert len(m) >= 50, len(m)
        assert np.mean(e < 2.0) >= 0.9, (len(m), np.percentile(e, [50, 90]))

    @pytest.mark.parametrize("name, bound", [("sift", 0.9), ("orb", 0.8)])
    def test_without_lk_refinement(self, photo, warped, name, bound):
        # SIFT is sub-pixel by itself (measured 99% within 2 px); ORB keypoints sit on pyramid-level
        # pixels (measured 88%), so its raw bound is lower.
        m = make_matcher(name, MatcherConfig(refine_lk=False)).match(photo, *warped)
        assert len(m) >= 50
        assert np.mean(warp_errors(m) < 2.0) >= bound

    def test_lk_refinement_sharpens_xfeat(self, photo, warped):
        # XFeat places keypoints by 8×8 cells: repeatable to ~1.5 px only, which is why LK runs.
        raw = make_matcher("xfeat_mnn", MatcherConfig(refine_lk=False)).match(photo, *warped)
        fine = make_matcher("xfeat_mnn").match(photo, *warped)
        assert np.median(warp_errors(fine)) < 0.5 * np.median(warp_errors(raw))

    @pytest.mark.parametrize("stops", [-0.8, 0.8])
    def test_lk_holds_when_the_camera_is_exposed_otherwise(self, photo, warped, stops):
        """The query exposed ±0.8 stop from the render (in linear light, with clipping): raw LK
        loses most matches (its brightness constancy fails), LK after local contrast
        normalisation keeps them at the precision it has on equal exposures."""
        lin = (photo.astype(np.float64) / 255) ** 2.2 * 2.0**stops
        exposed = np.round(255 * np.clip(lin, 0, 1) ** (1 / 2.2)).astype(np.uint8)
        same = make_matcher("xfeat_mnn").match(photo, *warped)
        raw = make_matcher("xfeat_mnn", MatcherConfig(lk_contrast_px=0.0)).match(exposed, *warped)
        fine = make_matcher("xfeat_mnn").match(exposed, *warped)
        assert len(raw) < 0.5 * len(fine), (len(raw), len(fine))
        assert len(fine) >= 0.7 * len(same), (len(fine), len(same))
        assert np.median(warp_errors(fine)) < 1.25 * np.median(warp_errors(same)) + 0.05

    def test_local_contrast_ignores_an_affine_intensity_change(self, photo):
        g = cv2.cvtColor(photo, cv2.COLOR_RGB2GRAY)
        a = local_contrast(g, 8.0).astype(int)
        b = local_contrast(np.clip(0.6 * g.astype(float) + 30, 0, 255).astype(np.uint8), 8.0).astype(int)
        assert np.median(np.abs(a - b)) <= 3  # quantisation of the scaled image


class TestRenderMask:
    @pytest.mark.parametrize("name", MATCHER_NAMES)
    def test_no_render_points_where_masked(self, matchers, photo, warped, name):
        img, valid = warped
        cut = valid.copy()
        cut[:, : int(0.4 * W)] = False
        cut[150:330, 380:520] = False
        m = matchers[name].match(photo, img, cut)
        full = matchers[name].match(photo, img, valid)
        assert len(m) >= 20
        assert in_mask(m.uv_render, cut, H, W).all()  # no render point where the mask is False
        # without the cut, matches do land there: the test above can fail
        assert (~in_mask(full.uv_render, cut, H, W)).sum() >= 10
        assert np.mean(warp_errors(m) < 2.0) >= 0.9

    @pytest.mark.parametrize("name", MATCHER_NAMES)
    def test_all_masked_gives_nothing(self, matchers, photo, warped, name):
        m = matchers[name].match(photo, warped[0], np.zeros((H, W), bool))
        assert len(m) == 0 and m.uv_render.shape == (0, 2) and m.uv_render.dtype == np.float32


class TestFeatureless:
    @pytest.mark.parametrize("name", MATCHER_NAMES)
    @pytest.mark.parametrize("case", ["black", "grey", "one_blank"])
    def test_zero_matches(self, matchers, photo, name, case):
        blank = np.full((H, W, 3), 0 if case == "black" else 128, np.uint8)
        q = photo if case == "one_blank" else blank
        m = matchers[name].match(q, blank)
        assert len(m) == 0
        assert m.uv_query.shape == (0, 2) and m.scores.shape == (0,) and m.scores.dtype == np.float32


class TestICL:
    """Consecutive frames of a real sequence against ground-truth poses and depth."""

    @pytest.mark.parametrize("name", MATCHER_NAMES)
    @pytest.mark.parametrize("pair", [(0, 1), (100, 105)], ids=["0-1", "100-105"])
    def test_consistent_with_gt_pose(self, matchers, icl, name, pair):
        a, b = pair
        m = matchers[name].match(icl.load_rgb(a), icl.load_rgb(b))
        K = icl.camera.K
        depth = icl.load_depth(a)
        i = np.rint(m.uv_query[:, 1]).astype(int)
        j = np.rint(m.uv_query[:, 0]).astype(int)
        z = depth[i, j]
        ok = z > 0
        p_w = transform_points(icl[a].T_wc, unproject(K, m.uv_query[ok], z[ok]))
        uv_b, _ = project(K, transform_points(icl[b].T_cw, p_w))
        e = np.linalg.norm(uv_b - m.uv_render[ok], axis=1)
        assert ok.sum() >= 30, ok.sum()
        assert np.median(e) < 3.0, np.median(e)
        assert np.mean(e < 3.0) >= 0.8, np.mean(e < 3.0)


class TestXFeat:
    def test_top_k_defaults_per_matcher_and_config_overrides(self, matchers, photo):
        """MNN keeps 4096 keypoints by default (docs/RESULTS.md: about twice the PnP inliers of 1024
        at nearly the same cost), LighterGlue 1024 (its attention grows with top_k²); an explicit
        xfeat_top_k wins for every XFeat matcher."""
        from ride.reloc.matching.xfeat import XFEAT_LIGHTERGLUE_TOP_K, XFEAT_MNN_TOP_K

        assert (XFEAT_MNN_TOP_K, XFEAT_LIGHTERGLUE_TOP_K) == (4096, 1024)
        assert matchers["xfeat_mnn"].top_k == matchers["xfeat_mnn_torch"].top_k == XFEAT_MNN_TOP_K
        assert matchers["xfeat_lighterglue"].top_k == XFEAT_LIGHTERGLUE_TOP_K
        small = make_matcher("xfeat_mnn", MatcherConfig(xfeat_top_k=100))
        assert small.top_k == 100
        _, uv, desc = small._detect(photo, None, (H, W))
        _, uv_all, _ = matchers["xfeat_mnn"]._detect(photo, None, (H, W))
        assert len(uv) == len(desc) == 100 < len(uv_all)
        np.testing.assert_array_equal(uv, uv_all[:100])  # the same ranking, cut earlier

    def test_detect_matches_reference(self, matchers, photo):
        """The fast detector (cv2.dilate NMS, mask before top-k) against XFeat.detectAndCompute."""
        import torch

        m = matchers["xfeat_mnn_torch"]
        with torch.inference_mode():
            kp, uv, desc = m._detect(photo, None, (H, W))
            x = torch.from_numpy(np.ascontiguousarray(photo.transpose(2, 0, 1)))[None].float() / 255
            ref = m.xfeat.detectAndCompute(x, top_k=m.top_k)[0]
        assert len(kp) == len(ref["keypoints"]) == m.top_k
        ours = {tuple(p) for p in kp.numpy().astype(int).tolist()}
        theirs = {tuple(p) for p in ref["keypoints"].numpy().astype(int).tolist()}
        assert len(ours & theirs) >= 0.99 * len(theirs)  # only score ties at the cut may differ
        np.testing.assert_array_equal(uv, kp.numpy())  # full size: no coordinate change
        idx = {p: k for k, p in enumerate(map(tuple, ref["keypoints"].numpy().astype(int).tolist()))}
        common = [(k, idx[p]) for k, p in enumerate(map(tuple, kp.numpy().astype(int).tolist())) if p in idx]
        a, b = np.array(common).T
        np.testing.assert_allclose(desc.numpy()[a], ref["descriptors"].numpy()[b], atol=1e-5)

    def test_lighterglue_loads_local_weights_offline(self, monkeypatch):
        import torch

        from models.xfeat import XFeatLighterGlueMatcher
        from ride.reloc.matching.xfeat import weights_path

        def no_network(*args, **kwargs):
            raise AssertionError("network access while building a matcher")

        monkeypatch.setattr(socket.socket, "connect", no_network)
        m = XFeatLighterGlueMatcher(MatcherConfig())
        assert not m.lighterglue.training and not m.xfeat.net.training
        state = torch.load(weights_path("xfeat-lighterglue.pt"), map_location="cpu", weights_only=True)
        key = "transformers.0.self_attn.Wqkv.weight"
        torch.testing.assert_close(m.lighterglue.state_dict()[key], state["matcher." + key])

    def test_torch_threads_restored(self, photo, warped):
        import torch

        before = torch.get_num_threads()
        m = make_matcher("xfeat_mnn_torch", MatcherConfig(torch_threads=1))
        assert len(m.match(photo, *warped)) > 0
        assert torch.get_num_threads() == before
