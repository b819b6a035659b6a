"""``ride loadtest``: N concurrent gRPC streaming sessions at F fps each against a running server.

    ride loadtest --server localhost:50051 --sessions 4 --fps 2 --duration 60 [--map NAME] [--seq DIR] [--json P]

Every session is its own channel (as separate robots are), creates a session, streams frames on
a fixed schedule (frame k at start + k/F) and matches each result to its frame by timestamp. A
client keeps at most ``--max-in-flight`` frames unanswered (default 4, the server's default queue):
when the server falls behind, the next frame waits and is sent late (counted as ``late``), so
latency stays bounded and the achieved fps says how far below the target the server got. After
``--duration`` a stream gets ``--grace`` seconds for its last results, then it is cancelled (the
frames still unanswered are counted, not hidden).
Frames come from a TUM-layout sequence (``--seq``) or from a synthetic route generated once into
a cache folder; the route is played forward and back (0 … n−1, n−2 … 1, …) so that the motion
stays continuous, with timestamps k/F apart, and coarse poses = ground truth moved 5 cm / 2°.

Reported: latency send → result (p50/p95/p99 over all results) and, beside it, the server's own
account of each frame: its queue wait (``timings_ms["queue"]``: arrival → start of its step) and
its compute (``timings_ms["total"]``), the share of frames that were relocalized against the map
(when the server reports it), achieved fps per session,
rejections (RESOURCE_EXHAUSTED, with the server's retry hint: a rejected session waits for it,
capped, and tries again until the run ends), other errors by status, and the server's resident
memory sampled once a second through ``GetServerStats``.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import grpc
import numpy as np

from ride.data.sequence import Sequence
from ride.errors import ConfigError, RideError
from ride.eval.reloc_eval import perturb_pose
from ride.records import environment, write_json
from ride.runtime.pipeline import QueryFrame
from service.client import RemoteError, RideClient
from service.codec import DepthEncoding
from service.sessions import FramePolicy, SessionOptions
from service.wire import frame_to_proto, result_from_proto

CACHE_DIR = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "ride" / "loadtest"
REJECTED = frozenset({"RESOURCE_EXHAUSTED"})
MAX_RETRY_WAIT_S = 5.0  # a rejected session retries after the server's hint, at most this long
STATS_EVERY_S = 1.0
LATE_S = 0.010  # a frame sent this long after its slot counts as late


def default_sequence(
    seed: int = 0, n_frames: int = 40, width: int = 320, height: int = 240, cache: Path = CACHE_DIR
) -> Path:
    """The bundled synthetic route, generated once into ``cache`` (same world as
    ``ride synth --seed SEED --frames N --width W --height H``)."""
    from ride.synth import generate_sequence

    root = Path(cache) / f"synth_{seed}_{n_frames}_{width}x{height}"
    if not (root / "synth.json").is_file():
        generate_sequence(seed, root, n_frames=n_frames, width=width, height=height, progress=True)
    return root


def load_frames(seq: Sequence, *, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """(image, coarse T_cw) per frame of the route, forward then back (ping-pong, no jump)."""
    order = list(range(len(seq))) + list(range(len(seq) - 2, 0, -1))
    cache = {
        i: (seq.load_rgb(i), perturb_pose(seq[i].T_cw, 0.05, 2.0, np.random.default_rng([seed, i])))
        for i in range(len(seq))
    }
    return [cache[i] for i in order]


@dataclass
class SessionRecord:
    """What one load-test session saw."""

    slot: int
    session_id: str | None = None
    sent: int = 0
    results: int = 0
    dropped: int = 0
    late: int = 0
    unanswered: int = 0
    latency_ms: list[float] = field(default_factory=list)
    queue_ms: list[float] = field(default_factory=list)  # the server's timings_ms["queue"]
    compute_ms: list[float] = field(default_factory=list)  # the server's timings_ms["total"]
    relocalized: list[bool] = field(default_factory=list)  # per result where the server says
    rejections: list[dict] = field(default_factory=list)  # {code, retry_after_ms, at_s}
    errors: list[dict] = field(default_factory=list)  # {code, details, at_s}
    streaming_s: float = 0.0

    def summary(self) -> dict:
        lat = np.asarray(self.latency_ms)
        return {
            "slot": self.slot,
            "session_id": self.session_id,
            "sent": self.sent,
            "results": self.results,
            "dropped": self.dropped,
            "late": self.late,
            "unanswered": self.unanswered,
            "streaming_s": self.streaming_s,
            "achieved_fps": self.results / self.streaming_s if self.streaming_s > 0 else 0.0,
            "latency_ms": _percentiles(lat),
            "queue_ms": _percentiles(np.asarray(self.queue_ms)),
            "compute_ms": _percentiles(np.asarray(self.compute_ms)),
            "relocalized": _share(self.relocalized),
            "rejections": len(self.rejections),
            "errors": self.errors,
        }


def _percentiles(lat: np.ndarray) -> dict:
    if not lat.size:
        return {}
    return {
        "p50": float(np.percentile(lat, 50)),
        "p95": float(np.percentile(lat, 95)),
        "p99": float(np.percentile(lat, 99)),
        "max": float(lat.max()),
        "n": int(lat.size),
    }


def _share(flags: list[bool]) -> dict:
    """``{"share", "n"}`` of the True flags; empty when there are none (an older server)."""
    return {"share": float(np.mean(flags)), "n": len(flags)} if flags else {}


def _run_session(
    rec: SessionRecord,
    make_client,
    map_id: str,
    camera,
    frames,
    *,
    fps: float,
    t_start: float,
    t_end: float,
    options: SessionOptions,
    image_format: str,
    max_in_flight: int,
    grace_s: float,
) -> None:
    """One session: create (retrying after rejections), stream on schedule until ``t_end``, close."""
    with make_client() as client:
        while True:
            now = time.perf_counter()
            if now >= t_end:
                return
            try:
                info = client.create_session(map_id, camera.K, camera.width, camera.height, options=options)
                break
            except RemoteError as e:
                if e.code not in REJECTED:
                    rec.errors.append({"code": e.code, "details": e.details[:200], "at_s": now - t_start})
                    return
                rec.rejections.append({"code": e.code, "retry_after_ms": e.retry_after_ms, "at_s": now - t_start})
                wait = min(MAX_RETRY_WAIT_S, (e.retry_after_ms or 1000) / 1000)
                time.sleep(max(0.0, min(wait, t_end - time.perf_counter())))
        rec.session_id = info.session_id
        sent_at: dict[int, float] = {}
        room = threading.Semaphore(max_in_flight)  # released per result (and per dropped frame)
        finished = threading.Event()
        t0 = time.perf_counter()
        ts0 = time.time_ns()
        step_ns = int(round(1e9 / fps))

        def paced() -> Iterator:
            k = 0
            while True:
                due = t0 + k / fps
                if due >= t_end:
                    return
                time.sleep(max(0.0, due - time.perf_counter()))
                while not room.acquire(timeout=0.5):  # the server is behind: wait, the frame goes late
                    if finished.is_set() or time.perf_counter() >= t_end:
                        return
                now = time.perf_counter()
                if now >= t_end:
                    return
                rec.late += now - due > LATE_S
                image, T = frames[k % len(frames)]
                f = QueryFrame(image, T, ts0 + k * step_ns)
                sent_at[f.timestamp_ns] = now
                rec.sent += 1
                k += 1
                yield frame_to_proto(info.session_id, f, image_format)

        call = client.stub.StreamFrames(paced(), metadata=client.metadata)
        # past the run's end plus the grace, whatever is still unanswered is cancelled and counted
        timer = threading.Timer(max(0.0, t_end + grace_s - time.perf_counter()), call.cancel)
        timer.daemon = True
        timer.start()
        try:
            for msg in call:
                res = result_from_proto(msg)
                rec.latency_ms.append((time.perf_counter() - sent_at.pop(res.timestamp_ns)) * 1e3)
                if "queue" in res.timings_ms:
                    rec.queue_ms.append(res.timings_ms["queue"])
                if "total" in res.timings_ms:
                    rec.compute_ms.append(res.timings_ms["total"])
                if res.relocalized is not None:
                    rec.relocalized.append(res.relocalized)
                rec.results += 1
                rec.dropped += res.dropped_before
                for _ in range(1 + res.dropped_before):
                    room.release()
        except grpc.RpcError as e:
            if e.code() is not grpc.StatusCode.CANCELLED or not timer.finished.is_set():
                code = e.code().name
                (rec.rejections if code in REJECTED else rec.errors).append(
                    {"code": code, "details": (e.details() or "")[:200], "at_s": time.perf_counter() - t_start}
                )
        finally:
            finished.set()
            timer.cancel()
            rec.streaming_s = min(time.perf_counter(), t_end) - t0
            rec.unanswered = rec.sent - rec.results - rec.dropped
            try:
                client.close_session(info.session_id)
            except RemoteError as e:
                rec.errors.append(
                    {"code": e.code, "details": f"close: {e.details[:200]}", "at_s": time.perf_counter() - t_start}
                )


def run_loadtest(
    make_client,
    *,
    sessions: int,
    fps: float,
    duration_s: float,
    frames,
    camera,
    map_id: str | None = None,
    options: SessionOptions = SessionOptions(),
    image_format: str = "raw",
    stagger_s: float | None = None,
    max_in_flight: int = 4,
    grace_s: float = 10.0,
) -> dict:
    """Run ``sessions`` concurrent streams for ``duration_s``; ``make_client()`` opens a
    ``RideClient`` (one per session, one for the stats sampler). Sessions start spread over one
    frame period (``stagger_s``, default 1/fps) so that their frames do not arrive in lockstep."""
    if sessions < 1 or fps <= 0 or duration_s <= 0 or max_in_flight < 1 or grace_s < 0:
        raise ConfigError(
            f"loadtest needs sessions >= 1, fps > 0, duration > 0, max_in_flight >= 1, grace >= 0 "
            f"(got {sessions}, {fps}, {duration_s}, {max_in_flight}, {grace_s})"
        )
    with make_client() as probe:
        maps = [m.map_id for m in probe.list_maps()]
        if map_id is None:
            map_id = maps[0]
        elif map_id not in maps:
            raise ConfigError(f"map {map_id!r} is not served (maps: {maps})")
        stats0 = probe.server_stats()
    stagger = (1.0 / fps if stagger_s is None else stagger_s) / sessions
    records = [SessionRecord(slot=k) for k in range(sessions)]
    samples: list[dict] = []
    load: list[tuple[float, float, float]] = [os.getloadavg()]
    stop = threading.Event()

    def sample() -> None:
        with make_client() as c:
            while not stop.wait(STATS_EVERY_S):
                try:
                    s = c.server_stats()
                    samples.append({"t_s": time.perf_counter() - t_start, **s})
                except RemoteError:
                    pass
                load.append(os.getloadavg())

    t_start = time.perf_counter()
    t_end = t_start + duration_s
    sampler = threading.Thread(target=sample, name="loadtest-stats", daemon=True)
    sampler.start()
    threads = []
    for k, rec in enumerate(records):
        th = threading.Thread(
            target=_run_session,
            name=f"loadtest-{k}",
            daemon=True,
            args=(rec, make_client, map_id, camera, frames),
            kwargs=dict(
                fps=fps,
                t_start=t_start,
                t_end=t_end + k * stagger,
                options=options,
                image_format=image_format,
                max_in_flight=max_in_flight,
                grace_s=grace_s,
            ),
        )
        threads.append(th)
        th.start()
        time.sleep(stagger)
    for th in threads:
        th.join(timeout=duration_s + grace_s + 60)
    hung = [k for k, th in enumerate(threads) if th.is_alive()]
    stop.set()
    sampler.join(timeout=10)
    wall = time.perf_counter() - t_start
    with make_client() as probe:
        stats1 = probe.server_stats()

    def pooled(name: str) -> np.ndarray:
        return np.concatenate([np.zeros(0)] + [np.asarray(getattr(r, name), np.float64) for r in records])

    per = [r.summary() for r in records]
    served = [p for p in per if p["session_id"] is not None]
    rss = [s["rss_bytes"] for s in samples] + [stats0["rss_bytes"], stats1["rss_bytes"]]
    errors = Counter(e["code"] for r in records for e in r.errors)
    la = np.asarray(load)
    return {
        "config": {
            "sessions": sessions,
            "fps": fps,
            "duration_s": duration_s,
            "map": map_id,
            "frame_size": [camera.width, camera.height],
            "policy": options.frame_policy.value,
            "depth_encoding": options.depth_encoding.value,
            "image_format": image_format,
            "max_in_flight": max_in_flight,
            "grace_s": grace_s,
        },
        "wall_s": wall,
        "latency_ms": _percentiles(pooled("latency_ms")),
        "queue_ms": _percentiles(pooled("queue_ms")),
        "compute_ms": _percentiles(pooled("compute_ms")),
        "relocalized": _share([x for r in records for x in r.relocalized]),
        "sessions_served": len(served),
        "achieved_fps": {
            "per_session": [p["achieved_fps"] for p in served],
            "min": min((p["achieved_fps"] for p in served), default=0.0),
            "mean": float(np.mean([p["achieved_fps"] for p in served])) if served else 0.0,
            "total": sum(p["results"] for p in served) / duration_s,
        },
        "frames": {
            "sent": sum(p["sent"] for p in per),
            "results": sum(p["results"] for p in per),
            "dropped": sum(p["dropped"] for p in per),
            "late": sum(p["late"] for p in per),
            "unanswered": sum(p["unanswered"] for p in per),
        },
        "rejections": {
            "total": sum(len(r.rejections) for r in records),
            "sessions_never_served": sessions - len(served),
            "codes": dict(Counter(x["code"] for r in records for x in r.rejections)),
            "retry_after_ms": sorted(
                {x["retry_after_ms"] for r in records for x in r.rejections if x.get("retry_after_ms") is not None}
            )[:10],
        },
        "errors": {"total": sum(errors.values()), "codes": dict(errors), "hung_sessions": hung},
        "server": {
            "rss_mb_start": stats0["rss_bytes"] / 2**20,
            "rss_mb_end": stats1["rss_bytes"] / 2**20,
            "rss_mb_max": max(rss) / 2**20,
            "peak_rss_mb": stats1["peak_rss_bytes"] / 2**20,
            "sessions_live_max": max([s["sessions_live"] for s in samples] + [stats0["sessions_live"]]),
            "sessions_live_end": stats1["sessions_live"],
            "max_sessions": stats1["max_sessions"],
            "rss_mb_samples": [round(s["rss_bytes"] / 2**20, 1) for s in samples],
        },
        "load_average": {
            "start": list(load[0]),
            "end": list(load[-1]),
            "mean_1min": float(la[:, 0].mean()),
            "max_1min": float(la[:, 0].max()),
        },
        "per_session": per,
    }


def format_loadtest(res: dict) -> str:
    c, lat, r, e, s = res["config"], res["latency_ms"], res["rejections"], res["errors"], res["server"]
    fps = res["achieved_fps"]
    lines = [
        f"loadtest: {c['sessions']} sessions x {c['fps']:g} fps for {c['duration_s']:g} s on map {c['map']!r} "
        f"({c['frame_size'][0]}x{c['frame_size'][1]}, {c['policy']})"
    ]
    if lat:
        lines.append(
            f"latency send->result: p50 {lat['p50']:.0f} ms, p95 {lat['p95']:.0f} ms, p99 {lat['p99']:.0f} ms "
            f"(max {lat['max']:.0f}, {lat['n']} results)"
        )
    for name, key in (("server queue wait", "queue_ms"), ("server compute", "compute_ms")):
        q = res.get(key) or {}
        if q:
            lines.append(
                f"{name}: p50 {q['p50']:.0f} ms, p95 {q['p95']:.0f} ms, p99 {q['p99']:.0f} ms (max {q['max']:.0f})"
            )
    rl = res.get("relocalized") or {}
    if rl:
        lines.append(f"relocalized: {100 * rl['share']:.0f} % of {rl['n']} frames")
    lines.append(
        f"achieved fps per session: min {fps['min']:.2f}, mean {fps['mean']:.2f} "
        f"({res['sessions_served']} sessions served, total {fps['total']:.2f} fps)"
    )
    fr = res["frames"]
    lines.append(
        f"frames: {fr['sent']} sent, {fr['results']} answered, {fr['late']} sent late (server behind), "
        f"{fr['dropped']} dropped, {fr['unanswered']} unanswered at the end"
    )
    lines.append(
        f"rejections: {r['total']} {r['codes'] or ''} ({r['sessions_never_served']} sessions never served); "
        f"errors: {e['total']} {e['codes'] or ''}" + (f"; HUNG {e['hung_sessions']}" if e["hung_sessions"] else "")
    )
    lines.append(
        f"server RSS: start {s['rss_mb_start']:.0f} MB, max {s['rss_mb_max']:.0f} MB, end {s['rss_mb_end']:.0f} MB "
        f"(peak {s['peak_rss_mb']:.0f} MB); sessions live max {s['sessions_live_max']}/{s['max_sessions']}"
    )
    la = res["load_average"]
    lines.append(
        f"load average (1 min) during the run: mean {la['mean_1min']:.2f}, max {la['max_1min']:.2f} "
        f"on {os.cpu_count()} CPUs"
    )
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ride loadtest", description="concurrent streaming sessions against a server")
    p.add_argument("--server", required=True, help="HOST:PORT")
    p.add_argument("--sessions", type=int, default=1)
    p.add_argument("--fps", type=float, default=2.0, help="frames per second per session")
    p.add_argument("--duration", type=float, default=60.0, help="seconds of streaming")
    p.add_argument("--map", default=None, help="map name on the server (default: the first it lists)")
    p.add_argument("--seq", default=None, help="TUM-layout sequence (default: the bundled synthetic route, cached)")
    p.add_argument(
        "--synth-size",
        type=int,
        nargs=2,
        default=(320, 240),
        metavar=("W", "H"),
        help="size of the bundled synthetic route (seed 0, 40 frames)",
    )
    p.add_argument("--policy", choices=[x.value for x in FramePolicy], default=FramePolicy.PROCESS_ALL.value)
    p.add_argument("--depth-encoding", choices=[x.value for x in DepthEncoding], default=DepthEncoding.FLOAT32_M.value)
    p.add_argument("--image-format", choices=["raw", "png", "jpeg"], default="raw")
    p.add_argument("--max-in-flight", type=int, default=4, help="unanswered frames per session before it waits")
    p.add_argument("--grace", type=float, default=10.0, help="seconds for the last results after --duration")
    p.add_argument("--api-key", default=None, help="sent as x-api-key")
    p.add_argument("--tls-ca", default=None, help="PEM file of the server's CA / self-signed cert: use TLS")
    p.add_argument("--json", default=None)
    return p


def loadtest_main(argv: list[str]) -> int:
    """``ride loadtest``: print the table, write the JSON record where asked."""
    a = _parser().parse_args(argv)
    try:
        seq = Sequence(a.seq if a.seq else default_sequence(width=a.synth_size[0], height=a.synth_size[1]))
        frames = load_frames(seq)
        roots = Path(a.tls_ca).read_bytes() if a.tls_ca else None

        def make_client() -> RideClient:
            return RideClient(a.server, api_key=a.api_key, root_certificates=roots, timeout_s=30.0)

        res = run_loadtest(
            make_client,
            sessions=a.sessions,
            fps=a.fps,
            duration_s=a.duration,
            frames=frames,
            camera=seq.camera,
            map_id=a.map,
            options=SessionOptions(FramePolicy(a.policy), DepthEncoding(a.depth_encoding)),
            image_format=a.image_format,
            max_in_flight=a.max_in_flight,
            grace_s=a.grace,
        )
    except (RideError, OSError) as e:
        print(f"ride loadtest: error: {e}", file=sys.stderr)
        return 2
    print(format_loadtest(res))
    if a.json:
        write_json({"server": a.server, "seq": str(seq.root), "environment": environment(), **res}, a.json)
    return 1 if res["errors"]["total"] or res["errors"]["hung_sessions"] else 0
