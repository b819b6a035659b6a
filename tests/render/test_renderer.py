import numpy as np
import pytest

from ride.errors import ConfigError, InvalidInputError
from ride.geometry import look_at, make_K, make_pose, scale_intrinsics
from ride.render.gaussians import GaussianMap, rgb_to_sh_dc
from ride.render.ply import read_ply
from ride.render.reference import render_reference
from ride.render.renderer import RenderConfig, render
from ride.render.sh import sh_basis
from tests.shared_paths import shared_path

# Parity bounds: the fast path accumulates colour, depth and transmittance in float32 while the
# reference uses float64 (and a cumulative product); over ≤ a few hundred contributions per
# pixel that leaves ~1e-6 relative error, so 1e-4 absolute on [0, 1] colour/alpha and 1e-4
# relative on depth is generous but still catches any rule difference (which shows as ≥ 1/255).
TOL_RGB = 1e-4
TOL_ALPHA = 1e-4
TOL_DEPTH_REL = 1e-4


def random_scene(n, degree, seed):
    rng = np.random.default_rng(seed)
    k = (degree + 1) ** 2
    means = rng.uniform([-1.2, -0.9, -0.3], [1.2, 0.9, 3.5], size=(n, 3))  # some behind / near the camera
    scales = np.exp(rng.uniform(np.log(0.01), np.log(0.25), size=(n, 3)))
    sh = rng.normal(size=(n, k, 3)) * 0.4
    return GaussianMap(means, scales, rng.normal(size=(n, 4)), rng.uniform(0.02, 1.0, n), sh)


def assert_parity(a, b):
    np.testing.assert_allclose(a.rgb, b.rgb, atol=TOL_RGB)
    np.testing.assert_allclose(a.alpha, b.alpha, atol=TOL_ALPHA)
    both = (a.alpha > 1e-3) & (b.alpha > 1e-3)
    np.testing.assert_allclose(a.depth[both], b.depth[both], rtol=TOL_DEPTH_REL)


class TestParityWithReference:
    @pytest.mark.parametrize("degree", [0, 1, 2, 3])
    def test_random_scenes(self, degree):
        gmap = random_scene(300, degree, seed=degree)
        K = make_K(60.0, 62.0, 27.3, 19.8)
        T_cw = make_pose(np.eye(3), [0.05, -0.02, 0.1])
        fast = render(gmap, T_cw, K, 56, 41, background=(0.2, 0.3, 0.4))
        ref = render_reference(gmap, T_cw, K, 56, 41, background=(0.2, 0.3, 0.4))
        assert fast.alpha.max() > 0.9 and fast.n_visible > 100  # the scene is not trivially empty
        assert_parity(fast, ref)

    def test_real_trained_model(self):
        gmap = read_ply(shared_path("data", "fixtures", "gs_donut", "point_cloud.ply"))
        gmap = gmap.subset(np.arange(0, len(gmap), 7))
        T_cw = look_at([0.25, 0.0, 0.2], [0, 0, 0.02])
        K = scale_intrinsics(make_K(500, 500, 319.5, 239.5), 0.125)
        fast, ref = render(gmap, T_cw, K, 80, 60), render_reference(gmap, T_cw, K, 80, 60)
        assert (fast.alpha > 0.5).mean() > 0.1
        assert_parity(fast, ref)

    @pytest.mark.parametrize("tile", [4, 8, 32])
    def test_tile_size_does_not_change_the_image(self, tile):
        gmap = random_scene(400, 1, seed=7)
        K = make_K(70.0, 70.0, 40.0, 30.0)
        a = render(gmap, np.eye(4), K, 80, 61)
        b = render(gmap, np.eye(4), K, 80, 61, config=RenderConfig(tile_px=tile))
        # exact up to float32 rounding: the rasteriser works with centres relative to the tile
        # origin, which round differently per tile (~1e-7 relative, a few ulp after compositing)
        np.testing.assert_allclose(a.rgb, b.rgb, atol=1e-5)
        np.testing.assert_allclose(a.depth, b.depth, rtol=1e-5)


def single_gaussian(mean, sigma, opacity, rgb):
    return GaussianMap(
        np.array([mean]),
        np.full((1, 3), sigma),
        np.array([[1.0, 0, 0, 0]]),
        np.array([opacity]),
        rgb_to_sh_dc(np.array([rgb]))[:, None, :],
    )


