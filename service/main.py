"""``ride serve`` and ``ride replay``: entry points taking their own argv (``ride.cli`` delegates).

    ride serve --map room=map.ply --prior map --grpc-port 50051
    ride replay SEQ --server localhost:50051 --map room --every 2 --json out/replay.json
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ride.bench import environment, write_json
from ride.bench_pipeline import depth_metrics, summarise
from ride.errors import ConfigError, RideError
from ride.geometry import pose_error
from ride.pipeline import QueryFrame, Runtime
from ride.reloc.evaluate import perturb_pose
from ride.sequence import Sequence
from service.client import RideClient
from service.codec import DepthEncoding
from service.grpc_server import ServerSettings, serve
from service.sessions import FramePolicy, SessionOptions

log = logging.getLogger("ride.serve")
DEFAULTS = ServerSettings()


def parse_maps(specs: list[str]) -> dict[str, Path]:
    """``NAME=PATH.ply`` arguments → {name: path}; ConfigError naming a bad or repeated one."""
    out: dict[str, Path] = {}
    for spec in specs:
        name, sep, path = spec.partition("=")
        if not sep or not name or not path:
            raise ConfigError(f"--map must be NAME=PATH.ply, got {spec!r}")
        if name in out:
            raise ConfigError(f"--map {name!r} is given twice")
        if not Path(path).is_file():
            raise ConfigError(f"--map {name}: {path} is not a file")
        out[name] = Path(path)
    return out


def _serve_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ride serve", description="serve the streaming runtime over gRPC")
    p.add_argument("--map", action="append", required=True, metavar="NAME=PATH.ply", help="a map by name (repeat)")
    p.add_argument("--prior", default="map", help="onnx:PATH | map (simulated needs ground truth: not servable)")
    p.add_argument("--matcher", default=None, help="matcher name (default: the runtime's)")
    p.add_argument("--host", default="127.0.0.1", help="interface to listen on (0.0.0.0: all)")
    p.add_argument("--grpc-port", type=int, default=50051)
    p.add_argument("--max-sessions", type=int, default=DEFAULTS.max_sessions)
    p.add_argument("--max-queued", type=int, default=DEFAULTS.max_queued_frames, help="queued frames per session")
    p.add_argument("--idle-timeout", type=float, default=DEFAULTS.idle_timeout_s, help="seconds")
    p.add_argument("--max-message-mb", type=float, default=DEFAULTS.max_message_bytes / 2**20)
    p.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def serve_main(argv: list[str]) -> int:
    """``ride serve``: load the maps and the runtime, serve until SIGINT/SIGTERM."""
    a = _serve_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if a.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        if a.prior.startswith("simulated"):
            raise ConfigError("--prior simulated needs each frame's ground-truth depth, which served frames do not "
                              "carry; use map or onnx:PATH")
        maps = parse_maps(a.map)
        settings = ServerSettings(max_sessions=a.max_sessions, max_queued_frames=a.max_queued,
                                  idle_timeout_s=a.idle_timeout, max_message_bytes=int(a.max_message_mb * 2**20))

        def load() -> Runtime:
            from ride.matching import DEFAULT_MATCHER
            from ride.ply import read_ply
            return Runtime({k: read_ply(v) for k, v in maps.items()}, prior=a.prior,
                           matcher=a.matcher or DEFAULT_MATCHER, threads=a.threads)

        server = serve(load, host=a.host, port=a.grpc_port, settings=settings)
    except RideError as e:
        print(f"ride serve: error: {e}", file=sys.stderr)
        return 2
    print(f"ride serve: {sorted(maps)} on {a.host}:{server.port} (gRPC, health SERVING)", flush=True)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        server.server.wait_for_termination()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop(grace_s=5.0)
    return 0


def _replay_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ride replay", description="stream a TUM sequence through a server and score it")
    p.add_argument("seq", help="sequence folder (TUM layout with groundtruth and depth)")
    p.add_argument("--server", required=True, help="HOST:PORT")
    p.add_argument("--map", required=True, help="map name on the server")
    p.add_argument("--every", type=int, default=1)
    p.add_argument("--frames", type=int, default=None, help="at most this many frames")
    p.add_argument("--seed", type=int, default=0, help="coarse-pose noise seed (per frame: [seed, i])")
    p.add_argument("--noise-t", type=float, default=0.05, help="coarse-pose translation error, m")
    p.add_argument("--noise-r", type=float, default=2.0, help="coarse-pose rotation error, degrees")
    p.add_argument("--policy", choices=[x.value for x in FramePolicy], default=FramePolicy.PROCESS_ALL.value)
    p.add_argument("--depth-encoding", choices=[x.value for x in DepthEncoding], default=DepthEncoding.FLOAT32_M.value)
    p.add_argument("--image-format", choices=["raw", "png", "jpeg"], default="raw")
    p.add_argument("--json", default=None)
    p.add_argument("--quiet", action="store_true")
    return p


def coarse_frames(seq: Sequence, frames: list[int], *, seed: int, noise_t_m: float, noise_r_deg: float,
                  ) -> Iterator[QueryFrame]:
    """Frames with coarse poses = ground truth moved by exactly noise_t_m / noise_r_deg, seeded
    per frame by [seed, i] as in ``ride.bench_pipeline.run_route``."""
    for i in frames:
        T = perturb_pose(seq[i].T_cw, noise_t_m, noise_r_deg, np.random.default_rng([seed, i]))
        yield QueryFrame(seq.load_rgb(i), T, int(round(seq[i].timestamp * 1e9)))


def replay(client: RideClient, seq: Sequence, map_id: str, frames: list[int], *, seed: int = 0,
           noise_t_m: float = 0.05, noise_r_deg: float = 2.0, options: SessionOptions = SessionOptions(),
           image_format: str = "raw", progress: bool = False) -> dict:
    """Stream ``frames`` of ``seq`` through one server session; per-frame records as
    ``run_route`` writes them, their summary and the client-side round-trip latency."""
    cam = seq.camera
    info = client.create_session(map_id, cam.K, cam.width, cam.height, options=options)
    by_ts = {int(round(seq[i].timestamp * 1e9)): i for i in frames}
    records, sent_at, latency_ms, dropped = [], {}, [], 0

    def timed() -> Iterator[QueryFrame]:
        for f in coarse_frames(seq, frames, seed=seed, noise_t_m=noise_t_m, noise_r_deg=noise_r_deg):
            sent_at[f.timestamp_ns] = time.perf_counter()
            yield f

    try:
        results = client.stream_frames(info.session_id, timed(), image_format=image_format)
        for res in tqdm(results, total=len(frames), desc="replay", disable=not progress):
            latency_ms.append((time.perf_counter() - sent_at[res.timestamp_ns]) * 1e3)
            i = by_ts[res.timestamp_ns]
            dropped += res.dropped_before
            t_err, r_err = pose_error(res.T_cw, seq[i].T_cw)
            records.append({"index": i, "status": res.status.value, "t_err_cm": 100 * float(t_err),
                            "r_err_deg": float(r_err), "anchors": int(len(res.anchors_z)),
                            "scale_initialised": res.scale_initialised, "flow_used": res.flow_used,
                            **depth_metrics(res.depth, res.valid, seq.load_depth(i)), "timings_ms": res.timings_ms})
    finally:
        client.close_session(info.session_id)
    lat = np.asarray(latency_ms)
    return {"session_id": info.session_id, "frames_sent": len(frames), "frames_dropped": dropped,
            "summary": summarise(records),
            "latency_ms": {"median": float(np.median(lat)), "p95": float(np.percentile(lat, 95))} if lat.size else {},
            "records": records}


def format_replay(res: dict) -> str:
    s = res["summary"]
    lines = [f"replayed {s['frames']} of {res['frames_sent']} frames ({res['frames_dropped']} dropped), "
             f"reloc success {100 * s['reloc_success']:.0f} %"]
    if s["t_err_cm_median"] is not None:
        lines.append(f"pose error median: {s['t_err_cm_median']:.2f} cm, {s['r_err_deg_median']:.3f}°")
    if s["abs_rel"] is not None:
        lines.append(f"depth: AbsRel {s['abs_rel']:.4f}, δ1 {s['delta1']:.4f}, coverage {s['coverage_mean']:.3f}")
    if res["latency_ms"]:
        lines.append(f"round trip: median {res['latency_ms']['median']:.1f} ms, p95 {res['latency_ms']['p95']:.1f} ms; "
                     f"server total median {s['timings_ms'].get('total', {}).get('median', float('nan')):.1f} ms")
    return "\n".join(lines)


def replay_main(argv: list[str]) -> int:
    """``ride replay``: print the accuracy table, write the JSON record where asked."""
    a = _replay_parser().parse_args(argv)
    try:
        if a.every < 1:
            raise ConfigError(f"--every must be >= 1, got {a.every}")
        seq = Sequence(a.seq)
        frames = list(range(0, len(seq), a.every))[: a.frames]
        options = SessionOptions(FramePolicy(a.policy), DepthEncoding(a.depth_encoding))
        with RideClient(a.server) as client:
            res = replay(client, seq, a.map, frames, seed=a.seed, noise_t_m=a.noise_t, noise_r_deg=a.noise_r,
                         options=options, image_format=a.image_format, progress=not a.quiet)
    except RideError as e:
        print(f"ride replay: error: {e}", file=sys.stderr)
        return 2
    print(format_replay(res))
    if a.json:
        write_json({"seq": a.seq, "server": a.server, "map": a.map, "environment": environment(), **res}, a.json)
    return 0
