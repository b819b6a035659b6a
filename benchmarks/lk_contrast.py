"""Relocalization with LK refinement on raw intensities against LK on locally contrast-normalised
images (``MatcherConfig.lk_contrast_px``, docs/RESULTS.md "Relocalization"): the served matcher
(``xfeat_mnn``, 4096 keypoints) and localizer (render scale 0.6), the same coarse poses (ground
truth moved by 5 cm and 2°, seeded per frame), one sequence after another.

    .venv/bin/python benchmarks/lk_contrast.py --json docs/results/lk_contrast.json

The sequences are ICL (every 4th frame), the synthetic validation worlds 101 and head-mounted 101
(every 2nd) and the head-mounted world's hand-held-camera stress variant
(``runs/stress/head101_e1_3x2_w540_handheld``, written by ``benchmarks/stress.py``; every 2nd).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ride.data.sequence import Sequence  # noqa: E402
from ride.eval.reloc_eval import evaluate_matcher  # noqa: E402
from ride.records import environment  # noqa: E402
from ride.reloc.localizer import LocalizerConfig  # noqa: E402
from ride.reloc.matching.base import MatcherConfig, make_matcher  # noqa: E402
from ride.render.ply import read_ply  # noqa: E402

SEQUENCES = {  # name → (sequence, map, every)
    "icl": ("../shared/data/icl_livingroom1", "runs/icl_every10.ply", 4),
    "seed101": ("runs/val/seed_101", "runs/val/seed_101/map.ply", 2),
    "head101": ("runs/val/head_101", "runs/val/head_101/map.ply", 2),
    "head101_w540_handheld": ("runs/stress/head101_e1_3x2_w540_handheld", "runs/val/head_101/map.ply", 2),
}
CONTRAST_PX = (0.0, MatcherConfig().lk_contrast_px)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", help="comma list of " + ", ".join(SEQUENCES))
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    names = a.only.split(",") if a.only else list(SEQUENCES)
    rows = []
    print("| sequence | lk_contrast_px | refined t median / p90 cm | refined r median / p90 ° | success | anchors/frame "
          "| anchor err median | match ms |")  # fmt: skip
    print("|---|---:|---|---|---:|---:|---:|---:|")
    for name in names:
        seq_path, map_path, every = SEQUENCES[name]
        seq, gmap = Sequence(ROOT / seq_path), read_ply(ROOT / map_path)
        frames = list(range(0, len(seq), every))
        for c in CONTRAST_PX:
            matcher = make_matcher("xfeat_mnn", MatcherConfig(xfeat_top_k=4096, lk_contrast_px=c))
            r = evaluate_matcher(seq, gmap, matcher, frames=frames, config=LocalizerConfig(render_scale=0.6))
            rows.append({"sequence": name, "path": seq_path, "every": every, "lk_contrast_px": c, **r})
            p = r["refined"]
            print(
                f"| {name} | {c:g} | {p['t_median_m'] * 100:.2f} / {p['t_p90_m'] * 100:.2f} "
                f"| {p['r_median_deg']:.3f} / {p['r_p90_deg']:.3f} | {r['success_rate'] * 100:.1f} % "
                f"| {r['anchors_per_frame']:.1f} | {r['anchor_rel_err_median'] * 100:.2f} % "
                f"| {r['ms']['match']['median']:.1f} |",
                flush=True,
            )
    if a.json:
        doc = {"command": "benchmarks/lk_contrast.py", "environment": environment(), "rows": rows}
        Path(a.json).write_text(json.dumps(doc, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
