"""The int8 FastDepth prior in each of the backend's QDQ modes (docs/method.md, "Quantized
graphs"): ``exact`` (QDQ pairs unfused), ``float`` (weights dequantized at load, float
activations) and ``fused`` (onnxruntime's integer kernels). Median-scaled AbsRel / δ1 on 20 ICL
frames, how far each output is from the exact one, and the network's own time and process CPU
(median of 60 runs at 224×224, 2 threads, in the same process, the modes interleaved).

    .venv/bin/python benchmarks/prior_exactness.py [--json PATH]
"""

import argparse
import time

import numpy as np
import onnxruntime as ort

from ride.data.sequence import Sequence
from ride.prior import make_prior
from ride.prior.onnx_prior import QDQ_MODES, OnnxPriorConfig
from ride.records import environment, write_json

MODEL = "../shared/models/fastdepth/fastdepth_224.onnx"


def scaled(prior: np.ndarray, gt: np.ndarray, floor: np.ndarray) -> tuple[float, float]:
    m = (gt > 0.3) & (gt < 20) & ~floor
    d = prior[m] * np.median(gt[m] / prior[m])
    r = np.maximum(d / gt[m], gt[m] / d)
    return float(np.mean(np.abs(d - gt[m]) / gt[m])), float(np.mean(r < 1.25))


def network_times(priors: dict, runs: int = 60) -> dict[str, tuple[float, float]]:
    """{mode: (wall ms, process CPU ms)} medians of the backend's own session, modes interleaved."""
    x = np.random.default_rng(0).uniform(0, 1, (1, 3, 224, 224)).astype(np.float32)
    sessions = {n: (p._session, {p._session.get_inputs()[0].name: x}) for n, p in priors.items()}
    for s, feed in sessions.values():
        for _ in range(5):
            s.run(None, feed)
    t: dict[str, list] = {n: [] for n in sessions}
    for _ in range(runs):
        for n, (s, feed) in sessions.items():
            t0, c0 = time.perf_counter(), time.process_time()
            s.run(None, feed)
            t[n].append((time.perf_counter() - t0, time.process_time() - c0))
    return {n: tuple(1000.0 * float(v) for v in np.median(np.asarray(r), axis=0)) for n, r in t.items()}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--json", default=None)
    a = p.parse_args()
    seq = Sequence("../shared/data/icl_livingroom1")
    priors = {q: make_prior(f"onnx:{MODEL}", config=OnnxPriorConfig(intra_op_threads=2, qdq=q)) for q in QDQ_MODES}
    rows: dict[str, list] = {n: [] for n in priors}
    rel_diff: dict[str, list] = {n: [] for n in priors if n != "exact"}
    for i in np.linspace(0, len(seq) - 1, 20).astype(int):
        img, gt = seq.load_rgb(int(i)), seq.load_depth(int(i))
        outs = {n: pr.run(img, None)[0] for n, pr in priors.items()}
        for n, o in outs.items():
            rows[n].append(scaled(o.prior, gt, o.floor_mask))
        for n in rel_diff:
            rel_diff[n].append(float(np.median(np.abs(outs[n].raw / outs["exact"].raw - 1.0))))
    times = network_times(priors)
    out = {"environment": environment(), "onnxruntime": ort.__version__, "frames": 20}
    for n, v in rows.items():
        v = np.asarray(v)
        out[n] = {
            "abs_rel": float(v[:, 0].mean()),
            "delta1": float(v[:, 1].mean()),
            "worst_frame_abs_rel": float(v[:, 0].max()),
            "network_ms": times[n][0],
            "network_cpu_ms": times[n][1],
        }
        if n in rel_diff:
            out[n]["median_relative_difference_vs_exact"] = float(np.median(rel_diff[n]))
            out[n]["max_frame_median_relative_difference_vs_exact"] = float(np.max(rel_diff[n]))
        print(
            f"{n}: median-scaled AbsRel {out[n]['abs_rel']:.4f} (worst frame {out[n]['worst_frame_abs_rel']:.3f}), "
            f"δ1 {out[n]['delta1']:.4f}, network {out[n]['network_ms']:.1f} ms wall / "
            f"{out[n]['network_cpu_ms']:.1f} ms CPU"
            + (
                f"; vs exact: median |R / R_exact − 1| per frame, median {np.median(rel_diff[n]):.4f}, "
                f"max {np.max(rel_diff[n]):.4f}"
                if n in rel_diff
                else ""
            )
        )
    if a.json:
        write_json(out, a.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
