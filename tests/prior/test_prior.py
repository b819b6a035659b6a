"""Prior backends (ride.prior): Eq. 3 on hand-made inputs, spec parsing, strict sidecars, the
ONNX backend on tiny graphs built here (stateless and stateful), FastDepth on real ICL frames,
the map prior on a synthetic frame and the simulated prior's error model."""

import json
import shutil

import cv2
import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper  # noqa: E402

from ride.errors import ConfigError, InvalidInputError, ModelUnavailableError  # noqa: E402
from ride.geometry import invert_pose  # noqa: E402
from ride.prior import FrameContext, PriorBackend, PriorState, apply_floor, make_prior  # noqa: E402
from ride.prior.onnx_prior import SIDECAR_DIR, parse_sidecar, upsample_bilinear  # noqa: E402
from ride.prior.simulated import SimulatedPriorConfig, fill_holes_nearest  # noqa: E402
from ride.render.renderer import render  # noqa: E402
from ride.synth import SynthConfig, build_scene, render_frame  # noqa: E402
from tests.shared_paths import shared_path  # noqa: E402

FASTDEPTH = ("models", "fastdepth", "fastdepth_224.onnx")
ICL = ("data", "icl_livingroom1")
ICL_FRAMES = np.linspace(0, 210, 10).astype(int)  # 10 frames spread over the 211-frame route


def ranks(x: np.ndarray) -> np.ndarray:
    return np.argsort(np.argsort(x)).astype(np.float64)


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(ranks(a), ranks(b))[0, 1])


def scaled_absrel(prior: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """(AbsRel after a per-frame median scale to GT, that scale) over mask ∧ GT in 0.3-20 m."""
    m = mask & (gt > 0.3) & (gt < 20.0)
    p, g = prior[m].astype(np.float64), gt[m].astype(np.float64)
    s = float(np.median(g / p))
    return float(np.mean(np.abs(p * s - g) / g)), s


def gradient_image(H=16, W=16) -> np.ndarray:
    """uint8 [H, W, 3] with distinct values: red ramps along x, green along y."""
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = np.linspace(20, 235, W).astype(np.uint8)[None, :]
    img[..., 1] = np.linspace(40, 200, H).astype(np.uint8)[:, None]
    img[..., 2] = 128
    return img


# ---------------------------------------------------------------- tiny ONNX graphs


def save_model(graph, path):
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)], ir_version=8)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def mean_graph(layout="nchw", size=16, offset=0.25):
    """out [1, 1, h, w] (or [1, h, w, 1]) = channel mean of the input + offset."""
    shape = [1, 3, size, size] if layout == "nchw" else [1, size, size, 3]
    axis = 1 if layout == "nchw" else 3
    out_shape = [1, 1, size, size] if layout == "nchw" else [1, size, size, 1]
    nodes = [
        helper.make_node("ReduceMean", ["x"], ["m"], axes=[axis], keepdims=1),
        helper.make_node("Add", ["m", "off"], ["y"]),
    ]
    return helper.make_graph(
        nodes,
        "mean",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, shape)],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, out_shape)],
        [helper.make_tensor("off", TensorProto.FLOAT, [], [offset])],
    )


def stateful_graph(size=16):
    """y = channel mean of x + mean(cache); cache_out = cache + 1 (cache [1, 4])."""
    nodes = [
        helper.make_node("ReduceMean", ["x"], ["m"], axes=[1], keepdims=1),
        helper.make_node("ReduceMean", ["cache"], ["c"], keepdims=0),
        helper.make_node("Add", ["m", "c"], ["y"]),
        helper.make_node("Add", ["cache", "one"], ["cache_out"]),
    ]
    return helper.make_graph(
        nodes,
        "stateful",
        [
            helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, size, size]),
            helper.make_tensor_value_info("cache", TensorProto.FLOAT, [1, 4]),
        ],
        [
            helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 1, size, size]),
            helper.make_tensor_value_info("cache_out", TensorProto.FLOAT, [1, 4]),
        ],
        [helper.make_tensor("one", TensorProto.FLOAT, [], [1.0])],
    )


def sidecar_dict(**over):
    d = {
        "format_version": 1,
        "input_name": "x",
        "output_name": "y",
        "input_size": [16, 16],
        "layout": "nchw",
        "mean": [0.0, 0.0, 0.0],
        "std": [1.0, 1.0, 1.0],
        "output": "inverse_depth",
    }
    d.update(over)
    return d


def write_model(tmp_path, graph, name="tiny.onnx", **sidecar):
    path = save_model(graph, tmp_path / name)
    (tmp_path / (name + ".json")).write_text(json.dumps(sidecar_dict(**sidecar)))
    return path


# ---------------------------------------------------------------- Eq. 3


class TestApplyFloor:
    def test_known_quantile_floor_and_reciprocal(self):
        # 1..1001 shuffled: numpy's linear Q_0.001 = 1 + 0.001 · 1000 = 2 exactly
        r = np.random.default_rng(0).permutation(np.arange(1, 1002, dtype=np.float32))
        r = np.concatenate([r, [np.nan] * 7]).reshape(8, 126)  # NaN padding: not in the quantile
        raw, prior, floor, zeta = apply_floor(r)
        assert zeta == pytest.approx(2.0)
        np.testing.assert_array_equal(floor, ~(r > 2.0))  # 1, 2 (R > ζ is strict) and the NaNs
        assert floor.sum() == 2 + 7
        np.testing.assert_allclose(prior[~floor], 1.0 / r[~floor], rtol=1e-7)
        np.testing.assert_allclose(prior[floor], 0.5, rtol=1e-7)
        assert np.isfinite(raw).all() and (raw[np.isnan(r)] == 0).all()
        assert prior.dtype == np.float32 and raw.dtype == np.float32 and floor.dtype == np.bool_

    def test_non_finite_and_non_positive_are_floor_and_ignored_by_quantile(self):
        r = np.arange(1, 1002, dtype=np.float64)
        bad = np.array([np.nan, np.inf, -np.inf, 0.0, -3.0, -1e9])
        raw, prior, floor, zeta = apply_floor(np.concatenate([r, bad]).reshape(1, -1))
        assert zeta == pytest.approx(2.0)  # the same ζ as without the bad values
        assert floor[0, -6:].all() and floor.sum() == 2 + 6
        np.testing.assert_allclose(prior[0, -6:], 0.5)
        np.testing.assert_array_equal(raw[0, -6:], 0.0)  # raw says invalid as 0, never NaN
        assert np.isfinite(prior).all() and np.isfinite(raw).all() and (prior > 0).all()

    @pytest.mark.parametrize("fill", [np.nan, 0.0, -1.0, np.inf])
    def test_all_invalid_frame_is_all_floor_with_unit_prior(self, fill):
        raw, prior, floor, zeta = apply_floor(np.full((4, 5), fill))
        assert zeta == 1.0 and floor.all()
        np.testing.assert_array_equal(prior, 1.0)
        np.testing.assert_array_equal(raw, 0.0)

    def test_constant_frame_is_all_floor(self):
        # ζ equals the constant and v needs R > ζ: the whole frame is floor, P = 1/ζ
        _, prior, floor, zeta = apply_floor(np.full((3, 3), 4.0))
        assert zeta == 4.0 and floor.all()
        np.testing.assert_allclose(prior, 0.25)

    def test_rejects_non_2d(self):
        with pytest.raises(InvalidInputError, match=r"\[H, W\]"):
            apply_floor(np.ones((2, 3, 4)))


