"""A route streamed through the runtime and scored against ground truth: per-frame records (pose
error, anchors, AbsRel / δ1 / coverage, timings) and their summary.

Coarse poses are the ground truth moved by exactly ``noise_t_m`` / ``noise_r_deg`` in a seeded
random direction per frame (``ride.eval.reloc_eval.perturb_pose``), as in ``ride reloc eval``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ride.eval.reloc_eval import perturb_pose
from ride.geometry import pose_error
from ride.runtime.pipeline import FrameResult, QueryFrame, Runtime, SessionState

STAGES = ("render", "match", "pnp", "reloc", "track", "prior", "flow", "calibrator", "total")
VALID_DEPTH_M = (0.3, 20.0)


def depth_metrics(depth: np.ndarray, valid: np.ndarray, depth_gt: np.ndarray) -> dict:
    """AbsRel and δ1 (Eq. 16) over valid output ∩ reference 0.3–20 m, with the output's coverage
    of the reference."""
    ref = (depth_gt > VALID_DEPTH_M[0]) & (depth_gt < VALID_DEPTH_M[1])
    m = ref & valid & (depth > 0)
    cov = float(m.sum() / max(ref.sum(), 1))
    if not m.any():
        return {"abs_rel": None, "delta1": None, "coverage": cov, "n": 0}
    d, g = depth[m].astype(np.float64), depth_gt[m].astype(np.float64)
    return {
        "abs_rel": float(np.mean(np.abs(d - g) / g)),
        "delta1": float(np.mean(np.maximum(d / g, g / d) < 1.25)),
        "coverage": cov,
        "n": int(m.sum()),
    }


def frame_record(i: int, res, T_gt: np.ndarray, depth_gt: np.ndarray) -> dict:
    """One frame's record: pose error against ``T_gt``, anchors, depth metrics against
    ``depth_gt``, timings (wall and process CPU ms), whether the frame relocalized and where its
    pose came from. ``res`` is a FrameResult, from the runtime or decoded off the wire (which may
    lack ``cpu_ms``, ``relocalized`` and ``pose_source``: the FrameResult defaults stand in)."""
    t_err, r_err = pose_error(res.T_cw, T_gt)
    return {
        "index": int(i),
        "status": res.status.value,
        "t_err_cm": 100 * float(t_err),
        "r_err_deg": float(r_err),
        "anchors": int(len(res.anchors_z)),
        "scale_initialised": res.scale_initialised,
        "flow_used": res.flow_used,
        **depth_metrics(res.depth, res.valid, depth_gt),
        "timings_ms": res.timings_ms,
        "cpu_ms": dict(getattr(res, "cpu_ms", None) or {}),
        "relocalized": bool(getattr(res, "relocalized", True)),
        "pose_source": str(getattr(res, "pose_source", "reloc")),
    }


def run_route(
    runtime: Runtime,
    seq,
    *,
    map_id: str,
    frames: list[int] | None = None,
    seed: int = 0,
    noise_t_m: float = 0.05,
    noise_r_deg: float = 2.0,
    on_frame: Callable[[int, FrameResult, dict], None] | None = None,
) -> tuple[list[dict], SessionState]:
    """Stream ``seq`` (a ``ride.data.sequence.Sequence`` with poses and depth) through one session.
    Returns one record per frame (pose error, anchors, depth metrics, timings) and the final state."""
    cam = seq.camera
    state = runtime.new_session(map_id, cam.K, cam.width, cam.height)
    records = []
    for i in range(len(seq)) if frames is None else frames:
        T_gt = seq[i].T_cw
        T_coarse = perturb_pose(T_gt, noise_t_m, noise_r_deg, np.random.default_rng([seed, i]))
        depth_gt = seq.load_depth(i)
        frame = QueryFrame(seq.load_rgb(i), T_coarse, int(round(seq[i].timestamp * 1e9)))
        res, state = runtime.step(frame, state, depth_gt=depth_gt)
        rec = frame_record(i, res, T_gt, depth_gt)
        records.append(rec)
        if on_frame is not None:
            on_frame(i, res, rec)
    return records, state


def summarise(records: list[dict]) -> dict:
    """Medians of the per-frame records; depth pooled as a pixel-weighted mean."""
    ok = [r for r in records if r["status"] == "OK"]
    scored = [r for r in records if r["n"]]
    n = sum(r["n"] for r in scored)
    out = {
        "frames": len(records),
        "reloc_success": len(ok) / max(len(records), 1),
        "t_err_cm_median": float(np.median([r["t_err_cm"] for r in ok])) if ok else None,
        "r_err_deg_median": float(np.median([r["r_err_deg"] for r in ok])) if ok else None,
        "anchors_mean": float(np.mean([r["anchors"] for r in records])) if records else 0.0,
        "abs_rel": sum(r["abs_rel"] * r["n"] for r in scored) / n if n else None,
        "delta1": sum(r["delta1"] * r["n"] for r in scored) / n if n else None,
        "coverage_mean": float(np.mean([r["coverage"] for r in records])) if records else 0.0,
    }
    out["timings_ms"] = stage_stats(records)
    return out


def stage_stats(records: list[dict], skip: int = 0, key: str = "timings_ms") -> dict:
    """{stage: {median, p95, n}} of ``key`` (``timings_ms``: wall ms, ``cpu_ms``: process CPU ms)
    over the records after the first ``skip``; n = the frames that ran the stage (reloc stages
    run only on frames that relocalize, track only on tracked ones)."""
    rows = [r.get(key) or {} for r in records[skip:]]
    out = {}
    for s in STAGES:
        v = [r[s] for r in rows if s in r]
        if v:
            out[s] = {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "n": len(v)}
    return out
