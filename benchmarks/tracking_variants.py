"""The anchors of the realtime preset, variant by variant, through the served step.

    .venv/bin/python benchmarks/tracking_variants.py --json docs/results/tracking_variants.json

Each variant is a set of ``ride.config`` overrides (``--set`` syntax) streamed over the same
frames with the same coarse poses (ground truth moved 5 cm / 2°): ICL every 5th frame (40 frames,
the map from ``ride map build … --every 10``) and validation world seed 101 every 2nd frame
(30 frames, ``ride synth --seed 101 --out runs/val/seed_101 --frames 60``). Reported per run:
AbsRel / δ1 of the served depth, the pose error over all frames and per source, the share of
frames relocalized.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict

import numpy as np

from ride.config import load_config
from ride.data.sequence import Sequence
from ride.eval.route import run_route, summarise
from ride.render.ply import read_ply

VARIANTS = {
    "paper": ["pipeline.preset=paper"],
    "no_anchors_when_tracked": ["pipeline.tracking.feed_anchors=false", "pipeline.tracking.surface_on_reloc=false"],
    "surface_tracked_frames_only": ["pipeline.tracking.surface_on_reloc=false"],
    "realtime": [],
}
WORLDS = {
    "icl_every5": ("../shared/data/icl_livingroom1", "runs/icl_every10.ply", 5, 40),
    "seed101_every2": ("runs/val/seed_101", "runs/val/seed_101/map.ply", 2, 30),
}


def run(seq_dir: str, map_path: str, every: int, n: int, sets: list[str]) -> dict:
    seq, gmap = Sequence(seq_dir), read_ply(map_path)
    runtime = load_config(sets=sets, environ={}).pipeline.build_runtime({"m": gmap})
    sources: list[str] = []
    records, _ = run_route(
        runtime,
        seq,
        map_id="m",
        frames=list(range(0, len(seq), every))[:n],
        on_frame=lambda i, res, rec: sources.append(res.pose_source),
    )
    s = summarise(records)
    by = defaultdict(list)
    for r, src in zip(records, sources):
        by[src].append((r["t_err_cm"], r["r_err_deg"]))
    t = [r["t_err_cm"] for r in records]
    rot = [r["r_err_deg"] for r in records]
    return {
        "sets": sets,
        "abs_rel": s["abs_rel"],
        "delta1": s["delta1"],
        "anchors_mean": s["anchors_mean"],
        "t_err_cm_median": float(np.median(t)),
        "r_err_deg_median": float(np.median(rot)),
        "relocalized_share": sources.count("reloc") / len(sources),
        "by_source": {
            k: {
                "n": len(v),
                "t_err_cm_median": float(np.median([a for a, _ in v])),
                "r_err_deg_median": float(np.median([b for _, b in v])),
            }
            for k, v in by.items()
        },
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS))
    a = ap.parse_args()
    out = {}
    for w, (seq, gmap, every, n) in WORLDS.items():
        for v in a.variants:
            out[f"{w}/{v}"] = r = run(seq, gmap, every, n, VARIANTS[v])
            print(
                f"{w:<16} {v:<28} AbsRel {r['abs_rel']:.4f} δ1 {r['delta1']:.4f} pose {r['t_err_cm_median']:.2f} cm "
                f"/ {r['r_err_deg_median']:.3f}° reloc {100 * r['relocalized_share']:.0f} %",
                flush=True,
            )
    with open(a.json, "w") as f:
        json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
