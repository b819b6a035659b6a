"""Two sessions' numba kernels at once: two Python threads each rendering N frames (and, with
--flow, each computing N flows) concurrently against the same work one after the other.

The kernels are compiled ``nogil=True`` (ride/render/renderer.py, ride/flow/optical.py), so a
second thread runs while the first is inside a kernel; ``--with-gil`` recompiles the same
kernels without it (the previous build) for the comparison in the same process. Every
concurrent output is checked byte for byte against the serial one.

    .venv/bin/python benchmarks/concurrent_kernels.py [--map runs/icl_every10.ply]
        [--seq ../shared/data/icl_livingroom1] [--frames 20] [--scale 0.6] [--flow] [--with-gil]
        [--json PATH]

--flow times compute_flow at half the frame size (the runtime's working size, 320x240 for ICL).
"""

from __future__ import annotations

import argparse
import os
import threading
import time

import cv2
import numba
import numpy as np

from ride.data.sequence import Sequence
from ride.flow import optical
from ride.geometry import scale_intrinsics
from ride.records import write_json
from ride.render import renderer
from ride.render.ply import read_ply

KERNELS = {
    renderer: ("_project", "_depth_order", "_bin", "_rasterise"),
    optical: ("_warp_kernel",),
}


def _with_gil() -> None:
    """Swap the module's kernels for the same Python functions compiled holding the GIL."""
    for mod, names in KERNELS.items():
        for name in names:
            k = getattr(mod, name)
            opts = {key: v for key, v in k.targetoptions.items() if key in ("parallel", "fastmath")}
            setattr(mod, name, numba.njit(nogil=False, **opts)(k.py_func))


def _time(jobs: list[list], concurrent: bool) -> tuple[float, list[list]]:
    """Wall seconds to run each list of zero-argument jobs, the lists one after the other
    (serial) or one thread per list (concurrent), and the outputs."""
    out: list[list] = [[] for _ in jobs]

    def run(k: int) -> None:
        out[k] = [job() for job in jobs[k]]

    t0 = time.perf_counter()
    if concurrent:
        threads = [threading.Thread(target=run, args=(k,)) for k in range(len(jobs))]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    else:
        for k in range(len(jobs)):
            run(k)
    return time.perf_counter() - t0, out


def _same(a, b) -> bool:
    fields = ("rgb", "depth", "alpha") if hasattr(a, "rgb") else ("backward", "forward", "confidence")
    return all(getattr(a, f).tobytes() == getattr(b, f).tobytes() for f in fields)


def measure(name: str, jobs: list[list], repeats: int) -> dict:
    for job in (jobs[0][0], jobs[1][0]):  # compile / load the cache, warm the pools
        job()
    serial, concurrent, ref = [], [], None
    identical = True
    for _ in range(repeats):
        s, ref = _time(jobs, concurrent=False)
        c, got = _time(jobs, concurrent=True)
        serial.append(s)
        concurrent.append(c)
        identical &= all(_same(x, y) for xs, ys in zip(ref, got) for x, y in zip(xs, ys))
    s, c = float(np.median(serial)), float(np.median(concurrent))
    n = sum(len(j) for j in jobs)
    print(
        f"{name}: {n} calls, serial {s:.3f} s ({1e3 * s / n:.1f} ms/call), two threads {c:.3f} s "
        f"({1e3 * c / n:.1f} ms/call): {s / c:.2f}x; outputs identical: {identical}"
    )
    return {"calls": n, "serial_s": s, "concurrent_s": c, "speedup": s / c, "identical": identical}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--map", default="runs/icl_every10.ply")
    p.add_argument("--seq", default="../shared/data/icl_livingroom1")
    p.add_argument("--frames", type=int, default=20, help="frames per thread")
    p.add_argument("--scale", type=float, default=0.6, help="render size / frame size (the serving 0.6)")
    p.add_argument("--repeats", type=int, default=3, help="serial/concurrent pairs; medians reported")
    p.add_argument("--flow", action="store_true", help="also compute_flow between consecutive frames")
    p.add_argument("--with-gil", action="store_true", help="kernels compiled holding the GIL (the old build)")
    p.add_argument("--json")
    a = p.parse_args()
    if a.with_gil:
        _with_gil()
    seq, gmap = Sequence(a.seq), read_ply(a.map)
    cam = seq.camera
    w, h = round(cam.width * a.scale), round(cam.height * a.scale)
    K = scale_intrinsics(cam.K, w / cam.width)
    idx = np.linspace(0, len(seq) - 2, 2 * a.frames).astype(int)

    def render_job(i: int):
        return lambda: renderer.render(gmap, seq[i].T_cw, K, w, h)

    jobs = [[render_job(i) for i in idx[k::2]] for k in range(2)]
    res = {
        "map": a.map,
        "seq": a.seq,
        "size": [w, h],
        "frames_per_thread": a.frames,
        "nogil": not a.with_gil,
        "cpus": len(os.sched_getaffinity(0)),
        "numba_threads": numba.config.NUMBA_NUM_THREADS,
    }
    res["render"] = measure(f"render {w}x{h}", jobs, a.repeats)
    res["threading_layer"] = numba.threading_layer()
    if a.flow:
        size = (cam.width // 2, cam.height // 2)  # the runtime's flow runs at the working size
        imgs = {
            int(i): cv2.resize(seq.load_rgb(int(i)), size, interpolation=cv2.INTER_AREA)
            for i in np.concatenate([idx, idx + 1])
        }

        def flow_job(i: int):
            return lambda: optical.compute_flow(imgs[i + 1], imgs[i])

        jobs = [[flow_job(int(i)) for i in idx[k::2]] for k in range(2)]
        res["flow"] = measure(f"compute_flow {size[0]}x{size[1]}", jobs, a.repeats)
    print(f"threading layer {res['threading_layer']}, {res['numba_threads']} numba threads, {res['cpus']} usable CPUs")
    if a.json:
        write_json(res, a.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
