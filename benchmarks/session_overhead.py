"""What a session costs on top of the runtime's step, per state store, in one run.

    .venv/bin/python benchmarks/session_overhead.py ../shared/data/icl_livingroom1 --map runs/icl_every10.ply \
        --frames 40 --json docs/results/session_overhead.json

The default configuration (``realtime``, FastDepth) steps the same ICL frames three ways, each on
its own route, interleaved frame by frame (the order rotating) so that the machine's drift reaches
the three alike: ``runtime.step`` directly (the baseline), through a ``SessionManager`` on the
memory store (what a single replica runs), and through one on a Redis store (a real
``redis-server``: every state written by the writer thread, frame summaries and previews
recorded). Medians and p95 of the wall time per frame, the ratios to the baseline, and per store
the median of what a call costs outside its step (its wall time minus the step's own).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ride.config import load_config  # noqa: E402
from ride.data.sequence import Sequence  # noqa: E402
from ride.eval.reloc_eval import perturb_pose  # noqa: E402
from ride.render.ply import read_ply  # noqa: E402
from ride.runtime.pipeline import QueryFrame  # noqa: E402
from service.sessions import SessionManager  # noqa: E402
from service.store import RedisStore  # noqa: E402
from tests import fleet  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("seq")
    ap.add_argument("--map", required=True)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--json", required=True)
    a = ap.parse_args(argv)
    seq = Sequence(a.seq)
    runtime = load_config().pipeline.build_runtime({"icl": read_ply(a.map)})
    idx = list(range(0, min(len(seq), 2 * a.frames), 2))[: a.frames]
    frames = [
        QueryFrame(
            seq.load_rgb(i),
            perturb_pose(seq[i].T_cw, 0.05, 2.0, np.random.default_rng([0, i])),
            int(round(seq[i].timestamp * 1e9)),
        )
        for i in idx
    ]
    cam = seq.camera
    tmp = Path(tempfile.mkdtemp(prefix="ride-overhead-"))
    redis = fleet.redis_server(tmp)
    out = {}
    try:
        memory = SessionManager(runtime, reloc_phases=False).start()
        shared = SessionManager(runtime, store=RedisStore(redis.url), reloc_phases=False).start()
        state = runtime.new_session("icl", cam.K, cam.width, cam.height)
        sids = {m: m.create("icl", cam.K, cam.width, cam.height).session_id for m in (memory, shared)}
        names = {None: "runtime.step", memory: "memory store", shared: "redis store"}
        wall = {n: [] for n in names.values()}
        outside = {n: [] for n in names.values()}
        for k, f in enumerate(frames):  # interleaved: the machine's drift reaches the three alike
            order = [None, memory, shared][k % 3 :] + [None, memory, shared][: k % 3]
            for m in order:
                t0 = time.perf_counter()
                if m is None:
                    _, state = runtime.step(f, state)
                else:
                    o = m.process(sids[m], f)
                dt = time.perf_counter() - t0
                wall[names[m]].append(dt * 1e3)
                if m is not None:
                    outside[names[m]].append(dt * 1e3 - o.compute_ms)
        assert shared._writer.flush(sids[shared], timeout_s=30)
        for m in (memory, shared):
            m.stop()
        for n in names.values():
            ts = np.asarray(wall[n][1:])
            out[n] = {"median_ms": float(np.median(ts)), "p95_ms": float(np.percentile(ts, 95))}
        overhead = {n: float(np.median(v[1:])) for n, v in outside.items() if v}
    finally:
        redis.stop()
    base = out["runtime.step"]
    for name, r in out.items():
        r["ratio_median"] = r["median_ms"] / base["median_ms"]
        r["ratio_p95"] = r["p95_ms"] / base["p95_ms"]
        if name in overhead:
            r["outside_step_median_ms"] = overhead[name]  # the call's wall time minus its step's
        extra = f"  outside the step {overhead[name]:.2f} ms" if name in overhead else ""
        print(
            f"{name:14s} median {r['median_ms']:6.1f} ms  p95 {r['p95_ms']:6.1f} ms  ratio {r['ratio_median']:.3f}{extra}"
        )
    Path(a.json).write_text(json.dumps({"frames": len(frames), "every": 2, "runs": out}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
