"""Geometry and conventions (ARCHITECTURE.md §3) as code.

- Poses are ``T_cw`` (4×4, world → camera, ``p_c = T_cw @ p_w``) or ``T_wc`` (its inverse).
- Camera axes are OpenCV's: x right, y down, z forward.
- Pixel centres: the centre of pixel (row i, column j) is (u, v) = (j, i).
- Quaternions are (w, x, y, z) inside RIDE (the INRIA 3DGS layout); TUM files carry
  (qx, qy, qz, qw) and the sequence reader converts.
- Depth is z-depth along the optical axis in metres.
"""

from __future__ import annotations

import numpy as np

from ride.errors import InvalidInputError

ORTHONORMAL_TOL = 1e-4  # |R^T R - I|_max; float32 poses written with 6-7 digits pass, garbage fails


def quat_to_rotmat(q_wxyz: np.ndarray) -> np.ndarray:
    """Unit (or unnormalised) quaternions [..., 4] (w, x, y, z) → rotation matrices [..., 3, 3]."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    if q.shape[-1] != 4:
        raise InvalidInputError(f"quaternion must have 4 components (w, x, y, z), got shape {q.shape}")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-12) or not np.all(np.isfinite(n)):
        raise InvalidInputError("quaternion has zero or non-finite norm")
    w, x, y, z = np.moveaxis(q / n, -1, 0)
    R = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return R.reshape(q.shape[:-1] + (3, 3))


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] → unit quaternions [..., 4] (w, x, y, z) with w ≥ 0."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise InvalidInputError(f"rotation must be [..., 3, 3], got shape {R.shape}")
    flat = R.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for k, m in enumerate(flat):
        # Shepperd's method: pick the largest diagonal term for numerical stability.
        tr = m[0, 0] + m[1, 1] + m[2, 2]
        if tr > 0:
            s = 2.0 * np.sqrt(tr + 1.0)
            q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
            s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
            q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        elif m[1, 1] > m[2, 2]:
            s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
            q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        else:
            s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
            q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
        q = np.asarray(q)
        q /= np.linalg.norm(q)
        out[k] = q if q[0] >= 0 else -q
    return out.reshape(R.shape[:-2] + (4,))


def axis_angle_to_rotmat(rotvec: np.ndarray) -> np.ndarray:
    """Rotation vector [3] (axis · angle, radians) → rotation matrix [3, 3] (Rodrigues)."""
    r = np.asarray(rotvec, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        return np.eye(3)
    k = r / theta
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * (Kx @ Kx)


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rotation [3, 3] and translation [3] → homogeneous transform [4, 4]."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert_pose(T_ab: np.ndarray) -> np.ndarray:
    """T_ab [4, 4] → T_ba, using the rigid structure (Rᵀ, −Rᵀt) rather than a general inverse."""
    T_ab = np.asarray(T_ab, dtype=np.float64)
    R, t = T_ab[:3, :3], T_ab[:3, 3]
    return make_pose(R.T, -R.T @ t)


def compose(T_ab: np.ndarray, T_bc: np.ndarray) -> np.ndarray:
    """T_ab ∘ T_bc = T_ac."""
    return np.asarray(T_ab, dtype=np.float64) @ np.asarray(T_bc, dtype=np.float64)


def transform_points(T_ab: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """Apply T_ab [4, 4] to points p_b [N, 3] → p_a [N, 3]."""
    p_b = np.asarray(p_b)
    return p_b @ T_ab[:3, :3].T + T_ab[:3, 3]


def pose_error(T_est: np.ndarray, T_ref: np.ndarray) -> tuple[float, float]:
    """Pose error between two ``T_cw``: (camera-centre distance in m, rotation angle in degrees).

    The translation error compares camera centres in the world (−Rᵀt), which is what a robot
    cares about and does not depend on the rotation error.
    """
    T_est = np.asarray(T_est, dtype=np.float64)
    T_ref = np.asarray(T_ref, dtype=np.float64)
    c_est = invert_pose(T_est)[:3, 3]
    c_ref = invert_pose(T_ref)[:3, 3]
    dR = T_est[:3, :3] @ T_ref[:3, :3].T
    cos = np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.linalg.norm(c_est - c_ref)), float(np.degrees(np.arccos(cos)))


def validate_pose(T: np.ndarray, name: str = "T_cw") -> np.ndarray:
    """Check a 4×4 rigid transform (finite, orthonormal rotation with det +1, last row 0 0 0 1)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise InvalidInputError(f"{name} must be 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InvalidInputError(f"{name} has non-finite entries")
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > ORTHONORMAL_TOL or np.linalg.det(R) < 0:
        raise InvalidInputError(
            f"{name} rotation is not orthonormal with det +1 (max |RᵀR − I| = {err:.2e}, "
            f"det = {np.linalg.det(R):.4f})"
        )
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise InvalidInputError(f"{name} last row must be [0 0 0 1], got {T[3].tolist()}")
    return T


def make_K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Pinhole intrinsics [3, 3]."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def validate_K(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Check intrinsics against the image they travel with: positive focal lengths, principal
    point inside the image, zero skew, last row 0 0 1."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise InvalidInputError(f"K must be a finite 3x3 matrix, got shape {K.shape}")
    if width <= 0 or height <= 0:
        raise InvalidInputError(f"image size must be positive, got {width}x{height}")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if fx <= 0 or fy <= 0:
        raise InvalidInputError(f"K focal lengths must be > 0, got fx={fx:g} fy={fy:g}")
    if not (-0.5 <= cx <= width - 0.5 and -0.5 <= cy <= height - 0.5):
        raise InvalidInputError(
            f"K principal point ({cx:g}, {cy:g}) lies outside a {width}x{height} image"
        )
    if K[0, 1] != 0 or K[1, 0] != 0 or np.abs(K[2] - [0, 0, 1]).max() > 1e-12:
        raise InvalidInputError("K must have zero skew and last row [0 0 1]")
    return K


def scale_intrinsics(K: np.ndarray, sx: float, sy: float | None = None) -> np.ndarray:
    """Intrinsics for an image resized by (sx, sy), with pixel centres at integers:
    u' = s (u + 0.5) − 0.5, so cx' = s (cx + 0.5) − 0.5 and fx' = s fx."""
    sy = sx if sy is None else sy
    K2 = np.array(K, dtype=np.float64)
    K2[0, 0] *= sx
    K2[1, 1] *= sy
    K2[0, 2] = sx * (K[0, 2] + 0.5) - 0.5
    K2[1, 2] = sy * (K[1, 2] + 0.5) - 0.5
    return K2


def project(K: np.ndarray, p_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points p_c [N, 3] → (uv [N, 2] px, z [N] m). Points with z ≤ 0 get NaN uv."""
    p_c = np.asarray(p_c, dtype=np.float64)
    z = p_c[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * p_c[:, 0] / z + K[0, 2]
        v = K[1, 1] * p_c[:, 1] / z + K[1, 2]
    uv = np.stack([u, v], axis=1)
    uv[z <= 0] = np.nan
    return uv, z


def unproject(K: np.ndarray, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Pixels uv [N, 2] with z-depth z [N] (m) → camera-frame points [N, 3]."""
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    x = (uv[:, 0] - K[0, 2]) / K[0, 0] * z
    y = (uv[:, 1] - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=1)


def unproject_depth(K: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Depth image [H, W] (m) → camera-frame points [H, W, 3] at every pixel centre."""
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    x = (u - K[0, 2]) / K[0, 0] * depth
    y = (v - K[1, 2]) / K[1, 1] * depth
    return np.stack([x, y, depth], axis=-1)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """``T_cw`` of an OpenCV camera at ``eye`` looking at ``target`` with world ``up`` pointing
    towards image-up (−y of the camera)."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise InvalidInputError("look_at: viewing direction is parallel to up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_wc = np.stack([x, y, z], axis=1)
    return invert_pose(make_pose(R_wc, eye))
