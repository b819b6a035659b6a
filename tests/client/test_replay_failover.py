"""``ride replay --server A,B`` through the failover client: the path to the replica breaks mid-
route and the first endpoint of the list is dead; the JSON reports every frame's result once
(frames.sent / results / lost, failovers, per frame index, timestamp and depth sha256) with the
depth of an uninterrupted run, and the accuracy scoring as before."""

from __future__ import annotations

import json
import socket
import threading

from service.main import replay_main


def _dead_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"127.0.0.1:{s.getsockname()[1]}"


def test_replay_rides_through_a_broken_connection(gated_server, proxy_to, client_seq, reference_sha, tmp_path, capsys):
    g = gated_server.gated
    p = proxy_to(gated_server.port)

    def cut_after_four_steps():
        g.wait_entered(4, timeout_s=60)
        p.cut()

    threading.Thread(target=cut_after_four_steps, daemon=True).start()
    out = tmp_path / "replay.json"
    argv = [str(client_seq.root), "--server", f"{_dead_endpoint()},127.0.0.1:{p.port}", "--map", "room"]
    assert replay_main([*argv, "--json", str(out), "--quiet", "--result-timeout", "10"]) == 0
    printed = capsys.readouterr().out
    n = len(reference_sha)
    assert f"replayed {n} of {n} frames (0 dropped)" in printed
    assert f"frames: {n} sent, {n} results, 0 lost; " in printed
    rec = json.loads(out.read_text())
    assert rec["frames"]["sent"] == rec["frames"]["results"] == n and rec["frames"]["lost"] == 0
    assert rec["failovers"] >= 1 and rec["frames"]["messages"] == n + rec["frames"]["resends"]
    assert [r["index"] for r in rec["results"]] == list(range(n))
    assert [r["depth_sha256"] for r in rec["results"]] == reference_sha
    assert all(isinstance(r["timestamp_ns"], int) for r in rec["results"])
    assert rec["summary"]["frames"] == n and rec["error"] is None
    assert [r["index"] for r in rec["records"]] == list(range(n))


def test_replay_with_no_endpoint_is_an_error(client_seq, capsys):
    assert replay_main([str(client_seq.root), "--server", " , ", "--map", "room", "--quiet"]) == 2
    assert "--server names no HOST:PORT" in capsys.readouterr().err
