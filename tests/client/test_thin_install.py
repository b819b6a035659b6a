"""``pip install clients/python`` into a fresh venv: ride_client imports with only grpcio,
protobuf and numpy (no numba, OpenCV, onnxruntime, SciPy, nor RIDE's own packages) and streams a
route through a real ``ride serve`` started from this checkout."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import textwrap
import venv
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
HEAVY = ("numba", "cv2", "onnxruntime", "scipy", "ride", "service")

THIN_SCRIPT = textwrap.dedent("""
    import importlib.util, json, sys
    import numpy as np
    import ride_client
    import ride_client.aio
    from ride_client import Frame, NewSession, RideClient

    loaded = sorted(m for m in {heavy!r} if m in sys.modules)
    findable = sorted(m for m in {heavy!r} if importlib.util.find_spec(m) is not None)
    data = np.load(sys.argv[2])
    frames = [Frame(data["rgb"][i], data["T"][i], int(data["ts"][i])) for i in range(len(data["ts"]))]
    with RideClient(sys.argv[1], timeout_s=30) as c:
        route = c.stream_route(NewSession("room", data["K"], int(data["wh"][0]), int(data["wh"][1])), frames)
        results = list(route)
        c.close_session(route.session_id)
    print(json.dumps({{
        "loaded": loaded, "findable": findable, "file": ride_client.__file__,
        "index": [r.index for r in results], "sha": [r.depth_sha256 for r in results],
        "failovers": route.failovers, "frames_sent": c.frames_sent,
    }}))
""").format(heavy=HEAVY)


@pytest.mark.slow
def test_thin_venv_imports_nothing_heavy_and_streams(tmp_path, client_seq, route_frames, reference_sha):
    env_dir = tmp_path / "thin"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    py = env_dir / "bin" / "python"
    pip = subprocess.run(
        [str(py), "-m", "pip", "install", "--quiet", "--disable-pip-version-check", str(REPO / "clients" / "python")],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert pip.returncode == 0, pip.stdout + pip.stderr

    n = 3
    cam = client_seq.camera
    np.savez(
        tmp_path / "frames.npz",
        rgb=np.stack([f.image for f in route_frames[:n]]),
        T=np.stack([f.T_cw_coarse for f in route_frames[:n]]),
        ts=np.array([f.timestamp_ns for f in route_frames[:n]], np.int64),
        K=cam.K,
        wh=np.array([cam.width, cam.height]),
    )
    (tmp_path / "thin_client.py").write_text(THIN_SCRIPT)

    serve = textwrap.dedent(f"""
        import sys
        from service.main import serve_main
        sys.exit(serve_main(["--map", "room={Path(client_seq.root) / "map.ply"}", "--prior", "map",
                             "--grpc-port", "0", "--threads", "1", "--max-sessions", "2",
                             "--set", "server.reloc_phases=false"]))
    """)
    proc = subprocess.Popen(
        [sys.executable, "-c", serve], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        line = proc.stdout.readline()
        m = re.search(r"on 127\.0\.0\.1:(\d+) \(gRPC, health SERVING", line)
        assert m, (line, proc.stderr.read() if proc.poll() is not None else "")
        # -I: neither this checkout nor PYTHONPATH on sys.path; the thin venv's site-packages only
        out = subprocess.run(
            [str(py), "-I", str(tmp_path / "thin_client.py"), f"127.0.0.1:{m.group(1)}", str(tmp_path / "frames.npz")],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=tmp_path,
        )
        assert out.returncode == 0, out.stderr
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=120)
    rec = json.loads(out.stdout.strip().splitlines()[-1])
    assert rec["loaded"] == [] and rec["findable"] == [], rec
    assert str(env_dir) in rec["file"]  # the installed copy, not the checkout's
    assert rec["index"] == list(range(n)) and rec["sha"] == reference_sha[:n]
    assert rec["failovers"] == 0 and rec["frames_sent"] == n
