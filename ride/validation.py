"""The one place where inputs are checked before core code trusts them: images, poses,
intrinsics, depth maps, frame sizes, timestamps, and array shapes in general (``check_shape``,
after kornia's KORNIA_CHECK_SHAPE). Every check raises ``InvalidInputError`` naming the argument
and quoting shapes and values, never whole arrays.

The limits below are the ones every transport enforces; the HTTP schema (``service.http_models``)
states them from these constants, and gRPC requests meet the same checks in the runtime.

Stage entry points (``relocalize``, ``render``, a prior's ``run``, ``compute_flow``, a matcher's
``match``) call these once; helpers behind an entry point trust what it checked.
"""

from __future__ import annotations

import numpy as np

from ride.errors import InvalidInputError

# Each side of a frame: at least 16 px (fewer carry too few pixels for flow or the prior; a frame
# matched against a map needs the matcher's ride.reloc.matching.base.MIN_IMAGE_SIDE_PX, 32) and at
# most 8192 px, refused before anything is allocated (a 30 kB PNG can claim 30000x30000 px, 2.7 GB
# decoded; 8192 covers 4K and 8K-wide cameras).
MIN_IMAGE_SIDE_PX = 16
MAX_IMAGE_SIDE_PX = 8192
# Timestamps travel as protobuf int64 over gRPC; HTTP accepts the same range.
TIMESTAMP_NS_MIN = -(2**63)
TIMESTAMP_NS_MAX = 2**63 - 1
ORTHONORMAL_TOL = 1e-4  # |R^T R - I|_max; float32 poses written with 6-7 digits pass, garbage fails


def check_shape(x: object, spec: str, name: str, dims: dict[str, int] | None = None) -> dict[str, int]:
    """Check an array's shape against ``spec``, e.g. ``"H, W, 3"`` or ``"M, 2"``.

    Each comma-separated axis is an integer (that exact size), a name (binds the size; the same
    name must have the same size on every axis and as in ``dims``, the sizes bound by an
    earlier call) or ``*`` (any size). Returns ``dims`` updated with this array's sizes (a new
    dict). Raises InvalidInputError quoting ``name``, the expected and the actual shape."""
    axes = [a.strip() for a in spec.split(",")] if spec.strip() else []
    bound = dict(dims or {})
    shape = getattr(x, "shape", None)
    if shape is None:
        raise InvalidInputError(f"{name} must be an array [{spec}], got {type(x).__name__}")
    shape = tuple(int(n) for n in shape)
    ok = len(shape) == len(axes)
    for axis, n in zip(axes, shape) if ok else ():
        if axis == "*":
            continue
        if axis.isdigit():
            ok = n == int(axis)
        elif bound.setdefault(axis, n) != n:
            ok = False
        if not ok:
            break
    if not ok:
        known = [str((dims or {}).get(a, a)) for a in axes]
        want = f"[{spec}]" + (f" = [{', '.join(known)}]" if any(a in (dims or {}) for a in axes) else "")
        raise InvalidInputError(f"{name} must be {want}, got shape {shape}")
    return bound


