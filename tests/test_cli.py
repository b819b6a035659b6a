"""The command line end to end on a tiny synthetic sequence: each subcommand runs and writes the
JSON keys its issue specifies."""

import json
import re

import pytest

from ride.cli import main
from ride.synth import generate_sequence


@pytest.fixture(scope="module")
def tiny_seq(tmp_path_factory):
    out = tmp_path_factory.mktemp("seq") / "synth"
    generate_sequence(0, out, n_frames=12, width=320, height=240, n_gaussians=120_000, progress=False)
    return out


def test_reloc_eval_json(tiny_seq, tmp_path, capsys):
    path = tmp_path / "reloc.json"
    rc = main(
        [
            "reloc",
            "eval",
            str(tiny_seq),
            "--map",
            str(tiny_seq / "map.ply"),
            "--matcher",
            "sift,orb",
            "--every",
            "3",
            "--resize-max-px",
            "0",
            "--quiet",
            "--json",
            str(path),
        ]
    )
    assert rc == 0
    r = json.loads(path.read_text())
    assert set(r["matchers"]) == {"sift", "orb"} and r["frames"] == [0, 3, 6, 9]
    assert r["matcher_config"]["resize_max_px"] is None
    m = r["matchers"]["sift"]
    for block in ("coarse", "refined"):
        assert set(m[block]) == {"t_median_m", "t_p90_m", "r_median_deg", "r_p90_deg"}
    assert m["coarse"]["t_median_m"] == pytest.approx(0.05) and m["coarse"]["r_median_deg"] == pytest.approx(2.0)
    assert m["refined"]["t_median_m"] < 0.05
    for key in ("success_rate", "anchors_per_frame", "anchor_rel_err_median", "anchor_within_5pct"):
        assert isinstance(m[key], float)
    assert set(m["ms"]) == {"render", "match", "pnp", "total"}
    assert all(set(v) == {"median", "p95"} for v in m["ms"].values())
    assert "sift" in capsys.readouterr().out


def test_map_build_eval_info(tiny_seq, tmp_path, capsys):
    ply = tmp_path / "built.ply"
    assert main(["map", "build", str(tiny_seq), "--every", "4", "--out", str(ply), "--quiet"]) == 0
    js = tmp_path / "eval.json"
    assert (
        main(
            [
                "map",
                "eval",
                str(tiny_seq),
                "--map",
                str(ply),
                "--every",
                "4",
                "--step",
                "1",
                "--quiet",
                "--json",
                str(js),
            ]
        )
        == 0
    )
    r = json.loads(js.read_text())
    assert r["frames_evaluated"] == 9 and 0 < r["abs_rel"] < 0.2 and r["coverage"] > 0.5 and r["psnr"] > 10
    assert main(["map", "info", str(ply)]) == 0
    assert "Gaussians, SH degree 0" in capsys.readouterr().out


def test_bench_render_quick(tmp_path):
    js = tmp_path / "bench.json"
    assert main(["bench", "render", "--quick", "--repeats", "3", "--json", str(js)]) == 0
    r = json.loads(js.read_text())
    assert {"gaussians", "width", "height", "median_ms", "p95_ms"} <= set(r["rows"][0])
    assert r["reference"]["speedup"] > 1 and r["env"]["cpus"] >= 1


def test_bad_map_is_a_clear_error(tiny_seq, tmp_path, capsys):
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nend_header\n")
    assert main(["map", "info", str(bad)]) == 2
    assert "bad.ply: missing vertex properties" in capsys.readouterr().err


def test_depth_eval_json(tiny_seq, tmp_path):
    js = tmp_path / "eval.json"
    assert (
        main(
            [
                "eval",
                str(tiny_seq),
                "--prior",
                "simulated:1",
                "--anchors",
                "rgbd",
                "--every",
                "2",
                "--outage",
                "4",
                "2",
                "--quiet",
                "--json",
                str(js),
            ]
        )
        == 0
    )
    r = json.loads(js.read_text())
    assert r["simulated_prior"] is True and len(r["frames"]) == 6
    for name in ("uniform_median", "robust_scale", "least_squares"):
        m = r["methods"][name]
        assert {"abs_rel", "delta1", "heldout", "tge", "coverage"} <= set(m)
        assert m["abs_rel"] < r["methods"]["unscaled_prior"]["abs_rel"]
        assert m["outage_coverage"] == 0.0  # per-frame baselines produce nothing without anchors


