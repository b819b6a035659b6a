"""Stress variants (ride/data/variants.py): geometry, depth and poses consistent with the source."""

import json
import subprocess
import sys
from dataclasses import asdict as _asdict

import numpy as np
import pytest

from ride.data.sequence import Camera, Sequence, SequenceWriter
from ride.data.variants import (
    VARIANT_FILE,
    Photometry,
    exposure_gains,
    fit_window,
    motion_blur,
    motion_flow,
    nearest_source_index,
    parse_aspect,
    source_pixel,
    write_variant,
)
from ride.errors import InvalidInputError
from ride.geometry import axis_angle_to_rotmat, make_pose, unproject

W, H, N = 64, 48, 9


@pytest.fixture(scope="module")
def src(tmp_path_factory) -> Sequence:
    """A 64×48 sequence with random RGB, smooth positive depth (a few holes) and random poses."""
    root = tmp_path_factory.mktemp("variants") / "src"
    cam = Camera(60.0, 61.0, 31.5, 23.5, W, H, 5000.0)
    w = SequenceWriter(root, cam)
    rng = np.random.default_rng(0)
    v, u = np.mgrid[0:H, 0:W]
    for i in range(N):
        d = (1.0 + 0.03 * u + 0.02 * v + 0.1 * i + rng.uniform(0, 0.01, (H, W))).astype(np.float32)
        d[rng.random((H, W)) < 0.02] = 0
        T_wc = make_pose(axis_angle_to_rotmat(rng.normal(size=3)), rng.normal(size=3))
        w.add(100.0 + i / 15, rng.integers(0, 255, (H, W, 3), dtype=np.uint8), d, T_wc)
    w.close()
    return Sequence(root)


def _record(path) -> dict:
    return json.loads((path / VARIANT_FILE).read_text())


def _check_geometry(src: Sequence, var: Sequence, record: dict, frame_pairs) -> None:
    """Every variant pixel unprojects with the variant's K to the point the source's K gives at
    the exactly corresponding source coordinates; its depth is the source depth at the nearest
    source pixel; and at that pixel the two points agree within half a source pixel."""
    Kv, Ks = var.camera.K, src.camera.K
    vv, uu = np.mgrid[0 : var.camera.height, 0 : var.camera.width]
    uv = np.stack([uu.ravel(), vv.ravel()], 1).astype(float)
    us, vs = source_pixel(record, uv[:, 0], uv[:, 1])
    z = np.full(len(uv), 2.0)
    np.testing.assert_allclose(unproject(Kv, uv, z), unproject(Ks, np.stack([us, vs], 1), z), atol=1e-9)
    for iv, is_ in frame_pairs:
        dv, ds = var.load_depth(iv), src.load_depth(is_)
        # the nearest source pixel: nearest in the window, then the window's offset
        win, sign = record["window"], {"crop": 1, "pad": -1, "none": 0}[record["window"]["fit"]]
        r = nearest_source_index(var.camera.height, win["height"])[vv.ravel()] + sign * win["y0"]
        c = nearest_source_index(var.camera.width, win["width"])[uu.ravel()] + sign * win["x0"]
        inside = (r >= 0) & (r < H) & (c >= 0) & (c < W)
        assert np.all(np.abs(r[inside] - vs[inside]) <= 0.5 + 1e-9) and np.all(
            np.abs(c[inside] - us[inside]) <= 0.5 + 1e-9
        )
        rows, cols = np.clip(r, 0, H - 1), np.clip(c, 0, W - 1)
        got, want = dv.ravel(), ds[rows, cols]
        np.testing.assert_array_equal(got[inside], want[inside])  # values copied, not interpolated
        assert np.all(got[~inside] == 0)  # padding is invalid depth
        ok = inside & (want > 0)
        pv = unproject(Kv, uv[ok], got[ok])
        ps = unproject(Ks, np.stack([cols[ok], rows[ok]], 1).astype(float), want[ok])
        tol = 0.5 * want[ok] / min(src.camera.fx, src.camera.fy) * np.sqrt(2) + 1e-9
        assert np.all(np.linalg.norm(pv - ps, axis=1) <= tol)


