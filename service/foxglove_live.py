"""Live sessions in Foxglove: ``ride serve --foxglove-port N`` (``server.foxglove_port``).

A Foxglove WebSocket server (foxglove-sdk) beside the gRPC and HTTP ports. Every frame a session
computes is published on that session's topics, in Foxglove's own schemas, stamped with the
frame's timestamp:

| topic | schema | what |
|---|---|---|
| ``/ride/<session id>/depth`` | ``foxglove.RawImage`` 32FC1 | metric depth, NaN = invalid (REP 118), frame ``camera`` |
| ``/ride/<session id>/calibration`` | ``foxglove.CameraCalibration`` | the session's K (rectified: no distortion) |
| ``/ride/<session id>/camera_pose`` | ``foxglove.PoseInFrame`` | the camera in frame ``map`` (T_cw inverted) |
| ``/ride/<session id>/anchors`` | ``foxglove.PointCloud`` | anchors x y z (m, frame ``camera``) and reliability |

Open Foxglove → "Open connection" → ``ws://HOST:N``. Channels are opened on a session's first
frame and closed for the oldest sessions beyond ``MAX_SESSIONS_SHOWN``; nothing is encoded while
no client subscribes to a channel (``Channel.has_sinks``).
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from dataclasses import dataclass

import foxglove
import numpy as np
from foxglove import messages as fm
from foxglove.channels import CameraCalibrationChannel, PointCloudChannel, PoseInFrameChannel, RawImageChannel

from ride.geometry import unproject
from ride.robot.conventions import camera_pose
from ride.runtime.pipeline import SessionState
from service.sessions import FrameOutcome

log = logging.getLogger(__name__)

MAX_SESSIONS_SHOWN = 64
MAP_FRAME, CAMERA_FRAME = "map", "camera"


@dataclass(slots=True)
class _Channels:
    depth: RawImageChannel
    calibration: CameraCalibrationChannel
    pose: PoseInFrameChannel
    anchors: PointCloudChannel

    def close(self) -> None:
        for c in (self.depth, self.calibration, self.pose, self.anchors):
            c.close()


class FoxgloveLive:
    """The WebSocket server and one set of channels per session; ``publish`` is a
    ``SessionManager.frame_listeners`` entry."""

    def __init__(self, host: str, port: int):
        self.context = foxglove.Context()
        self.server = foxglove.start_server(name="ride", host=host, port=port, context=self.context)
        self.port = self.server.port
        self._channels: OrderedDict[str, _Channels] = OrderedDict()
        self._lock = threading.Lock()

    def _for(self, session_id: str) -> _Channels:
        with self._lock:
            ch = self._channels.get(session_id)
            if ch is None:
                root, ctx = f"/ride/{session_id}", self.context
                ch = self._channels[session_id] = _Channels(
                    RawImageChannel(f"{root}/depth", context=ctx),
                    CameraCalibrationChannel(f"{root}/calibration", context=ctx),
                    PoseInFrameChannel(f"{root}/camera_pose", context=ctx),
                    PointCloudChannel(f"{root}/anchors", context=ctx),
                )
                while len(self._channels) > MAX_SESSIONS_SHOWN:
                    self._channels.popitem(last=False)[1].close()
            return ch

    def publish(self, session_id: str, state: SessionState, outcome: FrameOutcome) -> None:
        r = outcome.result
        ch = self._for(session_id)
        t_ns = int(r.timestamp_ns)
        stamp = fm.Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)
        if ch.depth.has_sinks():
            H, W = r.depth.shape
            depth = np.where(r.valid, r.depth, np.float32(np.nan)).astype("<f4")
            img = fm.RawImage(
                timestamp=stamp,
                frame_id=CAMERA_FRAME,
                width=W,
                height=H,
                encoding="32FC1",
                step=W * 4,
                data=depth.tobytes(),
            )
            ch.depth.log(img, log_time=t_ns)
        if ch.calibration.has_sinks():
            K = state.K
            P = np.concatenate([K, np.zeros((3, 1))], 1)
            cal = fm.CameraCalibration(
                timestamp=stamp,
                frame_id=CAMERA_FRAME,
                width=state.width,
                height=state.height,
                distortion_model="",
                D=[],
                K=K.ravel().tolist(),
                R=np.eye(3).ravel().tolist(),
                P=P.ravel().tolist(),
            )
            ch.calibration.log(cal, log_time=t_ns)
        if ch.pose.has_sinks():
            (x, y, z), (qx, qy, qz, qw) = camera_pose(r.T_cw)
            pose = fm.Pose(position=fm.Vector3(x=x, y=y, z=z), orientation=fm.Quaternion(x=qx, y=qy, z=qz, w=qw))
            ch.pose.log(fm.PoseInFrame(timestamp=stamp, frame_id=MAP_FRAME, pose=pose), log_time=t_ns)
        if ch.anchors.has_sinks():
            ch.anchors.log(_anchor_cloud(r, state.K, stamp), log_time=t_ns)

    def stop(self) -> None:
        with self._lock:
            for ch in self._channels.values():
                ch.close()
            self._channels.clear()
        self.server.stop()


def _anchor_cloud(r, K: np.ndarray, stamp) -> fm.PointCloud:
    """The frame's anchors back-projected into the camera frame (x y z float32, reliability)."""
    p_c = unproject(K, r.anchors_uv.astype(np.float64), r.anchors_z.astype(np.float64))
    pts = np.column_stack([p_c, r.anchors_reliability.astype(np.float64)]).astype("<f4")
    f32 = fm.PackedElementFieldNumericType.Float32
    fields = [
        fm.PackedElementField(name=n, offset=4 * i, type=f32) for i, n in enumerate(("x", "y", "z", "reliability"))
    ]
    return fm.PointCloud(timestamp=stamp, frame_id=CAMERA_FRAME, point_stride=16, fields=fields, data=pts.tobytes())
