"""ride.eval.depth: the methods × frames evaluation harness on a tiny synthetic world."""

import json
from dataclasses import replace

import numpy as np
import pytest

from ride.data.sequence import Sequence
from ride.errors import ConfigError
from ride.eval.depth import (
    METHODS,
    AnchorSamplerConfig,
    DepthEvalConfig,
    FrameInputs,
    evaluate_depth,
    format_table,
    register_method,
    sample_rgbd_anchors,
)
from ride.geometry import pose_error
from ride.render.ply import read_ply
from ride.runtime.pipeline import PipelineConfig
from ride.synth import generate_sequence

BASELINES = ["uniform_median", "robust_scale", "least_squares"]
ALL = BASELINES + ["unscaled_prior"]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = generate_sequence(
        0, tmp_path_factory.mktemp("synth"), n_frames=8, width=160, height=120, n_gaussians=60_000, progress=False
    )
    return Sequence(root), read_ply(root / "map.ply")


@pytest.fixture(scope="module")
def sim_result(world):
    seq, _ = world
    return evaluate_depth(seq, prior_spec="simulated", anchors="rgbd", methods=ALL, outage=(3, 2))


class _GroundTruth:
    """Returns the registered depth itself: the harness must score it AbsRel 0, TGE 0."""

    def __init__(self, seq):
        self.seq = seq

    def reset(self):
        pass

    def step(self, inputs: FrameInputs):
        d = self.seq.load_depth(inputs.index)
        return d, d > 0


class TestSampler:
    def test_heldout_disjoint_from_input_and_capped(self, world):
        seq, _ = world
        img, d = seq.load_rgb(0), seq.load_depth(0)
        a = sample_rgbd_anchors(img, d, np.random.default_rng(0), AnchorSamplerConfig(max_anchors=40))
        assert len(a.z) == 40 and len(a.z_heldout) > 10
        inp = {tuple(p) for p in a.uv.tolist()}
        held = {tuple(p) for p in a.uv_heldout.tolist()}
        assert not inp & held
        # Clean: the z are the registered depth at those (integer corner) pixels.
        u, v = a.uv[:, 0].astype(int), a.uv[:, 1].astype(int)
        np.testing.assert_allclose(a.z, d[v, u], rtol=1e-6)
        assert (a.z >= 0.3).all() and (a.z <= 20).all()

    def test_heldout_fraction_and_seeding(self, world):
        seq, _ = world
        img, d = seq.load_rgb(1), seq.load_depth(1)
        cfg = AnchorSamplerConfig(max_anchors=10_000)
        a = sample_rgbd_anchors(img, d, np.random.default_rng(5), cfg)
        b = sample_rgbd_anchors(img, d, np.random.default_rng(5), cfg)
        n = len(a.z) + len(a.z_heldout)
        assert abs(len(a.z_heldout) - 0.2 * n) <= 1
        np.testing.assert_array_equal(a.uv, b.uv)

    def test_config_rejects_bad_values(self):
        with pytest.raises(ConfigError):
            AnchorSamplerConfig(heldout_frac=1.0)
        with pytest.raises(ConfigError):
            AnchorSamplerConfig(max_anchors=0)
        with pytest.raises(ConfigError, match="did you mean 'reloc'"):
            DepthEvalConfig(anchors="relco")
        with pytest.raises(ConfigError):
            DepthEvalConfig(outage=(2, 0))


