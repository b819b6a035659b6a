"""``ride serve`` and ``ride replay``: entry functions taking their own argv (service/commands.py).

ride serve --map room=map.ply --grpc-port 50051 [--config ride.toml] [--set server.max_sessions=8]
ride replay SEQ --server localhost:50051 --map room --every 2 --json out/replay.json
ride replay SEQ --server replica-a:50051,replica-b:50051 --map room   # rides through a replica failure
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from tqdm import tqdm

from ride.config import SERVER_FLAGS, RideConfig, add_config_arguments, config_from_args
from ride.data.sequence import Sequence
from ride.errors import ConfigError, RideError
from ride.eval.reloc_eval import perturb_pose
from ride.eval.route import frame_record, summarise
from ride.records import environment, write_json
from ride.reloc import RelocStatus
from ride.runtime.pipeline import QueryFrame, Runtime
from ride_client import Frame, NewSession, ProtocolError, RemoteError, RideClient
from service.codec import DepthEncoding, encode_image
from service.grpc_server import serve
from service.logs import TEXT_FORMAT, configure_logging
from service.sessions import FramePolicy, SessionOptions
from service.tracing import configure_tracing

log = logging.getLogger("ride.serve")


def _serve_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ride serve",
        description="serve the streaming runtime over gRPC (and HTTP "
        "with --http-port); every setting is a key of ride.config (ride config show)",
    )
    add_config_arguments(p, ("--preset", "--prior", "--matcher", "--threads", "--second-pass") + SERVER_FLAGS)
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging (else server.log_level)")
    return p


def _say(cfg: RideConfig | None, message: str, *, level: int = logging.INFO, **fields) -> None:
    """A message of ``ride serve`` itself (start-up, an error): printed as ``ride serve: …`` with
    text logs (errors on stderr), a record of logger ``ride.serve`` with ``fields`` with JSON logs."""
    if cfg is not None and cfg.server.log_format == "json":
        log.log(level, message, extra=fields)
    else:
        print(f"ride serve: {message}", file=sys.stderr if level >= logging.ERROR else sys.stdout, flush=True)


def _demo_route(cfg: RideConfig):
    """With server.demo: the synthetic demo world (service.demo_route), served as one more map."""
    if not cfg.server.demo:
        return None
    import atexit
    import shutil
    import tempfile

    from service.demo_route import make_demo_route

    tmp = tempfile.mkdtemp(prefix="ride-demo-")
    atexit.register(shutil.rmtree, tmp, True)
    _say(cfg, "generating the demo world ...")
    return make_demo_route(tmp)


def serve_main(argv: list[str]) -> int:
    """``ride serve``: load the maps and the runtime, serve until SIGINT/SIGTERM."""
    a = _serve_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if a.verbose else logging.INFO, format=TEXT_FORMAT)
    cfg = tracer_provider = None
    try:
        cfg = config_from_args(a)
        configure_logging(logging.DEBUG if a.verbose else cfg.server.log_level, cfg.server.log_format)
        tracer_provider = configure_tracing(cfg.server)
        if cfg.pipeline.prior.startswith("simulated"):
            raise ConfigError(
                "pipeline.prior simulated needs each frame's ground-truth depth, which served frames "
                "do not carry; use fastdepth, map or onnx:PATH"
            )
        demo = _demo_route(cfg)
        maps = dict(cfg.server.maps) | ({demo.map_id: Path(demo.map_path)} if demo else {})
        if not maps:
            raise ConfigError(
                "no maps to serve: give --map NAME=PATH.ply (repeat), server.maps in --config FILE, or RIDE_MAPS"
            )

        def load() -> Runtime:
            from ride.render.ply import read_ply

            return cfg.pipeline.build_runtime({k: read_ply(v) for k, v in maps.items()})

        # the HTTP app listens before the runtime loads (/readyz 503 until attached)
        http = None
        if cfg.server.http_port is not None:
            from service.http_app import HttpBeside

            http = HttpBeside(cfg.server, demo=demo)
        server = serve(load, host=cfg.server.host, port=cfg.server.grpc_port, settings=cfg.server)
        if http is not None:
            http.attach(server.manager)  # one runtime, one SessionManager, both transports
    except RideError as e:
        _say(cfg, f"error: {e}", level=logging.ERROR)
        return 2
    access = ", second-pass reloc" if cfg.pipeline.localizer.second_pass else ""
    access += ", TLS" if cfg.server.tls else ""
    access += f", {len(cfg.server.api_keys)} API keys" if cfg.server.api_keys else ""
    # SIGINT and SIGTERM both stop the server cleanly, also when the parent started it with
    # SIGINT ignored (a background job of a non-interactive shell inherits SIG_IGN, and Python
    # then installs no KeyboardInterrupt handler of its own); installed before the server says
    # it serves, so a signal sent on that line still stops it gracefully
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        _say(
            cfg,
            f"{sorted(maps)} on {cfg.server.host}:{server.port} (gRPC, health SERVING{access}); "
            f"prior {cfg.pipeline.prior}",
            maps=sorted(maps),
            grpc_port=server.port,
            prior=cfg.pipeline.prior,
        )
        if http is not None:
            _say(
                cfg,
                f"HTTP on {http.server.url} (dashboard at /, API at /v1, /readyz, /metrics)",
                http_url=http.server.url,
            )
        server.server.wait_for_termination()
    except KeyboardInterrupt:
        pass
    finally:
        # the first signal stops the server; more of them while it drains change nothing (a
        # second SIGTERM from an impatient supervisor must not cut the graceful stop short)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        server.stop(grace_s=5.0)  # health NOT_SERVING, then the sessions drain (RideServer.stop)
        if http is not None:
            http.stop()
        if tracer_provider is not None:
            tracer_provider.shutdown()  # exports the spans still batched
    return 0


def _replay_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ride replay", description="stream a TUM sequence through a server and score it")
    p.add_argument("seq", help="sequence folder (TUM layout with groundtruth and depth)")
    p.add_argument(
        "--server",
        required=True,
        help="HOST:PORT, or several comma-separated (replicas: the route resumes on the next when one fails)",
    )
    p.add_argument("--map", required=True, help="map name on the server")
    p.add_argument("--every", type=int, default=1)
    p.add_argument("--frames", type=int, default=None, help="at most this many frames")
    p.add_argument("--seed", type=int, default=0, help="coarse-pose noise seed (per frame: [seed, i])")
    p.add_argument("--noise-t", type=float, default=0.05, help="coarse-pose translation error, m")
    p.add_argument("--noise-r", type=float, default=2.0, help="coarse-pose rotation error, degrees")
    p.add_argument(
        "--policy",
        choices=[x.value for x in FramePolicy],
        default=FramePolicy.PROCESS_ALL.value,
        help="PROCESS_ALL (default) rides through failovers; DROP_STALE streams once, without failover",
    )
    p.add_argument("--depth-encoding", choices=[x.value for x in DepthEncoding], default=DepthEncoding.FLOAT32_M.value)
    p.add_argument("--image-format", choices=["raw", "png", "jpeg"], default="raw")
    p.add_argument("--api-key", default=None, help="sent as x-api-key")
    p.add_argument("--tls-ca", default=None, help="PEM file of the server's CA / self-signed cert: use TLS")
    p.add_argument("--result-timeout", type=float, default=30.0, help="s without an answer before failing over")
    p.add_argument("--json", default=None)
    p.add_argument("--quiet", action="store_true")
    return p


def coarse_frames(
    seq: Sequence,
    frames: list[int],
    *,
    seed: int,
    noise_t_m: float,
    noise_r_deg: float,
) -> Iterator[QueryFrame]:
    """Frames with coarse poses = ground truth moved by exactly noise_t_m / noise_r_deg, seeded
    per frame by [seed, i] as in ``ride.eval.route.run_route``."""
    for i in frames:
        T = perturb_pose(seq[i].T_cw, noise_t_m, noise_r_deg, np.random.default_rng([seed, i]))
        yield QueryFrame(seq.load_rgb(i), T, int(round(seq[i].timestamp * 1e9)))


def _scored(res) -> SimpleNamespace:
    """A ride_client Result as ``frame_record`` reads it (status as RelocStatus)."""
    fields = {f.name: getattr(res, f.name) for f in dataclasses.fields(res)}
    return SimpleNamespace(**(fields | {"status": RelocStatus(res.status)}))


def replay(
    client: RideClient,
    seq: Sequence,
    map_id: str,
    frames: list[int],
    *,
    seed: int = 0,
    noise_t_m: float = 0.05,
    noise_r_deg: float = 2.0,
    options: SessionOptions = SessionOptions(),
    image_format: str = "raw",
    progress: bool = False,
) -> dict:
    """Stream ``frames`` of ``seq`` through one server session with ``client`` (a
    ``ride_client.RideClient``). Under PROCESS_ALL the route rides through failovers (each
    frame's result once, resumed on the next endpoint when a replica fails); under DROP_STALE
    it is one plain stream. Returns per-frame records as ``run_route`` writes them, their
    summary, the client-side round-trip latency (from a frame's first send), the frame counts
    (``frames``: sent, results, lost = sent without a result, resends), ``failovers``, per result
    ``{index, frame, timestamp_ns, depth_sha256}`` and ``error`` when the route ended early."""
    cam = seq.camera
    spec = NewSession(
        map_id,
        cam.K,
        cam.width,
        cam.height,
        depth_encoding=options.depth_encoding.value,
        frame_policy=options.frame_policy.value,
    )
    by_ts = {int(round(seq[i].timestamp * 1e9)): i for i in frames}
    records, results, sent_at, latency_ms, dropped = [], [], {}, [], 0

    def timed() -> Iterator[Frame]:
        for f in coarse_frames(seq, frames, seed=seed, noise_t_m=noise_t_m, noise_r_deg=noise_r_deg):
            sent_at[f.timestamp_ns] = time.perf_counter()
            image = f.image if image_format == "raw" else encode_image(f.image, image_format)
            yield Frame(image, f.T_cw_coarse, f.timestamp_ns)

    route = None
    if options.frame_policy is FramePolicy.PROCESS_ALL:
        route = client.stream_route(spec, timed())
        session_id, stream = route.session_id, iter(route)
    else:
        session_id = client.create_session(spec).session_id
        stream = client.stream_frames(session_id, timed())
    error = None
    try:
        for res in tqdm(stream, total=len(frames), desc="replay", disable=not progress):
            latency_ms.append((time.perf_counter() - sent_at[res.timestamp_ns]) * 1e3)
            i = by_ts[res.timestamp_ns]
            dropped += res.dropped_before
            records.append(frame_record(i, _scored(res), seq[i].T_cw, seq.load_depth(i)))
            results.append(
                {"index": res.index, "frame": i, "timestamp_ns": res.timestamp_ns, "depth_sha256": res.depth_sha256}
            )
    except (RemoteError, ProtocolError) as e:  # failover gave up: report what arrived
        error = str(e)
    finally:
        try:
            client.close_session(session_id)
        except RemoteError:
            pass  # the session is gone with its replica, or idles out
    sent = len(sent_at)
    lat = np.asarray(latency_ms)
    return {
        "session_id": session_id,
        "endpoints": list(client.endpoints),
        "frames_sent": len(frames),
        "frames_dropped": dropped,
        "frames": {
            "sent": sent,
            "results": len(results),
            "lost": sent - len(results),  # under DROP_STALE the dropped frames count here too
            "resends": route.resends if route else 0,
            "messages": route.frames_sent if route else sent,
        },
        "failovers": route.failovers if route else 0,
        "error": error,
        "summary": summarise(records),
        "latency_ms": {"median": float(np.median(lat)), "p95": float(np.percentile(lat, 95))} if lat.size else {},
        "records": records,
        "results": results,
    }


def format_replay(res: dict) -> str:
    s, n = res["summary"], res["frames"]
    lines = [
        f"replayed {s['frames']} of {res['frames_sent']} frames ({res['frames_dropped']} dropped), "
        f"reloc success {100 * s['reloc_success']:.0f} %",
        f"frames: {n['sent']} sent, {n['results']} results, {n['lost']} lost; "
        f"{res['failovers']} failovers ({n['resends']} re-sent)",
    ]
    if res.get("error"):
        lines.append(f"stopped early: {res['error']}")
    if s["t_err_cm_median"] is not None:
        lines.append(f"pose error median: {s['t_err_cm_median']:.2f} cm, {s['r_err_deg_median']:.3f}°")
    if s["abs_rel"] is not None:
        lines.append(f"depth: AbsRel {s['abs_rel']:.4f}, δ1 {s['delta1']:.4f}, coverage {s['coverage_mean']:.3f}")
    if res["latency_ms"]:
        lines.append(
            f"round trip: median {res['latency_ms']['median']:.1f} ms, p95 {res['latency_ms']['p95']:.1f} ms; "
            f"server total median {s['timings_ms'].get('total', {}).get('median', float('nan')):.1f} ms"
        )
    return "\n".join(lines)


def replay_main(argv: list[str]) -> int:
    """``ride replay``: print the accuracy table, write the JSON record where asked. A robot log
    (rosbag2 folder, .mcap, ROS 1 .bag) runs through the runtime in this process instead
    (``ride.robot.replay``: ROS results, TUM trajectory, Rerun; docs/robot.md)."""
    from ride.robot.detect import is_robot_log

    log = next((x for x in argv if not x.startswith("-") and is_robot_log(x)), None)
    if log is not None:
        if any(x == "--server" or x.startswith("--server=") for x in argv):
            print(
                f"ride replay: error: {log} is a robot log; it replays through the runtime here "
                "(ride replay LOG --map MAP.ply), not through a server",
                file=sys.stderr,
            )
            return 2
        from ride.commands import install_hint, missing_requirements

        missing = missing_requirements("robot")
        if missing:
            print(
                f"ride replay: error: a robot log needs the 'robot' extra (not installed: {', '.join(missing)}): "
                f"{install_hint('robot')}",
                file=sys.stderr,
            )
            return 2
        from ride.robot.replay import replay_main as replay_log_main

        return replay_log_main(argv)
    a = _replay_parser().parse_args(argv)
    try:
        if a.every < 1:
            raise ConfigError(f"--every must be >= 1, got {a.every}")
        seq = Sequence(a.seq)
        frames = list(range(0, len(seq), a.every))[: a.frames]
        options = SessionOptions(FramePolicy(a.policy), DepthEncoding(a.depth_encoding))
        roots = Path(a.tls_ca).read_bytes() if a.tls_ca else None
        endpoints = [e.strip() for e in a.server.split(",") if e.strip()]
        if not endpoints:
            raise ConfigError(f"--server names no HOST:PORT: {a.server!r}")
        with RideClient(
            endpoints, api_key=a.api_key, root_certificates=roots, result_timeout_s=a.result_timeout
        ) as client:
            res = replay(
                client,
                seq,
                a.map,
                frames,
                seed=a.seed,
                noise_t_m=a.noise_t,
                noise_r_deg=a.noise_r,
                options=options,
                image_format=a.image_format,
                progress=not a.quiet,
            )
    except (RideError, RemoteError, OSError) as e:
        print(f"ride replay: error: {e}", file=sys.stderr)
        return 2
    print(format_replay(res))
    if a.json:
        write_json({"seq": a.seq, "server": a.server, "map": a.map, "environment": environment(), **res}, a.json)
    return 1 if res["error"] else 0