def test_reloc_eval_and_bench_pipeline_take_the_xfeat_budget(tiny_seq, tmp_path, capsys):
    """--xfeat-top-k reaches the matcher: ride reloc eval records it; ride bench pipeline runs one
    budget (and one pass count) after the other in one process as --config SPECs
    (pipeline.matching.xfeat_top_k=K, pipeline.localizer.second_pass=true), the first as the
    baseline of the ratios."""
    path = tmp_path / "reloc.json"
    assert (
        main(
            [
                "reloc",
                "eval",
                str(tiny_seq),
                "--map",
                str(tiny_seq / "map.ply"),
                "--matcher",
                "xfeat_mnn",
                "--every",
                "6",
                "--xfeat-top-k",
                "40",
                "--quiet",
                "--json",
                str(path),
            ]
        )
        == 0
    )
    r = json.loads(path.read_text())
    assert r["matcher_config"]["xfeat_top_k"] == 40 and r["matchers"]["xfeat_mnn"]["xfeat_top_k"] == 40
    assert r["matchers"]["xfeat_mnn"]["anchors_per_frame"] <= 40

    path = tmp_path / "eval.json"
    assert (
        main(
            [
                "eval",
                str(tiny_seq),
                "--map",
                str(tiny_seq / "map.ply"),
                "--prior",
                "simulated:1",
                "--anchors",
                "reloc",
                "--every",
                "6",
                "--methods",
                "robust_scale",
                "--xfeat-top-k",
                "40",
                "--resize-max-px",
                "0",
                "--quiet",
                "--json",
                str(path),
            ]
        )
        == 0
    )
    e = json.loads(path.read_text())
    assert e["config"]["xfeat_top_k"] == 40 and e["config"]["matcher_resize_max_px"] is None
    assert all(f["n_anchors"] <= 40 for f in e["frames"])
    assert e["config"]["reloc_second_pass"] is False
    assert (
        main(
            [
                "eval",
                str(tiny_seq),
                "--map",
                str(tiny_seq / "map.ply"),
                "--prior",
                "simulated:1",
                "--anchors",
                "reloc",
                "--every",
                "6",
                "--methods",
                "robust_scale",
                "--second-pass",
                "--quiet",
                "--json",
                str(path),
            ]
        )
        == 0
    )
    assert json.loads(path.read_text())["config"]["reloc_second_pass"] is True
    # rgbd mode does not relocalize: the setting (which may come from a serving config file) is
    # recorded as not applying rather than refused
    assert (
        main(
            [
                "eval",
                str(tiny_seq),
                "--prior",
                "simulated:1",
                "--anchors",
                "rgbd",
                "--second-pass",
                "--methods",
                "robust_scale",
                "--quiet",
                "--json",
                str(path),
            ]
        )
        == 0
    )
    assert json.loads(path.read_text())["config"]["reloc_second_pass"] is None

    bench = ["bench", "pipeline", str(tiny_seq), "--map", str(tiny_seq / "map.ply"), "--prior", "simulated"]
    bench += ["--frames", "3", "--every", "3", "--warmup", "1"]  # the same frames for every configuration
    path = tmp_path / "bench.json"
    # the paper preset relocalizes every frame, so each timed frame's anchors come from the budget
    budgets = ["--config", "40=paper,pipeline.matching.xfeat_top_k=40"]
    budgets += ["--config", "2048=paper,pipeline.matching.xfeat_top_k=2048"]
    assert main(bench + budgets + ["--json", str(path)]) == 0
    b = json.loads(path.read_text())
    assert b["baseline"] == "40" and list(b["configs"]) == ["40", "2048"]
    assert [v["xfeat_top_k"] for v in b["configs"].values()] == [40, 2048]
    few, many = (b["configs"][k]["accuracy"]["anchors_mean"] for k in ("40", "2048"))
    assert few <= 40 < many
    assert all(v["timings_ms"]["total"]["median"] > 0 for v in b["configs"].values())
    assert "/ 40:" in capsys.readouterr().out

    passes = ["--config", "1pass=paper", "--config", "2pass=paper,pipeline.localizer.second_pass=true"]
    assert main(bench + passes + ["--json", str(path)]) == 0
    b = json.loads(path.read_text())
    assert b["baseline"] == "1pass" and list(b["configs"]) == ["1pass", "2pass"]
    assert [v["reloc_second_pass"] for v in b["configs"].values()] == [False, True]  # what the Runtime ran with