class TestWindow:
    def test_rules(self):
        assert parse_aspect("16:9") == pytest.approx(16 / 9) and parse_aspect(1.5) == 1.5
        # wider than 4:3: full width, rows cropped; narrower: full height, columns cropped
        assert fit_window(640, 480, "16:9") == fit_window(640, 480, "16:9", "crop")
        w = fit_window(640, 480, "16:9")
        assert (w.fit, w.x0, w.y0, w.width, w.height) == ("crop", 0, 60, 640, 360)
        w = fit_window(640, 480, "3:2")
        assert (w.x0, w.y0, w.width, w.height) == (0, 26, 640, 427)
        w = fit_window(640, 480, "1:1")
        assert (w.x0, w.y0, w.width, w.height) == (80, 0, 480, 480)
        w = fit_window(640, 480, "16:9", "pad")
        assert (w.fit, w.x0, w.y0, w.width, w.height) == ("pad", 106, 0, 853, 480)
        assert fit_window(640, 480, "4:3").fit == "none"
        for bad in ("x:3", "0:1", -1.0):
            with pytest.raises(InvalidInputError):
                parse_aspect(bad)

    def test_nearest_index(self):
        np.testing.assert_array_equal(nearest_source_index(4, 4), [0, 1, 2, 3])
        np.testing.assert_array_equal(nearest_source_index(2, 4), [0, 2])  # centres 0.5, 2.5: ties down
        np.testing.assert_array_equal(nearest_source_index(2, 6), [1, 4])


class TestVariants:
    def test_identity_copies(self, src, tmp_path):
        var = Sequence(write_variant(src, tmp_path / "v"))
        assert len(var) == N and var.camera == src.camera
        for i in (0, N - 1):
            np.testing.assert_array_equal(var.load_rgb(i), src.load_rgb(i))
            np.testing.assert_array_equal(var.load_depth(i), src.load_depth(i))

    @pytest.mark.parametrize("every", [2, 4, 16])
    def test_every(self, src, tmp_path, every):
        var = Sequence(write_variant(src, tmp_path / "v", every=every))
        kept = list(range(0, N, every))
        assert len(var) == len(kept) == _record(tmp_path / "v")["n_frames"]
        for iv, is_ in enumerate(kept):
            assert var[iv].timestamp == pytest.approx(src[is_].timestamp, abs=1e-6)
            np.testing.assert_allclose(var[iv].T_wc, src[is_].T_wc, atol=1e-6)

    @pytest.mark.parametrize(
        "aspect,fit,scale",
        [("16:9", "crop", 1.0), ("3:2", "crop", 1.0), ("1:1", "crop", 1.0), ("16:9", "pad", 1.0),
         (None, "crop", 0.5), (None, "crop", 0.37), ("16:9", "crop", 0.5), ("3:2", "pad", 0.6)],
    )  # fmt: skip
    def test_geometry(self, src, tmp_path, aspect, fit, scale):
        out = write_variant(src, tmp_path / "v", every=3, aspect=aspect, fit=fit, scale=scale)
        var, record = Sequence(out), _record(out)
        assert len(var) == 3
        if aspect is not None:
            w, h = var.camera.width, var.camera.height  # within the rounding of a small image
            assert w / h == pytest.approx(parse_aspect(aspect), rel=2 / min(w, h))
        assert var.load_rgb(0).shape == (var.camera.height, var.camera.width, 3)
        _check_geometry(src, var, record, [(0, 0), (2, 6)])
        np.testing.assert_allclose(var[1].T_wc, src[3].T_wc, atol=1e-6)

    def test_cache_and_rewrite(self, src, tmp_path):
        out = write_variant(src, tmp_path / "v", every=2)
        stamp = (out / "rgb.txt").stat().st_mtime_ns
        write_variant(src, out, every=2)  # same record: nothing written
        assert (out / "rgb.txt").stat().st_mtime_ns == stamp
        write_variant(src, out, every=4)  # another spec: rewritten
        assert len(Sequence(out)) == len(range(0, N, 4))

    def test_bad_args(self, src, tmp_path):
        for kw in ({"every": 0}, {"scale": 1.5}, {"scale": 0}, {"fit": "stretch"}, {"aspect": "a:b"}):
            with pytest.raises(InvalidInputError):
                write_variant(src, tmp_path / "v", **kw)


