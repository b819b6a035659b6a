"""``ride demo``: the main job on an embedded default, with nothing to download.

Until the calibrator and the service exist this is the best end-to-end run there is: make a
synthetic world (seed 0) and its route as an RGB-D sequence with the degraded map a robot would
have; relocalize every frame against that map from a noisy coarse pose (render → match →
PnP-RANSAC → metric anchors) and report pose error, anchors and anchor depth accuracy; then build
a second map from the route's own RGB-D frames and compare how both maps render against ground
truth.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ride.bench import time_call


def run_demo(out: Path, *, n_frames: int = 60, seed: int = 0, every: int = 10) -> int:
    from ride.map_eval import evaluate_map
    from ride.mapping import build_map
    from ride.matching import DEFAULT_MATCHER, make_matcher
    from ride.ply import read_ply, write_ply
    from ride.reloc.evaluate import evaluate_matcher, format_table
    from ride.renderer import render
    from ride.sequence import Sequence
    from ride.synth import generate_sequence

    out = Path(out)
    t0 = time.perf_counter()
    seq_dir = generate_sequence(seed, out / f"synth_{seed}", n_frames=n_frames, progress=True)
    t_synth = time.perf_counter() - t0
    seq = Sequence(seq_dir)
    robot_map = read_ply(Path(seq_dir) / "map.ply")
    cam = seq.camera

    reloc = {"matchers": {DEFAULT_MATCHER: evaluate_matcher(seq, robot_map, make_matcher(DEFAULT_MATCHER),
                                                           progress=True)}}
    t0 = time.perf_counter()
    built = build_map(seq, every=every)
    t_build = time.perf_counter() - t0
    write_ply(out / "built_from_rgbd.ply", built)
    rows = []
    for name, gmap in (("synthetic map (degraded)", robot_map), ("built from RGB-D", built)):
        res = evaluate_map(seq, gmap, every=every)
        ms = time_call(lambda: render(gmap, seq[0].T_cw, cam.K, cam.width, cam.height), 5, warmup=1)
        rows.append({"map": name, "gaussians": len(gmap), "render_median_ms": float(np.median(ms)),
                     **{k: res[k] for k in ("abs_rel", "coverage", "psnr", "frames_evaluated")}})

    print(f"\nRIDE demo: synthetic route seed {seed}, {len(seq)} frames {cam.width}x{cam.height} "
          f"(generated in {t_synth:.1f} s)")
    print("\nRelocalization against the degraded map from coarse poses 5 cm / 2° off:")
    print(format_table(reloc))
    print(f"\nMaps rendered at the held-out frames (RGB-D map built from every {every}th frame "
          f"in {t_build:.1f} s):")
    print(f"{'map':<26} {'gaussians':>9} {'abs_rel':>8} {'coverage':>9} {'psnr dB':>8} {'render ms':>10}")
    for r in rows:
        print(f"{r['map']:<26} {r['gaussians']:>9} {r['abs_rel']:>8.4f} {r['coverage']:>9.3f} "
              f"{r['psnr']:>8.2f} {r['render_median_ms']:>10.1f}")
    print("depth against the world's ground truth, which has moving objects that neither map has")
    (out / "demo.json").write_text(json.dumps({"seed": seed, "frames": len(seq), "reloc": reloc,
                                               "maps": rows}, indent=2) + "\n")
    print(f"wrote {out / 'demo.json'}")
    return 0