def validate_rgb(image: np.ndarray, name: str = "image", *, min_side_px: int = MIN_IMAGE_SIDE_PX) -> np.ndarray:
    """uint8 [H, W, 3] RGB, at least ``min_side_px`` on each side."""
    if not isinstance(image, np.ndarray):
        raise InvalidInputError(f"{name} must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise InvalidInputError(f"{name} must be uint8 RGB, got dtype {image.dtype}")
    check_shape(image, "H, W, 3", name)
    if image.shape[0] < min_side_px or image.shape[1] < min_side_px:
        raise InvalidInputError(
            f"{name} is {image.shape[1]}x{image.shape[0]}; at least {min_side_px}x{min_side_px} is needed"
        )
    return image


def validate_frame_size(
    width: object, height: object, name: str = "frame", *, min_side_px: int = MIN_IMAGE_SIDE_PX
) -> tuple[int, int]:
    """Integers with ``min_side_px`` ≤ width, height ≤ MAX_IMAGE_SIDE_PX. Returns (width, height)."""
    ok = all(isinstance(n, (int, np.integer)) and not isinstance(n, bool) for n in (width, height))
    if not ok or not all(min_side_px <= n <= MAX_IMAGE_SIDE_PX for n in (width, height)):
        raise InvalidInputError(
            f"{name} width and height must be integers in {min_side_px}..{MAX_IMAGE_SIDE_PX} px, "
            f"got {width!r}x{height!r}"
        )
    return int(width), int(height)


def validate_timestamp_ns(ts: object, name: str = "timestamp_ns") -> int:
    """An integer in int64's range, TIMESTAMP_NS_MIN..TIMESTAMP_NS_MAX. Returns it as int."""
    if isinstance(ts, bool) or not isinstance(ts, (int, np.integer)):
        raise InvalidInputError(f"{name} must be an integer, got {type(ts).__name__}")
    if not TIMESTAMP_NS_MIN <= ts <= TIMESTAMP_NS_MAX:
        raise InvalidInputError(f"{name} {int(ts)} is outside int64 ({TIMESTAMP_NS_MIN}..{TIMESTAMP_NS_MAX})")
    return int(ts)


def validate_mask(mask: np.ndarray, shape: tuple[int, int], name: str = "mask") -> np.ndarray:
    """bool [H, W] with (H, W) = ``shape``."""
    if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_:
        raise InvalidInputError(f"{name} must be a bool numpy array, got {getattr(mask, 'dtype', type(mask).__name__)}")
    check_shape(mask, "H, W", name, {"H": shape[0], "W": shape[1]})
    return mask


def validate_depth(depth: np.ndarray, name: str = "depth", shape: tuple[int, int] | None = None) -> np.ndarray:
    """Float z-depth [H, W] in metres, finite and ≥ 0 (0 = invalid); (H, W) = ``shape`` if given."""
    if not isinstance(depth, np.ndarray) or depth.dtype.kind != "f":
        raise InvalidInputError(
            f"{name} must be a float numpy array [H, W] (m), got {getattr(depth, 'dtype', type(depth).__name__)}"
        )
    check_shape(depth, "H, W", name, None if shape is None else {"H": shape[0], "W": shape[1]})
    bad = ~(np.isfinite(depth) & (depth >= 0))
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise InvalidInputError(
            f"{name} must be finite and ≥ 0 m (0 = invalid); {int(bad.sum())} pixels "
            f"are not, first ({int(i)}, {int(j)}) = {float(depth[i, j])!r}"
        )
    return depth


def validate_pose(T: np.ndarray, name: str = "T_cw") -> np.ndarray:
    """Check a 4×4 rigid transform (finite, orthonormal rotation with det +1, last row 0 0 0 1).
    Returns it as float64."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise InvalidInputError(f"{name} must be 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InvalidInputError(f"{name} has non-finite entries")
    R = T[:3, :3]
    with np.errstate(over="ignore", invalid="ignore"):  # huge entries: inf, refused below
        err = float(np.abs(R.T @ R - np.eye(3)).max())
        det = float(np.linalg.det(R))
    if not err <= ORTHONORMAL_TOL or not det > 0:
        raise InvalidInputError(
            f"{name} rotation is not orthonormal with det +1 (max |RᵀR − I| = {err:.2e}, det = {det:.4f})"
        )
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise InvalidInputError(f"{name} last row must be [0 0 0 1], got {T[3].tolist()}")
    return T


def validate_K(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Check intrinsics against the image they travel with: positive focal lengths, principal
    point inside the image, zero skew, last row 0 0 1. Returns K as float64."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise InvalidInputError(f"K must be a finite 3x3 matrix, got shape {K.shape}")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not np.all(np.isfinite(K)):
        raise InvalidInputError(f"K must be a finite 3x3 matrix, got fx={fx:g} fy={fy:g} cx={cx:g} cy={cy:g}")
    if width <= 0 or height <= 0:
        raise InvalidInputError(f"image size must be positive, got {width}x{height}")
    if fx <= 0 or fy <= 0:
        raise InvalidInputError(f"K focal lengths fx, fy must be > 0, got fx={fx:g} fy={fy:g}")
    if not (-0.5 <= cx <= width - 0.5 and -0.5 <= cy <= height - 0.5):
        raise InvalidInputError(f"K principal point ({cx:g}, {cy:g}) lies outside a {width}x{height} image")
    if K[0, 1] != 0 or K[1, 0] != 0 or np.abs(K[2] - [0, 0, 1]).max() > 1e-12:
        raise InvalidInputError(
            f"K must have zero skew and last row [0 0 1], got skew {K[0, 1]:g}, "
            f"K[1, 0] = {K[1, 0]:g}, last row {K[2].tolist()}"
        )
    return K


def validate_frame(image: np.ndarray, T_cw: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A query frame: RGB image, a rigid world → camera pose and intrinsics consistent with the
    image size. Returns them as (uint8 image, float64 T_cw, float64 K)."""
    image = validate_rgb(image, "image")
    H, W = image.shape[:2]
    return image, validate_pose(T_cw, "T_cw"), validate_K(K, W, H)
