"""``ride bench pipeline``: the streaming runtime per frame over a scored route (``ride.eval.route``):
per-stage and total wall median/p95, the process CPU per frame, the share of frames that
relocalized, cold start, resident memory of one runtime and the memory each extra session adds.

CPU is process CPU (``time.process_time``: every thread of the process, so the prior/flow side
thread and the numba and onnxruntime pools count). ``cpu_ms_per_frame`` is the process CPU while
the timed steps ran divided by their count; per-stage CPU comes from ``FrameResult.cpu_ms`` and
exists only with ``pipeline.overlap`` false (otherwise the side thread runs concurrently and only
the step's total is attributable)."""

from __future__ import annotations

import math
import time
from collections import Counter

import numpy as np

from ride.config import PipelineSettings
from ride.eval.route import run_route, stage_stats, summarise
from ride.records import rss_bytes


class _TimedSteps:
    """A runtime whose ``step`` also records the process CPU it took (seconds, one per call)."""

    def __init__(self, runtime) -> None:
        self._runtime = runtime
        self.cpu_s: list[float] = []

    def __getattr__(self, name: str):
        return getattr(self._runtime, name)

    def step(self, *args, **kwargs):
        c0 = time.process_time()
        out = self._runtime.step(*args, **kwargs)
        self.cpu_s.append(time.process_time() - c0)
        return out


def bench_pipeline(
    seq, gmap, *, pipeline: PipelineSettings, frames: list[int], warmup: int = 3, extra_sessions: int = 8
) -> dict:
    """The runtime of ``pipeline`` (``ride.config``) over ``gmap``: cold start (runtime
    construction and the first frame), per-stage wall and CPU timings over ``frames`` after
    ``warmup`` frames, process CPU per timed frame, the share relocalized, RSS of the loaded
    runtime and the memory per extra session."""
    rss0 = rss_bytes()
    t0 = time.perf_counter()
    runtime = pipeline.build_runtime({"bench": gmap})
    t_load = time.perf_counter() - t0
    first, _ = run_route(runtime, seq, map_id="bench", frames=frames[:1])
    t_cold = time.perf_counter() - t0
    timed = _TimedSteps(runtime)
    records, state = run_route(timed, seq, map_id="bench", frames=frames)
    rss_runtime = rss_bytes()
    rows, cpu_timed = records[warmup:], timed.cpu_s[warmup:]

    # extra sessions: each steps one frame and is kept alive, as a server holds them
    states = []
    rss_before = rss_bytes()
    for k in range(extra_sessions):
        _, s = run_route(runtime, seq, map_id="bench", frames=frames[k % len(frames) : k % len(frames) + 1], seed=k + 1)
        states.append(s)
    rss_after = rss_bytes()
    snap = [len(s.to_bytes()) for s in states]
    return {
        "frames": len(frames),
        "warmup": warmup,
        "timed_frames": len(rows),
        "size": [seq.camera.width, seq.camera.height],
        "working_size": list(runtime.working_size_for(seq.camera.width, seq.camera.height)),
        "prior": pipeline.prior,
        "matcher": pipeline.matcher,
        "providers": runtime.calibrator.providers,
        "threads": pipeline.threads,
        "preset": pipeline.preset,
        "overlap": runtime.config.overlap,
        "tracking": runtime.config.tracking.enabled,
        "xfeat_top_k": runtime.config.matcher.xfeat_top_k,
        "reloc_second_pass": runtime.config.localizer.second_pass,
        "load_s": t_load,
        "cold_start_s": t_cold,
        "first_frame_ms": first[0]["timings_ms"]["total"],
        "timings_ms": stage_stats(records, skip=warmup),
        "cpu_ms_per_frame": 1e3 * sum(cpu_timed) / len(cpu_timed) if cpu_timed else math.nan,
        "cpu_ms": stage_stats(records, skip=warmup, key="cpu_ms"),
        "relocalized_share": sum(r["relocalized"] for r in rows) / len(rows) if rows else math.nan,
        "pose_sources": dict(Counter(r["pose_source"] for r in rows)),
        "accuracy": {k: v for k, v in summarise(rows).items() if k != "timings_ms"},
        "memory": {
            "rss_before_runtime_mb": rss0 / 2**20,
            "rss_runtime_mb": rss_runtime / 2**20,
            "runtime_mb": (rss_runtime - rss0) / 2**20,
            "session_state_bytes": int(state.nbytes),
            "session_snapshot_bytes_median": float(np.median(snap)),
            "rss_per_extra_session_mb": (rss_after - rss_before) / 2**20 / max(extra_sessions, 1),
            "extra_sessions": extra_sessions,
        },
    }


