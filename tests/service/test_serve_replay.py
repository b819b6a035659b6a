"""``ride serve`` (service.main.serve_main) as a real subprocess and ``ride replay`` against it."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from ride.config import load_config
from ride.errors import ConfigError
from service.main import replay_main

REPO = Path(__file__).resolve().parents[2]


def test_serve_then_replay_reports_accuracy(seq, tmp_path, capsys):
    code = textwrap.dedent(f"""
        import sys
        from service.main import serve_main
        sys.exit(serve_main(["--map", "room={Path(seq.root) / "map.ply"}", "--prior", "map", "--grpc-port", "0",
                             "--threads", "1", "--max-sessions", "2", "--idle-timeout", "60"]))
    """)
    proc = subprocess.Popen(
        [sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        line = proc.stdout.readline()
        m = re.search(r"on 127\.0\.0\.1:(\d+) \(gRPC, health SERVING\)", line)
        assert m, (line, proc.stderr.read() if proc.poll() is not None else "")
        out = tmp_path / "replay.json"
        assert (
            replay_main(
                [
                    str(seq.root),
                    "--server",
                    f"127.0.0.1:{m.group(1)}",
                    "--map",
                    "room",
                    "--every",
                    "2",
                    "--json",
                    str(out),
                    "--quiet",
                    "--image-format",
                    "png",
                ]
            )
            == 0
        )
        printed = capsys.readouterr().out
        assert "replayed 4 of 4 frames (0 dropped)" in printed and "AbsRel" in printed
        rec = json.loads(out.read_text())
        s = rec["summary"]
        assert s["frames"] == 4 and s["reloc_success"] >= 0.75
        assert s["t_err_cm_median"] < 5.0 and s["abs_rel"] < 0.1  # refined below the 5 cm coarse error; metric depth
        assert [r["index"] for r in rec["records"]] == [0, 2, 4, 6]
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=120) == 0  # generous: a loaded 2-core CI machine exits slowly


def test_bad_map_arguments_name_the_problem(tmp_path):
    def maps(specs):
        return load_config(flags={"server.maps": specs}, flag_names={"server.maps": "--map"}, environ={}).server.maps

    with pytest.raises(ConfigError, match=r"server.maps \(flag --map\): each map must be NAME=PATH.ply"):
        maps(["room"])
    (tmp_path / "a.ply").write_bytes(b"")
    with pytest.raises(ConfigError, match="given twice"):
        maps([f"a={tmp_path / 'a.ply'}", f"a={tmp_path / 'a.ply'}"])
    with pytest.raises(ConfigError, match="is not a file"):
        maps([f"b={tmp_path / 'missing.ply'}"])
    assert maps([f"a={tmp_path / 'a.ply'}"]) == {"a": tmp_path / "a.ply"}


def test_second_pass_setting_reaches_the_runtime_config(monkeypatch):
    """--second-pass or RIDE_SECOND_PASS turns on the localizer's second pass and keeps the other
    serving defaults; a bad RIDE_SECOND_PASS is a ConfigError naming it."""
    from ride.config import config_from_args
    from ride.runtime.pipeline import SERVING_RENDER_SCALE
    from service.main import _serve_parser

    def config(argv):
        return config_from_args(_serve_parser().parse_args(argv)).pipeline.pipeline_config()

    monkeypatch.delenv("RIDE_SECOND_PASS", raising=False)
    assert config([]).localizer.second_pass is False
    assert config(["--second-pass"]).localizer.second_pass is True
    monkeypatch.setenv("RIDE_SECOND_PASS", "true")
    c = config([])
    assert c.localizer.second_pass is True and c.localizer.render_scale == SERVING_RENDER_SCALE
    monkeypatch.setenv("RIDE_SECOND_PASS", "maybe")
    with pytest.raises(ConfigError, match="RIDE_SECOND_PASS"):
        config([])


def test_repeated_signals_during_shutdown_change_nothing(seq):
    """SIGTERM, then more SIGTERM and SIGINT while the server drains (an impatient supervisor):
    the graceful stop runs to its end and the process exits 0 without a traceback."""
    code = textwrap.dedent(f"""
        import sys, time
        import service.grpc_server as g
        from service.main import serve_main
        stop = g.RideServer.stop
        def slow_stop(self, grace_s=None):  # a drain long enough for the extra signals to land in it
            print("draining", flush=True)
            time.sleep(1.5)
            stop(self, grace_s)
            print("stopped", flush=True)
        g.RideServer.stop = slow_stop
        sys.exit(serve_main(["--map", "room={Path(seq.root) / "map.ply"}", "--prior", "map", "--grpc-port", "0",
                             "--threads", "1", "--max-sessions", "2", "--http-port", "0"]))
    """)
    proc = subprocess.Popen(
        [sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        assert "health SERVING" in proc.stdout.readline()
        proc.send_signal(signal.SIGTERM)
        for line in proc.stdout:  # up to the drain (EOF: it exited without draining)
            if "draining" in line:
                break
        for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGTERM):
            proc.send_signal(sig)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert "stopped" in out and "Traceback" not in err and "KeyboardInterrupt" not in err