# ---------------------------------------------------------------- specs


class TestMakePrior:
    def test_unknown_scheme_suggests(self):
        with pytest.raises(ConfigError, match="did you mean 'onnx'"):
            make_prior("onxx:/x.onnx")
        with pytest.raises(ConfigError, match="did you mean 'simulated'"):
            make_prior("simulate")

    def test_bad_arguments(self):
        with pytest.raises(ConfigError, match="takes no argument"):
            make_prior("map:3")
        with pytest.raises(ConfigError, match="integer"):
            make_prior("simulated:abc")
        with pytest.raises(ConfigError, match="model path"):
            make_prior("onnx:")
        with pytest.raises(ConfigError, match="non-empty"):
            make_prior("  ")

    def test_unknown_option_suggests(self):
        with pytest.raises(ConfigError, match="did you mean 'providers'"):
            make_prior("onnx:/x.onnx", provider=["CPUExecutionProvider"])
        with pytest.raises(ConfigError, match="'seed'"):
            make_prior("simulated", seed=3)

    def test_names_and_kinds(self):
        sim, mp = make_prior("simulated:7"), make_prior("map")
        assert (sim.name, sim.kind, sim.init_state()) == ("simulated:7", "simulated", None)
        assert (mp.name, mp.kind, mp.init_state()) == ("map", "map", None)
        assert make_prior("simulated").name == "simulated:0"
        assert isinstance(sim, PriorBackend) and isinstance(mp, PriorBackend)


# ---------------------------------------------------------------- sidecars


class TestSidecar:
    def test_valid(self):
        sc = parse_sidecar(sidecar_dict())
        assert sc.input_size == (16, 16) and sc.net_size(480, 640) == (16, 16) and sc.state == ()

    def test_unknown_key_with_suggestion(self):
        with pytest.raises(ConfigError, match=r"unknown key 'input_nmae'.*did you mean 'input_name'"):
            parse_sidecar({**sidecar_dict(), "input_nmae": "x"})

    def test_missing_key_is_named(self):
        d = sidecar_dict()
        del d["output"]
        with pytest.raises(ConfigError, match="missing required key.*'output'"):
            parse_sidecar(d)

    def test_wrong_layout_value(self):
        with pytest.raises(ConfigError, match=r"'layout' must be one of .*got 'nhcw'.*did you mean"):
            parse_sidecar(sidecar_dict(layout="nhcw"))

    @pytest.mark.parametrize(
        "over, key",
        [
            (dict(output="metres"), "'output'"),
            (dict(std=[1.0, 0.0, 1.0]), "'std'"),
            (dict(mean=[0.5, 0.5]), "'mean'"),
            (dict(input_size=[16]), "'input_size'"),
            (dict(input_size="dynamic"), "'multiple_of'"),
            (dict(multiple_of=14), "'multiple_of'"),
            (dict(format_version=2), "'format_version'"),
            (dict(sha256="abc"), "'sha256'"),
            (dict(state_inputs=[{"name": "c", "shape": [1]}]), "pair up"),
            (dict(state_inputs=[{"name": "c", "shap": [1]}], state_outputs=["d"]), "did you mean 'shape'"),
            (dict(state_inputs=[{"name": "c", "shape": [0]}], state_outputs=["d"]), "shape"),
        ],
    )
    def test_bad_values_name_the_key(self, over, key):
        with pytest.raises(ConfigError, match=key):
            parse_sidecar(sidecar_dict(**over), "probe.json")

    def test_dynamic_size(self):
        sc = parse_sidecar(sidecar_dict(input_size="dynamic", multiple_of=14, long_side=518))
        assert sc.net_size(480, 640) == (392, 518)  # 480 · 518/640 = 388.5 → 392 (28 · 14)
        sc = parse_sidecar(sidecar_dict(input_size="dynamic", multiple_of=32))
        assert sc.net_size(480, 640) == (480, 640)

    def test_bad_json_file(self, tmp_path):
        save_model(mean_graph(), tmp_path / "m.onnx")
        (tmp_path / "m.onnx.json").write_text("{not json")
        with pytest.raises(ConfigError, match="not valid JSON"):
            make_prior(f"onnx:{tmp_path / 'm.onnx'}")


# ---------------------------------------------------------------- ONNX backend


