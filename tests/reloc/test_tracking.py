"""ride.reloc.tracking: the pose between relocalizations, from anchors tracked into the frame.

Geometry (seed_points, warp_anchors) is checked exactly; tracking on real ICL frames (the real
XFeat matcher, the real renderer over a map built from the sequence) against ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from ride.errors import ConfigError
from ride.eval.reloc_eval import perturb_pose
from ride.geometry import pose_error
from ride.reloc import Anchors, LocalizerConfig, relocalize
from ride.reloc.matching import make_matcher
from ride.reloc.tracking import TrackingConfig, plan, seed_points, to_gray, track_anchors, warp_anchors
from tests.shared_paths import shared_path

K = np.array([[480.0, 0, 319.5], [0, 480.0, 239.5], [0, 0, 1]])


def _pose(yaw_deg: float, t) -> np.ndarray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T = np.eye(4)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    T[:3, 3] = t
    return T


def _project(T, p_w):
    p_c = p_w @ T[:3, :3].T + T[:3, 3]
    uv = p_c @ K.T
    return uv[:, :2] / uv[:, 2:], p_c[:, 2]


class TestGeometry:
    def test_seed_points_lie_on_their_rays_at_the_pose(self):
        rng = np.random.default_rng(0)
        T = _pose(10.0, [0.1, -0.2, 0.3])
        uv = rng.uniform([0, 0], [639, 479], (50, 2)).astype(np.float32)
        z = rng.uniform(0.5, 4.0, 50).astype(np.float32)
        p_w = rng.normal(size=(50, 3)).astype(np.float32)  # the map points: off the rays
        seeds = seed_points(Anchors(uv, z, np.ones(50, np.float32), p_w), T, K)
        uv2, z2 = _project(T, seeds.p_w.astype(np.float64))
        np.testing.assert_allclose(uv2, uv, atol=1e-3)  # float32 points: ~1e-4 px
        np.testing.assert_allclose(z2, z, rtol=1e-5)
        assert np.array_equal(seeds.uv, uv) and np.array_equal(seeds.z, z)

    def test_warp_projects_and_drops_what_leaves_the_frame(self):
        T0, T1 = _pose(0.0, [0, 0, 0]), _pose(3.0, [0.05, 0, 0])
        p_w = np.array([[0, 0, 2.0], [0.3, 0.1, 3.0], [5.0, 0, 1.0], [0, 0, -1.0]], np.float32)
        pts = Anchors(np.zeros((4, 2), np.float32), np.ones(4, np.float32), np.arange(4, dtype=np.float32), p_w)
        out = warp_anchors(pts, T1, K, 640, 480)
        uv, z = _project(T1, p_w[:2].astype(np.float64))
        assert len(out) == 2 and np.array_equal(out.score, [0, 1])  # off to the side, behind: dropped
        np.testing.assert_allclose(out.uv, uv, atol=1e-3)
        np.testing.assert_allclose(out.z, z, rtol=1e-6)
        assert len(warp_anchors(pts, T0, K, 640, 480)) == 2

    def test_plan(self):
        cfg = TrackingConfig(reloc_interval=4)
        assert plan(cfg, has_track=False, since_reloc=0) == "nothing tracked"
        assert [plan(cfg, has_track=True, since_reloc=k) for k in range(3)] == [None, None, None]
        assert "every 4" in plan(cfg, has_track=True, since_reloc=3)
        assert plan(TrackingConfig(enabled=False), has_track=True, since_reloc=0) == "tracking disabled"
        assert plan(TrackingConfig(reloc_interval=1), has_track=True, since_reloc=0) is not None

    @pytest.mark.parametrize(
        "kw, word",
        [
            ({"reloc_interval": 0}, "reloc_interval"),
            ({"min_inliers": 3}, "min_inliers"),
            ({"lk_window_px": 20}, "lk_window_px"),
            ({"min_kept": 1.5}, "min_kept"),
            ({"fb_max_px": 0}, "fb_max_px"),
        ],
    )
    def test_bad_config_names_the_key(self, kw, word):
        with pytest.raises(ConfigError, match=word):
            TrackingConfig(**kw)


@pytest.fixture(scope="module")
def icl(tmp_path_factory):
    from ride.data.sequence import Sequence
    from ride.render.mapping import build_map

    seq = Sequence(shared_path("data", "icl_livingroom1"))
    gmap = build_map(seq, every=10)
    return seq, gmap, make_matcher("xfeat_mnn")


def _reloc(seq, gmap, matcher, i):
    T_coarse = perturb_pose(seq[i].T_cw, 0.05, 2.0, np.random.default_rng([0, i]))
    res = relocalize(seq.load_rgb(i), T_coarse, gmap, seq.camera.K, matcher, LocalizerConfig(render_scale=0.6))
    assert res.ok, res.message
    return res


class TestOnRealFrames:
    @pytest.mark.parametrize("a, b", [(20, 22), (120, 126)])
    def test_tracked_pose_is_as_good_as_relocalization(self, icl, a, b):
        """Anchors of frame a, seeded on their rays, tracked into frame b: the tracked pose adds at
        most 1 cm / 0.3° to the error frame a's relocalization had (it continues that pose; the
        error is not refitted), and the warped anchors' depth agrees with the sensor's."""
        seq, gmap, matcher = icl
        res = _reloc(seq, gmap, matcher, a)
        seeds = seed_points(res.anchors, res.T_cw, seq.camera.K)
        T_coarse = perturb_pose(seq[b].T_cw, 0.05, 2.0, np.random.default_rng([0, b]))
        tr = track_anchors(
            to_gray(seq.load_rgb(a)),
            to_gray(seq.load_rgb(b)),
            seeds,
            len(seeds),
            res.T_cw,
            T_coarse,
            seq.camera.K,
            TrackingConfig(),
            max_jump_m=0.5,
            max_jump_deg=15.0,
        )
        assert tr.ok, tr.message
        dt, dr = pose_error(tr.T_cw, seq[b].T_cw)
        dt_a, dr_a = pose_error(res.T_cw, seq[a].T_cw)
        assert dt < dt_a + 0.01 and dr < dr_a + 0.3, (dt, dr, dt_a, dr_a, tr.message)
        assert len(tr.anchors) >= 0.4 * len(seeds)
        warped = warp_anchors(res.anchors, tr.T_cw, seq.camera.K, seq.camera.width, seq.camera.height)
        depth = seq.load_depth(b)
        u, v = np.round(warped.uv).astype(int).T
        ok = depth[v, u] > 0
        rel = np.abs(warped.z[ok] - depth[v, u][ok]) / depth[v, u][ok]
        assert ok.sum() > 50 and np.median(rel) < 0.03, np.median(rel)

    def test_tracking_holds_through_an_exposure_change(self, icl):
        """Frame b exposed 0.8 stop darker than frame a (linear light, clipped): tracked on raw
        intensities LK keeps few points, on standardised frames it tracks as on equal exposures."""
        seq, gmap, matcher = icl
        a, b = 120, 124
        res = _reloc(seq, gmap, matcher, a)
        seeds = seed_points(res.anchors, res.T_cw, seq.camera.K)
        T_coarse = perturb_pose(seq[b].T_cw, 0.05, 2.0, np.random.default_rng([0, b]))
        lin = (seq.load_rgb(b).astype(np.float64) / 255) ** 2.2 * 2.0**-0.8
        darker = np.round(255 * np.clip(lin, 0, 1) ** (1 / 2.2)).astype(np.uint8)

        def track(normalize: bool, img_b):
            return track_anchors(
                to_gray(seq.load_rgb(a), normalize),
                to_gray(img_b, normalize),
                seeds,
                len(seeds),
                res.T_cw,
                T_coarse,
                seq.camera.K,
                TrackingConfig(normalize=normalize),
                max_jump_m=0.5,
                max_jump_deg=15.0,
            )

        same, raw, norm = track(True, seq.load_rgb(b)), track(False, darker), track(True, darker)
        assert same.ok and norm.ok, (same.message, norm.message)
        assert len(norm.anchors) >= 0.9 * len(same.anchors), (len(norm.anchors), len(same.anchors))
        assert not raw.ok or len(raw.anchors) < 0.5 * len(norm.anchors), (raw.message, len(raw.anchors))
        dt, dr = pose_error(norm.T_cw, seq[b].T_cw)
        dt_s, dr_s = pose_error(same.T_cw, seq[b].T_cw)
        assert dt < dt_s + 0.005 and dr < dr_s + 0.1, (dt, dr, dt_s, dr_s)

    def test_to_gray_standardises_the_frame(self, icl):
        seq = icl[0]
        g = to_gray(seq.load_rgb(0), normalize=True).astype(np.float64)
        assert abs(g.mean() - 128) < 2 and abs(g.std() - 48) < 2
        half = (seq.load_rgb(0) // 2).astype(np.uint8)
        assert np.median(np.abs(to_gray(half, True).astype(int) - g)) <= 1

    def test_tracking_into_another_place_fails_with_the_reason(self, icl):
        seq, gmap, matcher = icl
        res = _reloc(seq, gmap, matcher, 20)
        seeds = seed_points(res.anchors, res.T_cw, seq.camera.K)
        tr = track_anchors(
            to_gray(seq.load_rgb(20)),
            to_gray(seq.load_rgb(200)),  # far along the route: the points are not there
            seeds,
            len(seeds),
            res.T_cw,
            seq[200].T_cw,
            seq.camera.K,
            TrackingConfig(),
            max_jump_m=0.5,
            max_jump_deg=15.0,
        )
        assert not tr.ok and len(tr.anchors) == 0
        assert any(w in tr.message for w in ("tracked", "inliers", "moved", "coarse", "constrained")), tr.message
