"""The ``ride`` command line. Each subcommand imports what it needs when it runs.

The core commands are here; serve, replay, loadtest, demo (service/), train (models/) and export,
bench calibrator (export/) are contributed through the ``ride.commands`` entry points
(``ride.commands``), so the core imports none of those packages."""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import logging
import sys
import time
from collections.abc import Mapping
from pathlib import Path

from ride.commands import DISTRIBUTION, Command, discover, entry_points, install_hint, load, missing_requirements
from ride.errors import ConfigError, RideError
from ride.records import write_json

log = logging.getLogger("ride")
_OWN_PACKAGES = {"ride", "service", "models", "export"}


def _emit(table: str, result: dict, json_path: str | None) -> int:
    """Print a command's table and write its JSON record where asked."""
    print(table)
    if json_path:
        write_json(result, json_path)
    return 0


def _cmd_synth(a: argparse.Namespace) -> int:
    from ride.synth import generate_sequence

    t0 = time.perf_counter()
    out = generate_sequence(
        a.seed,
        a.out,
        n_frames=a.frames,
        width=a.width,
        height=a.height,
        fps=a.fps,
        n_gaussians=a.gaussians,
        route=a.route,
        progress=not a.quiet,
    )
    meta = json.loads((Path(out) / "synth.json").read_text())
    print(
        f"wrote {out}: {a.frames} frames {a.width}x{a.height} @ {a.fps:g} Hz, "
        f"world {meta.get('world_gaussians')} Gaussians, map {meta.get('map_gaussians')} "
        f"({time.perf_counter() - t0:.1f} s)"
    )
    return 0


def _cmd_map_build(a: argparse.Namespace) -> int:
    from ride.data.sequence import Sequence
    from ride.render.mapping import build_map
    from ride.render.ply import write_ply

    t0 = time.perf_counter()
    gmap = build_map(Sequence(a.seq), every=a.every, progress=not a.quiet)
    write_ply(a.out, gmap)
    print(f"wrote {a.out}: {len(gmap)} Gaussians from every {a.every}th frame ({time.perf_counter() - t0:.1f} s)")
    return 0


def _cmd_map_eval(a: argparse.Namespace) -> int:
    from ride.data.sequence import Sequence
    from ride.eval.map_eval import evaluate_map
    from ride.render.ply import read_ply

    res = evaluate_map(
        Sequence(a.seq), read_ply(a.map), every=a.every, alpha_min=a.alpha_min, step=a.step, progress=not a.quiet
    )
    res = {"sequence": str(a.seq), "map": str(a.map), **res}
    print(
        f"frames {res['frames_evaluated']}  abs_rel {res['abs_rel']:.4f}  "
        f"coverage {res['coverage']:.3f}  psnr {res['psnr']:.2f} dB"
    )
    if a.json:
        write_json(res, a.json)
    return 0


def _cmd_map_info(a: argparse.Namespace) -> int:
    from ride.render.ply import read_ply

    gmap = read_ply(a.map)
    lo, hi = gmap.bounds()
    print(
        f"{a.map}: {len(gmap)} Gaussians, SH degree {gmap.sh_degree}, bounds "
        f"[{lo[0]:.2f} {lo[1]:.2f} {lo[2]:.2f}] .. [{hi[0]:.2f} {hi[1]:.2f} {hi[2]:.2f}] m, "
        f"median scale {float(gmap.scales.max(1).mean()) * 1000:.1f} mm, "
        f"mean opacity {float(gmap.opacities.mean()):.2f}"
    )
    return 0


