"""The stress protocol (docs/RESULTS.md, "Stress protocol"): RIDE and the per-frame baselines on
variants of ICL that change what the walk changes — speed (every 1/2/4/8/16 frames), aspect
(4:3, 3:2, 16:9 centre crops), another camera (the walk's 540 × 360 frame, then also a hand-held
camera's motion blur, exposure drift, noise and JPEG) and a worse prior (FastDepth at a lower
input size), each at every speed — through the served path, one table.

    .venv/bin/python benchmarks/stress.py                       # the whole grid, resumable
    .venv/bin/python benchmarks/stress.py --only 'icl_e1_*,icl_e2_4x3'   # a subset (names, globs)
    .venv/bin/python benchmarks/stress.py --table-only          # the table from what finished

Each variant is a sequence folder written by ``ride.data.variants.write_variant`` under
``runs/stress/<name>/`` (cached by its ``variant.json``) and scored by one
``ride eval VARIANT --map MAP --anchors reloc --quiet --json runs/stress/json/<name>.json``
— the default configuration (no ``--preset``, no ``--checkpoint``; the worse-prior variant adds
only ``--prior onnx:runs/stress/prior/fastdepth_S.onnx``). A variant whose JSON exists is not run
again (delete it to rerun). The table compares RIDE with the best per-frame baseline
(``ride.eval.depth.BASELINE_METHODS``, ``robust_scale_spatial`` included; ``unscaled_prior`` is
a reference row, not a baseline) on each metric separately: lower AbsRel, higher δ1, lower TGE.
The summary goes to ``docs/results/stress_icl.json`` (per variant: the command, the variant
record, every method's aggregate, the pose summary, the served record; per-frame rows stay in
``runs/stress/json/``).
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from fnmatch import fnmatch
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ride.data.sequence import Sequence  # noqa: E402
from ride.data.variants import fit_window, write_variant  # noqa: E402
from ride.eval.depth import BASELINE_METHODS  # noqa: E402

SEQ = "../shared/data/icl_livingroom1"
MAP = "runs/icl_every10.ply"
CACHE = "runs/stress"
EVERY = (1, 2, 4, 8, 16)
ASPECTS = ("4:3", "3:2", "16:9")
CAMERA_WIDTH = 540  # the held-out head-mounted walk's frame: 540 × 360
PHOTOMETRY = "handheld"  # ride.data.variants.PHOTOMETRY_PRESETS
WORSE_PRIOR_SIZE = 160  # FastDepth's network input, square (the packaged graph runs at 224 × 224)
METRICS = (("abs_rel", "AbsRel", -1), ("delta1", "δ1", +1), ("tge", "TGE", -1))  # sign: +1 higher is better


def variant_name(every: int, aspect: str, prior: str | None = None, tag: str = "icl", camera: str = "") -> str:
    return f"{tag}_e{every}_{aspect.replace(':', 'x')}{camera}" + (f"_{prior}" if prior else "")


def grid(
    every=EVERY,
    aspects=ASPECTS,
    worse_prior_size: int | None = WORSE_PRIOR_SIZE,
    tag: str = "icl",
    camera_width: int | None = CAMERA_WIDTH,
    photometry: str | None = PHOTOMETRY,
) -> list[dict]:
    """The variants, in the order they run: the cheap ones (few frames) first."""
    rows = [
        {
            "name": variant_name(k, a, None, tag),
            "every": k,
            "aspect": a,
            "prior": None,
            "folder": variant_name(k, a, None, tag),
        }
        for k in sorted(every, reverse=True)
        for a in aspects
    ]
    if camera_width:  # another camera: the held-out walk's 3:2 frame at its width, then also its photometry
        for cam in ("", photometry) if photometry else ("",):
            suffix = f"_w{camera_width}" + (f"_{cam}" if cam else "")
            rows += [
                {
                    "name": variant_name(k, "3:2", None, tag, suffix),
                    "every": k,
                    "aspect": "3:2",
                    "prior": None,
                    "folder": variant_name(k, "3:2", None, tag, suffix),
                    "width": camera_width,
                    "photometry": cam or None,
                }
                for k in sorted(every, reverse=True)
            ]
    if worse_prior_size:  # the worse prior at every speed, 4:3
        prior_tag = f"fd{worse_prior_size}"
        rows += [
            {
                "name": variant_name(k, "4:3", prior_tag, tag),
                "every": k,
                "aspect": "4:3",
                "prior": worse_prior_size,
                "folder": variant_name(k, "4:3", None, tag),
            }
            for k in sorted(every, reverse=True)
        ]
    return rows


def make_low_res_prior(size: int, out_dir: Path) -> Path:
    """The packaged FastDepth graph rebound to a size × size input (the way ``#multiscale`` rebinds
    it, ``ride.prior.onnx_prior.rebind_input_size``), with its sidecar beside it; the path for
    ``--prior onnx:PATH``. Checked by loading it (inputs and outputs against the sidecar)."""
    from ride.prior import resolve_prior_spec
    from ride.prior.onnx_prior import OnnxPrior, find_sidecar, load_sidecar, rebind_input_size

    path = out_dir / f"fastdepth_{size}.onnx"
    side = path.with_name(path.name + ".json")
    if path.is_file() and side.is_file():
        return path
    src = Path(resolve_prior_spec("fastdepth").partition(":")[2])
    src_side = find_sidecar(src)
    d = json.loads(src_side.read_text())
    out_dir.mkdir(parents=True, exist_ok=True)
    path.write_bytes(rebind_input_size(src, load_sidecar(src_side), (size, size)))
    d.update(
        description=d.get("description", "") + f"; input rebound to {size}x{size} (benchmarks/stress.py)",
        provenance=f"{src} rebound by ride.prior.onnx_prior.rebind_input_size",
        input_size=[size, size],
    )
    d.pop("sha256", None)
    d.pop("multiscale_sizes", None)
    side.write_text(json.dumps(d, indent=2) + "\n")
    OnnxPrior(path)  # loads the graph and checks its inputs and outputs against the sidecar
    return path


def eval_command(
    variant_dir: Path, map_path: str, json_path: Path, prior: str | None, sets: tuple[str, ...] = ()
) -> list[str]:
    cmd = [str(ROOT / ".venv/bin/ride"), "eval", str(variant_dir), "--map", map_path, "--anchors", "reloc"]
    if prior:
        cmd += ["--prior", prior]
    for kv in sets:
        cmd += ["--set", kv]
    return cmd + ["--quiet", "--json", str(json_path)]


def _rel(p: Path) -> str:
    try:
        return str(p.resolve().relative_to(ROOT))
    except ValueError:
        return str(p)


def json_dir(cache: Path, label: str | None) -> Path:
    """Where a run's per-variant JSON go: ``cache/json`` (the default configuration) or
    ``cache/json_<label>`` (a run with ``--set`` changes, e.g. a candidate calibrator)."""
    return cache / ("json" if not label else f"json_{label}")


def run_grid(
    rows: list[dict],
    seq: str,
    map_path: str,
    cache: Path,
    dry_run: bool = False,
    sets: tuple[str, ...] = (),
    label: str | None = None,
) -> None:
    jdir = json_dir(cache, label)
    jdir.mkdir(parents=True, exist_ok=True)
    source_camera = None  # read once, for the rows at another camera's width
    (cache / "logs").mkdir(parents=True, exist_ok=True)
    for r in rows:
        out = jdir / f"{r['name']}.json"
        if out.is_file():
            print(f"[stress] {r['name']}: done ({_rel(out)})", flush=True)
            continue
        folder = cache / r["folder"]
        prior = None
        if r["prior"]:
            prior = "onnx:" + _rel(make_low_res_prior(r["prior"], cache / "prior"))
        cmd = eval_command(Path(_rel(folder)), map_path, Path(_rel(out)), prior, sets)
        print(f"[stress] {r['name']}: {shlex.join(cmd)}", flush=True)
        if dry_run:
            continue
        aspect = None if r["aspect"] == "4:3" else r["aspect"]
        scale = 1.0
        if r.get("width"):
            cam = source_camera or (source_camera := Sequence(seq).camera)
            scale = r["width"] / fit_window(cam.width, cam.height, aspect).width
        write_variant(seq, folder, every=r["every"], aspect=aspect, scale=scale, photometry=r.get("photometry"))
        t0 = time.monotonic()
        tmp = out.with_suffix(".json.part")
        with open(cache / "logs" / f"{r['name']}{'_' + label if label else ''}.log", "w") as log:
            rc = subprocess.run(cmd[:-1] + [str(tmp)], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT).returncode
        if rc != 0:
            print(f"[stress] {r['name']}: ride eval exited {rc} (log {cache}/logs/{r['name']}.log)", flush=True)
            continue
        tmp.rename(out)  # only a finished run counts as done
        print(f"[stress] {r['name']}: {time.monotonic() - t0:.0f} s", flush=True)


def summarize(
    rows: list[dict], cache: Path, map_path: str, sets: tuple[str, ...] = (), label: str | None = None
) -> list[dict]:
    table = []
    for r in rows:
        out = json_dir(cache, label) / f"{r['name']}.json"
        if not out.is_file():
            continue
        res = json.loads(out.read_text())
        methods = res["methods"]
        ride = {k: methods["ride"][k] for k, _, _ in METRICS}
        best, ok = {}, {}
        for k, _, sign in METRICS:
            cands = [(m, methods[m][k]) for m in BASELINE_METHODS if m in methods and methods[m][k] is not None]
            name, val = (max if sign > 0 else min)(cands, key=lambda x: x[1])
            best[k] = {"method": name, "value": val}
            ok[k] = ride[k] is not None and (ride[k] >= val if sign > 0 else ride[k] <= val)
        var = json.loads((cache / r["folder"] / "variant.json").read_text())
        prior = res["prior"]
        table.append(
            {
                "variant": r["name"],
                "every": r["every"],
                "aspect": r["aspect"],
                "prior": prior,
                "frames": res["config"]["n_frames"],
                "size": [var["camera"]["width"], var["camera"]["height"]],
                "ride": ride,
                "best_baseline": best,
                "ride_at_least_as_good": ok,
                "command": shlex.join(
                    [".venv/bin/python", "benchmarks/stress.py", "--only", r["name"]]
                    + [x for kv in sets for x in ("--set", kv)]
                    + (["--label", label] if label else [])
                ),
                "eval_command": shlex.join(
                    [".venv/bin/ride"]
                    + eval_command(
                        Path(_rel(cache / r["folder"])),
                        map_path,
                        Path(_rel(out)),
                        None if prior == "fastdepth" else prior,
                        sets,
                    )[1:]
                ),
                "variant_record": {k: var[k] for k in ("spec", "window", "camera", "n_frames")},
                "methods": methods,
                "pose": res.get("pose"),
                "served": res.get("served"),
            }
        )
    return table


def format_table(table: list[dict], markdown: bool = False) -> str:
    def f(x):
        return "—" if x is None else f"{x:.4f}"

    head = ["variant", "frames", "size", "RIDE AbsRel", "RIDE δ1", "RIDE TGE",
            "best AbsRel", "best δ1", "best TGE", "RIDE ≥ best (AbsRel δ1 TGE)"]  # fmt: skip
    lines = []
    for t in table:
        b = t["best_baseline"]
        short = {"robust_scale_spatial": "rss", "uniform_median": "um", "robust_scale": "rs", "least_squares": "ls"}
        lines.append(
            [t["variant"], str(t["frames"]), f"{t['size'][0]}×{t['size'][1]}"]
            + [f(t["ride"][k]) for k, _, _ in METRICS]
            + [f"{f(b[k]['value'])} ({short.get(b[k]['method'], b[k]['method'])})" for k, _, _ in METRICS]
            + [" ".join("yes" if t["ride_at_least_as_good"][k] else "NO" for k, _, _ in METRICS)]
        )
    if markdown:
        out = ["| " + " | ".join(head) + " |", "|" + "|".join(["---", "---:", "---"] + ["---:"] * 6 + ["---"]) + "|"]
        out += ["| " + " | ".join(row) + " |" for row in lines]
        return "\n".join(out)
    widths = [max(len(h), *(len(r[i]) for r in lines)) if lines else len(h) for i, h in enumerate(head)]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    return "\n".join([fmt.format(*head)] + [fmt.format(*r) for r in lines])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seq", default=SEQ, help="the source TUM sequence")
    ap.add_argument("--map", default=MAP, help="its metric 3DGS map")
    ap.add_argument("--cache", default=CACHE, help="variant folders, per-variant JSON and logs")
    ap.add_argument("--every", default=",".join(map(str, EVERY)), help="subsampling factors")
    ap.add_argument(
        "--aspects", default=",".join(ASPECTS), help="aspects (centre crop; 4:3 = the source's own: 640×480 here)"
    )
    ap.add_argument("--tag", default="icl", help="variant name prefix (e.g. seed101 for --seq runs/val/seed_101)")
    ap.add_argument("--worse-prior-size", type=int, default=WORSE_PRIOR_SIZE, help="0 = no worse-prior variant")
    ap.add_argument(
        "--camera-width", type=int, default=CAMERA_WIDTH, help="another camera: 3:2 crop scaled to this width; 0 = none"
    )
    ap.add_argument(
        "--photometry", default=PHOTOMETRY, help="its image formation (ride.data.variants preset); '' = none"
    )
    ap.add_argument("--only", help="comma list of variant names or globs (icl_e1_*): run only those")
    ap.add_argument("--json", help="the summary (default docs/results/stress_TAG.json; '' = none)")
    ap.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="passed to every ride eval (e.g. pipeline.calibrator_dir=DIR); use with --label",
    )
    ap.add_argument("--label", help="per-variant JSON in CACHE/json_LABEL (a run with --set changes)")
    ap.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    ap.add_argument("--table-only", action="store_true", help="run nothing; the table of what finished")
    ap.add_argument("--markdown", action="store_true", help="print the table as markdown")
    a = ap.parse_args()
    cache = Path(a.cache)
    rows = grid(
        [int(k) for k in a.every.split(",")],
        a.aspects.split(","),
        a.worse_prior_size or None,
        a.tag,
        a.camera_width or None,
        a.photometry or None,
    )
    a.json = f"docs/results/stress_{a.tag}.json" if a.json is None else a.json
    todo = rows if not a.only else [r for r in rows if any(fnmatch(r["name"], p) for p in a.only.split(","))]
    if not todo:
        print(f"--only {a.only!r} matches none of {[r['name'] for r in rows]}", file=sys.stderr)
        return 2
    if a.sets and not a.label:
        print("--set changes the configuration: give the run a --label", file=sys.stderr)
        return 2
    sets = tuple(a.sets)
    if not a.table_only:
        run_grid(todo, a.seq, a.map, cache, a.dry_run, sets, a.label)
    table = summarize(rows, cache, a.map, sets, a.label)  # every finished variant of the grid, not only --only's
    print(format_table(table, a.markdown))
    missing = [r["name"] for r in rows if r["name"] not in {t["variant"] for t in table}]
    if missing:
        print(f"\nnot finished: {', '.join(missing)}")
    if a.json and table:
        doc = {
            "protocol": "benchmarks/stress.py (docs/RESULTS.md, 'Stress protocol')",
            "source": a.seq,
            "map": a.map,
            "baselines": list(BASELINE_METHODS),
            "set": list(sets),
            "comparison": "per metric, RIDE against the best baseline on that metric: AbsRel lower, δ1 higher, "
            "TGE lower; at least as good = ties count",
            "variants_missing": missing,
            "rows": table,
        }
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(doc, indent=1) + "\n")
        print(f"\nwrote {a.json} ({len(table)} of {len(rows)} variants)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
