"""export/calibrator.py: the missing-flow convention, the exported graph (checker, contract,
manifest), per-output parity with the torch step, and a 30-frame chain on a synthetic sequence
through ``ride.calibrate.calibrator.CalibratorRuntime``.

tests/export has no __init__.py (as tests/models): pytest imports this file by its basename,
which is unique under tests/.
"""

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from onnx import numpy_helper

from export.calibrator import (
    EXPORTER,
    TOLERANCES,
    CalibratorStep,
    compare_outputs,
    export_calibrator,
    flat_inputs,
    knn_ties,
    main,
    parity_failures,
    random_frame,
    random_state,
    reference_step,
    run_session,
    tolerances_for,
    weights_sha256,
)
from models import CalibratorInputs, FlowInputs, RideCalibrator
from models.train import TrainConfig, load_checkpoint, make_checkpoint, save_checkpoint
from ride.calibrate.calibrator import (
    INPUT_NAMES,
    MANIFEST_NAME,
    ONNX_NAME,
    OUTPUT_NAMES,
    STATE_FIELDS,
    CalibratorRuntime,
    CalibratorStateArrays,
)
from ride.data.sequence import Sequence
from ride.errors import ConfigError, RideError
from ride.eval.depth import sample_rgbd_anchors
from ride.flow import compute_flow
from ride.prior import FrameContext, make_prior
from ride.synth import generate_sequence

H, W, M = 240, 320, 256  # the default working size and anchor slots
N_CHAIN = 30
METRICS = {"val": {"abs_rel": 0.123}}


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def model() -> RideCalibrator:
    torch.manual_seed(0)
    return RideCalibrator().eval()


@pytest.fixture(scope="module")
def exported(model, tmp_path_factory) -> tuple[Path, dict, Path]:
    """The seed-0 model saved as a checkpoint and exported through the CLI entry point."""
    root = tmp_path_factory.mktemp("calib_export")
    ck = save_checkpoint(make_checkpoint(model, TrainConfig(), stage=3, metrics=METRICS), root / "calibrator.pt")
    out = root / "onnx"
    torch.set_num_threads(1)
    # one size: tests/export/test_calibrator_set.py covers the default's several
    assert main(["--checkpoint", str(ck), "--out", str(out), "--sizes", "320x240"]) == 0
    return out, json.loads((out / MANIFEST_NAME).read_text()), ck


@pytest.fixture(scope="module")
def runtime(exported) -> CalibratorRuntime:
    return CalibratorRuntime(exported[0], intra_op_threads=1)


@pytest.fixture(scope="module")
def session(runtime):
    return runtime._session


# ------------------------------------------------------------------ the missing-flow convention


class TestMissingFlowConvention:
    """flow=None in RideCalibrator.step ≡ zero flow, zero confidence, in_bounds False (the graph's way)."""

    @pytest.mark.parametrize("initialised", [False, True])
    @pytest.mark.parametrize("hw", [(64, 96), (H, W)])
    def test_zero_flow_is_bit_identical_to_none(self, model, initialised, hw):
        h, w = hw
        x = random_frame(3, h, w, 48, flow=False)
        s = random_state(3, model, h, w, initialised=initialised)
        zero = FlowInputs(torch.zeros(1, 2, h, w), torch.zeros(1, 1, h, w), torch.zeros(1, 1, h, w, dtype=torch.bool))
        ref, s_ref = reference_step(model, x, s)
        got, s_got = reference_step(model, CalibratorInputs(x.image, x.prior, x.floor_mask, x.uv, x.z, x.pad, zero), s)
        for name in OUTPUT_NAMES:
            assert ref[name].dtype == got[name].dtype
            np.testing.assert_array_equal(got[name], ref[name], err_msg=name)
        # not vacuous: a real flow changes the new history (its cues enter the GRU even without H_{t−1})
        flowing = random_frame(3, h, w, 48, flow=True)
        moved, _ = reference_step(
            model, CalibratorInputs(x.image, x.prior, x.floor_mask, x.uv, x.z, x.pad, flowing.flow), s
        )
        assert not np.array_equal(moved["state_out_hidden"], ref["state_out_hidden"])

    def test_flat_inputs_use_the_convention(self, model):
        x = random_frame(4, 64, 96, 16, flow=False)
        f = flat_inputs(x, model.init_state(1, 64, 96))
        assert list(f) == list(INPUT_NAMES)
        assert not f["flow_backward"].any() and not f["flow_confidence"].any() and not f["flow_in_bounds"].any()
        assert f["flow_in_bounds"].dtype == torch.bool