class TestOnnxPrior:
    def test_missing_model_names_path(self, tmp_path):
        p = tmp_path / "nope" / "vda_small.onnx"
        with pytest.raises(ModelUnavailableError, match=str(p)):
            make_prior(f"onnx:{p}")

    def test_missing_sidecar_lists_lookups(self, tmp_path):
        p = save_model(mean_graph(), tmp_path / "lonely.onnx")
        with pytest.raises(ConfigError, match="lonely.onnx.json"):
            make_prior(f"onnx:{p}")

    def test_missing_provider_is_an_error_not_a_fallback(self, tmp_path):
        p = write_model(tmp_path, mean_graph())
        with pytest.raises(ModelUnavailableError, match="NopeExecutionProvider"):
            make_prior(f"onnx:{p}", providers=["NopeExecutionProvider"])
        with pytest.raises(ConfigError, match="intra_op_threads"):
            make_prior(f"onnx:{p}", intra_op_threads=-1)

    def test_corrupt_model_file(self, tmp_path):
        p = tmp_path / "broken.onnx"
        p.write_bytes(b"not a protobuf")
        (tmp_path / "broken.onnx.json").write_text(json.dumps(sidecar_dict()))
        with pytest.raises(ModelUnavailableError, match="broken.onnx"):
            make_prior(f"onnx:{p}")

    def test_sidecar_names_must_match_graph(self, tmp_path):
        p = write_model(tmp_path, mean_graph(), output_name="depth")
        with pytest.raises(ConfigError, match="no output 'depth'"):
            make_prior(f"onnx:{p}")

    @pytest.mark.parametrize("layout", ["nchw", "nhwc"])
    def test_normalisation_and_layout(self, tmp_path, layout):
        mean, std = [0.1, 0.2, 0.3], [0.5, 0.25, 2.0]
        p = write_model(tmp_path, mean_graph(layout), layout=layout, mean=mean, std=std)
        prior = make_prior(f"onnx:{p}", intra_op_threads=1)
        img = gradient_image()
        out, state = prior.run(img, None)
        x = (img / 255.0 - np.array(mean)) / np.array(std)
        expect = x.mean(axis=2) + 0.25
        good = ~out.floor_mask
        np.testing.assert_allclose(out.raw[good], expect[good], rtol=1e-5)
        assert state is None and prior.kind == "learned" and not out.simulated and out.features is None
        assert prior.name == "onnx:tiny"

    def test_depth_output_becomes_inverse_depth(self, tmp_path):
        p = write_model(tmp_path, mean_graph(offset=0.5), output="depth")
        img = gradient_image()
        out, _ = make_prior(f"onnx:{p}").run(img, None)
        expect = 1.0 / ((img / 255.0).mean(axis=2) + 0.5)
        good = ~out.floor_mask
        assert good.mean() > 0.98
        np.testing.assert_allclose(out.raw[good], expect[good], rtol=1e-5)
        np.testing.assert_allclose(out.prior[good], 1.0 / expect[good], rtol=1e-5)

    def test_non_positive_depth_is_invalid(self, tmp_path):
        # depth = channel mean − 0.5: the dark half of the image predicts d ≤ 0 → floor, finite P
        p = write_model(tmp_path, mean_graph(offset=-0.5), output="depth")
        img = gradient_image(32, 32)
        img[:, :16] = 10  # mean ≈ 0.04 → d < 0
        img[:, 16:] = 250
        img[:, 16:, 0] = np.linspace(200, 255, 16).astype(np.uint8)
        out, _ = make_prior(f"onnx:{p}").run(img, None)
        assert out.floor_mask[:, :14].all() and not out.floor_mask[:, 18:].all()
        assert np.isfinite(out.prior).all() and (out.prior > 0).all()
        np.testing.assert_array_equal(out.raw[:, :14], 0.0)

    def test_upsampled_to_image_resolution(self, tmp_path):
        p = write_model(tmp_path, mean_graph())
        prior = make_prior(f"onnx:{p}")
        img = gradient_image(48, 64)
        out, _ = prior.run(img, None)
        assert out.raw.shape == out.prior.shape == out.floor_mask.shape == (48, 64)
        assert out.raw.dtype == np.float32

    def test_upsample_uses_pixel_centres(self):
        # 4 → 8 px: u = (u' + 0.5) / 2 − 0.5, so columns 1, 2 sample u = 0.25, 0.75; borders clamp
        x = np.tile(np.arange(4, dtype=np.float32), (4, 1))
        up, ok = upsample_bilinear(x, np.ones_like(x, bool), 8, 8)
        np.testing.assert_allclose(up[0], [0, 0.25, 0.75, 1.25, 1.75, 2.25, 2.75, 3], atol=1e-6)
        assert ok.all()

    def test_upsample_keeps_invalid_out(self):
        x = np.full((4, 4), 2.0, np.float32)
        valid = np.ones((4, 4), bool)
        valid[:, :2] = False
        x[~valid] = 1e6  # would bleed in if not masked
        up, ok = upsample_bilinear(x, valid, 8, 8)
        np.testing.assert_allclose(up[ok], 2.0, rtol=1e-6)
        assert not ok[:, :3].any() and ok[:, 5:].all()
        np.testing.assert_array_equal(up[~ok], 0.0)

    def test_bad_image_raises(self, tmp_path):
        prior = make_prior(f"onnx:{write_model(tmp_path, mean_graph())}")
        for bad in (
            np.zeros((16, 16, 3), np.float32),
            np.zeros((16, 16), np.uint8),
            np.zeros((8, 8, 3), np.uint8),
            [[0, 0, 0]],
        ):
            with pytest.raises(InvalidInputError):
                prior.run(bad, None)
        with pytest.raises(InvalidInputError, match="stateless"):
            prior.run(gradient_image(), PriorState({}))


