"""ride.robot.writer / viewers / replay: the real runtime over a robot log of a synthetic world,
every output read back by an independent reader (rosbags for .mcap and rosbag2, evo for the TUM
file, the rerun CLI for the .rrd)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from ride.data.sequence import Sequence
from ride.geometry import invert_pose, pose_error, quat_to_rotmat, unproject
from ride.render.ply import read_ply
from ride.robot.log import LogSpec, PoseSpec, RobotLog
from ride.robot.replay import replay_log, replay_main
from ride.robot.viewers import RerunWriter, foxglove_layout
from ride.robot.writer import RosResultWriter, TumTrajectoryWriter, WriterConfig
from ride.runtime.pipeline import Runtime
from ride.synth import generate_sequence
from tests.robot.robot_logs import LogOptions, write_log

N = 4
TS = get_typestore(Stores.ROS2_HUMBLE)


class _Collect:
    def __init__(self):
        self.results = []

    def write(self, result, rgb=None):
        self.results.append(result)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    d = tmp_path_factory.mktemp("robot_out")
    root = generate_sequence(1, d / "seq", n_frames=N, width=320, height=240, n_gaussians=40_000, progress=False)
    seq = Sequence(root)
    log_path = write_log(d / "log", seq, list(range(N)), LogOptions(noise=(0.05, 2.0), gt_topic=True, depth="32FC1"))
    return d, seq, log_path


@pytest.fixture(scope="module")
def replayed(world):
    """The runtime over the log, results into an .mcap, a sqlite3 rosbag2 (16UC1), TUM and .rrd."""
    d, seq, log_path = world
    spec = LogSpec(pose=PoseSpec(source="tf"), gt_pose=PoseSpec(source="/ground_truth/pose", camera_axes="optical"))
    runtime = Runtime({"room": read_ply(Path(seq.root) / "map.ply")}, prior="map")
    out = {"mcap": d / "out.mcap", "bag": d / "out_bag", "tum": d / "refined.txt", "rrd": d / "out.rrd"}
    with RobotLog(log_path, spec) as log:
        cfg = WriterConfig(camera_frame=log.camera_frame)
        collect = _Collect()
        sinks = [
            RosResultWriter(out["mcap"], log.camera, cfg, map_id="room"),
            RosResultWriter(
                out["bag"], log.camera, WriterConfig(depth_encoding="16UC1", storage="sqlite3"), map_id="room"
            ),
            _Tum(TumTrajectoryWriter(out["tum"])),
            RerunWriter(out["rrd"], log.camera),
            collect,
        ]
        sinks[3].log_map(runtime.maps["room"], max_points=5000)
        report = replay_log(runtime, log, map_id="room", sinks=sinks)
        for s in sinks[:4]:
            s.close()
        camera = log.camera
    return out, report, collect.results, camera


class _Tum:
    def __init__(self, w):
        self.w = w

    def write(self, result, rgb=None):
        self.w.write(result.timestamp_ns, result.T_cw)

    def close(self):
        self.w.close()


def _messages(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with AnyReader([path], default_typestore=TS) as r:
        for c, t, raw in r.messages():
            out.setdefault(c.topic, []).append((t, r.deserialize(raw, c.msgtype)))
    return out


def test_replay_scores_against_the_logs_ground_truth(replayed, world):
    _, report, results, _ = replayed
    seq = world[1]
    assert report["frames"] == N and report["ground_truth"] and not report["skipped"]
    s = report["summary"]
    # the coarse pose is the log's own, 5 cm / 2° off as written (no perturbation on top)
    assert abs(s["coarse_t_err_cm_median"] - 5.0) < 1e-6 and abs(s["coarse_r_err_deg_median"] - 2.0) < 1e-4
    # scored against the log's ground-truth topic = the world's ground truth
    for rec, res in zip(report["records"], results):
        assert abs(rec["t_err_cm"] - 100 * pose_error(res.T_cw, seq[rec["index"]].T_cw)[0]) < 1e-9
    assert s["abs_rel"] is not None and s["abs_rel"] < 0.1 and len(results) == N


def test_mcap_round_trip(replayed):
    out, _, results, camera = replayed
    msgs = _messages(out["mcap"])
    assert {len(v) for v in msgs.values()} == {N}
    assert set(msgs) == {
        "/ride/depth",
        "/ride/image",
        "/ride/camera_info",
        "/ride/pose",
        "/ride/anchors",
        "/ride/status",
        "/tf",
    }
    for (t, depth), (_, pose), (_, cloud), (_, info), (_, diag), res in zip(
        msgs["/ride/depth"],
        msgs["/ride/pose"],
        msgs["/ride/anchors"],
        msgs["/ride/camera_info"],
        msgs["/ride/status"],
        results,
    ):
        assert t == res.timestamp_ns == depth.header.stamp.sec * 10**9 + depth.header.stamp.nanosec
        # 32FC1, NaN exactly where the result is invalid, the metres elsewhere bit for bit
        assert depth.encoding == "32FC1" and depth.header.frame_id == "camera_color_optical_frame"
        d = np.frombuffer(depth.data.tobytes(), "<f4").reshape(depth.height, depth.width)
        assert np.array_equal(np.isnan(d), ~(res.valid & (res.depth > 0)))
        assert np.array_equal(d[~np.isnan(d)], res.depth[~np.isnan(d)])
        # the pose is T_wc of the optical frame in the map, quaternion (x, y, z, w)
        p, q = pose.pose.pose.position, pose.pose.pose.orientation
        T_wc = np.eye(4)
        T_wc[:3, :3], T_wc[:3, 3] = quat_to_rotmat(np.array([q.w, q.x, q.y, q.z])), [p.x, p.y, p.z]
        assert pose.header.frame_id == "map" and np.abs(T_wc - invert_pose(res.T_cw)).max() < 1e-12
        cov = np.asarray(pose.pose.covariance).reshape(6, 6)
        if res.quality is not None:  # REP 103 order x y z rx ry rz: RIDE's order, unchanged
            assert np.allclose(cov, res.quality.covariance, rtol=1e-12, atol=0)
        else:
            assert not cov.any()
        # PointCloud2: x y z reliability float32, the anchors unprojected in the optical frame
        assert [(f.name, f.offset, f.datatype) for f in cloud.fields] == [
            ("x", 0, 7),
            ("y", 4, 7),
            ("z", 8, 7),
            ("reliability", 12, 7),
        ]
        pts = np.frombuffer(cloud.data.tobytes(), "<f4").reshape(-1, 4)
        assert cloud.width == len(res.anchors_z) == len(pts) > 0
        assert np.allclose(pts[:, :3], unproject(camera.K, res.anchors_uv, res.anchors_z), atol=1e-5)
        assert np.array_equal(pts[:, 3], res.anchors_reliability.astype(np.float32))
        assert np.array_equal(np.asarray(info.k).reshape(3, 3), camera.K) and not np.any(info.d)
        st = diag.status[0]
        kv = {v.key: v.value for v in st.values}
        assert kv["status"] == res.status.value and int(kv["anchors"]) == len(res.anchors_z)
        assert st.level == (0 if res.status.value == "OK" and res.scale_initialised else 1)


def test_rosbag2_16uc1_round_trip(replayed):
    out, _, results, _ = replayed
    assert (out["bag"] / "metadata.yaml").is_file()
    msgs = _messages(out["bag"])
    for (_, depth), res in zip(msgs["/ride/depth"], results):
        mm = np.frombuffer(depth.data.tobytes(), "<u2").reshape(depth.height, depth.width)
        assert depth.encoding == "16UC1" and np.array_equal(mm == 0, ~(res.valid & (res.depth > 0)))
        m = mm > 0  # millimetres: rounding to the nearest is at most half a millimetre
        assert np.abs(mm[m] * 1e-3 - res.depth[m]).max() <= 0.5e-3 + 1e-6


def test_tum_file_reads_in_evo(replayed, world):
    from evo.core import metrics, sync
    from evo.tools import file_interface

    out, report, results, _ = replayed
    _, seq, _ = world
    gt_path = out["tum"].parent / "gt.txt"
    with TumTrajectoryWriter(gt_path) as w:
        for i in range(N):
            w.write(int(round(seq[i].timestamp * 1e9)), seq[i].T_cw)
    est = file_interface.read_tum_trajectory_file(str(out["tum"]))
    ref = file_interface.read_tum_trajectory_file(str(gt_path))
    assert est.num_poses == N
    ref, est = sync.associate_trajectories(ref, est, max_diff=1e-3)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    rmse = ape.get_statistic(metrics.StatisticsType.rmse)
    ours = np.sqrt(np.mean([(r["t_err_cm"] / 100) ** 2 for r in report["records"]]))
    assert abs(rmse - ours) < 1e-6  # evo's APE = RIDE's own camera-centre error (9-decimal file)
    # and the command robot developers run: evo_ape tum GT TRAJ, its RMSE the same
    evo_ape = Path(sys.executable).parent / "evo_ape"
    if not evo_ape.exists():
        pytest.skip(f"{evo_ape} is absent (the evo package installs it)")
    run = subprocess.run(
        [str(evo_ape), "tum", str(gt_path), str(out["tum"]), "--t_max_diff", "0.001", "--no_warnings"],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "MPLBACKEND": "Agg", "HOME": str(gt_path.parent)},
    )
    assert run.returncode == 0, run.stderr
    m = re.search(r"^\s*rmse\s+([0-9.eE+-]+)", run.stdout, re.M)
    assert m and abs(float(m.group(1)) - ours) < 1e-6, run.stdout


def test_rrd_loads_in_rerun(replayed):
    out, *_ = replayed
    beside = Path(sys.executable).parent / "rerun"  # rerun-sdk's CLI, in the virtualenv's bin/
    exe = str(beside) if beside.exists() else shutil.which("rerun") or str(beside)
    if not Path(exe).exists():
        pytest.skip("the rerun CLI (rerun-sdk) is not on PATH")
    subprocess.run([exe, "rrd", "verify", str(out["rrd"])], check=True, capture_output=True, timeout=120)
    text = subprocess.run(
        [exe, "rrd", "print", "-v", str(out["rrd"])], check=True, capture_output=True, text=True, timeout=120
    ).stdout
    rows: dict[str, int] = {}
    for n, entity in re.findall(r"with (\d+) rows .* - (/\S+) - data columns", text):
        rows[entity] = rows.get(entity, 0) + int(n)
    for e in ("/world/camera", "/world/camera/image/rgb", "/world/camera/image/depth", "/world/camera/anchors"):
        assert rows.get(e) == N, (e, rows)
    assert rows.get("/world/camera/image") == 1  # the pinhole, static
    assert rows.get("/world/map") == 1  # the map's points, static


def test_foxglove_layout_names_the_written_topics(replayed):
    out, *_ = replayed
    layout = foxglove_layout(WriterConfig())
    text = json.dumps(layout)
    written = set(_messages(out["mcap"]))
    named = set(re.findall(r'"(/ride/[a-z_]+)"', text))
    assert named and named <= written and {"/ride/depth", "/ride/anchors", "/ride/status"} <= named


def test_replay_command(world, tmp_path, capsys):
    d, seq, log_path = world
    args = [str(log_path), "--map", str(Path(seq.root) / "map.ply"), "--pose", "tf", "--prior", "map", "--quiet"]
    args += ["--gt-pose", "/ground_truth/pose", "--gt-camera-axes", "optical", "--frames", "2"]
    args += ["--out", str(tmp_path / "r.mcap"), "--tum", str(tmp_path / "t.txt"), "--json", str(tmp_path / "r.json")]
    args += ["--foxglove-layout", str(tmp_path / "layout.json"), "--rerun", str(tmp_path / "r.rrd")]
    assert replay_main(args) == 0
    assert (tmp_path / "r.rrd").stat().st_size > 10_000  # frames and the map's points
    rec = json.loads((tmp_path / "r.json").read_text())
    assert rec["frames"] == 2 and len(_messages(tmp_path / "r.mcap")["/ride/depth"]) == 2
    assert len((tmp_path / "t.txt").read_text().splitlines()) == 2 + 2
    assert replay_main([str(log_path), "--map", str(Path(seq.root) / "map.ply"), "--quiet"]) == 2  # ambiguous pose
    assert replay_main([str(log_path), "--describe"]) == 0
    assert "/ground_truth/pose  [geometry_msgs/msg/PoseStamped]" in capsys.readouterr().out


def test_ride_replay_takes_a_log_and_a_tum_folder_apart(world, tmp_path, capsys, monkeypatch):
    """``ride replay LOG`` (the service's command) hands a robot log to ride.robot.replay; with
    --server it says that a log replays here, not through a server (exit 2)."""
    from ride.cli import main

    d, seq, log_path = world
    args = ["replay", str(log_path), "--map", str(Path(seq.root) / "map.ply"), "--pose", "tf", "--prior", "map"]
    args += ["--quiet", "--frames", "1", "--tum", str(tmp_path / "t.txt")]
    assert main(args) == 0
    assert len((tmp_path / "t.txt").read_text().splitlines()) == 2 + 1  # two comment lines, one pose
    assert main(["replay", str(log_path), "--server", "127.0.0.1:1", "--map", "m"]) == 2
    assert "is a robot log; it replays through the runtime here" in capsys.readouterr().err
    # without the robot extra: one line naming it, no traceback
    import ride.commands

    real = ride.commands.missing_requirements
    monkeypatch.setattr(ride.commands, "missing_requirements", lambda e: ["rosbags"] if e == "robot" else real(e))
    assert main(["replay", str(log_path), "--map", "m.ply"]) == 2
    assert "needs the 'robot' extra (not installed: rosbags): pip install -e '.[robot]'" in capsys.readouterr().err


def test_writer_refuses_to_overwrite(world, tmp_path):
    (tmp_path / "x.mcap").write_bytes(b"")
    from ride.errors import InvalidInputError

    with pytest.raises(InvalidInputError, match="exists"):
        RosResultWriter(tmp_path / "x.mcap", world[1].camera)