class TestKnownValues:
    def test_single_gaussian_centre_pixel(self):
        g = single_gaussian([0, 0, 2.0], 0.05, 0.6, [0.8, 0.4, 0.2])
        K = make_K(100, 100, 15, 10)
        out = render(g, np.eye(4), K, 31, 21)
        # centre pixel (row 10, col 15): p = 0, alpha = opacity, colour premultiplied by alpha
        assert out.alpha[10, 15] == pytest.approx(0.6, abs=1e-6)
        np.testing.assert_allclose(out.rgb[10, 15], 0.6 * np.array([0.8, 0.4, 0.2]), atol=1e-6)
        assert out.depth[10, 15] == pytest.approx(2.0, abs=1e-6)
        # one pixel right: sigma_px² = (100·0.05/2)² + 0.3 = 6.55 → alpha = 0.6 exp(−1/(2·6.55))
        assert out.alpha[10, 16] == pytest.approx(0.6 * np.exp(-0.5 / 6.55), rel=1e-5)
        # far outside the 3σ ellipse nothing is drawn
        assert out.alpha[10, 0] == 0 and out.depth[10, 0] == 0

    def test_opacity_clamp_and_saturation(self):
        g = single_gaussian([0, 0, 2.0], 0.05, 1.0, [1, 1, 1])
        out = render(g, np.eye(4), make_K(100, 100, 15, 10), 31, 21)
        assert out.alpha.max() == pytest.approx(0.99, abs=1e-6)  # α_max

    def plane(self, z, rgb, n=41, extent=1.5):
        g = np.linspace(-extent, extent, n)
        xy = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
        m = len(xy)
        step = g[1] - g[0]
        return GaussianMap(
            np.c_[xy, np.full(m, z)],
            np.tile([step, step, 0.002], (m, 1)),
            np.tile([1.0, 0, 0, 0], (m, 1)),
            np.full(m, 0.95),
            rgb_to_sh_dc(np.tile(rgb, (m, 1)))[:, None, :],
        )

    def test_plane_depth_and_occlusion(self):
        near, far = self.plane(2.0, [1, 0, 0]), self.plane(3.0, [0, 0, 1])
        K = make_K(50, 50, 31.5, 23.5)
        out = render(GaussianMap.concat([far, near]), np.eye(4), K, 64, 48)
        assert out.alpha.min() > 0.999
        # the near plane is opaque: its depth and colour, not a blend with the far one
        np.testing.assert_allclose(out.depth, 2.0, atol=2e-3)
        assert out.rgb[..., 0].min() > 0.95 and out.rgb[..., 2].max() < 0.05

    def test_near_plane_culling(self):
        g = single_gaussian([0, 0, 0.15], 0.01, 0.9, [1, 1, 1])
        assert render(g, np.eye(4), make_K(100, 100, 15, 10), 31, 21).alpha.max() == 0
        on = render(g, np.eye(4), make_K(100, 100, 15, 10), 31, 21, config=RenderConfig(near_m=0.1))
        assert on.alpha.max() > 0.5

    def test_view_dependent_colour(self):
        # a degree-1 Gaussian seen from two sides takes the SH value at each viewing direction
        sh = np.zeros((1, 4, 3))
        sh[0, 3, :] = 0.5  # the −C1·x basis function
        g = GaussianMap(np.zeros((1, 3)), np.full((1, 3), 0.05), np.array([[1.0, 0, 0, 0]]), np.array([0.5]), sh)
        K = make_K(100, 100, 15, 10)
        for eye in ([-2.0, 0, 0], [2.0, 0, 0]):
            out = render(g, look_at(eye, [0, 0, 0]), K, 31, 21)
            d = -np.asarray(eye) / 2.0
            expect = max(0.0, float(sh_basis(d[None], 1)[0] @ sh[0, :, 0]) + 0.5)
            assert out.rgb[10, 15, 0] == pytest.approx(0.5 * expect, abs=1e-5)


class TestInputs:
    def test_bad_pose(self):
        T = np.eye(4)
        T[0, 1] = 0.3
        with pytest.raises(InvalidInputError, match="orthonormal"):
            render(random_scene(5, 0, 0), T, make_K(50, 50, 20, 20), 40, 40)

    def test_K_inconsistent_with_image(self):
        with pytest.raises(InvalidInputError, match="principal point"):
            render(random_scene(5, 0, 0), np.eye(4), make_K(525, 525, 319.5, 239.5), 64, 48)

    def test_bad_config(self):
        with pytest.raises(ConfigError, match="near_m"):
            RenderConfig(near_m=0)


class TestConcurrency:
    def test_kernels_release_the_gil(self):
        from ride.render import renderer

        for kernel in (renderer._project, renderer._depth_order, renderer._bin, renderer._rasterise):
            assert kernel.targetoptions.get("nogil") is True, kernel.__name__

    def test_two_threads_render_what_one_renders(self):
        """The kernels release the GIL (nogil), so two sessions' renders run at once in numba's
        threading layer; each gets the serial render byte for byte."""
        import threading

        import numba

        gmap = random_scene(3000, 2, seed=11)
        K = make_K(120.0, 120.0, 79.5, 59.5)
        poses = [make_pose(np.eye(3), [0.03 * k, -0.01 * k, 0.05]) for k in range(2)]
        serial = [render(gmap, T, K, 160, 120) for T in poses]
        assert numba.threading_layer() in ("omp", "tbb")  # workqueue is not safe for concurrent launches
        out: dict[int, list] = {0: [], 1: []}
        barrier = threading.Barrier(2)

        def worker(k):
            barrier.wait()
            for _ in range(6):
                out[k].append(render(gmap, poses[k], K, 160, 120))

        threads = [threading.Thread(target=worker, args=(k,)) for k in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        for k in range(2):
            assert len(out[k]) == 6
            for got in out[k]:
                for name in ("rgb", "depth", "alpha"):
                    assert getattr(got, name).tobytes() == getattr(serial[k], name).tobytes(), name
                assert got.n_visible == serial[k].n_visible
