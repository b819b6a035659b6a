"""Does the carried state ever make depth worse than RIDE's own per-frame decoder? Per stress variant.

    .venv/bin/python benchmarks/stress.py                      # the variants (cached under runs/stress/)
    .venv/bin/python benchmarks/stress_state.py --json docs/results/stress_state.json

For each variant: ``ride eval VARIANT --anchors reloc --checkpoint models/checkpoints/ride_calibrator.pt
--methods ride,ride_no_state,robust_scale_spatial``: the served RIDE, the torch twin of its
calibrator with the state reset every frame (``ride_no_state``, the per-frame decoder) and the
per-frame spatial baseline. Runs resume (a variant whose JSON exists is not run again).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CHECKPOINT = "models/checkpoints/ride_calibrator.pt"
MAPS = {
    "icl": "runs/icl_every10.ply",
    "seed101": "runs/val/seed_101/map.ply",
    "head101": "runs/val/head_101/map.ply",
    "head102": "runs/val/head_102/map.ply",
}
VARIANTS = (
    "icl_e16_4x3",
    "icl_e16_16x9",
    "icl_e4_4x3",
    "icl_e1_4x3",
    "seed101_e16_4x3",
    "seed101_e16_16x9",
    "seed101_e4_4x3",
    "head101_e4_4x3",
    "head101_e3_4x3",
    "head101_e1_4x3",
    "head102_e3_4x3",
    "icl_e4_3x2_w540_handheld",
    "head101_e3_3x2_w540_handheld",
    "head101_e1_3x2_w540_handheld",
    "head102_e3_3x2_w540_handheld",
)
METHODS = ("ride", "ride_no_state", "robust_scale_spatial")
METRICS = ("abs_rel", "delta1", "tge")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default="runs/stress")
    ap.add_argument("--json", default="docs/results/stress_state.json")
    a = ap.parse_args(argv)
    cache = REPO / a.cache
    (cache / "json_state").mkdir(parents=True, exist_ok=True)
    rows = []
    for v in VARIANTS:
        out = cache / "json_state" / f"{v}.json"
        if not (out.exists() and "ride_no_state" in json.loads(out.read_text())["methods"]):
            cmd = [str(REPO / ".venv/bin/ride"), "eval", str(cache / v), "--map", MAPS[v.split("_")[0]]]
            cmd += ["--anchors", "reloc", "--checkpoint", CHECKPOINT, "--methods", ",".join(METHODS)]
            subprocess.run([*cmd, "--quiet", "--json", str(out)], cwd=REPO, check=True, capture_output=True)
        m = json.loads(out.read_text())["methods"]
        row = {"variant": v, "frames": m["ride"]["frames_scored"]}
        row |= {k: {x: m[k][x] for x in METRICS} for k in METHODS}
        lower = {"abs_rel": True, "delta1": False, "tge": True}
        row["ride_vs_no_state"] = {
            x: (m["ride"][x] <= m["ride_no_state"][x]) if lower[x] else (m["ride"][x] >= m["ride_no_state"][x])
            for x in METRICS
        }
        rows.append(row)
    print("| variant | frames | RIDE | RIDE, no state | robust_scale_spatial | RIDE ≥ no state (AbsRel δ1 TGE) |")
    print("|---|---:|---|---|---|---|")

    def cell(r: dict, k: str) -> str:
        return " / ".join(f"{r[k][x]:.4f}" for x in METRICS)

    for r in rows:
        ok = " ".join("yes" if r["ride_vs_no_state"][x] else "NO" for x in METRICS)
        print(
            f"| {r['variant']} | {r['frames']} | {cell(r, 'ride')} | {cell(r, 'ride_no_state')} | {cell(r, 'robust_scale_spatial')} | {ok} |"
        )
    if a.json:
        Path(a.json).write_text(json.dumps({"checkpoint": CHECKPOINT, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