def _ms(v: float | None, width: int) -> str:
    return f"{'—':>{width}}" if v is None or not math.isfinite(v) else f"{v:>{width}.1f}"


def format_pipeline_table(res: dict) -> str:
    t, c = res["timings_ms"], res.get("cpu_ms", {})
    n = res.get("timed_frames", res["frames"] - res["warmup"])
    label = f"{res['label']}: " if res.get("label") else ""
    lines = [
        f"{label}pipeline {res['size'][0]}x{res['size'][1]} (calibrator at {res['working_size'][0]}x"
        f"{res['working_size'][1]}), preset {res.get('preset', '—')}, prior {res['prior']}, matcher "
        f"{res['matcher']}, {n} timed frames",
        f"{'stage':<12} {'n':>4} {'median ms':>10} {'p95 ms':>8} {'CPU median ms':>14}",
    ]
    lines += [
        f"{s:<12} {v.get('n', n):>4} {v['median']:>10.1f} {v['p95']:>8.1f} {_ms(c.get(s, {}).get('median'), 14)}"
        for s, v in t.items()
    ]
    if "cpu_ms_per_frame" in res:
        tot = c.get("total", {})
        sources = ", ".join(f"{k} {v}" for k, v in sorted(res.get("pose_sources", {}).items()))
        lines.append(
            f"CPU {res['cpu_ms_per_frame']:.1f} ms per frame (process CPU over the timed steps; step total "
            f"median {_ms(tot.get('median'), 0)}, p95 {_ms(tot.get('p95'), 0)} ms"
            + ("" if len(c) > 1 else "; per stage only with pipeline.overlap false")
            + f"); relocalized {100 * res['relocalized_share']:.0f} % of frames ({sources})"
        )
    m, a = res["memory"], res["accuracy"]
    lines.append(
        f"cold start {res['cold_start_s']:.2f} s (load {res['load_s']:.2f} s, first frame "
        f"{res['first_frame_ms']:.0f} ms); runtime RSS +{m['runtime_mb']:.0f} MB; per session state "
        f"{m['session_state_bytes'] / 1e6:.2f} MB (snapshot {m['session_snapshot_bytes_median'] / 1e6:.2f} MB, "
        f"RSS +{m['rss_per_extra_session_mb']:.2f} MB)"
    )
    if a.get("abs_rel") is not None:
        lines.append(
            f"accuracy: pose OK {100 * a['reloc_success']:.0f} %, t {a['t_err_cm_median']:.2f} cm, "
            f"r {a['r_err_deg_median']:.3f}°, AbsRel {a['abs_rel']:.4f}, δ1 {a['delta1']:.4f}, "
            f"coverage {a['coverage_mean']:.3f}"
        )
    return "\n".join(lines)


RATIO_KEYS = ("total_median", "total_p95", "cpu_ms_per_frame")


def _headline(res: dict) -> dict:
    t = res["timings_ms"].get("total", {})
    return {
        "total_median": t.get("median", math.nan),
        "total_p95": t.get("p95", math.nan),
        "cpu_ms_per_frame": res.get("cpu_ms_per_frame", math.nan),
    }


def pipeline_ratios(runs: dict[str, dict], baseline: str) -> dict[str, dict]:
    """{label: {total_median, total_p95, cpu_ms_per_frame}} of each run over ``baseline``'s."""
    base = _headline(runs[baseline])
    out = {}
    for label, res in runs.items():
        h = _headline(res)
        out[label] = {k: h[k] / base[k] if base[k] and math.isfinite(base[k]) else math.nan for k in RATIO_KEYS}
    return out


def format_comparison(runs: dict[str, dict], baseline: str, ratios: dict[str, dict]) -> str:
    """Each run's table, then one line per run: total wall median / p95, CPU per frame, the share
    relocalized, and their ratios to the baseline (the first)."""
    w = max(12, *(len(k) for k in runs))
    lines = ["\n\n".join(format_pipeline_table(r) for r in runs.values()), ""]
    lines.append(
        f"{'config':<{w}} {'median ms':>10} {'p95 ms':>8} {'CPU ms/frame':>13} {'reloc %':>8}   "
        f"/ {baseline}: {'median':>6} {'p95':>6} {'CPU':>6}"
    )
    for label, res in runs.items():
        h, q = _headline(res), ratios[label]
        lines.append(
            f"{label:<{w}} {h['total_median']:>10.1f} {h['total_p95']:>8.1f} {h['cpu_ms_per_frame']:>13.1f} "
            f"{100 * res['relocalized_share']:>8.0f}   {'':>{len(baseline) + 4}}{q['total_median']:>6.3f} "
            f"{q['total_p95']:>6.3f} {q['cpu_ms_per_frame']:>6.3f}"
        )
    return "\n".join(lines)
