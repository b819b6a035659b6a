"""Choose the shipped calibrator among candidates on the VALIDATION worlds with the stress
protocol's spread — never on ICL or the training worlds.

    .venv/bin/python benchmarks/select_recipe.py \
        --candidate shipped=default \
        --candidate robot=runs/recipe_a/onnx:fixed \
        --candidate spread=runs/recipe_b/onnx:nearest \
        --json docs/results/selection_recipe.json

A candidate is NAME=DEFAULT or NAME=CALIBRATOR_DIR:POLICY: the exported calibrator folder (its
``sizes/`` graphs included) and ``pipeline.calibrator_aspect`` (nearest | fixed); ``default``
is the default configuration as it stands (``benchmarks/stress.py`` without ``--set``). Each
runs ``benchmarks/stress.py``'s served ``ride eval`` on every validation variant: the synthetic
validation world 101 on the robot route and the head-mounted worlds 101 and 102
(``ride synth --seed S [--route head] --frames 60``), each at every frame in 4:3, 3:2 and 16:9,
at every 4th (robot) or 3rd (head) frame in 4:3 and 16:9, and with the worse prior (FastDepth
at 160×160) at every frame — 18 variants. Variants and per-candidate JSON are cached in
``runs/stress`` (``json_<NAME>/``).

The rule, fixed before any candidate was scored: a candidate earns one point per variant and
metric (AbsRel, δ1, TGE) where RIDE is at least as good as the best per-frame baseline of the
same run (the issue's bar); the most points win; a tie goes to the lower mean RIDE AbsRel.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import stress  # noqa: E402

# (tag, source, map, every values beyond 1)
WORLDS = (
    ("seed101", "runs/val/seed_101", "runs/val/seed_101/map.ply", 4),
    ("head101", "runs/val/head_101", "runs/val/head_101/map.ply", 3),
    ("head102", "runs/val/head_102", "runs/val/head_102/map.ply", 3),
)
WORLD_COMMANDS = {
    "seed101": ".venv/bin/ride synth --seed 101 --out runs/val/seed_101 --frames 60 --quiet",
    "head101": ".venv/bin/ride synth --seed 101 --route head --frames 60 --out runs/val/head_101 --quiet",
    "head102": ".venv/bin/ride synth --seed 102 --route head --frames 60 --out runs/val/head_102 --quiet",
}


def validation_rows(tag: str, k: int) -> list[dict]:
    """The 6 variants of one world: every frame × 3 aspects, every k-th × 4:3 and 16:9, worse prior."""
    rows = stress.grid((1, k), stress.ASPECTS, stress.WORSE_PRIOR_SIZE, tag)
    keep = (
        {stress.variant_name(1, a, None, tag) for a in stress.ASPECTS}
        | {stress.variant_name(k, a, None, tag) for a in ("4:3", "16:9")}
        | {stress.variant_name(1, "4:3", f"fd{stress.WORSE_PRIOR_SIZE}", tag)}
    )
    return [r for r in rows if r["name"] in keep]


def parse_candidate(text: str) -> tuple[str, tuple[str, ...], str | None]:
    """NAME=default | NAME=DIR:POLICY → (name, --set values, label)."""
    name, sep, spec = text.partition("=")
    if not sep or not name.isidentifier():
        raise SystemExit(f"--candidate {text!r}: expected NAME=default or NAME=CALIBRATOR_DIR:POLICY")
    if spec == "default":
        return name, (), None
    folder, _, policy = spec.rpartition(":")
    if policy not in ("nearest", "fixed") or not (ROOT / folder / "manifest.json").is_file():
        raise SystemExit(f"--candidate {text!r}: {folder}/manifest.json must exist and POLICY be nearest|fixed")
    return name, (f"pipeline.calibrator_dir={folder}", f"pipeline.calibrator_aspect={policy}"), name


def score(table: list[dict]) -> dict:
    n = len(table)
    points = sum(int(ok) for t in table for ok in t["ride_at_least_as_good"].values())

    def mean(key: str, which: str) -> float | None:
        vals = [t["ride"][key] if which == "ride" else t["best_baseline"][key]["value"] for t in table]
        vals = [v for v in vals if v is not None]
        return sum(vals) / len(vals) if vals else None

    return {
        "variants": n,
        "points": points,
        "of": 3 * n,
        "ride_mean": {k: mean(k, "ride") for k, _, _ in stress.METRICS},
        "best_baseline_mean": {k: mean(k, "best") for k, _, _ in stress.METRICS},
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--candidate", action="append", required=True, metavar="NAME=DIR:POLICY|NAME=default")
    ap.add_argument("--cache", default=stress.CACHE)
    ap.add_argument("--json", default=None, help="the comparison (per candidate: score and every row)")
    ap.add_argument("--table-only", action="store_true", help="score what finished, run nothing")
    a = ap.parse_args()
    cache = Path(a.cache)
    for tag, src, _, _ in WORLDS:
        if not (ROOT / src / "groundtruth.txt").is_file():
            print(f"missing validation world {src}: {WORLD_COMMANDS[tag]}", file=sys.stderr)
            return 2
    results = {}
    for text in a.candidate:
        name, sets, label = parse_candidate(text)
        table = []
        for tag, src, map_path, k in WORLDS:
            rows = validation_rows(tag, k)
            if not a.table_only:
                stress.run_grid(rows, src, map_path, cache, sets=sets, label=label)
            table += stress.summarize(rows, cache, map_path, sets, label)
        results[name] = {"spec": text, "set": list(sets), "score": score(table), "rows": table}
    order = sorted(results, key=lambda n: (-results[n]["score"]["points"], results[n]["score"]["ride_mean"]["abs_rel"]))
    print(f"{'candidate':<12} {'points':>9}  {'RIDE AbsRel':>11} {'δ1':>7} {'TGE':>7}   best baseline (mean)")
    for n in order:
        s = results[n]["score"]
        r, b = s["ride_mean"], s["best_baseline_mean"]
        print(
            f"{n:<12} {s['points']:>4}/{s['of']:<4} {r['abs_rel']:>11.4f} {r['delta1']:>7.4f} {r['tge']:>7.4f}   "
            f"{b['abs_rel']:.4f} {b['delta1']:.4f} {b['tge']:.4f}"
        )
    print(f"\nchosen: {order[0]}")
    if a.json:
        doc = {
            "protocol": "benchmarks/select_recipe.py (validation worlds, stress variants, served path)",
            "rule": "one point per variant and metric where RIDE >= the best per-frame baseline of the same run; "
            "most points win, ties to the lower mean RIDE AbsRel",
            "worlds": {t: WORLD_COMMANDS[t] for t, *_ in WORLDS},
            "chosen": order[0],
            "candidates": results,
        }
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(doc, indent=1) + "\n")
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
