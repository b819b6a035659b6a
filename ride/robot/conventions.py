"""ROS conventions at RIDE's robot boundary, and their conversion to RIDE's (ARCHITECTURE.md §3).

- REP 103: a body frame (``base_link``, ``camera_link``) has x forward, y left, z up; a camera's
  *optical* frame (by REP 105 naming ``*_optical_frame``) has z forward, x right, y down, which
  are RIDE's (OpenCV's) camera axes.
- A ROS pose or transform of frame ``child`` in frame ``parent`` maps child coordinates to parent
  coordinates: it is ``T_parent_child``. RIDE's ``T_cw`` of a camera whose optical frame is
  ``c`` in the map frame ``w`` is its inverse.
- ROS quaternions are (x, y, z, w); RIDE's are (w, x, y, z) (``ride.geometry``).
- ``PoseWithCovariance.covariance`` is row-major 6×6 in the order (x, y, z, rotation about X,
  rotation about Y, rotation about Z) of the parent frame's fixed axes. RIDE's pose covariance
  (``ride.reloc.pnp.PoseQuality.covariance``) perturbs the camera centre in the world and the
  rotation on the left, R_wc ← exp([δθ]×) R_wc: the same order and the same fixed (world) axes, so
  it crosses unchanged when the map frame is RIDE's world, whichever child frame it describes.
"""

from __future__ import annotations

import numpy as np

from ride.errors import InvalidInputError
from ride.geometry import make_pose, quat_to_rotmat, rotmat_to_quat

# Rotation of the optical frame in the body frame of the same camera (REP 103): the optical z
# (forward) is the body x, the optical x (right) is −body y, the optical y (down) is −body z.
# Its quaternion (x, y, z, w) = (−0.5, 0.5, −0.5, 0.5) is the static transform
# camera_link → camera_optical_frame that ROS camera drivers publish (rpy −π/2, 0, −π/2).
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
T_BODY_OPTICAL = make_pose(R_BODY_OPTICAL, np.zeros(3))
Q_BODY_OPTICAL_XYZW = (-0.5, 0.5, -0.5, 0.5)

CAMERA_AXES = ("auto", "optical", "body")


def is_optical_frame(frame_id: str) -> bool:
    """REP 105 naming: an optical frame's id ends with ``optical_frame`` (or ``_optical``)."""
    f = frame_id.strip("/").lower()
    return f.endswith("optical_frame") or f.endswith("_optical")


def resolve_camera_axes(camera_axes: str, frame_id: str | None) -> str:
    """``optical`` or ``body``: the axes of the frame a pose source describes. ``auto`` reads
    them from the frame's REP 105 name and needs one."""
    if camera_axes not in CAMERA_AXES:
        raise InvalidInputError(f"camera_axes must be one of {CAMERA_AXES}, got {camera_axes!r}")
    if camera_axes != "auto":
        return camera_axes
    if not frame_id:
        raise InvalidInputError(
            "the pose source names no child frame (geometry_msgs PoseStamped): say whether it is the camera's "
            "optical frame (z forward, x right, y down) or a body frame (x forward, y left, z up): "
            "camera_axes='optical' or 'body' (--camera-axes)"
        )
    return "optical" if is_optical_frame(frame_id) else "body"


def ros_pose_to_matrix(position, orientation) -> np.ndarray:
    """A ROS ``Pose``/``Transform`` (objects with x y z, and x y z w) → T_parent_child [4, 4] float64."""
    q = np.array([orientation.w, orientation.x, orientation.y, orientation.z], np.float64)
    t = np.array([position.x, position.y, position.z], np.float64)
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))):
        raise InvalidInputError(f"pose with non-finite values: position {t.tolist()}, orientation {q.tolist()}")
    n = np.linalg.norm(q)
    if abs(n - 1.0) > 1e-3:  # drivers publish unit quaternions; far from unit means a broken message
        raise InvalidInputError(f"pose quaternion has norm {n:.6f}, not 1")
    return make_pose(quat_to_rotmat(q / n), t)


def matrix_to_ros_pose(T_parent_child: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T_parent_child [4, 4] → (position [3], quaternion (x, y, z, w) [4] with w ≥ 0)."""
    q_wxyz = rotmat_to_quat(np.asarray(T_parent_child, np.float64)[:3, :3])
    return np.asarray(T_parent_child[:3, 3], np.float64), q_wxyz[[1, 2, 3, 0]]


def camera_pose(T_cw: np.ndarray) -> tuple[list[float], list[float]]:
    """RIDE's T_cw [4, 4] → the camera in the map frame as ROS publishes it (REP 103,
    geometry_msgs/Pose of the optical frame): (position [3] m, quaternion x y z w [4], w ≥ 0)."""
    T = np.asarray(T_cw, np.float64)
    R, t = T[:3, :3], T[:3, 3]
    T_wc = np.eye(4)
    T_wc[:3, :3], T_wc[:3, 3] = R.T, -R.T @ t
    p, q = matrix_to_ros_pose(T_wc)
    return p.tolist(), q.tolist()


def optical_pose(T_w_frame: np.ndarray, axes: str) -> np.ndarray:
    """The optical frame's pose T_w_optical [4, 4] from the pose of a frame with ``axes``
    (``optical``: unchanged; ``body``: the same camera's body frame, times the fixed REP 103 rotation)."""
    return T_w_frame if axes == "optical" else T_w_frame @ T_BODY_OPTICAL


def covariance_to_ros(cov: np.ndarray | None) -> np.ndarray:
    """RIDE's 6×6 pose covariance → the 36 row-major float64 of ``PoseWithCovariance``. Unknown
    (None, or not finite: too few inliers to invert JᵀJ) → all zeros, what ROS reads as 'unknown'."""
    if cov is None:
        return np.zeros(36)
    c = np.asarray(cov, np.float64)
    if c.shape != (6, 6):
        raise InvalidInputError(f"pose covariance must be [6, 6], got shape {c.shape}")
    if not np.all(np.isfinite(c)):
        return np.zeros(36)
    return 0.5 * (c + c.T).reshape(36)  # symmetric by construction; symmetrise float noise away