class TestStatefulOnnx:
    @pytest.fixture
    def prior(self, tmp_path):
        p = write_model(
            tmp_path, stateful_graph(), state_inputs=[{"name": "cache", "shape": [1, 4]}], state_outputs=["cache_out"]
        )
        return make_prior(f"onnx:{p}")

    def test_state_is_carried_and_reset(self, prior):
        img = gradient_image()
        base = (img / 255.0).mean(axis=2)
        state = prior.init_state()
        np.testing.assert_array_equal(state.tensors["cache"], np.zeros((1, 4), np.float32))
        for k in range(3):
            out, state = prior.run(img, state)
            good = ~out.floor_mask
            np.testing.assert_allclose(out.raw[good], base[good] + k, rtol=1e-5)
            np.testing.assert_array_equal(state.tensors["cache"], np.full((1, 4), k + 1.0, np.float32))
        out, _ = prior.run(img, prior.init_state())  # a new route starts from zeros again
        np.testing.assert_allclose(out.raw[~out.floor_mask], base[~out.floor_mask], rtol=1e-5)

    def test_state_round_trips_through_bytes(self, prior):
        _, state = prior.run(gradient_image(), prior.init_state())
        again = PriorState.from_bytes(state.to_bytes())
        np.testing.assert_array_equal(again.tensors["cache"], state.tensors["cache"])
        out_a, _ = prior.run(gradient_image(), state)
        out_b, _ = prior.run(gradient_image(), again)
        np.testing.assert_array_equal(out_a.raw, out_b.raw)
        with pytest.raises(InvalidInputError):
            PriorState.from_bytes(b"garbage")

    def test_bad_state_raises(self, prior):
        with pytest.raises(InvalidInputError, match="init_state"):
            prior.run(gradient_image(), None)
        with pytest.raises(InvalidInputError, match="cache"):
            prior.run(gradient_image(), PriorState({"cache": np.zeros((1, 5), np.float32)}))
        with pytest.raises(InvalidInputError, match="does not declare"):
            prior.run(
                gradient_image(), PriorState({"cache": np.zeros((1, 4), np.float32), "extra": np.zeros(1, np.float32)})
            )

    def test_declared_state_shape_must_match_graph(self, tmp_path):
        p = write_model(
            tmp_path, stateful_graph(), state_inputs=[{"name": "cache", "shape": [1, 3]}], state_outputs=["cache_out"]
        )
        with pytest.raises(ConfigError, match="cache"):
            make_prior(f"onnx:{p}")

    def test_undeclared_graph_input(self, tmp_path):
        p = write_model(tmp_path, stateful_graph())
        with pytest.raises(ConfigError, match=r"\['cache'\] are not declared"):
            make_prior(f"onnx:{p}")


# ---------------------------------------------------------------- FastDepth on ICL


@pytest.fixture(scope="module")
def icl():
    from ride.data.sequence import Sequence

    seq = Sequence(shared_path(*ICL))
    return [(seq.load_rgb(int(i)), seq.load_depth(int(i)), int(i)) for i in ICL_FRAMES]


@pytest.fixture(scope="module")
def fastdepth():
    return make_prior(f"onnx:{shared_path(*FASTDEPTH)}", intra_op_threads=2)


class TestFastDepth:
    def test_packaged_sidecar_is_found(self, fastdepth):
        assert fastdepth.sidecar.source == str(SIDECAR_DIR / "fastdepth_224.onnx.json")
        assert fastdepth.sidecar.input_size == (224, 224) and fastdepth.init_state() is None

    def test_packaged_sidecar_refuses_another_file_of_that_name(self, tmp_path):
        save_model(mean_graph(), tmp_path / "fastdepth_224.onnx")
        with pytest.raises(ConfigError, match="different model"):
            make_prior(f"onnx:{tmp_path / 'fastdepth_224.onnx'}")

    def test_sidecar_beside_the_model_wins(self, tmp_path):
        p = tmp_path / "fastdepth_224.onnx"
        shutil.copyfile(shared_path(*FASTDEPTH), p)  # a temporary copy, outside the project tree
        (tmp_path / "fastdepth_224.onnx.json").write_text(
            json.dumps(sidecar_dict(input_name="image", output_name="depth", input_size=[224, 224], output="depth"))
        )
        assert make_prior(f"onnx:{p}").sidecar.source == str(tmp_path / "fastdepth_224.onnx.json")

    def test_full_resolution_finite(self, fastdepth, icl):
        img, _, _ = icl[0]
        out, _ = fastdepth.run(img, None)
        assert out.prior.shape == (480, 640) and out.prior.dtype == np.float32
        assert np.isfinite(out.prior).all() and (out.prior > 0).all() and np.isfinite(out.raw).all()
        assert out.floor_mask.mean() < 0.01  # only the 0.1 % floor (plus ties at the quantised floor)

    def test_median_scaled_absrel(self, fastdepth, icl):
        # Measured 0.149 over these 10 frames (max 0.18; 0.146 over 20, README 0.149); the bound leaves margin
        # for onnxruntime versions and resize differences.
        errs = [scaled_absrel(fastdepth.run(img, None)[0].prior, gt, np.ones_like(gt, bool))[0] for img, gt, _ in icl]
        assert np.mean(errs) < 0.2, np.round(errs, 3)
        assert max(errs) < 0.25, np.round(errs, 3)

    def test_quantized_graph_runs_exactly_on_every_cpu(self, fastdepth, icl):
        # FastDepth is a QDQ int8 graph. The backend keeps its QDQ pairs unfused
        # (OnnxPriorConfig.exact_qdq), so it equals onnxruntime with no graph optimisation at all
        # (the graph's own float semantics) whatever the CPU; the fused u8s8 kernels saturate on
        # AVX2-only CPUs (ICL frame 200, uniform-median AbsRel 0.50 on such a machine, 0.19 exact).
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
        reference = make_prior(f"onnx:{shared_path(*FASTDEPTH)}", intra_op_threads=2)
        reference._session = ort.InferenceSession(
            str(shared_path(*FASTDEPTH)), sess_options=opts, providers=["CPUExecutionProvider"]
        )
        for img, gt, i in icl:
            got, want = fastdepth.run(img, None)[0], reference.run(img, None)[0]
            np.testing.assert_allclose(got.raw, want.raw, rtol=1e-5, atol=1e-6, err_msg=f"frame {i}")
            assert scaled_absrel(got.prior, gt, np.ones_like(gt, bool))[0] < 0.25, i

    def test_inverse_depth_ordering_agrees_with_gt(self, fastdepth, icl):
        # Of random pixel pairs whose GT depths differ by > 25 %, the share that R_t orders the
        # same way (nearer = larger); measured 0.66-0.92 per frame (median 0.85). Whole-frame
        # Spearman is weaker on ICL's shallow views (0.32-0.83, median 0.63).
        rng = np.random.default_rng(0)
        agree, rho = [], []
        for img, gt, _ in icl:
            out, _ = fastdepth.run(img, None)
            m = (gt > 0.3) & ~out.floor_mask
            r, g = out.raw[m], gt[m]
            a, b = rng.integers(0, g.size, (2, 20_000))
            sel = np.maximum(g[a] / g[b], g[b] / g[a]) > 1.25
            agree.append(np.mean((r[a][sel] > r[b][sel]) == (g[a][sel] < g[b][sel])))
            rho.append(spearman(r[::13], 1.0 / g[::13]))
        assert np.median(agree) > 0.78 and min(agree) > 0.6, np.round(agree, 3)
        assert np.median(rho) > 0.5, np.round(rho, 3)


