"""``ride replay LOG``: a robot log through the runtime, with the robot's own poses as coarse poses.

Each frame goes to ``Runtime.step`` with the log's coarse ``T_cw`` (no perturbation: the robot's
localization error is the real one) and its header stamp; each result goes to every sink (the ROS
log, the TUM trajectory, the Rerun recording). Where the log has ground truth the frame is also
scored (``ride.eval.route.frame_record``: pose error, depth AbsRel / δ1 against the depth topic),
and the coarse pose's own error is recorded beside the refined one. Results are written either way.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Protocol

import numpy as np
from tqdm import tqdm

from ride.errors import ConfigError, RideError
from ride.eval.route import frame_record, summarise
from ride.geometry import pose_error
from ride.robot.conventions import CAMERA_AXES
from ride.robot.log import LogFrame, LogSpec, PoseSpec, RobotLog, describe_log
from ride.robot.poses import MATCH_METHODS, PoseMatching
from ride.robot.viewers import RerunWriter, write_foxglove_layout
from ride.robot.writer import DEPTH_ENCODINGS, STORAGES, RosResultWriter, TumTrajectoryWriter, WriterConfig
from ride.runtime.pipeline import QueryFrame, Runtime


class ResultSink(Protocol):
    def write(self, result, rgb: np.ndarray | None = None) -> None: ...


class _TumSink:
    def __init__(self, writer: TumTrajectoryWriter):
        self.writer = writer

    def write(self, result, rgb=None) -> None:
        self.writer.write(int(result.timestamp_ns), result.T_cw)

    def close(self) -> None:
        self.writer.close()


def query_frames(log: RobotLog, frames: Sequence[int] | None = None) -> Iterator[tuple[LogFrame, QueryFrame]]:
    """(log frame, the QueryFrame to send: RGB, the log's coarse T_cw, header stamp) in log order —
    for the runtime here, or for a client that streams them to a server."""
    keep = None if frames is None else set(log.check_frames(frames))
    for f, rgb, _ in log.iter_frames():
        if keep is None or f.index in keep:
            yield f, QueryFrame(rgb, f.T_cw, f.timestamp_ns)


def score(f: LogFrame, result, depth_gt: np.ndarray | None) -> dict:
    """One frame's record: ``frame_record`` against the ground truth when the log has it, and the
    coarse pose's error beside it; without ground truth only the result's own numbers."""
    if f.T_cw_gt is None:
        rec = {"index": f.index, "status": result.status.value, "anchors": int(len(result.anchors_z)), "n": 0}
        rec |= {"scale_initialised": result.scale_initialised, "timings_ms": result.timings_ms}
        rec |= {"pose_source": str(getattr(result, "pose_source", "")), "coverage": float(np.mean(result.valid))}
        return rec
    if depth_gt is None:
        depth_gt = np.zeros_like(result.depth)  # no depth reference: depth metrics are None, n = 0
    rec = frame_record(f.index, result, f.T_cw_gt, depth_gt)
    t, r = pose_error(f.T_cw, f.T_cw_gt)
    rec |= {"coarse_t_err_cm": 100 * float(t), "coarse_r_err_deg": float(r)}
    return rec


def replay_log(
    runtime: Runtime,
    log: RobotLog,
    *,
    map_id: str,
    sinks: Sequence[ResultSink] = (),
    frames: Sequence[int] | None = None,
    progress: bool = False,
) -> dict:
    """Step every frame of ``log`` (or ``frames``) through one session; results to ``sinks``.
    Returns {frames, skipped, records, summary} (summary of the scored frames when there is ground truth)."""
    cam = log.camera
    state = runtime.new_session(map_id, cam.K, cam.width, cam.height)
    records = []
    n = len(log) if frames is None else len(frames)
    for f, q in tqdm(query_frames(log, frames), total=n, desc="replay", disable=not progress):
        depth_gt = log.load_depth(f.index) if f.T_cw_gt is not None and f.depth_log_time_ns is not None else None
        result, state = runtime.step(q, state)
        for s in sinks:
            s.write(result, q.image)
        records.append(score(f, result, depth_gt))
    scored = [r for r in records if "t_err_cm" in r]
    out = {
        "frames": len(records),
        "skipped": [{"timestamp_ns": s.timestamp_ns, "reason": s.reason} for s in log.skipped],
        "ground_truth": bool(scored),
        "summary": summarise(scored) if scored else None,
        "records": records,
    }
    if scored:
        out["summary"]["coarse_t_err_cm_median"] = float(np.median([r["coarse_t_err_cm"] for r in scored]))
        out["summary"]["coarse_r_err_deg_median"] = float(np.median([r["coarse_r_err_deg"] for r in scored]))
    return out


def _pose_spec(source, map_frame, camera_frame, axes) -> PoseSpec:
    return PoseSpec(source=source, map_frame=map_frame, camera_frame=camera_frame, camera_axes=axes)


def add_log_arguments(p: argparse.ArgumentParser) -> None:
    """The log-reading options (``log_spec_from_args`` reads them back)."""
    g = p.add_argument_group("log", "topics and frames (detected when the log has exactly one candidate)")
    g.add_argument("--image-topic", help="sensor_msgs/Image or CompressedImage topic")
    g.add_argument("--camera-info-topic", help="sensor_msgs/CameraInfo topic (default: the image's namespace)")
    g.add_argument("--pose", help="coarse pose: 'tf' or an Odometry / PoseStamped / PoseWithCovarianceStamped topic")
    g.add_argument("--map-frame", help="world frame of the map (default: the pose topic's frame / the TF root)")
    g.add_argument("--camera-frame", help="camera frame for TF (default: the image's header frame_id)")
    g.add_argument("--camera-axes", choices=CAMERA_AXES, default="auto", help="axes of the posed frame (REP 103/105)")
    g.add_argument("--gt-pose", help="ground-truth pose: 'tf' (with --gt-camera-frame) or a pose topic")
    g.add_argument("--gt-map-frame")
    g.add_argument("--gt-camera-frame")
    g.add_argument("--gt-camera-axes", choices=CAMERA_AXES, default="auto")
    g.add_argument("--gt-depth-topic", help="depth Image (32FC1 m / 16UC1 mm) to score against; '' = none")
    g.add_argument("--match", choices=MATCH_METHODS, default="interpolate", help="pose-to-image matching")
    g.add_argument("--max-dt", type=float, default=PoseMatching().max_dt_s, help="nearest pose tolerance, s")
    g.add_argument("--max-gap", type=float, default=PoseMatching().max_gap_s, help="interpolation: max pose gap, s")
    g.add_argument("--new-k", choices=("same", "alpha0", "projection"), default="same", help="rectified K")


def log_spec_from_args(a: argparse.Namespace) -> LogSpec:
    gt = (
        _pose_spec(a.gt_pose, a.gt_map_frame, a.gt_camera_frame, a.gt_camera_axes)
        if a.gt_pose or a.gt_camera_frame
        else None
    )
    if gt is not None and gt.source is None:
        gt = _pose_spec("tf", a.gt_map_frame, a.gt_camera_frame, a.gt_camera_axes)
    return LogSpec(
        image_topic=a.image_topic,
        camera_info_topic=a.camera_info_topic,
        pose=_pose_spec(a.pose, a.map_frame, a.camera_frame, a.camera_axes),
        gt_pose=gt,
        gt_depth_topic=a.gt_depth_topic,
        matching=PoseMatching(method=a.match, max_dt_s=a.max_dt, max_gap_s=a.max_gap),
        new_K=a.new_k,
    )


def _parser() -> argparse.ArgumentParser:
    from ride.config import add_config_arguments

    p = argparse.ArgumentParser(
        prog="ride replay",
        description="run a robot log (rosbag2 folder, .mcap, .bag) through RIDE and write ROS results",
    )
    p.add_argument("log", help="rosbag2 folder, .mcap or ROS 1 .bag")
    p.add_argument("--map", metavar="MAP.ply", help="the 3DGS map (INRIA .ply), in the log's map frame (required)")
    add_log_arguments(p)
    o = p.add_argument_group("outputs")
    o.add_argument("--out", help="results: an .mcap file, or else a rosbag2 folder")
    o.add_argument("--storage", choices=STORAGES, default="mcap", help="rosbag2 folder storage")
    o.add_argument("--depth-format", choices=DEPTH_ENCODINGS, default="32FC1")
    o.add_argument("--no-image", action="store_true", help="do not copy the RGB frames into --out")
    o.add_argument("--tum", metavar="TRAJ.txt", help="refined T_wc in TUM format (evo_ape tum GT TRAJ.txt)")
    o.add_argument("--rerun", metavar="OUT.rrd", help="Rerun recording")
    o.add_argument("--foxglove-layout", metavar="LAYOUT.json", help="Foxglove layout for --out's topics")
    o.add_argument("--frames", type=int, default=None, help="at most this many frames")
    o.add_argument("--json", default=None, help="per-frame records and summary")
    o.add_argument("--describe", action="store_true", help="list the log's topics and TF frames, and exit")
    o.add_argument("--quiet", action="store_true")
    add_config_arguments(p, ("--preset", "--prior", "--matcher", "--threads"))
    return p


def replay_main(argv: list[str]) -> int:
    """``ride replay LOG --map-ply MAP.ply [--out OUT.mcap] [--tum T.txt] [--rerun OUT.rrd] …``."""
    from ride.config import config_from_args
    from ride.render.ply import read_ply

    a = _parser().parse_args(argv)
    sinks: list = []
    try:
        if a.frames is not None and a.frames < 1:
            raise ConfigError(f"--frames must be >= 1, got {a.frames}")
        if a.describe:
            print(describe_log(a.log))
            return 0
        if not a.map:
            raise ConfigError("--map MAP.ply is required (the 3DGS map in the log's map frame)")
        with RobotLog(a.log, log_spec_from_args(a)) as log:
            wcfg = WriterConfig(
                map_frame=log.pose_source.map_frame or "map",
                camera_frame=log.camera_frame or "camera_optical_frame",
                depth_encoding=a.depth_format,
                include_image=not a.no_image,
                storage=a.storage,
            )
            cfg = config_from_args(a)
            gmap = read_ply(a.map)
            runtime = cfg.pipeline.build_runtime({"map": gmap})
            if a.out:
                sinks.append(RosResultWriter(a.out, log.camera, wcfg, map_id=Path(a.map).name))
            if a.tum:
                sinks.append(_TumSink(TumTrajectoryWriter(a.tum)))
            if a.rerun:
                sinks.append(RerunWriter(a.rerun, log.camera))
                sinks[-1].log_map(gmap)
            if a.foxglove_layout:
                write_foxglove_layout(a.foxglove_layout, wcfg)
            frames = list(range(len(log)))[: a.frames] if a.frames else None
            res = replay_log(runtime, log, map_id="map", sinks=sinks, frames=frames, progress=not a.quiet)
    except (RideError, OSError) as e:
        print(f"ride replay: error: {e}", file=sys.stderr)
        return 2
    finally:
        for s in sinks:
            s.close()
    print(format_replay(res))
    if a.json:
        Path(a.json).write_text(json.dumps({"log": a.log, "map": a.map, **res}, indent=2, default=float) + "\n")
    return 0


def format_replay(res: dict) -> str:
    lines = [f"replayed {res['frames']} frames ({len(res['skipped'])} without a pose skipped)"]
    s = res["summary"]
    if s is None:
        lines.append("no ground truth in the log: results written, not scored")
        return "\n".join(lines)
    if s["t_err_cm_median"] is not None:
        lines.append(
            f"pose error median: {s['t_err_cm_median']:.2f} cm, {s['r_err_deg_median']:.3f}° "
            f"(coarse: {s['coarse_t_err_cm_median']:.2f} cm, {s['coarse_r_err_deg_median']:.3f}°)"
        )
    if s["abs_rel"] is not None:
        lines.append(f"depth: AbsRel {s['abs_rel']:.4f}, δ1 {s['delta1']:.4f}, coverage {s['coverage_mean']:.3f}")
    return "\n".join(lines)


def main() -> int:  # pragma: no cover - `python -m ride.robot.replay`
    return replay_main(sys.argv[1:])


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
