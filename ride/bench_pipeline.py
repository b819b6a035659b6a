"""A route through the streaming runtime, scored against ground truth, and its benchmark
(``ride bench pipeline``): per-stage and total median/p95 per frame, cold start, resident memory
of one runtime and the memory each extra session adds.

Coarse poses are the ground truth moved by exactly ``noise_t_m`` / ``noise_r_deg`` in a seeded
random direction per frame (``ride.reloc.evaluate.perturb_pose``), as in ``ride reloc eval``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

import numpy as np

from ride.geometry import pose_error
from ride.pipeline import FrameResult, PipelineConfig, QueryFrame, Runtime, SessionState
from ride.reloc.evaluate import perturb_pose

STAGES = ("render", "match", "pnp", "reloc", "prior", "flow", "calibrator", "total")
VALID_DEPTH_M = (0.3, 20.0)


def rss_bytes() -> int:
    """Resident set size of this process (Linux /proc; 0 where unavailable)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def depth_metrics(depth: np.ndarray, valid: np.ndarray, depth_gt: np.ndarray) -> dict:
    """AbsRel and δ1 (Eq. 16) over valid output ∩ reference 0.3–20 m, with the output's coverage
    of the reference."""
    ref = (depth_gt > VALID_DEPTH_M[0]) & (depth_gt < VALID_DEPTH_M[1])
    m = ref & valid & (depth > 0)
    cov = float(m.sum() / max(ref.sum(), 1))
    if not m.any():
        return {"abs_rel": None, "delta1": None, "coverage": cov, "n": 0}
    d, g = depth[m].astype(np.float64), depth_gt[m].astype(np.float64)
    return {"abs_rel": float(np.mean(np.abs(d - g) / g)), "delta1": float(np.mean(np.maximum(d / g, g / d) < 1.25)),
            "coverage": cov, "n": int(m.sum())}


def run_route(runtime: Runtime, seq, *, map_id: str, frames: list[int] | None = None, seed: int = 0,
              noise_t_m: float = 0.05, noise_r_deg: float = 2.0,
              on_frame: Callable[[int, FrameResult, dict], None] | None = None,
              ) -> tuple[list[dict], SessionState]:
    """Stream ``seq`` (a ``ride.sequence.Sequence`` with poses and depth) through one session.
    Returns one record per frame (pose error, anchors, depth metrics, timings) and the final state."""
    cam = seq.camera
    state = runtime.new_session(map_id, cam.K, cam.width, cam.height)
    records = []
    for i in (range(len(seq)) if frames is None else frames):
        T_gt = seq[i].T_cw
        T_coarse = perturb_pose(T_gt, noise_t_m, noise_r_deg, np.random.default_rng([seed, i]))
        depth_gt = seq.load_depth(i)
        frame = QueryFrame(seq.load_rgb(i), T_coarse, int(round(seq[i].timestamp * 1e9)))
        res, state = runtime.step(frame, state, depth_gt=depth_gt)
        t_err, r_err = pose_error(res.T_cw, T_gt)
        rec = {"index": int(i), "status": res.status.value, "t_err_cm": 100 * float(t_err), "r_err_deg": float(r_err),
               "anchors": int(len(res.anchors_z)), "scale_initialised": res.scale_initialised,
               "flow_used": res.flow_used, **depth_metrics(res.depth, res.valid, depth_gt),
               "timings_ms": res.timings_ms}
        records.append(rec)
        if on_frame is not None:
            on_frame(i, res, rec)
    return records, state


def summarise(records: list[dict]) -> dict:
    """Medians of the per-frame records; depth pooled as a pixel-weighted mean."""
    ok = [r for r in records if r["status"] == "OK"]
    scored = [r for r in records if r["n"]]
    n = sum(r["n"] for r in scored)
    out = {"frames": len(records), "reloc_success": len(ok) / max(len(records), 1),
           "t_err_cm_median": float(np.median([r["t_err_cm"] for r in ok])) if ok else None,
           "r_err_deg_median": float(np.median([r["r_err_deg"] for r in ok])) if ok else None,
           "anchors_mean": float(np.mean([r["anchors"] for r in records])) if records else 0.0,
           "abs_rel": sum(r["abs_rel"] * r["n"] for r in scored) / n if n else None,
           "delta1": sum(r["delta1"] * r["n"] for r in scored) / n if n else None,
           "coverage_mean": float(np.mean([r["coverage"] for r in records])) if records else 0.0}
    out["timings_ms"] = stage_stats(records)
    return out