# ---------------------------------------------------------------- map prior


@pytest.fixture(scope="module")
def synth():
    scene = build_scene(0, SynthConfig(n_frames=3, width=160, height=120, n_gaussians=60_000))
    return scene, render_frame(scene, 1)


class TestMapPrior:
    def test_equals_inverse_rendered_depth(self, synth):
        scene, frame = synth
        T_cw, K = invert_pose(scene.route.T_wc[1]), scene.config.K
        ctx = FrameContext(index=1, gmap=scene.degraded.gmap, T_cw=T_cw, K=K)
        out, state = make_prior("map").run(frame.rgb, None, frame_ctx=ctx)
        ref = render(scene.degraded.gmap, T_cw, K, 160, 120)
        valid = (ref.alpha > 0.5) & (ref.depth > 0)
        assert valid.mean() > 0.9 and state is None and not out.simulated
        np.testing.assert_allclose(out.raw[valid], 1.0 / ref.depth[valid], rtol=1e-6)
        np.testing.assert_array_equal(out.raw[~valid], 0.0)
        # P = rendered depth outside the floor; the floor is the invalid pixels + the 0.1 % farthest
        np.testing.assert_allclose(out.prior[~out.floor_mask], ref.depth[~out.floor_mask], rtol=1e-6)
        assert (out.floor_mask >= ~valid).all()
        assert (out.floor_mask & valid).sum() <= np.ceil(0.001 * valid.sum()) + 1

    def test_needs_map_pose_and_K(self, synth):
        _, frame = synth
        with pytest.raises(InvalidInputError, match="gmap, T_cw and K"):
            make_prior("map").run(frame.rgb, None, frame_ctx=FrameContext(index=0))
        with pytest.raises(InvalidInputError):
            make_prior("map").run(frame.rgb.astype(np.float32), None, frame_ctx=FrameContext(index=0))


# ---------------------------------------------------------------- simulated prior


def sim_run(spec, img, gt, k):
    return make_prior(spec).run(img, None, frame_ctx=FrameContext(index=k, depth_gt=gt))[0]


class TestSimulatedPrior:
    def test_deterministic_by_seed_and_frame(self, synth):
        _, f = synth
        a, b = sim_run("simulated:3", f.rgb, f.depth, 1), sim_run("simulated:3", f.rgb, f.depth, 1)
        np.testing.assert_array_equal(a.raw, b.raw)
        np.testing.assert_array_equal(a.prior, b.prior)
        assert a.simulated and b.simulated
        c = sim_run("simulated:4", f.rgb, f.depth, 1)
        assert np.abs(np.log(c.prior / a.prior)).mean() > 0.05
        d = sim_run("simulated:3", f.rgb, f.depth, 2)  # same GT, next frame: flicker and drift
        assert not np.array_equal(a.raw, d.raw)

    def test_not_metric(self, synth):
        _, f = synth
        scales = [
            scaled_absrel(sim_run(f"simulated:{s}", f.rgb, f.depth, 1).prior, f.depth, f.depth > 0)[1] for s in range(6)
        ]
        # exp(a_0) is m^{±1}, m in [2, 10]: every median ratio is a factor ≥ ~1.5 away from 1
        assert all(abs(np.log(s)) > np.log(1.5) for s in scales), scales
        assert max(scales) / min(scales) > 3.0, scales

    def test_scale_varies_over_frames(self, synth):
        _, f = synth
        scales = [
            scaled_absrel(sim_run("simulated:0", f.rgb, f.depth, k).prior, f.depth, f.depth > 0)[1]
            for k in range(0, 60, 6)
        ]
        assert np.std(np.log(scales)) > 0.01, scales  # flicker σ = 3 % + slow drift

    def test_keeps_ordering_on_synthetic_frame(self, synth):
        _, f = synth
        for s in range(4):
            out = sim_run(f"simulated:{s}", f.rgb, f.depth, 1)
            m = (f.depth > 0) & ~out.floor_mask
            assert spearman(out.prior[m], f.depth[m]) > 0.85, s  # measured 0.89-0.98

    def test_icl_absrel_and_ordering(self, icl):
        # Over 10 ICL frames and 8 seeds, measured AbsRel 0.034-0.075 (mean 0.050) after median
        # scaling and Spearman ≥ 0.926 (docs/RESULTS.md, "Prior"); bounds with margin.
        for s in range(4):
            errs, rho = [], []
            for img, gt, k in icl:
                out = sim_run(f"simulated:{s}", img, gt, k)
                errs.append(scaled_absrel(out.prior, gt, ~out.floor_mask)[0])
                m = (gt > 0.3) & ~out.floor_mask
                rho.append(spearman(out.prior[m][::7], gt[m][::7]))
            assert 0.02 < np.mean(errs) < 0.12, (s, np.round(errs, 3))
            assert np.mean(rho) > 0.9, (s, np.round(rho, 3))

    def test_holes_are_filled(self, synth):
        _, f = synth
        gt = f.depth.copy()
        gt[40:60, 50:90] = 0.0  # a hole where a real network still predicts
        out = sim_run("simulated:1", f.rgb, gt, 1)
        assert (out.raw[40:60, 50:90] > 0).all() and not out.floor_mask[45:55, 60:80].any()
        assert np.isfinite(out.prior).all()

    def test_all_invalid_gt(self, synth):
        _, f = synth
        out = sim_run("simulated:1", f.rgb, np.zeros_like(f.depth), 0)
        assert np.isfinite(out.prior).all() and (out.prior > 0).all()

    def test_bad_inputs(self, synth):
        _, f = synth
        sim = make_prior("simulated")
        with pytest.raises(InvalidInputError, match="depth_gt"):
            sim.run(f.rgb, None, frame_ctx=FrameContext(index=0))
        with pytest.raises(InvalidInputError, match="depth_gt"):
            sim.run(f.rgb, None, frame_ctx=FrameContext(index=0, depth_gt=f.depth[:-1]))
        bad = f.depth.copy()
        bad[0, 0] = np.nan
        with pytest.raises(InvalidInputError, match="finite"):
            sim.run(f.rgb, None, frame_ctx=FrameContext(index=0, depth_gt=bad))
        with pytest.raises(InvalidInputError):
            sim.run(f.rgb[..., :2], None, frame_ctx=FrameContext(index=0, depth_gt=f.depth))
        with pytest.raises(InvalidInputError, match="index"):
            FrameContext(index=-1)

    def test_config_is_validated(self):
        with pytest.raises(ConfigError, match="scale_min"):
            SimulatedPriorConfig(scale_min=0.5)
        with pytest.raises(ConfigError, match="field_log_std"):
            SimulatedPriorConfig(field_log_std=-0.1)
        with pytest.raises(ConfigError, match="seed"):
            make_prior("simulated:-2")

    def test_fill_holes_nearest(self):
        x = np.array([[1.0, 0.0, 0.0, 4.0]])
        valid = np.array([[True, False, False, True]])
        np.testing.assert_array_equal(fill_holes_nearest(x, valid), [[1.0, 1.0, 4.0, 4.0]])

    def test_flip_is_the_mean_of_the_frame_and_its_mirror(self, icl):
        # onnx:PATH#flip averages the inverse depth of the frame and of its mirror (un-mirrored);
        # bilinear resizing with pixel centres commutes with the mirror, so the result equals the
        # mean of two plain runs up to float rounding (rtol 1e-5, the exactness test's tolerance)
        plain = make_prior(f"onnx:{shared_path(*FASTDEPTH)}", intra_op_threads=2)
        flip = make_prior(f"onnx:{shared_path(*FASTDEPTH)}#flip", intra_op_threads=2)
        assert flip.name == "onnx:fastdepth_224#flip" and plain.name == "onnx:fastdepth_224"
        img, gt, _ = icl[3]
        a = plain.run(img, None)[0].raw
        b = plain.run(np.ascontiguousarray(img[:, ::-1]), None)[0].raw[:, ::-1]
        got = flip.run(img, None)[0]
        np.testing.assert_allclose(got.raw, 0.5 * (a + b), rtol=1e-5, atol=1e-7)
        assert np.abs(a - b).max() > 1e-3 * a.max()  # the mirror's prediction differs
        assert scaled_absrel(got.prior, gt, np.ones_like(gt, bool))[0] < 0.25