def test_bench_pipeline_runs_named_configurations_with_cpu(tiny_seq, tmp_path, capsys):
    """ride bench pipeline --config SPEC...: each configuration on the same frames, process CPU per
    frame and per stage, the share relocalized, ratios against the first; a bad SPEC exits 2
    naming it before anything runs."""
    bench = ["bench", "pipeline", str(tiny_seq), "--map", str(tiny_seq / "map.ply"), "--prior", "simulated"]
    bench += ["--frames", "4", "--every", "2", "--warmup", "1"]
    toml = tmp_path / "serial.toml"
    toml.write_text('[pipeline]\npreset = "paper"\noverlap = false\n')
    path = tmp_path / "bench.json"
    specs = ["--config", "realtime", "--config", f"serial={toml},pipeline.localizer.render_scale=0.5"]
    assert main(bench + specs + ["--json", str(path)]) == 0
    b = json.loads(path.read_text())
    assert b["baseline"] == "realtime" and list(b["configs"]) == ["realtime", "serial"] == list(b["ratios"])
    assert b["ratios"]["realtime"] == {"total_median": 1.0, "total_p95": 1.0, "cpu_ms_per_frame": 1.0}
    for label, r in b["configs"].items():
        assert 0 < r["cpu_ms_per_frame"] < float("inf"), label
        assert r["timed_frames"] == 3 and r["timings_ms"]["total"]["n"] == 3
        assert set(r["cpu_ms"]["total"]) == {"median", "p95", "n"} and r["cpu_ms"]["total"]["median"] > 0
        assert 0 <= r["relocalized_share"] <= 1 and sum(r["pose_sources"].values()) == 3
        assert r["memory"]["session_state_bytes"] > 0
        assert all(0 < v < float("inf") for v in b["ratios"][label].values())
    rt, serial = b["configs"]["realtime"], b["configs"]["serial"]
    assert rt["preset"] == "realtime" and rt["overlap"] is True and set(rt["cpu_ms"]) == {"total"}
    assert serial["preset"] == "paper" and serial["overlap"] is False and serial["config"]["source_kind"] == "file"
    assert serial["relocalized_share"] == 1.0 and serial["timings_ms"]["reloc"]["n"] == 3
    assert {"reloc", "prior", "flow", "calibrator"} <= set(serial["cpu_ms"])  # per stage: overlap off
    assert "track" not in serial["timings_ms"]
    out = capsys.readouterr().out
    assert "CPU median ms" in out and "CPU ms/frame" in out and "/ realtime:" in out

    # one configuration: its result as before, with the CPU numbers
    assert main(bench + ["--config", "paper", "--json", str(path)]) == 0
    one = json.loads(path.read_text())
    assert "configs" not in one and one["label"] == "paper" and one["relocalized_share"] == 1.0
    assert one["cpu_ms_per_frame"] > 0 and "CPU" in capsys.readouterr().out

    for spec, named in (
        ("nope", "unknown preset 'nope'"),
        ("realtime,pipeline.tracking.nope=3", "pipeline.tracking.nope"),
        ("realtime,reloc_interval", "'reloc_interval' is no KEY=VALUE"),
        (str(tmp_path / "absent.toml"), "no TOML file"),
    ):
        assert main(bench + ["--config", "paper", "--config", spec]) == 2
        err = capsys.readouterr().err
        assert f"--config {spec!r}" in err and named in err, err


def test_bench_prior_interleaves_specs_against_the_first(tiny_seq, tmp_path, capsys):
    """ride bench prior times each spec on the same frames; the first is the baseline (ratio 1)."""
    path = tmp_path / "prior.json"
    assert (
        main(
            [
                "bench",
                "prior",
                str(tiny_seq),
                "--prior",
                "simulated:1",
                "simulated:2",
                "--frames",
                "3",
                "--warmup",
                "1",
                "--json",
                str(path),
            ]
        )
        == 0
    )
    b = json.loads(path.read_text())
    assert b["baseline"] == "simulated:1" and set(b["variants"]) == {"simulated:1", "simulated:2"}
    assert b["variants"]["simulated:1"]["ratio_median"] == 1.0
    assert all(v["median_ms"] > 0 and v["p95_ms"] >= v["median_ms"] for v in b["variants"].values())
    assert b["frames"] == 3 and b["environment"]["cpus"] >= 1
    assert "baseline simulated:1" in capsys.readouterr().out
    assert main(["bench", "prior", str(tiny_seq), "--prior", "map"]) == 2
    assert "the map prior's cost is the render" in capsys.readouterr().err
    assert main(["bench", "prior", str(tiny_seq), "--prior", "simulated:1", "simulated:1"]) == 2
    assert "distinct prior specs" in capsys.readouterr().err


# ---- commands other packages contribute (ride.commands entry points) ------------------------------


