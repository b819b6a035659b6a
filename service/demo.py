"""``ride demo``: the main job through the streaming service, with nothing to download.

Makes the synthetic world of seed 0 and its route (as ``ride.runtime.demo``), starts the gRPC server
in-process on a free local port over one runtime (render → match → PnP-RANSAC → anchors → prior
→ flow → ONNX calibrator), and streams the route through it with ``RideClient`` from coarse
poses 5 cm / 2° off, one session whose state lives on the server. Prints per frame the pose
error, anchors and depth against the world's ground truth, then a summary — the same table as
``ride demo --local`` (``ride.runtime.demo``, which steps the runtime directly; the numbers agree).

Needs only the ``serve`` extra: nothing here or below imports torch.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from ride.config import PipelineSettings, add_config_arguments, config_from_args
from ride.errors import ConfigError, RideError
from ride.eval.route import frame_record, summarise
from ride.runtime.demo import prior_record


def run_demo(
    out: Path,
    *,
    n_frames: int = 60,
    seed: int = 0,
    pipeline: PipelineSettings = PipelineSettings(),
    width: int = 640,
    height: int = 480,
    n_gaussians: int = 300_000,
) -> dict:
    """Generate the route, serve the runtime of ``pipeline`` (``ride.config``) over gRPC
    in-process, stream the route; print the table and return the record written to
    ``out/demo.json``."""
    from ride.data.sequence import Sequence
    from ride.render.ply import read_ply
    from ride.synth import generate_sequence
    from service.client import RideClient
    from service.grpc_server import ServerSettings, serve

    prior = pipeline.prior
    if prior.startswith("simulated"):
        raise ConfigError(
            "--prior simulated needs each frame's ground-truth depth, which served frames do not carry; "
            "use map or onnx:PATH, or ride demo --local"
        )
    out = Path(out)
    t0 = time.perf_counter()
    seq_dir = generate_sequence(
        seed,
        out / f"synth_{seed}",
        n_frames=n_frames,
        width=width,
        height=height,
        n_gaussians=n_gaussians,
        progress=True,
    )
    t_synth = time.perf_counter() - t0
    seq = Sequence(seq_dir)
    t0 = time.perf_counter()
    runtime = pipeline.build_runtime({"synth": read_ply(Path(seq_dir) / "map.ply")})
    server = serve(runtime, host="127.0.0.1", port=0, settings=ServerSettings(max_sessions=2))
    t_load = time.perf_counter() - t0
    cam = seq.camera
    try:
        print(
            f"\nRIDE demo: synthetic route seed {seed}, {len(seq)} frames {cam.width}x{cam.height} (generated in "
            f"{t_synth:.1f} s); gRPC server on 127.0.0.1:{server.port} ready in {t_load:.1f} s: matcher "
            f"{pipeline.matcher}, prior {prior}, calibrator ONNX at {runtime.working_size[0]}x"
            f"{runtime.working_size[1]} on {', '.join(runtime.calibrator.providers)}"
        )
        print(
            f"{'frame':>5} {'status':<16} {'t cm':>6} {'r °':>6} {'anchors':>7} {'α':>7} {'AbsRel':>7} {'δ1':>6} "
            f"{'cover':>6} {'ms':>6}"
        )
        records, latency_ms, state_bytes = _stream(RideClient, server.port, seq, seed)
    finally:
        server.stop(grace_s=2)
    s = summarise(records)
    t = s["timings_ms"]["total"]
    lat = np.asarray(latency_ms)
    fmt = lambda v, f: "—" if v is None else f.format(v)
    print(
        f"\nsummary: reloc success {100 * s['reloc_success']:.1f} %, pose error median "
        f"{fmt(s['t_err_cm_median'], '{:.2f}')} cm / {fmt(s['r_err_deg_median'], '{:.3f}')}°, "
        f"{s['anchors_mean']:.0f} anchors per frame; depth AbsRel {fmt(s['abs_rel'], '{:.4f}')}, "
        f"δ1 {fmt(s['delta1'], '{:.4f}')}, coverage {s['coverage_mean']:.3f}; {t['median']:.0f} ms per frame "
        f"median (p95 {t['p95']:.0f}) on the server, {np.median(lat):.0f} ms send→result over gRPC (frames sent "
        f"back to back: includes queueing); "
        f"session state {state_bytes / 1e6:.2f} MB"
    )
    print("depth is scored against the world's ground truth, which has moving objects the map does not")
    rec = {
        "seed": seed,
        **prior_record(runtime, prior),
        "transport": "grpc",
        "summary": s,
        "round_trip_ms": {"median": float(np.median(lat)), "p95": float(np.percentile(lat, 95))},
        "frames": records,
    }
    (out / "demo.json").write_text(json.dumps(rec, indent=2) + "\n")
    print(f"wrote {out / 'demo.json'}")
    return rec


def _stream(client_cls, port: int, seq, seed: int) -> tuple[list[dict], list[float], int]:
    """Stream the whole route in one session; per-frame records as ``run_route`` writes them."""
    from service.main import coarse_frames

    cam = seq.camera
    frames = list(range(len(seq)))
    by_ts = {int(round(seq[i].timestamp * 1e9)): i for i in frames}
    records, latency_ms, sent_at = [], [], {}
    with client_cls(f"127.0.0.1:{port}") as client:
        sid = client.create_session("synth", cam.K, cam.width, cam.height).session_id

        def timed():
            for f in coarse_frames(seq, frames, seed=seed, noise_t_m=0.05, noise_r_deg=2.0):
                sent_at[f.timestamp_ns] = time.perf_counter()
                yield f

        for res in client.stream_frames(sid, timed()):
            latency_ms.append((time.perf_counter() - sent_at[res.timestamp_ns]) * 1e3)
            i = by_ts[res.timestamp_ns]
            rec = frame_record(i, res, seq[i].T_cw, seq.load_depth(i))
            records.append(rec)
            _show(i, res, rec)
        state_bytes = client.get_session(sid).state_bytes
        client.close_session(sid)
    return records, latency_ms, state_bytes


def _show(i: int, res, rec: dict) -> None:
    f = lambda v, s: "     —" if v is None else s.format(v)
    print(
        f"{i:>5} {rec['status']:<16} {rec['t_err_cm']:>6.2f} {rec['r_err_deg']:>6.3f} {rec['anchors']:>7} "
        f"{res.alpha_global:>7.3f} {f(rec['abs_rel'], '{:>7.4f}')} {f(rec['delta1'], '{:>6.3f}')} "
        f"{rec['coverage']:>6.3f} {rec['timings_ms']['total']:>6.0f}",
        flush=True,
    )


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ride demo",
        description="the main job on an embedded default (nothing to "
        "download), streamed through an in-process gRPC server",
    )
    p.add_argument("--out", default="out/demo")
    p.add_argument("--frames", type=int, default=60, help="frames of the synthetic route")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--local", action="store_true", help="step the runtime directly, no server (ride.runtime.demo)")
    add_config_arguments(p, ("--preset", "--prior", "--matcher", "--threads", "--second-pass"))
    return p


def demo_main(argv: list[str]) -> int:
    """``ride demo``: the gRPC demo (``--local``: ``ride.runtime.demo``, no server)."""
    a = _parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        if a.frames < 2:
            raise ConfigError(f"--frames must be >= 2, got {a.frames}")
        pipeline = config_from_args(a).pipeline
        if a.local:
            from ride.runtime.demo import run_demo as run_local

            return run_local(Path(a.out), n_frames=a.frames, seed=a.seed, pipeline=pipeline)
        run_demo(Path(a.out), n_frames=a.frames, seed=a.seed, pipeline=pipeline)
    except RideError as e:
        print(f"ride demo: error: {e}", file=sys.stderr)
        return 2
    return 0