# ------------------------------------------------------------------ the graph and its manifest


class TestGraph:
    def test_checker_passes(self, exported):
        onnx.checker.check_model(str(exported[0] / ONNX_NAME), full_check=True)

    def test_contract(self, session):
        ins = {i.name: (i.shape, i.type) for i in session.get_inputs()}
        assert [i.name for i in session.get_inputs()] == list(INPUT_NAMES)
        assert [o.name for o in session.get_outputs()] == list(OUTPUT_NAMES)
        assert ins["image"] == ([1, 3, H, W], "tensor(float)")
        assert ins["uv"] == ([1, M, 2], "tensor(float)")
        assert ins["pad"] == ([1, M], "tensor(bool)")
        assert ins["flow_in_bounds"] == ([1, 1, H, W], "tensor(bool)")
        assert ins["state_hidden"] == ([1, 16, H // 8, W // 8], "tensor(float)")
        assert ins["state_initialised"] == ([1], "tensor(bool)")

    def test_manifest(self, exported):
        out, m, ck = exported
        assert m["format_version"] == 1 and m["opset"] == 18 and m["exporter"] == EXPORTER
        assert set(m["versions"]) == {"onnx", "torch", "onnxruntime"} and m["versions"]["torch"] == torch.__version__
        assert m["working_size"] == {"height": H, "width": W} and m["max_anchors"] == M
        assert m["onnx_sha256"] == hashlib.sha256((out / ONNX_NAME).read_bytes()).hexdigest()
        ck_dict = torch.load(ck, weights_only=True)
        assert m["checkpoint"] == {
            "path": str(ck),
            "config_hash": ck_dict["config_hash"],
            "stage": 3,
            "metrics": METRICS,
            "weights_sha256": weights_sha256(load_checkpoint(ck)),
        }
        shapes = {e["name"]: (e["shape"], e["dtype"]) for e in m["inputs"] + m["outputs"]}
        assert [e["name"] for e in m["inputs"]] == list(INPUT_NAMES)
        assert [e["name"] for e in m["outputs"]] == list(OUTPUT_NAMES)
        assert shapes["depth"] == ([1, 1, H, W], "float32") and shapes["valid"] == ([1, 1, H, W], "bool")
        assert shapes["eta"] == ([1, M], "float32") and shapes["state_out_hidden"] == ([1, 16, 30, 40], "float32")
        for check in ("random_frames", "chain_10_frames"):
            rep = m["parity"][check]
            assert list(rep) == list(OUTPUT_NAMES) and all(d["ok"] for d in rep.values())
            assert rep["depth"]["max_rel"] <= TOLERANCES["depth"][0]
        assert m["parity"]["tolerances"]["depth"] == {"rtol": 1e-4, "atol": 1e-6}

    def test_bare_model_manifest_and_arguments(self, model, tmp_path):
        m = export_calibrator(model, tmp_path, height=64, width=96, max_anchors=32)
        assert m["checkpoint"] == {
            "path": None,
            "config_hash": None,
            "stage": None,
            "metrics": None,
            "weights_sha256": weights_sha256(model),
        }
        assert m["working_size"] == {"height": 64, "width": 96} and m["max_anchors"] == 32
        rt = CalibratorRuntime(tmp_path, intra_op_threads=1)
        assert rt.init_state().hidden.shape == (1, 16, 8, 12)
        for kw in ({"height": 100}, {"width": 0}, {"max_anchors": 0}, {"opset": 17}):
            with pytest.raises(ConfigError):
                export_calibrator(model, tmp_path / "bad", **kw)

    def test_cli_reports_a_bad_checkpoint(self, tmp_path, capsys):
        torch.save({"format_version": 99}, tmp_path / "x.pt")
        assert main(["--checkpoint", str(tmp_path / "x.pt"), "--out", str(tmp_path / "o")]) == 2
        assert "format_version 99" in capsys.readouterr().err
        assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------ per-output parity, random frames


class TestParity:
    """Tolerances: export.calibrator.TOLERANCES (float32 summation order; depth rel ≤ 1e-4,
    bounded quantities ≤ 1e-5 abs); booleans exactly equal (none comes from a conv near a threshold)."""

    @pytest.mark.parametrize("flow", [True, False])
    @pytest.mark.parametrize("initialised", [True, False])
    def test_random_frame(self, model, session, flow, initialised):
        x = random_frame(11, H, W, M, flow=flow)
        s = random_state(11, model, H, W, initialised=initialised)
        ref, _ = reference_step(model, x, s)
        diffs = compare_outputs(ref, run_session(session, x, s))
        assert parity_failures(diffs) == []
        assert diffs["depth"].max_rel <= 1e-4
        for name in ("valid", "obs_valid", "anchor_valid", "state_out_initialised", "state_out_has_prev"):
            assert diffs[name].mismatches == 0
        # the case is what it claims: padding, floor and (when initialised) valid depth are present
        assert x.pad.any() and x.floor_mask.any() and ref["anchor_valid"].sum() >= 8
        assert ref["valid"].any() == (initialised or bool(ref["obs_valid"][0]))

    def test_knn_ties(self):
        # k = 1: (0, 0) has two nearest neighbours at d² = 1, (5, 5) two at d² = 41; (9, 9) is not a
        # candidate, so it neither ties (5, 5)'s search nor has a tie itself (32 < 145 = 145)
        uv = np.array([[[0, 0], [1, 0], [0, 1], [5, 5], [9, 9]]], np.float32)
        valid = np.array([[True, True, True, True, False]])
        np.testing.assert_array_equal(knn_ties(uv, valid, k=1), [[True, False, False, True, False]])
        grid = np.stack(np.meshgrid(np.arange(4), np.arange(4)), -1).reshape(1, 16, 2).astype(np.float32)
        assert knn_ties(grid, np.ones((1, 16), bool)).any()  # a lattice has ties at k = 8
        assert tolerances_for(grid, np.ones((1, 16), bool))["eta"] == (0.0, 1e-3)
        jittered = grid + np.random.default_rng(0).uniform(-0.1, 0.1, grid.shape).astype(np.float32)
        assert tolerances_for(jittered, np.ones((1, 16), bool)) == TOLERANCES
        # the invalid anchor is not a candidate: without it (4, 4) has a unique nearest neighbour
        np.testing.assert_array_equal(
            knn_ties(uv + np.float32(0.25) * np.arange(5)[None, :, None], valid, k=1), [[False] * 5]
        )

    def test_wrapper_is_the_step(self, model):
        x, s = random_frame(12, 64, 96, 24, flow=True), random_state(12, model, 64, 96, initialised=True)
        with torch.inference_mode():
            flat = CalibratorStep(model)(*flat_inputs(x, s).values())
        ref, _ = reference_step(model, x, s)
        for name, t in zip(OUTPUT_NAMES, flat):
            np.testing.assert_array_equal(t.numpy(), ref[name], err_msg=name)


# ------------------------------------------------------------------ 30-frame chain on real frames


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> list[dict]:
    """30 frames of a synthetic sequence at 320×240: image, simulated prior, DIS flow, RGB-D anchors."""
    root = generate_sequence(
        0,
        tmp_path_factory.mktemp("calib_seq") / "seq",
        n_frames=N_CHAIN,
        width=W,
        height=H,
        n_gaussians=30_000,
        progress=False,
    )
    seq, prior = Sequence(root), make_prior("simulated:0")
    out, prev = [], None
    for i in range(N_CHAIN):
        img, d = seq.load_rgb(i), seq.load_depth(i)
        p, _ = prior.run(img, None, frame_ctx=FrameContext(index=i, depth_gt=d))
        a = sample_rgbd_anchors(img, d, np.random.default_rng(i))
        out.append(
            {
                "image": img,
                "prior": p.prior,
                "floor_mask": p.floor_mask,
                "uv": a.uv,
                "z": a.z,
                "flow": None if prev is None else compute_flow(img, prev),
            }
        )
        prev = img
    return out


def _torch_inputs(f: dict) -> CalibratorInputs:
    """A frame as the torch step takes it, padded to M as models.eval_method does."""
    n = min(len(f["z"]), M)
    uv, z, pad = torch.zeros(1, M, 2), torch.zeros(1, M), torch.ones(1, M, dtype=torch.bool)
    uv[0, :n], z[0, :n], pad[0, :n] = torch.from_numpy(f["uv"][:n]), torch.from_numpy(f["z"][:n]), False
    fl = None
    if f["flow"] is not None:
        fl = FlowInputs(
            torch.from_numpy(f["flow"].backward.transpose(2, 0, 1).copy())[None],
            torch.from_numpy(f["flow"].confidence)[None, None],
            torch.from_numpy(f["flow"].in_bounds)[None, None],
        )
    return CalibratorInputs(
        image=torch.from_numpy(f["image"]).permute(2, 0, 1).float()[None] / 255.0,
        prior=torch.from_numpy(f["prior"])[None, None],
        floor_mask=torch.from_numpy(f["floor_mask"])[None, None],
        uv=uv,
        z=z,
        pad=pad,
        flow=fl,
    )


CHAIN_NAMES = (
    "depth",
    "valid",
    "alpha_global",
    "alpha_obs",
    "obs_valid",
    "gain",
    "drift",
    "eta",
    "anchor_valid",
    "delta_sp",
    "delta_tmp",
) + tuple(f"state_out_{k}" for k in STATE_FIELDS)


def chain_diffs(model: RideCalibrator, runtime: CalibratorRuntime, frames: list[dict]) -> list[dict]:
    """Per frame, the comparison (compare_outputs, TOLERANCES) of the torch step chain and the
    runtime chain, each carrying its own state from init_state()."""
    s_ref, s_rt, per_frame = model.init_state(1, H, W), runtime.init_state(), []
    for f in frames:
        ref, s_ref = reference_step(model, _torch_inputs(f), s_ref)
        res, s_rt = runtime.step(f["image"], f["prior"], f["floor_mask"], f["uv"], f["z"], f["flow"], s_rt)
        n = min(len(f["z"]), M)
        got = {
            "depth": res.depth[None, None],
            "valid": res.valid[None, None],
            "eta": res.eta[None, :n],
            "anchor_valid": res.anchor_valid[None, :n],
            "delta_sp": res.delta_sp[None, None],
            "delta_tmp": res.delta_tmp[None, None],
            **{k: np.array([getattr(res, k)]) for k in ("alpha_global", "alpha_obs", "obs_valid", "gain", "drift")},
            **{f"state_out_{k}": getattr(s_rt, k) for k in STATE_FIELDS},
        }
        ref = {**ref, "eta": ref["eta"][:, :n], "anchor_valid": ref["anchor_valid"][:, :n]}
        tol = tolerances_for(_torch_inputs(f).uv.numpy(), ref["anchor_valid"])
        per_frame.append(compare_outputs(ref, got, CHAIN_NAMES, tolerances=tol))
    return per_frame


class TestChain:
    def test_thirty_frames(self, model, runtime, frames):
        diffs = chain_diffs(model, runtime, frames)
        assert [parity_failures(d) for d in diffs] == [[]] * N_CHAIN
        # integer-pixel corners give k-NN ties (η then within TIE_ETA_TOL, export.calibrator.knn_ties);
        # α, depth and the state stay within their strict tolerances on every frame regardless
        assert any(knn_ties(_torch_inputs(f).uv.numpy(), np.ones((1, M), bool)).any() for f in frames)
        assert max(d["depth"].max_rel for d in diffs) <= 1e-4  # per-frame depth, relative
        last = diffs[-1]
        for k in ("alpha_global", "hidden", "g_prev"):  # the final state, within TOLERANCES
            assert last[f"state_out_{k}"].ok
        assert last["state_out_initialised"].mismatches == last["state_out_has_prev"].mismatches == 0
        # the chain is informative: real anchors and flow, an initialised scale, valid depth
        assert all(len(f["z"]) >= 8 for f in frames) and all(f["flow"] is not None for f in frames[1:])
        res, s = runtime.step(
            frames[0]["image"],
            frames[0]["prior"],
            frames[0]["floor_mask"],
            frames[0]["uv"],
            frames[0]["z"],
            None,
            runtime.init_state(),
        )
        assert res.initialised and res.valid.mean() > 0.5 and bool(s.has_prev[0])

    def test_a_perturbed_graph_fails(self, model, exported, frames, tmp_path):
        src = exported[0]
        proto = onnx.load(str(src / ONNX_NAME))
        init = next(t for t in proto.graph.initializer if t.name == "calibrator.encoder.stem.weight")
        init.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(init) * np.float32(1.01), init.name))  # 1 % off
        onnx.save(proto, str(tmp_path / ONNX_NAME))
        m = json.loads((src / MANIFEST_NAME).read_text())
        m["onnx_sha256"] = hashlib.sha256((tmp_path / ONNX_NAME).read_bytes()).hexdigest()
        (tmp_path / MANIFEST_NAME).write_text(json.dumps(m))
        diffs = chain_diffs(model, CalibratorRuntime(tmp_path, intra_op_threads=1), frames[:3])
        assert any(parity_failures(d) for d in diffs)

    def test_other_weights_fail(self, runtime, frames):
        torch.manual_seed(1)
        other = RideCalibrator().eval()
        diffs = chain_diffs(other, runtime, frames[:2])
        assert any(parity_failures(d) for d in diffs)


