"""Sessions that outlive a replica, on the ICL map: the fleet bars of docs/service.md.

    .venv/bin/python benchmarks/failover.py ../shared/data/icl_livingroom1 --map runs/icl_every10.ply \
        --every 4 --json docs/results/failover_icl.json

Starts a real ``redis-server`` and two ``ride serve`` replicas sharing it (tests/fleet.py: the same
processes the compose file runs), then replays the route with ``ride replay --server A,B`` four
times: uninterrupted (the reference), with the replica holding the session killed (SIGKILL) after
``--kill-after`` frames, and through nginx (``grpc_pass``, deploy/nginx/) with a kill -9 and with a
rolling restart (SIGTERM, restart, then the other one). Each run must answer every frame
(``frames.lost`` = 0) with each frame's depth sha256 equal to the reference's. Replicas keep
``server.reloc_phases = false`` so that a route has the same relocalization schedule on every
replica (what the reference comparison needs); everything else is the default configuration.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests import fleet  # noqa: E402


def _replay(seq: str, server: str, every: int, out: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "ride.cli", "replay", seq, "--server", server, "--map", "icl"]
    cmd += ["--every", str(every), "--json", str(out), "--quiet", "--result-timeout", "10"]
    return subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _holder_after(store_url: str, frames: int, timeout: float = 300.0) -> str:
    """The replica holding the (only) session once it has processed ``frames`` frames."""
    from service.store import RedisStore

    store = RedisStore(store_url)
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        metas = store.sessions()
        if metas and metas[0].frames_processed >= frames:
            held = store.holder(metas[0].session_id)
            if held is not None:
                return held[0]
        time.sleep(0.05)
    raise TimeoutError(f"no session reached {frames} frames")


def _run(name, seq, server, every, tmp, action=None) -> dict:
    out = tmp / f"{name}.json"
    p = _replay(seq, server, every, out)
    events = []
    if action is not None:
        th = threading.Thread(target=lambda: events.extend(action()), daemon=True)
        th.start()
    log, _ = p.communicate(timeout=1200)
    if action is not None:
        th.join(600)
    if p.returncode != 0:
        raise RuntimeError(f"{name}: ride replay exited {p.returncode}:\n{log}")
    rec = json.loads(out.read_text())
    return {"name": name, "events": events, "log": log.strip().splitlines()[-3:], **rec}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("seq")
    ap.add_argument("--map", required=True, help="the map's .ply")
    ap.add_argument("--every", type=int, default=4)
    ap.add_argument("--kill-after", type=int, default=10, help="frames processed before the kill")
    ap.add_argument("--json", required=True)
    a = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="ride-failover-"))
    redis = fleet.redis_server(tmp)
    settings = {"server.reloc_phases": False, "server.lease_ttl_s": 3.0}
    common = dict(state_store=redis.url, settings=settings, prior="fastdepth", threads=2)
    A = fleet.Replica("a", {"icl": a.map}, tmp, **common)
    B = fleet.Replica("b", {"icl": a.map}, tmp, **common)
    by_name = {"a": A, "b": B}
    fleet.start_all(A, B)
    runs = []
    try:
        both = f"{A.address},{B.address}"
        runs.append(_run("uninterrupted", a.seq, both, a.every, tmp))

        def kill_holder() -> list[dict]:
            victim = by_name[_holder_after(redis.url, a.kill_after)]
            victim.kill()
            ev = [{"t": time.time(), "event": "SIGKILL", "replica": victim.name}]
            victim.start()  # back for the next run
            return ev + [{"t": time.time(), "event": "restarted", "replica": victim.name}]

        runs.append(_run("kill9_endpoints", a.seq, both, a.every, tmp, kill_holder))
        with fleet.Balancer([A, B], tmp) as lb:
            runs.append(_run("kill9_balancer", a.seq, lb.address, a.every, tmp, kill_holder))

            def rolling() -> list[dict]:
                _holder_after(redis.url, a.kill_after)
                ev = []
                for r in (A, B):
                    r.terminate()
                    ev.append({"t": time.time(), "event": "SIGTERM (drained)", "replica": r.name})
                    r.start()
                    ev.append({"t": time.time(), "event": "serving again", "replica": r.name})
                return ev

            runs.append(_run("rolling_restart_balancer", a.seq, lb.address, a.every, tmp, rolling))
    finally:
        for r in (A, B):
            r.stop()
        redis.stop()
    ref = [x["depth_sha256"] for x in runs[0]["results"]]
    table = []
    for r in runs:
        sha = [x["depth_sha256"] for x in r["results"]]
        row = {
            "run": r["name"],
            "frames": r["frames"],
            "failovers": r["failovers"],
            "depth_sha256_equal_to_uninterrupted": sha == ref,
            "events": r["events"],
            "error": r["error"],
            "summary": {k: r["summary"].get(k) for k in ("abs_rel", "delta1", "tge")},
        }
        table.append(row)
        print(
            f"{r['name']:26s} sent {r['frames']['sent']:3d} results {r['frames']['results']:3d} "
            f"lost {r['frames']['lost']} failovers {r['failovers']} re-sent {r['frames']['resends']:2d} "
            f"sha256 equal {sha == ref}"
        )
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps({"every": a.every, "kill_after": a.kill_after, "runs": table}, indent=1))
    ok = all(r["frames"]["lost"] == 0 and r["depth_sha256_equal_to_uninterrupted"] for r in table)
    ok &= all(r["failovers"] >= 1 for r in table[1:])
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