class TestFlipSpec:
    def test_pointwise_model_is_flip_invariant(self, tmp_path):
        p = write_model(tmp_path, mean_graph())
        img = gradient_image(32, 48)
        a = make_prior(f"onnx:{p}").run(img, None)[0].raw
        b = make_prior(f"onnx:{p}#flip").run(img, None)[0].raw
        np.testing.assert_allclose(b, a, rtol=1e-6)

    def test_unknown_flag_suggests(self, tmp_path):
        p = write_model(tmp_path, mean_graph())
        with pytest.raises(ConfigError, match="unknown flag 'flp'.*did you mean 'flip'"):
            make_prior(f"onnx:{p}#flp")
        with pytest.raises(ConfigError, match="needs a model path"):
            make_prior("onnx:#flip")

    def test_stateful_model_cannot_flip(self, tmp_path):
        p = write_model(
            tmp_path, stateful_graph(), state_inputs=[{"name": "cache", "shape": [1, 4]}], state_outputs=["cache_out"]
        )
        with pytest.raises(ConfigError, match="stateful"):
            make_prior(f"onnx:{p}#flip")


# ---------------------------------------------------------------- #multiscale


def reshape_graph(size=16, flat=False):
    """A fixed-size graph as exporters write one: channel mean + 0.25, then a Reshape whose shape
    constant holds the export size ([1, h, w, 1], or [1, h·w] when ``flat``), then NHWC → NCHW."""
    shape = [1, size * size] if flat else [1, size, size, 1]
    nodes = [
        helper.make_node("ReduceMean", ["x"], ["m"], axes=[1], keepdims=1),
        helper.make_node("Add", ["m", "off"], ["a"]),
        helper.make_node("Reshape", ["a", "shape"], ["r"]),
    ]
    if flat:
        out = helper.make_tensor_value_info("r", TensorProto.FLOAT, shape)
    else:
        nodes.append(helper.make_node("Transpose", ["r"], ["y"], perm=[0, 3, 1, 2]))
        out = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 1, size, size])
    return helper.make_graph(
        nodes,
        "reshape",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, size, size])],
        [out],
        [
            helper.make_tensor("off", TensorProto.FLOAT, [], [0.25]),
            helper.make_tensor("shape", TensorProto.INT64, [len(shape)], shape),
        ],
    )


def channel_mean_inverse(img: np.ndarray, h: int, w: int) -> np.ndarray:
    """What reshape_graph returns for ``img`` at network size (h, w): inverse depth."""
    x = cv2.resize(img.astype(np.float32) / 255.0, (w, h), interpolation=cv2.INTER_LINEAR)
    return x.mean(axis=2) + 0.25