# ------------------------------------------------------------------ runtime on a real graph


class TestRuntime:
    def test_providers_and_sessions(self, runtime, frames):
        assert runtime.providers == ("CPUExecutionProvider",)
        assert runtime.manifest["max_anchors"] == M
        f = frames[1]
        # two sessions through one runtime: each result depends only on its own state
        a0, b0 = runtime.init_state(), runtime.init_state()
        ra, a1 = runtime.step(f["image"], f["prior"], f["floor_mask"], f["uv"], f["z"], f["flow"], a0)
        _, b1 = runtime.step(f["image"], f["prior"], f["floor_mask"], f["uv"][:5], f["z"][:5], None, b0)
        ra2, _ = runtime.step(f["image"], f["prior"], f["floor_mask"], f["uv"], f["z"], f["flow"], a0)
        np.testing.assert_array_equal(ra.depth, ra2.depth)
        assert bool(a1.initialised[0]) and not bool(b1.initialised[0])  # 5 anchors < 8: no valid scale
        assert CalibratorStateArrays.from_bytes(a1.to_bytes()).to_bytes() == a1.to_bytes()
        assert a1.nbytes == 86_470

    def test_truncation_and_float_image(self, runtime, frames):
        f, s = frames[2], runtime.init_state()
        uv = np.concatenate([f["uv"]] * 3)[: M + 40]
        z = np.concatenate([f["z"]] * 3)[: M + 40]
        res, _ = runtime.step(f["image"], f["prior"], f["floor_mask"], uv, z, f["flow"], s)
        image_f32 = f["image"].astype(np.float32) / np.float32(255.0)
        res_m, _ = runtime.step(image_f32, f["prior"], f["floor_mask"], uv[:M], z[:M], f["flow"], s)
        assert res.eta.shape == (M + 40,) and not res.eta[M:].any() and not res.anchor_valid[M:].any()
        np.testing.assert_array_equal(res.eta[:M], res_m.eta)
        np.testing.assert_array_equal(res.depth, res_m.depth)

    def test_bad_inputs(self, runtime, frames):
        from ride.errors import InvalidInputError

        f, s = frames[1], runtime.init_state()
        args = [f["image"], f["prior"], f["floor_mask"], f["uv"], f["z"], f["flow"], s]
        for i, bad in [
            (0, f["image"][:-16]),
            (0, f["image"].astype(np.float64)),
            (1, f["prior"][None]),
            (1, -f["prior"]),
            (2, f["floor_mask"].astype(np.uint8)),
            (3, f["uv"][:, :1]),
            (4, f["z"][:-1]),
            (6, "state"),
        ]:
            with pytest.raises(InvalidInputError):
                runtime.step(*args[:i], bad, *args[i + 1 :])
        small_shapes = {"hidden": (1, 16, 8, 8), "depth_prev": (1, 2, 8, 8)}  # consistent, but not 320×240's
        small = CalibratorStateArrays(
            **{k: np.zeros(small_shapes[k], np.float32) if k in small_shapes else getattr(s, k) for k in STATE_FIELDS}
        )
        with pytest.raises(InvalidInputError, match="hidden"):
            runtime.step(*args[:6], small)

    def test_sha256_mismatch_is_detected(self, exported, tmp_path):
        for name in (ONNX_NAME, MANIFEST_NAME):
            shutil.copy(exported[0] / name, tmp_path / name)
        with (tmp_path / ONNX_NAME).open("ab") as fh:
            fh.write(b"\0")
        with pytest.raises(ConfigError, match="onnx_sha256"):
            CalibratorRuntime(tmp_path)
        assert issubclass(ConfigError, RideError)
