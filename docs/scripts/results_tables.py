"""Markdown tables of docs/RESULTS.md from the JSONs that docs/scripts/results.sh writes.

    .venv/bin/python docs/scripts/results_tables.py [docs/results]

Table 1: RIDE against the baselines per dataset and anchor mode; Table 2: the ablations; Table 3:
per prior backend; and the bar checks, each printed with the numbers it compares.
"""

import json
import sys
from pathlib import Path

BASELINES = ["uniform_median", "robust_scale", "robust_scale_spatial", "least_squares"]
ABLATIONS = ["ride", "ride_no_state", "ride_shuffled_history", "ride_shuffled_flow", "ride_no_flow_conf"]
DATASETS = [("icl", "icl_livingroom1"), ("synth1", "synthetic test seed 1"), ("synth9", "synthetic test seed 9"),
            ("synth15", "synthetic test seed 15")]


def fmt(x, p=4):
    return "—" if x is None else f"{x:.{p}f}"


def row(name, m):
    return (f"| {name} | {fmt(m['abs_rel'])} | {fmt(m['delta1'])} | {fmt(m.get('heldout'))} | {fmt(m['tge'])} | "
            f"{fmt(m['coverage'], 3)} | {fmt(m.get('outage_coverage'), 3)} |")


HEAD = "| method | AbsRel | δ1 | held-out | TGE | coverage | outage coverage |\n|---|---:|---:|---:|---:|---:|---:|"


def load(root: Path, key: str, prior: str, mode: str):
    p = root / f"results_{key}_{prior}_{mode}.json"
    return json.loads(p.read_text()) if p.is_file() else None


def bars(name: str, mode: str, m: dict) -> list[str]:
    r, base = m["ride"], {b: m[b] for b in BASELINES if b in m}
    best_d1 = max(v["delta1"] for v in base.values())
    best_tge = min(v["tge"] for v in base.values())
    others = {k: v for k, v in m.items() if k != "ride"}
    out = [f"- {name}, {mode}: RIDE δ1 {r['delta1']:.4f} vs best other {max(v['delta1'] for v in others.values()):.4f} "
           f"({'✓' if r['delta1'] > max(v['delta1'] for v in others.values()) else '✗'} best δ1); TGE {r['tge']:.4f} "
           f"vs best other {min(v['tge'] for v in others.values()):.4f} ({'✓' if r['tge'] < min(v['tge'] for v in others.values()) else '✗'} best TGE); "
           f"TGE {100 * (1 - r['tge'] / best_tge):.1f} % below the best baseline {best_tge:.4f} "
           f"({'✓' if r['tge'] <= 0.7 * best_tge else '✗'} ≥ 30 %); best baseline δ1 {best_d1:.4f}"]
    if mode == "reloc":
        worst = min(v["abs_rel"] for v in base.values())
        out.append(f"  AbsRel {r['abs_rel']:.4f} vs lowest baseline {worst:.4f} ({'✓' if r['abs_rel'] < worst else '✗'} below every baseline)")
    if r.get("outage_coverage") is not None:
        out.append(f"  outage coverage {r['outage_coverage']:.3f} ({'✓' if r['outage_coverage'] >= 0.95 else '✗'} ≥ 0.95); "
                   f"baselines {max(v['outage_coverage'] for v in base.values()):.3f} (per-frame: none)")
    return out


def main() -> None:
    root = Path(sys.argv[1] if len(sys.argv) > 1 else "docs/results")
    checks = []
    for mode in ("rgbd", "reloc"):
        print(f"\n### Table 1 — {mode} anchors, FastDepth prior\n")
        for key, title in DATASETS:
            d = load(root, key, "fastdepth", mode)
            if d is None:
                continue
            m = d["methods"]
            print(f"**{title}** ({d['config']['n_frames']} frames, outage {d['config']['outage']})\n\n{HEAD}")
            for n in ["ride"] + BASELINES:
                if n in m:
                    print(row(f"**{n}**" if n == "ride" else n, m[n]))
            print()
            checks += bars(title, mode, m)
        print(f"\n### Table 2 — ablations, {mode} anchors, FastDepth prior\n")
        for key, title in DATASETS:
            d = load(root, key, "fastdepth", mode)
            if d is None:
                continue
            print(f"**{title}**\n\n{HEAD}")
            for n in ABLATIONS:
                if n in d["methods"]:
                    print(row(n, d["methods"][n]))
            print()
    print("\n### Table 3 — per prior backend, rgbd anchors, synthetic test seeds\n")
    for prior in ("map", "simulated"):
        for key, title in DATASETS[1:]:
            d = load(root, key, prior, "rgbd")
            if d is None:
                continue
            print(f"**{title}, prior {d['prior']}**\n\n{HEAD}")
            for n in ["ride", "ride_no_state"] + BASELINES:
                if n in d["methods"]:
                    print(row(n, d["methods"][n]))
            print()
    print("\n### Bars\n")
    print("\n".join(checks))
    icl = load(root, "icl", "fastdepth", "reloc")
    if icl is not None:
        r = icl["methods"]["ride"]
        print(f"- icl_livingroom1 reloc: RIDE δ1 {r['delta1']:.4f} ({'✓' if r['delta1'] >= 0.93 else '✗'} ≥ 0.93), "
              f"AbsRel {r['abs_rel']:.4f} ({'✓' if r['abs_rel'] <= 0.09 else '✗'} ≤ 0.09)")


if __name__ == "__main__":
    main()