def test_help_lists_every_command_and_version_prints(capsys):
    import importlib.metadata

    from ride.commands import ENTRY_POINT_GROUP

    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    contributed = {ep.name.split(".")[0] for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}
    assert {"serve", "replay", "loadtest", "demo", "train", "export"} <= contributed
    for cmd in contributed | {"synth", "map", "render", "bench", "reloc", "eval", "config"}:
        assert re.search(rf"^    {cmd}\b", text, re.M), cmd
    with pytest.raises(SystemExit):
        main(["bench", "--help"])
    assert re.search(r"^    calibrator\b", capsys.readouterr().out, re.M)
    with pytest.raises(SystemExit):
        main(["export", "--help"])
    text = capsys.readouterr().out
    assert all(re.search(rf"^    {c}\b", text, re.M) for c in ("calibrator", "prior", "xfeat")), text
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    out = capsys.readouterr().out
    assert e.value.code == 0 and re.match(r"ride \d+\.\d+\.\d+\S* \(ride-depth\)\n", out), out
    # the shipped weights by sha256 prefix (those of the runtime's identity), the API, the state format
    from ride.calibrate.calibrator import graph_files, identity_sha256
    from ride.onnx_session import file_sha256
    from ride.paths import ARTIFACTS
    from ride.runtime.state import STATE_VERSION

    graphs = graph_files(ARTIFACTS / "calibrator")
    assert re.search(rf"^calibrator +calibrator\.onnx +sha256 {file_sha256(graphs[0])[:12]}$", out, re.M), out
    if len(graphs) > 1:
        every = identity_sha256([file_sha256(p) for p in graphs])[:12]
        assert re.search(rf"^ +\+ sizes [0-9x, ]+ +\(calibrator_aspect=nearest: sha256 {every}\)$", out, re.M), out
    assert re.search(rf"^matcher +\S+ +sha256 {file_sha256(ARTIFACTS / 'xfeat/xfeat_backbone.onnx')[:12]}$", out, re.M)
    from ride_client._gen import ride_pb2

    assert re.search(rf"^api +{re.escape(ride_pb2.DESCRIPTOR.package)} ", out, re.M), out  # the proto's own package
    assert f"format v{STATE_VERSION}" in out


def test_every_contributed_command_names_a_real_function_and_extra():
    """Each entry point loads a Command without importing its package's heavy modules; its target
    module exists and its extra is one of pyproject's."""
    import importlib.util
    import tomllib
    from pathlib import Path

    from ride.commands import Command, discover

    extras = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]
    cmds = discover()
    assert {
        ("serve",),
        ("replay",),
        ("loadtest",),
        ("demo",),
        ("train",),
        ("export",),
        ("export", "prior"),
        ("export", "calibrator"),
        ("export", "xfeat"),
        ("bench", "calibrator"),
    } <= set(cmds)
    for path, cmd in cmds.items():
        assert isinstance(cmd, Command), (path, cmd)
        module = cmd.target.partition(":")[0]
        assert importlib.util.find_spec(module) is not None, (path, module)
        assert cmd.extra in extras, (path, cmd.extra)


def test_listing_the_commands_imports_no_grpc_or_torch():
    import subprocess
    import sys
    from pathlib import Path

    code = (
        "import sys; from ride.commands import discover; discover(); "
        "bad = [m for m in ('grpc', 'torch', 'fastapi', 'service.main', 'models.train', 'export.calibrator') "
        "if m in sys.modules]; assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1], timeout=120)


def test_a_command_whose_extra_is_missing_answers_in_one_line(monkeypatch, capsys):
    import ride.cli as cli
    from ride.commands import Command

    fake = Command("no_such_module_for_ride_tests:main", "needs an extra", extra="serve")
    real = cli.load
    monkeypatch.setattr(cli, "load", lambda ep: fake if ep.name == "serve" else real(ep))
    monkeypatch.setattr(cli, "missing_requirements", lambda extra: ["grpcio", "fastapi"])
    assert main(["serve", "--map", "x=y.ply"]) == 2
    err = capsys.readouterr().err
    assert err == (
        "ride serve: error: needs the 'serve' extra (not installed: grpcio, fastapi): pip install -e '.[serve]'\n"
    )
    # with the extra installed, a missing module is a bug: it is raised, not explained away
    monkeypatch.setattr(cli, "missing_requirements", lambda extra: [])
    with pytest.raises(ModuleNotFoundError):
        main(["serve"])


def test_export_without_a_subcommand_is_the_calibrator_export():
    from ride.cli import _find_plugin
    from ride.commands import discover

    cmds = discover()
    assert _find_plugin(["export", "--checkpoint", "c.pt", "--out", "d"], cmds) == ("export",)
    assert _find_plugin(["export", "prior", "--from", "x", "y"], cmds) == ("export", "prior")
    assert _find_plugin(["export", "--help"], cmds) is None  # the group's help lists its commands
    assert _find_plugin(["bench", "calibrator"], cmds) == ("bench", "calibrator")
    assert _find_plugin(["bench", "render"], cmds) is None  # a core command
    assert cmds[("export",)].target == cmds[("export", "calibrator")].target