def _cmd_render(a: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from ride.data.sequence import Sequence
    from ride.render.ply import read_ply
    from ride.render.renderer import render

    seq = Sequence(a.seq)
    cam, frame = seq.camera, seq[a.frame]
    out = render(read_ply(a.map), frame.T_cw, cam.K, cam.width, cam.height)
    rgb = (out.rgb * 255 + 0.5).astype(np.uint8)
    d = out.depth
    dmax = float(np.percentile(d[out.alpha > 0.5], 99)) if (out.alpha > 0.5).any() else 1.0
    dcol = cv2.applyColorMap((np.clip(d / dmax, 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    dcol[out.alpha < 0.5] = 0
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(a.out, np.concatenate([cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), dcol], axis=1))
    print(f"wrote {a.out} (rgb | depth 0..{dmax:.2f} m), {out.n_visible} visible Gaussians")
    return 0


def _cmd_bench_render(a: argparse.Namespace) -> int:
    from ride.bench.components import bench_render, format_render_table

    cases = [(100_000, 320, 240), (300_000, 640, 480)] if not a.quick else [(20_000, 160, 120)]
    res = bench_render(cases, repeats=a.repeats)
    return _emit(format_render_table(res), res, a.json)


def _matcher_config(a: argparse.Namespace):
    """The MatcherConfig of --xfeat-top-k / --resize-max-px (0 = full resolution), or None when
    neither is given (the matcher's defaults)."""
    from ride.reloc.matching import MatcherConfig

    overrides: dict = {}
    if a.resize_max_px is not None:
        overrides["resize_max_px"] = a.resize_max_px or None
    if a.xfeat_top_k is not None:
        overrides["xfeat_top_k"] = a.xfeat_top_k
    return MatcherConfig(**overrides) if overrides else None


def _cmd_reloc_eval(a: argparse.Namespace) -> int:
    from dataclasses import asdict

    from ride.data.sequence import Sequence
    from ride.eval.reloc_eval import evaluate_matcher, format_table
    from ride.records import environment
    from ride.reloc import LocalizerConfig, PnPConfig
    from ride.reloc.matching import MATCHER_NAMES, MatcherConfig, make_matcher
    from ride.render.ply import read_ply

    seq, gmap = Sequence(a.seq), read_ply(a.map)
    names = list(MATCHER_NAMES) if a.matcher == "all" else a.matcher.split(",")
    frames = list(range(0, len(seq), a.every))
    if a.max_frames:
        frames = frames[: a.max_frames]
    result = {
        "sequence": str(a.seq),
        "map": str(a.map),
        "noise_t_m": a.noise_t,
        "noise_r_deg": a.noise_r,
        "seed": a.seed,
        "frames": frames,
        "env": environment(),
        "matchers": {},
    }
    config = LocalizerConfig(pnp=PnPConfig(method=a.pnp_method, refine=a.pnp_refine), second_pass=a.second_pass)
    result["config"] = asdict(config)
    mcfg = _matcher_config(a)
    result["matcher_config"] = asdict(mcfg or MatcherConfig())
    for name in names:
        matcher = make_matcher(name, mcfg)
        result["matchers"][name] = evaluate_matcher(
            seq,
            gmap,
            matcher,
            noise_t_m=a.noise_t,
            noise_r_deg=a.noise_r,
            seed=a.seed,
            frames=frames,
            config=config,
            progress=not a.quiet,
        )
        result["matchers"][name]["xfeat_top_k"] = getattr(matcher, "top_k", None)
    return _emit(format_table(result), result, a.json)


def _cmd_reloc_compare(a: argparse.Namespace) -> int:
    from dataclasses import asdict

    from ride.data.sequence import Sequence
    from ride.eval.reloc_eval import config_variants, evaluate_matcher, format_compare
    from ride.records import environment
    from ride.reloc.matching import make_matcher
    from ride.render.ply import read_ply

    seq, gmap = Sequence(a.seq), read_ply(a.map)
    frames = list(range(0, len(seq), a.every))
    variants = config_variants()
    names = list(variants) if a.variants == "all" else a.variants.split(",")
    matcher = make_matcher(a.matcher)
    result = {
        "sequence": str(a.seq),
        "map": str(a.map),
        "matcher": a.matcher,
        "frames": frames,
        "env": environment(),
        "configs": {},
        "variants": {},
    }
    for name in names:
        result["configs"][name] = asdict(variants[name])
        result["variants"][name] = evaluate_matcher(
            seq, gmap, matcher, frames=frames, config=variants[name], progress=not a.quiet
        )
    return _emit(format_compare(result), result, a.json)


def _cmd_eval(a: argparse.Namespace) -> int:
    from ride.config import config_from_args
    from ride.data.sequence import Sequence
    from ride.eval.depth import evaluate_depth, format_table, register_checkpoint_methods
    from ride.render.ply import read_ply

    pipeline = config_from_args(a).pipeline  # the serving configuration, with --config / RIDE_* / --set / flags
    if a.checkpoint:  # the torch calibrator's ablations (models/, torch), found by entry point
        register_checkpoint_methods(a.checkpoint)
    seq = Sequence(a.seq)
    result = evaluate_depth(
        seq,
        pipeline=pipeline,
        anchors=a.anchors,
        methods=a.methods.split(","),
        gmap=read_ply(a.map) if a.map else None,
        frames=list(range(0, len(seq), a.every)),
        seed=a.seed,
        outage=tuple(a.outage) if a.outage else None,
        progress=not a.quiet,
    )
    return _emit(format_table(result), result, a.json)


def _bench_config(spec: str, a: argparse.Namespace) -> tuple[str, dict, object]:
    """A ``--config`` SPEC of ``ride bench pipeline``, ``[LABEL=]SOURCE[,KEY=VALUE...]``: its
    label, what it was made of, and its ``PipelineSettings``. SOURCE is a preset
    (``ride.config.PRESETS``) or a TOML file; KEY=VALUE are ``--set`` overrides (a part without
    ``=`` continues the previous value, so list values keep their commas). The command's --set
    and flags apply to every configuration: defaults < preset < file < env < --set < the SPEC's
    overrides < flags."""
    from ride.config import PRESETS, config_from_args

    head, *parts = spec.split(",")
    label, sep, source = head.partition("=")
    if not sep:
        label, source = spec, head
    label, source = label.strip(), source.strip()
    overrides: list[str] = []
    for part in parts:
        if "=" in part:
            overrides.append(part.strip())
        elif overrides:
            overrides[-1] += "," + part
        else:
            raise ConfigError(f"--config {spec!r}: {part!r} is no KEY=VALUE (SPEC is [LABEL=]SOURCE[,KEY=VALUE...])")
    if not label or not source:
        raise ConfigError(f"--config {spec!r}: SPEC is [LABEL=]SOURCE[,KEY=VALUE...] with a label and a source")
    is_preset = source in PRESETS
    if not is_preset and not Path(source).is_file():
        from ride.hints import unknown_name

        if source.endswith(".toml") or "/" in source:
            raise ConfigError(f"--config {spec!r}: no TOML file {source!r}")
        raise ConfigError(f"--config {spec!r}: {unknown_name('preset', source, PRESETS)} and no TOML file of that name")
    ns = argparse.Namespace(**vars(a))
    ns.config = None if is_preset else source
    ns.ride_config_set = [*a.ride_config_set, *([f"pipeline.preset={source}"] if is_preset else []), *overrides]
    try:
        pipeline = config_from_args(ns).pipeline
    except ConfigError as e:
        raise ConfigError(f"--config {spec!r}: {e}") from None
    made_of = {"spec": spec, "source": source, "source_kind": "preset" if is_preset else "file", "overrides": overrides}
    return label, made_of, pipeline


def _cmd_bench_pipeline(a: argparse.Namespace) -> int:
    from ride.bench.pipeline import bench_pipeline, format_comparison, format_pipeline_table, pipeline_ratios
    from ride.config import config_from_args
    from ride.data.sequence import Sequence
    from ride.records import environment
    from ride.render.ply import read_ply

    # every SPEC is resolved before anything runs, so a bad one costs no benchmark time
    configs: dict[str, tuple[dict, object]] = {}
    for spec in a.bench_configs or []:
        label, made_of, pipeline = _bench_config(spec, a)
        if label in configs:
            raise ConfigError(f"--config {spec!r}: the label {label!r} is taken (name it: LABEL=SOURCE,...)")
        configs[label] = (made_of, pipeline)
    if not configs:  # the command's own configuration ($RIDE_CONFIG, --set, flags)
        pipeline = config_from_args(argparse.Namespace(**{**vars(a), "config": None})).pipeline
        configs[pipeline.preset] = ({"spec": None}, pipeline)
    seq = Sequence(a.seq)
    frames = list(range(0, len(seq), a.every))[: a.frames]
    if len(frames) <= a.warmup:
        raise ConfigError(
            f"{len(frames)} frames leave none to time after --warmup {a.warmup}: more --frames or less --every"
        )
    gmap = read_ply(a.map)
    env = environment()
    runs = {}
    # one process, one after the other, same frames: the first configuration is the baseline
    for label, (made_of, pipeline) in configs.items():
        res = bench_pipeline(seq, gmap, pipeline=pipeline, frames=frames, warmup=a.warmup)
        res.update({"label": label, "config": made_of, "seq": a.seq, "map": a.map, "environment": env})
        runs[label] = res
    if len(runs) == 1:
        return _emit(format_pipeline_table(res), res, a.json)
    first = next(iter(runs))
    ratios = pipeline_ratios(runs, first)
    return _emit(format_comparison(runs, first, ratios), {"configs": runs, "baseline": first, "ratios": ratios}, a.json)


def _cmd_bench_prior(a: argparse.Namespace) -> int:
    from ride.bench.components import bench_prior, format_prior_table
    from ride.data.sequence import Sequence
    from ride.records import environment

    try:
        res = bench_prior(Sequence(a.seq), a.prior, frames=a.frames, warmup=a.warmup, threads=a.threads)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    res.update({"seq": a.seq, "environment": environment()})
    return _emit(format_prior_table(res), res, a.json)


def _cmd_config_show(a: argparse.Namespace) -> int:
    from ride.config import config_from_args, format_config

    print(format_config(config_from_args(a)), end="")
    return 0


def _version() -> str:
    try:
        return importlib.metadata.version(DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError:  # a checkout that was never installed
        from ride import __version__

        return __version__


def version_report() -> str:
    """``ride --version``: the package, the weights it ships (sha256 prefixes, what a snapshot's
    identity and the service's /v1/info report in full), the wire API and the state format."""
    from ride import API_VERSION
    from ride.calibrate.calibrator import graph_files, identity_sha256
    from ride.onnx_session import file_sha256
    from ride.paths import ARTIFACTS
    from ride.runtime.state import STATE_VERSION

    lines = [f"ride {_version()} ({DISTRIBUTION})"]
    graphs = [p for p in graph_files(ARTIFACTS / "calibrator") if p.is_file()]
    # the primary graph (what a default runtime identifies itself by); with every working size
    # (pipeline.calibrator_aspect = nearest) the identity covers all of them
    lines.append(f"{'calibrator':<11}calibrator.onnx  sha256 {file_sha256(graphs[0])[:12] if graphs else 'missing'}")
    if len(graphs) > 1:
        sizes = ", ".join(p.parent.name for p in graphs[1:])
        digest = identity_sha256([file_sha256(p) for p in graphs])[:12]
        lines.append(f"{'':<11}+ sizes {sizes}  (calibrator_aspect=nearest: sha256 {digest})")
    for name, path in (
        ("prior", ARTIFACTS / "prior" / "fastdepth_224.onnx"),
        ("matcher", ARTIFACTS / "xfeat" / "xfeat_backbone.onnx"),
    ):
        digest = file_sha256(path)[:12] if path.is_file() else "missing"
        lines.append(f"{name:<11}{path.name}  sha256 {digest}")
    api = f"{API_VERSION} (gRPC package, HTTP /v1)"
    lines += [f"{'api':<11}{api}", f"{'state':<11}session snapshot format v{STATE_VERSION}"]
    return "\n".join(lines)


class _VersionAction(argparse.Action):
    def __init__(self, option_strings, dest, **kw):
        super().__init__(option_strings, dest, nargs=0, help="the package, weights, API and state versions; exit")

    def __call__(self, parser, namespace, values, option_string=None):
        print(version_report())
        parser.exit()


def build_parser(plugins: Mapping[tuple[str, ...], Command | Exception] | None = None) -> argparse.ArgumentParser:
    """The core commands, and a placeholder for each contributed one (``ride.commands``) so that
    ``ride --help`` lists it; ``main`` hands those to their package before parsing."""
    from ride.config import FLAGS, PIPELINE_FLAGS, add_config_arguments
    from ride.reloc import LocalizerConfig, PnPConfig

    plugins = discover() if plugins is None else plugins
    PNP_DEFAULTS, LOC_DEFAULTS = PnPConfig(), LocalizerConfig()
    p = argparse.ArgumentParser(
        prog="ride",
        description="RIDE: dense metric depth from a 3DGS map",
        epilog=None
        if plugins
        else "no commands of other packages are installed: "
        "pip install -e . declares them (serve, demo, train, export, ...)",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    p.add_argument("--version", action=_VersionAction)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("synth", help="generate a synthetic world, its degraded map and a route")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", required=True)
    s.add_argument("--frames", type=int, default=200)
    s.add_argument("--width", type=int, default=640)
    s.add_argument("--height", type=int, default=480)
    s.add_argument("--fps", type=float, default=15.0)
    s.add_argument("--gaussians", type=int, default=300_000, help="static world size")
    s.add_argument(
        "--route",
        choices=["robot", "head"],
        default="robot",
        help="how the camera is carried: robot (slow, the training worlds) or head (a head-mounted camera "
        "on a walking person: faster, gait bob, quick looks around)",
    )
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(fn=_cmd_synth)

    m = sub.add_parser("map", help="build, evaluate or inspect 3DGS maps").add_subparsers(dest="map_cmd", required=True)
    b = m.add_parser("build", help="fuse an RGB-D sequence into a Gaussian map")
    b.add_argument("seq")
    b.add_argument("--every", type=int, default=10, help="use every K-th frame")
    b.add_argument("--out", required=True)
    b.add_argument("--quiet", action="store_true")
    b.set_defaults(fn=_cmd_map_build)
    e = m.add_parser("eval", help="render a map at a sequence's held-out frames against its depth")
    e.add_argument("seq")
    e.add_argument("--map", required=True)
    e.add_argument("--every", type=int, default=10, help="frames ≡ 0 mod K were used to build; skip them")
    e.add_argument("--alpha-min", type=float, default=0.5)
    e.add_argument("--step", type=int, default=5, help="evaluate every STEP-th held-out frame (1 = all)")
    e.add_argument("--quiet", action="store_true")
    e.add_argument("--json")
    e.set_defaults(fn=_cmd_map_eval)
    i = m.add_parser("info", help="print a map's size, SH degree and bounds")
    i.add_argument("map")
    i.set_defaults(fn=_cmd_map_info)

    r = sub.add_parser("render", help="render a map at a sequence frame's pose to a PNG")
    r.add_argument("--map", required=True)
    r.add_argument("--seq", required=True)
    r.add_argument("--frame", type=int, default=0)
    r.add_argument("--out", required=True)
    r.set_defaults(fn=_cmd_render)

    bn = sub.add_parser("bench", help="benchmarks").add_subparsers(dest="bench_cmd", required=True)
    br = bn.add_parser("render", help="CPU renderer speed on synthetic-world maps")
    br.add_argument("--repeats", type=int, default=20)
    br.add_argument("--quick", action="store_true", help="one small case (smoke run)")
    br.add_argument("--json")
    br.set_defaults(fn=_cmd_bench_render)
    bp = bn.add_parser(
        "pipeline",
        help="the streaming runtime per frame: stages (wall and CPU), cold start, memory; named configurations",
        conflict_handler="resolve",  # its --config is the repeatable SPEC below, not the one TOML file
    )
    bp.add_argument("seq", help="a TUM-layout sequence with poses and depth")
    bp.add_argument("--map", required=True)
    bp.add_argument("--frames", type=int, default=40)
    bp.add_argument("--every", type=int, default=1)
    bp.add_argument("--warmup", type=int, default=3)
    bp.add_argument("--json")
    add_config_arguments(bp, ("--prior", "--matcher", "--threads"))
    bp.add_argument(
        "--config",
        dest="bench_configs",
        action="append",
        metavar="SPEC",
        help="a configuration to run, [LABEL=]SOURCE[,KEY=VALUE...]: SOURCE a preset (realtime, paper) or "
        "a TOML file, KEY=VALUE --set-style overrides, e.g. --config paper --config realtime --config "
        "rt4=realtime,pipeline.tracking.reloc_interval=4; repeatable: one after the other on the same "
        "frames, ratios against the first; --set and the flags apply to each; default: the "
        "configuration of $RIDE_CONFIG, --set and the flags",
    )
    bp.set_defaults(fn=_cmd_bench_pipeline)
    bq = bn.add_parser("prior", help="prior backends per frame, interleaved on the same frames")
    bq.add_argument("seq", help="a TUM-layout sequence (with depth, for a simulated prior)")
    bq.add_argument(
        "--prior",
        nargs="+",
        required=True,
        help="prior specs, e.g. onnx:PATH onnx:PATH#flip onnx:PATH#multiscale (the first is the baseline)",
    )
    bq.add_argument("--frames", type=int, default=40)
    bq.add_argument("--warmup", type=int, default=3)
    bq.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    bq.add_argument("--json")
    bq.set_defaults(fn=_cmd_bench_prior)

    rl = sub.add_parser("reloc", help="relocalization front end").add_subparsers(dest="reloc_cmd", required=True)
    re_ = rl.add_parser("eval", help="relocalize a sequence from noisy coarse poses, per matcher")
    re_.add_argument("seq")
    re_.add_argument("--map", required=True)
    re_.add_argument("--matcher", default="all", help="a name, a comma list, or 'all'")
    re_.add_argument("--noise-t", type=float, default=0.05, help="coarse pose translation error (m)")
    re_.add_argument("--noise-r", type=float, default=2.0, help="coarse pose rotation error (deg)")
    re_.add_argument("--seed", type=int, default=0)
    re_.add_argument("--every", type=int, default=1, help="use every K-th frame")
    re_.add_argument("--max-frames", type=int, default=0)
    re_.add_argument(
        "--resize-max-px",
        type=int,
        default=None,
        help="matcher detection size (longer side, px); 0 = full resolution; default: the matcher config's",
    )
    re_.add_argument(
        "--xfeat-top-k",
        type=int,
        default=None,
        help="XFeat keypoints per image; default: the matcher's own (4096 MNN, 1024 LighterGlue)",
    )
    re_.add_argument(
        "--pnp-method", default=PNP_DEFAULTS.method, help="sqpnp | epnp | iterative | usac_magsac | usac_accurate"
    )
    re_.add_argument("--pnp-refine", default=PNP_DEFAULTS.refine, help="lm | vvs | none")
    re_.add_argument(
        "--second-pass",
        action=argparse.BooleanOptionalAction,
        default=LOC_DEFAULTS.second_pass,
        help="render again at the refined pose and re-match",
    )
    re_.add_argument("--quiet", action="store_true")
    re_.add_argument("--json")
    re_.set_defaults(fn=_cmd_reloc_eval)

    rc = rl.add_parser("compare", help="compare localizer settings (PnP variants, thresholds, second pass)")
    rc.add_argument("seq")
    rc.add_argument("--map", required=True)
    rc.add_argument("--matcher", default="xfeat_mnn")
    rc.add_argument("--variants", default="all", help="comma list of names or 'all'")
    rc.add_argument("--every", type=int, default=8)
    rc.add_argument("--quiet", action="store_true")
    rc.add_argument("--json")
    rc.set_defaults(fn=_cmd_reloc_compare)

    ev = sub.add_parser("eval", help="dense metric depth: methods on one prior and one anchor protocol")
    ev.add_argument("seq")
    ev.add_argument("--map", help="the metric 3DGS map (needed for --anchors reloc and --prior map)")
    ev.add_argument("--anchors", default="rgbd", help="rgbd (registered depth, with held-out anchors) | reloc")
    ev.add_argument(
        "--methods",
        default="ride,robust_scale_spatial,uniform_median,robust_scale,least_squares,unscaled_prior",
        help="comma list; ride is the served runtime's depth, robust_scale_spatial its calibrator per frame without memory",
    )
    ev.add_argument("--every", type=int, default=1, help="evaluate every K-th frame")
    ev.add_argument("--outage", type=int, nargs=2, metavar=("START", "LEN"), help="frames without anchors")
    ev.add_argument(
        "--checkpoint",
        help="a trained torch calibrator (ride train): adds ride_torch and the "
        "ablations ride_no_state, robust_scale_spatial, ride_shuffled_* (needs torch)",
    )
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--quiet", action="store_true")
    ev.add_argument("--json")
    add_config_arguments(ev, PIPELINE_FLAGS)  # --prior, --matcher, ... (the matcher's flags: reloc mode)
    ev.set_defaults(fn=_cmd_eval)

    cf = sub.add_parser("config", help="the configuration (pipeline and server) every command reads")
    cfs = cf.add_subparsers(dest="config_cmd", required=True)
    cs = cfs.add_parser(
        "show",
        help="print the effective configuration as TOML, each value with where it came "
        "from (default, file, env, set, flag)",
    )
    add_config_arguments(cs, FLAGS)
    cs.set_defaults(fn=_cmd_config_show)

    _add_plugin_placeholders(sub, {"bench": bn}, plugins)

    return p


def _add_plugin_placeholders(sub, groups: dict, plugins: Mapping[tuple[str, ...], Command | Exception]) -> None:
    """A subparser per contributed command, for ``--help`` only (``main`` dispatches them before
    parsing): ``name`` at the top, ``group.name`` inside a core group (bench) or a group of its own
    (export, whose bare entry point is the group's default command)."""

    def help_of(path):
        cmd = plugins.get(path)
        return cmd.help if isinstance(cmd, Command) else f"(cannot be loaded: {cmd})" if cmd else None

    core = set(sub.choices)
    for path in plugins:
        if path[0] in core and (len(path) == 1 or path[0] not in groups):
            log.debug("ride.commands entry %s is a core command's name; ignored", ".".join(path))
            continue
        if len(path) == 1:
            if not any(len(q) == 2 and q[0] == path[0] for q in plugins):
                sub.add_parser(path[0], help=help_of(path), add_help=False)
        elif len(path) == 2:
            if path[0] not in groups:
                gp = sub.add_parser(path[0], help=help_of(path[:1]) or f"{path[0]} commands")
                groups[path[0]] = gp.add_subparsers(dest=f"{path[0]}_cmd", required=True, metavar="COMMAND")
            groups[path[0]].add_parser(path[1], help=help_of(path), add_help=False)


def _find_plugin(argv: list[str], plugins: Mapping[tuple[str, ...], object]) -> tuple[str, ...] | None:
    """The contributed command that ``argv`` starts with; a group's bare command (``export``)
    when the next word is no subcommand and no request for the group's help."""
    if tuple(argv[:2]) in plugins and len(argv) >= 2:
        return tuple(argv[:2])
    if tuple(argv[:1]) in plugins:
        grouped = any(len(q) == 2 and q[0] == argv[0] for q in plugins)
        if not grouped or argv[1:2] not in ([], ["-h"], ["--help"]):
            return tuple(argv[:1])
    return None


def run_plugin(path: tuple[str, ...], cmd: Command | Exception, argv: list[str]) -> int:
    """Run a contributed command with its own argv. A module of its extra that is not installed
    is one line naming the extra to install, never a traceback."""
    name = "ride " + " ".join(path)
    if not isinstance(cmd, Command):
        print(f"{name}: error: the command cannot be loaded: {cmd}", file=sys.stderr)
        return 2
    try:
        return cmd.load()(argv)
    except ModuleNotFoundError as e:
        if not cmd.extra:
            raise
        missing = missing_requirements(cmd.extra)
        if missing is None:  # no install metadata to read: judge by the module that is missing
            unmet = bool(e.name) and e.name.split(".")[0] not in _OWN_PACKAGES
        else:
            unmet = bool(missing)
        if not unmet:
            raise
        what = f"not installed: {', '.join(missing)}" if missing else f"no module {e.name!r}"
        print(f"{name}: error: needs the '{cmd.extra}' extra ({what}): {install_hint(cmd.extra)}", file=sys.stderr)
        return 2


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    eps = entry_points()
    path = _find_plugin(argv, eps)
    if path is not None:  # only that command's entry point loads
        return run_plugin(path, load(eps[path]), argv[len(path) :])
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        return args.fn(args)
    except RideError as e:
        print(f"ride: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