class TestEvaluateRgbd:
    def test_structure_and_json(self, sim_result):
        r = json.loads(json.dumps(sim_result, allow_nan=False))  # JSON-ready: no NaN anywhere
        assert {"sequence", "prior", "anchors", "frames", "methods", "simulated_prior"} <= set(r)
        assert r["anchors"] == "rgbd" and r["prior"] == "simulated" and len(r["frames"]) == 8
        for m in ALL:
            assert {"abs_rel", "delta1", "heldout", "tge", "coverage", "outage_coverage"} <= set(r["methods"][m])
            assert set(r["frames"][0]["methods"][m]) >= {"abs_rel", "delta1", "coverage", "heldout", "tge"}
        assert r["frames"][0]["methods"]["least_squares"]["tge"] is None  # no previous frame

    def test_simulated_flag(self, sim_result):
        assert sim_result["simulated_prior"] is True
        assert "SIMULATED PRIOR" in format_table(sim_result)

    def test_baselines_beat_unscaled_prior(self, sim_result):
        m = sim_result["methods"]
        assert m["unscaled_prior"]["abs_rel"] > 0.5  # the relative prior is far from metric
        for b in BASELINES:
            assert m[b]["abs_rel"] < 0.15, (b, m[b])
            assert m[b]["abs_rel"] < 0.3 * m["unscaled_prior"]["abs_rel"]
            assert m[b]["delta1"] > 0.9
            assert 0 < m[b]["heldout"] < 0.15
            assert np.isfinite(m[b]["tge"]) and 0 <= m[b]["tge"] < 0.1
            assert m[b]["tge_pairs"] == 4  # 7 pairs less the 3 touching outage frames 3, 4

    def test_outage_gives_per_frame_baselines_no_depth(self, sim_result):
        for f in sim_result["frames"]:
            assert f["outage"] == (3 <= f["index"] < 5)
            assert (f["n_anchors"] == 0) == f["outage"]
        for b in BASELINES:
            m = sim_result["methods"][b]
            assert m["outage_coverage"] == 0.0
            assert m["coverage"] == pytest.approx(
                6 / 8 * np.mean([f["methods"][b]["coverage"] for f in sim_result["frames"] if not f["outage"]])
            )
            for f in sim_result["frames"]:
                if f["outage"]:
                    assert f["methods"][b]["abs_rel"] is None and f["methods"][b]["coverage"] == 0.0
        # The unscaled prior does not need anchors, so it keeps its coverage in the outage.
        assert sim_result["methods"]["unscaled_prior"]["outage_coverage"] > 0.9

    def test_map_prior(self, world):
        seq, gmap = world
        r = evaluate_depth(seq, prior_spec="map", anchors="rgbd", methods=BASELINES, gmap=gmap, frames=[0, 1, 2, 3])
        assert r["simulated_prior"] is False
        for b in BASELINES:
            assert r["methods"][b]["abs_rel"] < 0.15 and r["methods"][b]["delta1"] > 0.85
        with pytest.raises(ConfigError, match="gmap"):
            evaluate_depth(seq, prior_spec="map", anchors="rgbd", methods=BASELINES, frames=[0])

    def test_custom_method_scored_exactly(self, world):
        seq, _ = world
        register_method("gt_depth_test", lambda: _GroundTruth(seq), overwrite=True)
        try:
            r = evaluate_depth(
                seq, prior_spec="simulated", anchors="rgbd", methods=["gt_depth_test"], frames=[0, 1, 2, 3]
            )
        finally:
            METHODS.pop("gt_depth_test")
        m = r["methods"]["gt_depth_test"]
        assert m["abs_rel"] == pytest.approx(0.0, abs=1e-7)
        assert m["delta1"] == 1.0 and m["coverage"] == 1.0
        assert m["tge"] == pytest.approx(0.0, abs=1e-6) and m["tge_pairs"] == 3
        assert m["heldout"] < 1e-6

    def test_observer_sees_every_output_and_its_tge_terms(self, world):
        # the observer gets each method's output per frame; rebuilding Eq. 17 from it with
        # ride.eval.metrics.tge_residual gives the harness's own per-frame TGE exactly
        from ride.eval.metrics import tge_residual

        seq, _ = world
        seen: list[dict] = []
        frames = [0, 1, 2, 3]
        r = evaluate_depth(
            seq, prior_spec="simulated", anchors="rgbd", methods=BASELINES[:2], frames=frames, observer=seen.append
        )
        assert [(o["index"], o["method"]) for o in seen] == [(i, m) for i in frames for m in BASELINES[:2]]
        assert seen[0]["corr"] is None and all(o["corr"] is not None for o in seen[2:])
        for k in range(2, len(seen)):
            o, p = seen[k], seen[k - 2]
            e, om = tge_residual(
                o["depth"], p["depth"], o["valid"], p["valid"], o["depth_gt"], p["depth_gt"], o["corr"][0], o["corr"][1]
            )
            want = r["frames"][k // 2]["methods"][o["method"]]["tge"]
            assert om.any() and np.abs(e[om]).mean() == pytest.approx(want, rel=1e-12)
            assert np.all(e[~om] == 0.0)

    def test_unknown_method_and_duplicate_registration(self, world):
        seq, _ = world
        with pytest.raises(ConfigError, match="did you mean 'robust_scale'"):
            evaluate_depth(seq, prior_spec="simulated", anchors="rgbd", methods=["robust_scal"])
        with pytest.raises(ConfigError, match="already registered"):
            register_method("robust_scale", METHODS["robust_scale"])


def test_reloc_mode_with_sift(tmp_path):
    root = generate_sequence(0, tmp_path, n_frames=3, width=320, height=240, n_gaussians=60_000, progress=False)
    seq, gmap = Sequence(root), read_ply(root / "map.ply")
    r = evaluate_depth(seq, prior_spec="simulated", anchors="reloc", methods=BASELINES, gmap=gmap, matcher="sift")
    assert r["anchors"] == "reloc" and r["simulated_prior"] is True
    assert all(f["reloc_status"] == "OK" and f["n_anchors"] >= 8 and f["n_heldout"] == 0 for f in r["frames"])
    for b in BASELINES:
        m = r["methods"][b]
        assert m["heldout"] is None  # no held-out set in the robot protocol
        assert m["abs_rel"] < 0.15 and m["delta1"] > 0.85 and m["coverage"] > 0.9
        assert np.isfinite(m["tge"])
    with pytest.raises(ConfigError, match="gmap"):
        evaluate_depth(seq, prior_spec="simulated", anchors="reloc", methods=BASELINES)


def test_reloc_mode_passes_the_matcher_config(tmp_path):
    """pipeline_config's matcher reaches the runtime: a 40-keypoint XFeat budget leaves fewer
    anchors than the default one, and the budget in use is recorded in the run's config."""
    from ride.reloc.matching import MatcherConfig

    root = generate_sequence(0, tmp_path, n_frames=2, width=320, height=240, n_gaussians=60_000, progress=False)
    seq, gmap = Sequence(root), read_ply(root / "map.ply")
    runs = {
        k: evaluate_depth(
            seq,
            prior_spec="simulated",
            anchors="reloc",
            methods=BASELINES[:1],
            gmap=gmap,
            pipeline_config=None if k is None else replace(PipelineConfig(), matcher=MatcherConfig(xfeat_top_k=k)),
        )
        for k in (None, 40)
    }
    assert runs[None]["config"]["xfeat_top_k"] == 4096 and runs[40]["config"]["xfeat_top_k"] == 40
    few, many = ([f["n_anchors"] for f in runs[k]["frames"]] for k in (40, None))
    assert all(a <= 40 for a in few) and all(a > b for a, b in zip(many, few))


def test_reloc_mode_passes_the_localizer_config(tmp_path):
    """pipeline_config's localizer reaches the runtime: with the second pass (render again at the
    refined pose, re-match, PnP again) the refined pose is that of the second match, so its error
    differs from the one-pass run's on some frame (the anchor count does not tell: surface anchors
    fill the anchor budget either way); the setting is recorded (None in rgbd mode, which does not
    relocalize)."""

    root = generate_sequence(0, tmp_path, n_frames=3, width=320, height=240, n_gaussians=60_000, progress=False)
    seq, gmap = Sequence(root), read_ply(root / "map.ply")
    runs = {
        p: evaluate_depth(
            seq,
            prior_spec="simulated",
            anchors="reloc",
            methods=BASELINES[:1],
            gmap=gmap,
            noise_r_deg=4.0,
            pipeline_config=_second_pass(p),
        )
        for p in (False, True)
    }
    assert runs[False]["config"]["reloc_second_pass"] is False and runs[True]["config"]["reloc_second_pass"] is True
    assert all(f["reloc_status"] == "OK" for r in runs.values() for f in r["frames"])
    one, two = ([(f["t_err_cm"], f["r_err_deg"]) for f in runs[p]["frames"]] for p in (False, True))
    assert one != two
    r = evaluate_depth(
        seq,
        prior_spec="simulated",
        anchors="rgbd",
        methods=BASELINES[:1],
        frames=[0],
        pipeline_config=_second_pass(True),
    )
    assert r["config"]["reloc_second_pass"] is None


def _second_pass(on: bool) -> PipelineConfig:
    base = PipelineConfig()
    return replace(base, localizer=replace(base.localizer, second_pass=on))


def test_method_ride_is_the_runtime_step(tmp_path):
    """One path: method ``ride`` scores exactly what ``Runtime.step`` returns for the same frames
    and coarse poses (bit-identical depth, same statuses), the baselines see that step's anchors,
    and the JSON names the prior and the path that ran."""
    from ride.eval.reloc_eval import perturb_pose
    from ride.runtime.pipeline import QueryFrame, Runtime

    root = generate_sequence(0, tmp_path, n_frames=4, width=320, height=240, n_gaussians=60_000, progress=False)
    seq, gmap = Sequence(root), read_ply(root / "map.ply")
    frames = [0, 2, 3]
    seen = {}
    r = evaluate_depth(
        seq,
        prior_spec="simulated",
        anchors="reloc",
        methods=["ride", "uniform_median"],
        gmap=gmap,
        frames=frames,
        observer=lambda o: seen.setdefault((o["index"], o["method"]), o["depth"]),
    )
    assert r["served"]["path"] == "ride.runtime.pipeline.step"
    assert r["served"]["prior_spec"] == "simulated" and r["served"]["prior_kind"] == "simulated"
    runtime = Runtime({"m": gmap}, prior="simulated")
    state = runtime.new_session("m", seq.camera.K, seq.camera.width, seq.camera.height)
    for f, i in zip(r["frames"], frames):
        T = perturb_pose(seq[i].T_cw, 0.05, 2.0, np.random.default_rng([0, i]))
        res, state = runtime.step(
            QueryFrame(seq.load_rgb(i), T, int(round(seq[i].timestamp * 1e9))), state, depth_gt=seq.load_depth(i)
        )
        assert f["reloc_status"] == res.status.value and f["n_anchors"] == len(res.anchors_z)
        np.testing.assert_array_equal(seen[(i, "ride")], res.depth)
        # the pose record is the served pose against ground truth, and where it came from
        t_err, r_err = pose_error(res.T_cw, seq[i].T_cw)
        assert f["pose_source"] == res.pose_source
        assert f["t_err_cm"] == pytest.approx(100 * t_err, abs=1e-9)
        assert f["r_err_deg"] == pytest.approx(r_err, abs=1e-9)
    assert r["methods"]["ride"]["abs_rel"] is not None
    pose = r["pose"]
    assert pose["n"] == len(frames) and sum(v["n"] for v in pose["by_source"].values()) == len(frames)
    assert pose["t_err_cm_median"] == pytest.approx(np.median([f["t_err_cm"] for f in r["frames"]]))
    assert pose["relocalized_share"] == sum(f["pose_source"] == "reloc" for f in r["frames"]) / len(frames)
    assert "pose over all 3 frames" in format_table(r)


def test_default_prior_is_the_packaged_fastdepth(world):
    seq, _ = world
    r = evaluate_depth(seq, anchors="rgbd", methods=["ride", "uniform_median"], frames=[0, 1])
    assert r["prior"] == "fastdepth" and r["served"]["prior_kind"] == "learned"
    assert r["served"]["prior_resolved"].endswith("ride/artifacts/prior/fastdepth_224.onnx")
    assert r["simulated_prior"] is False
