"""Viewer outputs: a Foxglove layout for the written topics, and a Rerun recording (``.rrd``).

``foxglove_layout(config)`` is the layout JSON that Foxglove's "Import layout" reads: the RGB
frame and the depth (turbo colour map) with the rectified CameraInfo, a 3D panel following the
map frame with the anchors coloured by reliability and the pose, and the diagnostics.

``RerunWriter(path, camera)`` saves a recording to a file (no viewer is started): per frame, on
the timelines ``time`` (header stamp) and ``frame``, ``world/camera`` the refined camera pose
(T_wc), ``world/camera/image`` its pinhole (RDF = OpenCV axes, the rectified K) with ``rgb`` and
``depth`` (metres, 0 = invalid), ``world/camera/anchors`` the anchors as 3D points in the camera
frame (coloured red → green by reliability), ``status/anchors`` and ``status/valid_fraction``
as scalars. ``rerun out.rrd`` opens it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ride.data.sequence import Camera
from ride.geometry import invert_pose, unproject
from ride.render.gaussians import GaussianMap
from ride.robot.writer import WriterConfig


def foxglove_layout(config: WriterConfig = WriterConfig()) -> dict:
    """A Foxglove layout (JSON-able dict) for the topics ``RosResultWriter`` writes under ``config``."""
    t = config.topics
    image = {
        "cameraState": {},
        "imageMode": {"imageTopic": t.image, "calibrationTopic": t.camera_info},
        "topics": {t.anchors: {"visible": True, "colorField": "reliability", "colorMode": "colormap", "pointSize": 4}},
    }
    depth = {
        "cameraState": {},
        "imageMode": {
            "imageTopic": t.depth,
            "calibrationTopic": t.camera_info,
            "colorMode": "colormap",
            "colorMap": "turbo",
            "minValue": 0.0,
            "maxValue": 6.0 if config.depth_encoding == "32FC1" else 6000.0,
        },
    }
    scene = {
        "followTf": config.map_frame,
        "followMode": "follow-pose",
        "scene": {},
        "transforms": {},
        "topics": {
            t.anchors: {
                "visible": True,
                "colorField": "reliability",
                "colorMode": "colormap",
                "colorMap": "turbo",
                "pointSize": 6,
            },
            t.pose: {"visible": True, "type": "arrow"},
            t.depth: {"visible": False},
            t.image: {"visible": False},
        },
        "layers": {"grid": {"layerId": "foxglove.Grid", "visible": True, "frameId": config.map_frame}},
    }
    status = {"topicToRender": t.status, "pinnedIds": [], "hardwareIdFilter": "", "sortByLevel": True}
    return {
        "configById": {"Image!rgb": image, "Image!depth": depth, "3D!scene": scene, "DiagnosticSummary!status": status},
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1.0},
        "layout": {
            "direction": "row",
            "first": {"direction": "column", "first": "Image!rgb", "second": "Image!depth"},
            "second": {
                "direction": "column",
                "first": "3D!scene",
                "second": "DiagnosticSummary!status",
                "splitPercentage": 70,
            },
        },
    }


def write_foxglove_layout(path: str | Path, config: WriterConfig = WriterConfig()) -> Path:
    p = Path(path)
    p.write_text(json.dumps(foxglove_layout(config), indent=2) + "\n")
    return p


class RerunWriter:
    """Results into a Rerun recording file (module docstring). Close it to flush the file."""

    def __init__(self, path: str | Path, camera: Camera, *, application_id: str = "ride"):
        import rerun as rr  # imported here: the viewer SDK loads only when a recording is asked for

        self._rr = rr
        self.path = Path(path)
        self.camera = camera
        self.rec = rr.RecordingStream(application_id)
        self.rec.save(str(self.path))
        self.rec.log(
            "world/camera/image",
            rr.Pinhole(
                image_from_camera=camera.K, resolution=[camera.width, camera.height], camera_xyz=rr.ViewCoordinates.RDF
            ),
            static=True,
        )

    def log_map(self, gmap: GaussianMap, max_points: int = 200_000) -> None:
        """The map's Gaussian centres in their base colour, static under ``world/map`` (at most
        ``max_points``, an even subsample of a larger map)."""
        step = max(1, -(-len(gmap) // max_points))
        colors = (255 * gmap.rgb_dc[::step]).astype(np.uint8)
        self.rec.log("world/map", self._rr.Points3D(gmap.means[::step], colors=colors, radii=0.004), static=True)

    def __enter__(self) -> RerunWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def write(self, result, rgb: np.ndarray | None = None) -> None:
        rr, rec = self._rr, self.rec
        rec.set_time("time", timestamp=int(result.timestamp_ns) * 1e-9)
        rec.set_time("frame", sequence=int(result.index))
        T_wc = invert_pose(np.asarray(result.T_cw, np.float64))
        rec.log("world/camera", rr.Transform3D(translation=T_wc[:3, 3], mat3x3=T_wc[:3, :3]))
        if rgb is not None:
            rec.log("world/camera/image/rgb", rr.Image(np.ascontiguousarray(rgb, np.uint8)))
        depth = np.where(result.valid, result.depth, 0).astype(np.float32)
        rec.log("world/camera/image/depth", rr.DepthImage(depth, meter=1.0))
        eta = np.clip(np.asarray(result.anchors_reliability, np.float64), 0, 1)
        if len(eta):
            p_c = unproject(
                self.camera.K, np.asarray(result.anchors_uv, np.float64), np.asarray(result.anchors_z, np.float64)
            )
            colors = np.stack([255 * (1 - eta), 255 * eta, np.zeros_like(eta)], 1).astype(np.uint8)
        else:
            p_c, colors = np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
        rec.log("world/camera/anchors", rr.Points3D(p_c, colors=colors, radii=0.01))
        rec.log("status/anchors", rr.Scalars(float(len(eta))))
        rec.log("status/valid_fraction", rr.Scalars(float(np.mean(result.valid))))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