class TestMultiscale:
    def test_mean_over_sizes_at_image_resolution(self, tmp_path):
        # #multiscale = the mean over the sizes of each size's inverse depth upsampled to the
        # image (pixel centres); the fixed-size graph is rebound to 8 × 12 for the second one.
        # Tolerance 1e-5: float32 rounding of the same resizes.
        p = write_model(tmp_path, reshape_graph(), multiscale_sizes=[[8, 12]])
        img = gradient_image(24, 40)
        plain = make_prior(f"onnx:{p}").run(img, None)[0].raw
        ms = make_prior(f"onnx:{p}#multiscale")
        assert ms.name == "onnx:tiny#multiscale"
        got = ms.run(img, None)[0].raw
        up = [
            cv2.resize(channel_mean_inverse(img, h, w), (40, 24), interpolation=cv2.INTER_LINEAR)
            for h, w in ((16, 16), (8, 12))
        ]
        np.testing.assert_allclose(plain, up[0], rtol=1e-5)
        np.testing.assert_allclose(got, 0.5 * (up[0] + up[1]), rtol=1e-5)
        assert np.abs(up[0] - up[1]).max() > 1e-3  # the two sizes do differ

    def test_dynamic_model_runs_the_sizes_as_they_are(self, tmp_path):
        # a model with symbolic h, w needs no rebind: the same session runs at every size
        x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, "h", "w"])
        y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 1, "h", "w"])
        g = helper.make_graph(
            [
                helper.make_node("ReduceMean", ["x"], ["m"], axes=[1], keepdims=1),
                helper.make_node("Add", ["m", "off"], ["y"]),
            ],
            "dyn",
            [x],
            [y],
            [helper.make_tensor("off", TensorProto.FLOAT, [], [0.25])],
        )
        p = write_model(tmp_path, g, input_size="dynamic", multiple_of=4, multiscale_sizes=[[8, 12]])
        ms = make_prior(f"onnx:{p}#multiscale")
        assert ms._extra[0][1] is ms._session
        img = gradient_image(24, 40)
        up = [
            cv2.resize(channel_mean_inverse(img, h, w), (40, 24), interpolation=cv2.INTER_LINEAR)
            for h, w in ((24, 40), (8, 12))
        ]
        np.testing.assert_allclose(ms.run(img, None)[0].raw, 0.5 * (up[0] + up[1]), rtol=1e-5)

    def test_flip_and_multiscale_combine(self, tmp_path):
        p = write_model(tmp_path, reshape_graph(), multiscale_sizes=[[8, 12]])
        img = gradient_image(24, 40)
        both = make_prior(f"onnx:{p}#flip,multiscale")
        assert both.name == "onnx:tiny#flip,multiscale"
        # a pointwise graph is mirror-invariant, so adding the flip changes nothing
        np.testing.assert_allclose(
            both.run(img, None)[0].raw, make_prior(f"onnx:{p}#multiscale").run(img, None)[0].raw, rtol=1e-6
        )

    def test_a_graph_that_cannot_be_rebound_is_named(self, tmp_path):
        p = write_model(tmp_path, reshape_graph(flat=True), output_name="r", multiscale_sizes=[[8, 12]])
        make_prior(f"onnx:{p}")  # fine at its own size
        with pytest.raises(ConfigError, match=r"multiscale size \[8, 12\]|rebound to \[8, 12\]"):
            make_prior(f"onnx:{p}#multiscale")

    def test_needs_sizes_in_the_sidecar(self, tmp_path):
        p = write_model(tmp_path, reshape_graph())
        with pytest.raises(ConfigError, match="#multiscale needs 'multiscale_sizes'"):
            make_prior(f"onnx:{p}#multiscale")
        with pytest.raises(ConfigError, match="unknown flag 'multscale'.*did you mean 'multiscale'"):
            make_prior(f"onnx:{p}#multscale")

    @pytest.mark.parametrize(
        "over, match",
        [
            (dict(multiscale_sizes=[16, 16]), "list of \\[h, w\\] pairs"),
            (dict(multiscale_sizes=[[16, 16]]), "repeats a size"),
            (dict(multiscale_sizes=[[8, 12], [8, 12]]), "repeats a size"),
            (dict(multiscale_sizes=[[0, 12]]), "'multiscale_sizes'"),
            (dict(input_size="dynamic", multiple_of=14, multiscale_sizes=[[28, 30]]), "multiple of 'multiple_of'"),
            (
                dict(multiscale_sizes=[[8, 12]], state_inputs=[{"name": "c", "shape": [1, 4]}], state_outputs=["d"]),
                "stateful",
            ),
        ],
    )
    def test_bad_sizes_name_the_key(self, over, match):
        with pytest.raises(ConfigError, match=match):
            parse_sidecar(sidecar_dict(**over), "probe.json")

    def test_fastdepth_rebound_to_its_own_size_is_the_same_graph(self, icl):
        # rebinding changes only shapes: at the export size the graph computes exactly what the
        # file does (tolerance 0: the same kernels on the same tensors)
        import onnxruntime as ort

        from ride.prior.onnx_prior import QDQ_FUSION_OPTIMIZERS, rebind_input_size

        fd = make_prior(f"onnx:{shared_path(*FASTDEPTH)}", intra_op_threads=2)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 2
        sess = ort.InferenceSession(
            rebind_input_size(fd.model_path, fd.sidecar, (224, 224)),
            opts,
            providers=["CPUExecutionProvider"],
            disabled_optimizers=list(QDQ_FUSION_OPTIMIZERS),
        )
        x = fd.preprocess(icl[0][0])
        np.testing.assert_array_equal(sess.run(None, {"image": x})[0], fd._session.run(None, {"image": x})[0])

    def test_fastdepth_multiscale_on_icl(self, icl):
        # the packaged sidecar adds 256 × 320 (chosen on the validation worlds, docs/RESULTS.md);
        # the bound is the plain prior's (test_flip_is_the_mean_of_the_frame_and_its_mirror)
        ms = make_prior(f"onnx:{shared_path(*FASTDEPTH)}#multiscale", intra_op_threads=2)
        assert ms.sidecar.multiscale_sizes == ((256, 320),) and ms._extra[0][1] is not ms._session
        img, gt, _ = icl[3]
        out = ms.run(img, None)[0]
        assert out.raw.shape == gt.shape and np.isfinite(out.prior).all()
        assert scaled_absrel(out.prior, gt, np.ones_like(gt, bool))[0] < 0.25


# ---------------------------------------------------------------- quantized graphs: exact / float / fused


