"""Does the recipe command, rerun from scratch, give the shipped calibrator again?

    .venv/bin/ride train --recipe models/recipes/ride_calibrator.toml --out runs/recipe_rerun
    .venv/bin/python benchmarks/recipe_rerun.py runs/recipe_rerun/calibrator.pt --json docs/results/recipe_rerun.json

Compares the rerun's checkpoint with ``models/checkpoints/ride_calibrator.pt``: the recipe each
records (sha256), the weights tensor by tensor (how many are bit-identical, the largest
difference), and both calibrators on ICL every 2nd frame at 4:3 through the served path (the
stress variant ``icl_e2_4x3``: ``ride eval runs/stress/icl_e2_4x3 --map runs/icl_every10.ply
--anchors reloc``, the rerun exported at 320×240 and given by ``--set
pipeline.calibrator_dir``). The bar: AbsRel and δ1 within 0.003 of the shipped one's.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SHIPPED = "models/checkpoints/ride_calibrator.pt"
VARIANT = "runs/stress/icl_e2_4x3"
MAP = "runs/icl_every10.ply"
BAR = 0.003


def weights_report(a: dict, b: dict) -> dict:
    wa, wb = a["state_dict"], b["state_dict"]
    same = sum(int(wa[k].shape == wb[k].shape and bool((wa[k] == wb[k]).all())) for k in wa)
    diff = max(float((wa[k].double() - wb[k].double()).abs().max()) for k in wa if wa[k].shape == wb[k].shape)
    return {"tensors": len(wa), "bit_identical": same, "max_abs_difference": diff, "same_keys": wa.keys() == wb.keys()}


def served(label: str, json_path: Path, calibrator_dir: Path | None) -> dict:
    cmd = [".venv/bin/ride", "eval", VARIANT, "--map", MAP, "--anchors", "reloc", "--quiet", "--json", str(json_path)]
    if calibrator_dir is not None:
        cmd += ["--set", f"pipeline.calibrator_dir={calibrator_dir}"]
    print(f"[rerun] {label}: {shlex.join(cmd)}", flush=True)
    subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
    m = json.loads(json_path.read_text())["methods"]["ride"]
    return {"command": shlex.join(cmd), **{k: m[k] for k in ("abs_rel", "delta1", "tge")}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("rerun", help="the rerun's calibrator.pt")
    ap.add_argument("--work", default="runs/recipe_rerun_check", help="export and per-run JSON")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    from export.calibrator import export_calibrator
    from models.train import read_checkpoint

    shipped, rerun = read_checkpoint(ROOT / SHIPPED), read_checkpoint(a.rerun)
    work = ROOT / a.work
    work.mkdir(parents=True, exist_ok=True)
    rec_s, rec_r = shipped["metrics"].get("recipe", {}), rerun["metrics"].get("recipe", {})
    out = {
        "shipped": SHIPPED,
        "rerun": a.rerun,
        "recipe_sha256": {"shipped": rec_s.get("sha256"), "rerun": rec_r.get("sha256")},
        "config_hash_equal": shipped["config_hash"] == rerun["config_hash"],
        "weights": weights_report(shipped, rerun),
    }
    export_calibrator(a.rerun, work / "onnx")
    out["icl_e2_4x3"] = {
        "shipped": served("shipped", work / "shipped.json", None),
        "rerun": served("rerun", work / "rerun.json", work / "onnx"),
    }
    s, r = out["icl_e2_4x3"]["shipped"], out["icl_e2_4x3"]["rerun"]
    out["difference"] = {k: r[k] - s[k] for k in ("abs_rel", "delta1", "tge")}
    out["within_bar"] = all(abs(out["difference"][k]) <= BAR for k in ("abs_rel", "delta1"))
    w = out["weights"]
    print(
        f"recipe sha256 equal: {rec_s.get('sha256') == rec_r.get('sha256')}; weights: {w['bit_identical']}/"
        f"{w['tensors']} tensors bit-identical, max |diff| {w['max_abs_difference']:.3g}"
    )
    print(
        f"ICL every 2nd 4:3: shipped {s['abs_rel']:.4f} / {s['delta1']:.4f} / {s['tge']:.4f}, rerun "
        f"{r['abs_rel']:.4f} / {r['delta1']:.4f} / {r['tge']:.4f}; within {BAR}: {out['within_bar']}"
    )
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1) + "\n")
        print(f"wrote {a.json}")
    return 0 if out["within_bar"] else 1


if __name__ == "__main__":
    sys.exit(main())
