"""Tests of the procedural synthetic worlds (ride.synth) on tiny configurations.

Sizes: 64×48 images, 20k Gaussians (≈ 10 cm sample spacing), 5 frames. The depth bound is the
16-bit PNG quantisation, half a step of 1/5000 m.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict

import numpy as np
import pytest

from ride.data.sequence import Sequence
from ride.errors import ConfigError
from ride.geometry import invert_pose
from ride.render.ply import read_ply
from ride.render.renderer import render
from ride.synth import SynthConfig, build_scene, build_world, generate_sequence, render_frame, synth_map
from ride.synth.degrade import DegradeConfig
from ride.synth.generate import config_from_dict, write_sequence
from ride.synth.route import ROUTE_STYLES, RouteConfig, make_route
from ride.synth.textures import PHOTO_FILES, load_photo
from ride.synth.world import stream

TINY = dict(n_frames=5, width=64, height=48, fps=15.0, n_gaussians=20_000)
DEPTH_STEP_M = 1.0 / 5000.0


@pytest.fixture(scope="module")
def scene0():
    return build_scene(0, SynthConfig(**TINY))


@pytest.fixture(scope="module")
def folder0(tmp_path_factory):
    return generate_sequence(0, tmp_path_factory.mktemp("seed0"), progress=False, **TINY)


def _files(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


class TestDeterminism:
    def test_same_seed_gives_byte_identical_output(self, folder0, tmp_path):
        again = generate_sequence(0, tmp_path / "again", progress=False, **TINY)
        a, b = _files(folder0), _files(again)
        assert sorted(a) == sorted(b)
        assert len([k for k in a if k.startswith("rgb/")]) == TINY["n_frames"]
        for name in a:
            assert a[name] == b[name], name

    def test_different_seeds_differ(self, folder0, tmp_path):
        other = generate_sequence(1, tmp_path / "seed1", progress=False, **TINY)
        assert (folder0 / "map.ply").read_bytes() != (other / "map.ply").read_bytes()
        s0, s1 = Sequence(folder0), Sequence(other)
        assert not np.array_equal(s0.load_rgb(0), s1.load_rgb(0))
        assert not np.allclose(s0[0].T_wc, s1[0].T_wc)
        m0, m1 = (json.loads((f / "synth.json").read_text()) for f in (folder0, other))
        assert m0["room_m"] != m1["room_m"]


class TestWorld:
    @pytest.mark.parametrize("n", [20_000, 60_000])
    def test_gaussian_count_meets_the_target(self, n):
        world = build_world(3, n_gaussians=n)
        assert abs(len(world.gaussians) - n) <= 0.03 * n  # bisection on the exact count

    def test_layout_does_not_depend_on_the_count(self):
        a, b = build_world(2, n_gaussians=5_000), build_world(2, n_gaussians=20_000)
        assert a.layout.room_m == b.layout.room_m
        assert [o.centre_xy for o in a.layout.obstacles] == [o.centre_xy for o in b.layout.obstacles]
        assert a.spacing_m > 1.8 * b.spacing_m  # 4× fewer Gaussians → about 2× the spacing

    def test_gaussians_are_flat_opaque_and_textured(self, scene0):
        g = scene0.world.gaussians
        s = np.sort(g.scales, axis=1)
        assert np.all(s[:, 0] <= 0.002) and np.all(s[:, 1] >= 0.5 * scene0.world.spacing_m)
        assert np.all((g.opacities >= 0.9) & (g.opacities <= 0.99))
        X, Y, Z = scene0.world.layout.room_m
        assert np.all(g.means >= -1e-6) and np.all(g.means <= np.array([X, Y, Z]) + 1e-6)
        floor = g.means[:, 2] < 1e-6
        assert floor.sum() > 1000 and g.rgb_dc[floor].std(axis=0).mean() > 0.03  # not a flat colour

    def test_shipped_photos_load_without_network(self):
        for name in PHOTO_FILES:
            img = load_photo(name)
            assert img.ndim == 3 and img.shape[2] == 3 and min(img.shape[:2]) >= 100, name
            assert img.dtype == np.float32 and 0 <= img.min() and img.max() <= 1 and img.std() > 0.02, name

    def test_synth_map_camera_sees_the_room(self):
        gmap, T_cw = synth_map(4, 5_000)
        out = render(gmap, T_cw, SynthConfig(**TINY).K, 64, 48)
        assert (out.alpha > 0.5).mean() > 0.95
        assert np.median(out.depth[out.alpha > 0.5]) > 0.8


class TestRoute:
    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_speed_frame_rate_height_and_yaw_rate(self, seed):
        world = build_world(seed, n_gaussians=2_000)
        fps = 15.0
        r = make_route(world.layout, 300, fps, stream(seed, "route"))
        np.testing.assert_allclose(np.diff(r.timestamps_s), 1 / fps, atol=1e-9)
        speed = np.linalg.norm(np.diff(r.positions, axis=0), axis=1) * fps
        assert speed.min() >= 0.3 and speed.max() <= 1.0
        assert np.all((r.positions[:, 2] >= 1.0) & (r.positions[:, 2] <= 1.6))
        fwd = r.T_wc[:, :3, 2]
        yaw = np.unwrap(np.arctan2(fwd[:, 1], fwd[:, 0]))
        assert np.degrees(np.abs(np.diff(yaw))).max() * fps <= 61.0  # rate limit 60 °/s
        assert np.degrees(np.ptp(yaw)) > 45.0  # it turns
        pitch = np.degrees(np.arcsin(fwd[:, 2]))
        assert np.all((pitch > -20) & (pitch < 0))

    @pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
    def test_camera_stays_inside_with_clearance(self, seed):
        world = build_world(seed, n_gaussians=2_000)
        r = make_route(world.layout, 600, 15.0, stream(seed, "route"))  # 40 s, longer than any test route
        assert world.layout.clearance(r.positions[:, :2]).min() >= 0.5

    def test_shorter_route_is_a_prefix(self):
        world = build_world(0, n_gaussians=2_000)
        a = make_route(world.layout, 20, 15.0, stream(0, "route"))
        b = make_route(world.layout, 200, 15.0, stream(0, "route"))
        np.testing.assert_allclose(a.T_wc, b.T_wc[:20], atol=1e-9)

    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_a_head_mounted_route_is_faster_and_turns_quicker_and_stays_inside(self, seed):
        world = build_world(seed, n_gaussians=2_000)
        fps = 15.0
        robot = make_route(world.layout, 300, fps, stream(seed, "route"), ROUTE_STYLES["robot"])
        head = make_route(world.layout, 300, fps, stream(seed, "route"), ROUTE_STYLES["head"])
        speed = np.linalg.norm(np.diff(head.positions, axis=0), axis=1) * fps
        assert 0.8 <= np.median(speed) <= 1.7 and np.median(speed) > 1.5 * np.median(
            np.linalg.norm(np.diff(robot.positions, axis=0), axis=1) * fps
        )  # about 8 cm between frames at 15 Hz, as a walking person's head camera

        def yaw_rate(r):
            fwd = r.T_wc[:, :3, 2]
            return np.degrees(np.abs(np.diff(np.unwrap(np.arctan2(fwd[:, 1], fwd[:, 0]))))) * fps

        assert yaw_rate(head).max() <= 121.0 and np.percentile(yaw_rate(head), 90) > np.percentile(yaw_rate(robot), 90)
        assert world.layout.clearance(head.positions[:, :2]).min() >= 0.5
        with pytest.raises(ConfigError, match="unknown route style"):
            generate_sequence(0, "unused", route="drone")

    def test_bad_route_config_is_rejected(self):
        with pytest.raises(ConfigError):
            RouteConfig(speed_mps=(0.2, 0.5))  # below the lower speed bound
        with pytest.raises(ConfigError):
            SynthConfig(fps=60.0)


class TestMovingObjects:
    def test_seed0_has_a_mover_in_view_that_the_map_lacks(self, scene0, folder0):
        assert 1 <= len(scene0.movers) <= 3
        seq = Sequence(folder0)
        gmap = read_ply(folder0 / "map.ply")
        K, (W, H) = seq.camera.K, (seq.camera.width, seq.camera.height)
        seen = 0
        for k in range(len(seq)):
            T_cw, t = seq[k].T_cw, seq[k].timestamp
            obj = render(scene0.movers[0].gaussians_at(t), T_cw, K, W, H)
            mask = obj.alpha > 0.9
            if mask.sum() < 10:
                continue
            seen += 1
            depth_gt = seq.load_depth(k)
            depth_map = render(gmap, T_cw, K, W, H).depth
            # The object stands in front of the static surfaces, and the map only has those.
            closer = depth_gt[mask] < depth_map[mask] - 0.3
            assert closer.mean() > 0.9
            # Ground truth is the object's depth, up to blending with what lies behind at its rim.
            assert np.mean(np.abs(depth_gt[mask] - obj.depth[mask]) < 0.05) > 0.9
        assert seen >= 1

    def test_movers_move_smoothly_and_keep_off_furniture(self, scene0):
        t = np.arange(0, 20, 1 / 15)
        for m in scene0.movers:
            c = m.centre_xy(t)
            v = np.linalg.norm(np.diff(c, axis=0), axis=1) * 15
            assert v.max() < 1.5 and np.abs(np.diff(v)).max() * 15 < 3.0  # m/s, m/s²
            assert scene0.world.layout.clearance(c).min() >= m.radius_m


class TestDegradedMap:
    def test_holes_noise_colour_and_floaters(self, scene0):
        world, d = scene0.world.gaussians, scene0.degraded
        cfg = scene0.config.degrade
        assert len(d.holes) == cfg.n_holes and d.n_dropped > 0
        assert len(d.gmap) == len(world) - d.n_dropped + cfg.n_floaters
        kept = d.gmap.subset(np.arange(d.n_kept))
        for h in d.holes:
            # Shrunk by 5σ of the position noise, a hole holds no surviving world Gaussian.
            assert not h.contains(kept.means, shrink_m=5 * cfg.position_noise_m).any()
        inside = np.zeros(len(world), bool)
        for h in d.holes:
            inside |= h.contains(world.means)
        assert inside.sum() == d.n_dropped
        orig = world.subset(~inside)
        noise = (kept.means - orig.means).std()
        assert 0.6 * cfg.position_noise_m < noise < 1.4 * cfg.position_noise_m
        shift = np.abs(kept.rgb_dc - orig.rgb_dc).mean()
        assert 0.002 < shift < cfg.colour_gain + cfg.colour_offset
        floaters = d.gmap.subset(np.arange(d.n_kept, len(d.gmap)))
        X, Y, Z = scene0.world.layout.room_m
        g = cfg.floater_wall_gap_m
        assert len(floaters) == cfg.n_floaters
        assert np.all((floaters.means > g - 1e-6) & (floaters.means < np.array([X, Y, Z]) - g + 1e-6))

    def test_map_file_holds_the_degraded_map(self, scene0, folder0):
        gmap = read_ply(folder0 / "map.ply")
        assert len(gmap) == len(scene0.degraded.gmap)
        np.testing.assert_allclose(gmap.means, scene0.degraded.gmap.means, atol=1e-6)

    def test_bad_degrade_config_is_rejected(self):
        with pytest.raises(ConfigError):
            DegradeConfig(n_holes=-1)
        with pytest.raises(ConfigError):
            DegradeConfig(floater_opacity=(0.5, 1.5))


class TestWrittenSequence:
    def test_reads_back_and_depth_matches_a_render(self, scene0, folder0):
        seq = Sequence(folder0)
        assert len(seq) == TINY["n_frames"]
        np.testing.assert_allclose(seq.camera.K, scene0.config.K)
        for k in (0, len(seq) - 1):
            f = seq[k]
            np.testing.assert_allclose(f.T_wc, scene0.route.T_wc[k], atol=1e-6)
            out = render(scene0.gaussians_at(f.timestamp), f.T_cw, seq.camera.K, 64, 48)
            ref = np.where(out.alpha >= 0.5, out.depth, 0.0)
            got = seq.load_depth(k)
            both = (ref > 0) & (got > 0)
            assert (ref > 0).mean() > 0.95 and np.mean((ref > 0) == (got > 0)) > 0.99
            assert np.abs(got[both] - ref[both]).max() <= 0.5 * DEPTH_STEP_M + 1e-5

    def test_frames_are_covered(self, scene0):
        for k in range(scene0.config.n_frames):
            fr = render_frame(scene0, k)
            assert (fr.alpha > 0.5).mean() > 0.95
            assert fr.depth[fr.depth > 0].min() > 0.3  # no degenerate view into a surface

    def test_rgb_carries_sensor_effects(self, scene0, folder0):
        seq = Sequence(folder0)
        clean = render_frame(scene0, 2, sensor=False)
        rgb = seq.load_rgb(2).astype(np.float64)
        diff = np.abs(rgb - clean.rgb.astype(np.float64))
        assert 0.5 < diff.mean() < 25.0  # noise, blur, exposure: visible but small
        assert rgb.std() > 10.0

    def test_metadata_regenerates_the_scene(self, scene0, folder0):
        meta = json.loads((folder0 / "synth.json").read_text())
        assert meta["seed"] == 0 and meta["generator_version"]
        assert meta["world_gaussians"] == len(scene0.world.gaussians)
        assert meta["map_gaussians"] == len(read_ply(folder0 / "map.ply"))
        assert len(meta["moving_objects"]) == len(scene0.movers)
        cfg = config_from_dict(meta["config"])
        assert asdict(cfg) == asdict(scene0.config)
        again = build_scene(meta["seed"], cfg)
        np.testing.assert_array_equal(again.degraded.gmap.means, scene0.degraded.gmap.means)

    def test_unknown_config_key_is_rejected_with_a_hint(self):
        d = asdict(SynthConfig(**TINY))
        d["degrade"]["n_hole"] = 3
        del d["degrade"]["n_holes"]
        with pytest.raises(ConfigError, match="n_holes"):
            config_from_dict(d)

    def test_write_sequence_with_a_custom_config(self, tmp_path):
        cfg = SynthConfig(**{**TINY, "n_frames": 2}, degrade=DegradeConfig(n_holes=0, n_floaters=0))
        scene = build_scene(5, cfg)
        out = write_sequence(scene, tmp_path / "s5", progress=False)
        gmap = read_ply(out / "map.ply")
        assert len(gmap) == len(scene.world.gaussians)
        assert math.isclose(json.loads((out / "synth.json").read_text())["config"]["degrade"]["n_floaters"], 0)
        assert np.allclose(invert_pose(Sequence(out)[1].T_cw), scene.route.T_wc[1], atol=1e-6)