def qdq_conv_graph(size=16):
    """A tiny QDQ graph as quantizers write them: the input quantized to uint8 and back, a 3×3
    Conv (3 → 2 channels) on per-channel int8 weights and an int32 bias, each dequantized, a Relu,
    the activation quantized and back, then a Q → Transpose → DQ round trip (a layout op in the
    integer domain) and 1 + channel 0 as the output. Returns (graph, w_float, b_float)."""
    from onnx import numpy_helper

    rng = np.random.default_rng(7)
    w_q = rng.integers(-127, 128, (2, 3, 3, 3)).astype(np.int8)
    w_s = np.float32([0.004, 0.0025])
    b_q = rng.integers(-500, 500, 2).astype(np.int32)
    b_s = np.float32([0.0004, 0.00025])
    a_s, a_zp = np.float32(1 / 255), np.uint8(0)
    r_s, r_zp = np.float32(0.02), np.uint8(3)
    inits = [
        numpy_helper.from_array(w_q, "w_q"),
        numpy_helper.from_array(w_s, "w_s"),
        numpy_helper.from_array(np.zeros(2, np.int8), "w_zp"),
        numpy_helper.from_array(b_q, "b_q"),
        numpy_helper.from_array(b_s, "b_s"),
        numpy_helper.from_array(np.zeros(2, np.int32), "b_zp"),
        numpy_helper.from_array(np.array(a_s), "a_s"),
        numpy_helper.from_array(np.array(a_zp), "a_zp"),
        numpy_helper.from_array(np.array(r_s), "r_s"),
        numpy_helper.from_array(np.array(r_zp), "r_zp"),
        numpy_helper.from_array(np.float32([1.0]), "one"),
        numpy_helper.from_array(np.array([0], np.int64), "c0"),
    ]
    nodes = [
        helper.make_node("QuantizeLinear", ["x", "a_s", "a_zp"], ["x_q"]),
        helper.make_node("DequantizeLinear", ["x_q", "a_s", "a_zp"], ["x_dq"]),
        helper.make_node("DequantizeLinear", ["w_q", "w_s", "w_zp"], ["w"], axis=0),
        helper.make_node("DequantizeLinear", ["b_q", "b_s", "b_zp"], ["b"], axis=0),
        helper.make_node("Conv", ["x_dq", "w", "b"], ["conv"], pads=[1, 1, 1, 1]),
        helper.make_node("Relu", ["conv"], ["relu"]),
        helper.make_node("QuantizeLinear", ["relu", "r_s", "r_zp"], ["relu_q"]),
        helper.make_node("Transpose", ["relu_q"], ["relu_qt"], perm=[0, 1, 3, 2]),
        helper.make_node("DequantizeLinear", ["relu_qt", "r_s", "r_zp"], ["relu_t"]),
        helper.make_node("Gather", ["relu_t", "c0"], ["ch0"], axis=1),
        helper.make_node("Add", ["ch0", "one"], ["y"]),
    ]
    graph = helper.make_graph(
        nodes,
        "qdq_conv",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, size, size])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 1, size, size])],
        inits,
    )
    w = (w_q.astype(np.float32) * w_s[:, None, None, None]).astype(np.float32)
    b = (b_q.astype(np.float32) * b_s).astype(np.float32)
    return graph, w, b


def conv3x3_reference(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[1, C, h, w] ⊛ [K, C, 3, 3] + b with zero padding, in float64."""
    _, C, h, wd = x.shape
    xp = np.pad(x[0].astype(np.float64), ((0, 0), (1, 1), (1, 1)))
    out = np.zeros((w.shape[0], h, wd))
    for k in range(w.shape[0]):
        for c in range(C):
            for dy in range(3):
                for dx in range(3):
                    out[k] += w[k, c, dy, dx] * xp[c, dy : dy + h, dx : dx + wd]
        out[k] += b[k]
    return out


class TestQuantizedModes:
    def test_float_graph_is_the_float_network(self, tmp_path):
        """#float: no Q/DQ node is left, the weights are the dequantized constants and the
        activations are not rounded: the output is conv(x, w) + b → relu, transposed, + 1, in
        float (float32 against float64: 1e-5); #exact rounds the input to 1/255 and the
        activation to 0.02, so it differs by up to a rounding step."""
        from ride.prior.onnx_prior import float_activations

        graph, w, b = qdq_conv_graph()
        p = write_model(tmp_path, graph)
        folded = onnx.load_from_string(float_activations(p))
        onnx.checker.check_model(folded)
        assert not {n.op_type for n in folded.graph.node} & {"QuantizeLinear", "DequantizeLinear"}
        assert [o.name for o in folded.graph.output] == ["y"]
        img = gradient_image()
        x = (img.astype(np.float32) / np.float32(255.0)).transpose(2, 0, 1)[None]
        want = 1.0 + np.maximum(conv3x3_reference(x, w, b), 0)[0].T
        flt = make_prior(f"onnx:{p}#float", intra_op_threads=1)
        exact = make_prior(f"onnx:{p}", intra_op_threads=1)
        assert flt.name.endswith("#float") and exact.name == "onnx:tiny" and flt.quantized
        got = flt.run(img, None)[0].raw
        np.testing.assert_allclose(got, want, rtol=1e-5)
        ex = exact.run(img, None)[0].raw
        assert np.abs(ex - want).max() <= 0.02 / 2 + 0.02  # activation step (plus the input's rounding)
        assert np.abs(ex - want).max() > 1e-4  # and the exact graph does round

    def test_mode_from_flag_option_and_errors(self, tmp_path):
        graph, _, _ = qdq_conv_graph()
        p = write_model(tmp_path, graph)
        assert make_prior(f"onnx:{p}", qdq="float").config.qdq == "float"
        assert make_prior(f"onnx:{p}#exact", qdq="float").config.qdq == "exact"  # the spec's flag wins
        assert make_prior(f"onnx:{p}#fused").name == "onnx:tiny#fused"
        with pytest.raises(ConfigError, match="2 QDQ modes"):
            make_prior(f"onnx:{p}#float,exact")
        with pytest.raises(ConfigError, match="qdq mode 'int4'"):
            make_prior(f"onnx:{p}", qdq="int4")
        # a float graph has nothing to dequantize: every mode is the same network, and its name says none
        plain = write_model(tmp_path, mean_graph(), name="plain.onnx")
        assert make_prior(f"onnx:{plain}", qdq="float").name == "onnx:plain"

    def test_fastdepth_float_close_to_exact_and_as_accurate(self, fastdepth, icl):
        """FastDepth with float activations against the exact QDQ graph on 10 ICL frames:
        measured median relative difference 2.4–3.6 % per frame; median-scaled AbsRel within
        0.01 of the exact graph's on average (docs/method.md, "Quantized graphs")."""
        flt = make_prior(f"onnx:{shared_path(*FASTDEPTH)}#float", intra_op_threads=2)
        diffs, err_f, err_e = [], [], []
        for img, gt, _ in icl:
            a, e = flt.run(img, None)[0], fastdepth.run(img, None)[0]
            diffs.append(float(np.median(np.abs(a.raw / e.raw - 1))))
            full = np.ones_like(gt, bool)
            err_f.append(scaled_absrel(a.prior, gt, full)[0])
            err_e.append(scaled_absrel(e.prior, gt, full)[0])
        assert 0.005 < np.median(diffs) < 0.06, np.round(diffs, 4)
        assert abs(np.mean(err_f) - np.mean(err_e)) < 0.01, (np.mean(err_f), np.mean(err_e))