def stage_stats(records: list[dict], skip: int = 0) -> dict:
    """{stage: {median, p95}} over the records after the first ``skip``."""
    rows = records[skip:]
    out = {}
    for s in STAGES:
        v = [r["timings_ms"][s] for r in rows if s in r["timings_ms"]]
        if v:
            out[s] = {"median": float(np.median(v)), "p95": float(np.percentile(v, 95))}
    return out


def bench_pipeline(seq, gmap, *, prior: str, matcher: str, frames: list[int], warmup: int = 3,
                   extra_sessions: int = 8, threads: int = 2, config: PipelineConfig = PipelineConfig()) -> dict:
    """Cold start (runtime construction and the first frame), per-stage timings over ``frames``
    after ``warmup`` frames, RSS of the loaded runtime and the memory per extra session."""
    rss0 = rss_bytes()
    t0 = time.perf_counter()
    runtime = Runtime({"bench": gmap}, prior=prior, matcher=matcher, config=config, threads=threads)
    t_load = time.perf_counter() - t0
    first, _ = run_route(runtime, seq, map_id="bench", frames=frames[:1])
    t_cold = time.perf_counter() - t0
    records, state = run_route(runtime, seq, map_id="bench", frames=frames)
    rss_runtime = rss_bytes()

    # extra sessions: each steps one frame and is kept alive, as a server holds them
    states = []
    rss_before = rss_bytes()
    for k in range(extra_sessions):
        _, s = run_route(runtime, seq, map_id="bench", frames=frames[k % len(frames):k % len(frames) + 1], seed=k + 1)
        states.append(s)
    rss_after = rss_bytes()
    snap = [len(s.to_bytes()) for s in states]
    return {
        "frames": len(frames), "warmup": warmup, "size": [seq.camera.width, seq.camera.height],
        "working_size": list(runtime.working_size), "prior": prior, "matcher": matcher,
        "providers": runtime.calibrator.providers, "threads": threads,
        "reloc_second_pass": runtime.config.localizer.second_pass,
        "load_s": t_load, "cold_start_s": t_cold, "first_frame_ms": first[0]["timings_ms"]["total"],
        "timings_ms": stage_stats(records, skip=warmup),
        "accuracy": {k: v for k, v in summarise(records[warmup:]).items() if k != "timings_ms"},
        "memory": {"rss_before_runtime_mb": rss0 / 2**20, "rss_runtime_mb": rss_runtime / 2**20,
                   "runtime_mb": (rss_runtime - rss0) / 2**20,
                   "session_state_bytes": int(state.nbytes), "session_snapshot_bytes_median": float(np.median(snap)),
                   "rss_per_extra_session_mb": (rss_after - rss_before) / 2**20 / max(extra_sessions, 1),
                   "extra_sessions": extra_sessions},
    }


def format_pipeline_table(res: dict) -> str:
    t = res["timings_ms"]
    lines = [f"pipeline {res['size'][0]}x{res['size'][1]} (calibrator at {res['working_size'][0]}x"
             f"{res['working_size'][1]}), prior {res['prior']}, matcher {res['matcher']}, "
             f"{res['frames'] - res['warmup']} timed frames",
             f"{'stage':<12} {'median ms':>10} {'p95 ms':>8}"]
    lines += [f"{s:<12} {v['median']:>10.1f} {v['p95']:>8.1f}" for s, v in t.items()]
    m, a = res["memory"], res["accuracy"]
    lines.append(f"cold start {res['cold_start_s']:.2f} s (load {res['load_s']:.2f} s, first frame "
                 f"{res['first_frame_ms']:.0f} ms); runtime RSS +{m['runtime_mb']:.0f} MB; per session state "
                 f"{m['session_state_bytes'] / 1e6:.2f} MB (snapshot {m['session_snapshot_bytes_median'] / 1e6:.2f} MB, "
                 f"RSS +{m['rss_per_extra_session_mb']:.2f} MB)")
    if a.get("abs_rel") is not None:
        lines.append(f"accuracy: reloc {100 * a['reloc_success']:.0f} %, t {a['t_err_cm_median']:.2f} cm, "
                     f"r {a['r_err_deg_median']:.3f}°, AbsRel {a['abs_rel']:.4f}, δ1 {a['delta1']:.4f}, "
                     f"coverage {a['coverage_mean']:.3f}")
    return "\n".join(lines)