def test_ride_eval_on_a_variant(tmp_path):
    """`ride eval` (reloc anchors, the served path) runs on a cropped, subsampled, downscaled
    variant of a tiny synthetic world, with the world's own map."""
    from ride.synth import generate_sequence

    root = generate_sequence(
        3, tmp_path / "world", n_frames=6, width=160, height=120, n_gaussians=20_000, progress=False
    )
    var = write_variant(root, tmp_path / "var", every=2, aspect="16:9", scale=0.8)
    assert Sequence(var).camera.width == 128 and Sequence(var).camera.height == 72
    out = tmp_path / "eval.json"
    cmd = [sys.executable, "-m", "ride.cli", "eval", str(var), "--map", str(root / "map.ply"), "--anchors", "reloc"]
    cmd += ["--prior", "map", "--threads", "1", "--quiet", "--json", str(out)]
    subprocess.run(cmd, check=True, capture_output=True, timeout=600)
    res = json.loads(out.read_text())
    assert res["config"]["n_frames"] == 3
    for name in ("ride", "robust_scale_spatial"):
        m = res["methods"][name]
        assert m["frames_scored"] == 3 and m["abs_rel"] is not None and m["delta1"] is not None


# ---- another camera: motion blur, exposure drift, noise, JPEG ---------------------------------


def test_motion_flow_of_a_sideways_step_is_the_stereo_disparity():
    """A camera moved by b along its own x sees a point at depth z shift by −fx b / z (pixels)."""
    K = np.array([[60.0, 0, 31.5], [0, 61.0, 23.5], [0, 0, 1]])
    depth = np.full((H, W), 2.0, np.float32)
    depth[10:20, 10:20] = 4.0
    depth[0, 0] = 0.0  # no depth: takes the median motion
    T_a, T_b = np.eye(4), make_pose(np.eye(3), np.array([0.1, 0.0, 0.0]))
    flow = motion_flow(depth, K, T_a, T_b)
    np.testing.assert_allclose(flow[30, 40], [-60.0 * 0.1 / 2.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(flow[15, 15], [-60.0 * 0.1 / 4.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(flow[0, 0], [-3.0, 0.0], atol=1e-5)


def test_motion_blur_smears_along_the_motion_only():
    """A vertical edge blurred by a horizontal motion spreads across columns and keeps every row
    the same; a zero exposure leaves the image as it is."""
    img = np.zeros((H, W, 3), np.uint8)
    img[:, W // 2 :] = 200
    flow = np.zeros((H, W, 2), np.float32)
    flow[..., 0] = 20.0
    assert motion_blur(img, flow, 0.0) is img
    out = motion_blur(img, flow, 0.5)  # a 10 px streak
    row = out[H // 2, :, 0].astype(int)
    assert (out == out[:1]).all()  # rows identical
    assert 0 < row[W // 2 - 3] < row[W // 2 + 3] < 200  # the edge ramps over the streak
    assert row[0] == 0 and row[-1] == 200  # far from it, unchanged
    assert np.all(np.diff(row) >= 0)


def test_photometry_is_seeded_per_source_frame(src, tmp_path):
    """A subsampled variant's frames are the full variant's frames (same blur, gain and noise
    draws), the gain walk stays within its bound, and another seed gives other noise."""
    photo = Photometry(
        exposure_s=0.02, gain_step_stops=0.5, gain_max_stops=0.7, read_noise=4, shot_noise=1, jpeg_quality=80
    )
    full = Sequence(write_variant(src, tmp_path / "full", photometry=photo))
    every3 = Sequence(write_variant(src, tmp_path / "e3", every=3, photometry=photo))
    for k in range(len(every3)):
        np.testing.assert_array_equal(every3.load_rgb(k), full.load_rgb(3 * k))
        np.testing.assert_array_equal(every3.load_depth(k), src.load_depth(3 * k))
    assert np.abs(full.load_rgb(4).astype(int) - src.load_rgb(4).astype(int)).mean() > 2
    g = exposure_gains(200, photo)
    assert g[0] == 0 and np.abs(g).max() <= 0.7 + 1e-12 and np.abs(g).max() > 0.3
    other = Sequence(write_variant(src, tmp_path / "s1", photometry={**_asdict(photo), "seed": 1}))
    assert not np.array_equal(other.load_rgb(4), full.load_rgb(4))
    assert _record(tmp_path / "full")["spec"]["photometry"]["exposure_s"] == 0.02
    assert "photometry" not in _record(write_variant(src, tmp_path / "plain"))["spec"]


def test_photometry_errors_name_the_field(src, tmp_path):
    with pytest.raises(InvalidInputError, match="photometry preset must be one of"):
        write_variant(src, tmp_path / "a", photometry="phone")
    with pytest.raises(InvalidInputError, match="photometry.exposure_s"):
        write_variant(src, tmp_path / "b", photometry={"exposure_s": -1})
    with pytest.raises(InvalidInputError, match=r"unknown fields \['iso'\]"):
        write_variant(src, tmp_path / "c", photometry={"iso": 800})
    assert not (tmp_path / "a").exists()
