"""Time per frame of the FastDepth prior, plain and with its test-time augmentations (flip,
multiscale), interleaved in one process (docs/prior.md, "Test-time flip, measured" and
"Multiscale, measured").

    .venv/bin/python docs/scripts/prior_flip_time.py [--frames 40] [--threads 2] \
        [--variants plain,flip,multiscale,flip+multiscale] [--json PATH]

ICL living room 1 at 640×480, each frame run by every variant in turn after 3 warm-up frames;
medians and p95 of `PriorBackend.run` (network, resize, Eq. 3), and each variant's ratio of
medians against the first (default: plain and flip, the stop-12 measurement).
"""

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from ride.prior import make_prior
from ride.sequence import Sequence

FD = "onnx:../shared/models/fastdepth/fastdepth_224.onnx"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seq", default="../shared/data/icl_livingroom1")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--variants", default="plain,flip",
                    help="comma-separated: plain, or the spec flags joined by '+' (flip+multiscale)")
    ap.add_argument("--json")
    a = ap.parse_args()
    seq = Sequence(a.seq)
    variants = a.variants.split(",")
    priors = {v: make_prior(FD if v == "plain" else FD + "#" + v.replace("+", ","), intra_op_threads=a.threads)
              for v in variants}
    idx = np.linspace(0, len(seq) - 1, a.frames + 3).astype(int)
    times = {k: [] for k in priors}
    for n, i in enumerate(idx):
        img = seq.load_rgb(int(i))
        for k, p in priors.items():
            t0 = time.perf_counter()
            p.run(img, None)
            if n >= 3:
                times[k].append(1e3 * (time.perf_counter() - t0))
    out = {k: {"median_ms": float(np.median(v)), "p95_ms": float(np.percentile(v, 95))} for k, v in times.items()}
    base = out[variants[0]]["median_ms"]
    if variants == ["plain", "flip"]:
        out["ratio_median"] = out["flip"]["median_ms"] / base     # the stop-12 file's key
    else:
        out["ratio_median"] = {v: out[v]["median_ms"] / base for v in variants[1:]}
    out["machine"] = {"cpu": platform.processor() or platform.machine(), "threads": a.threads, "frames": a.frames}
    print(json.dumps(out, indent=1))
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
