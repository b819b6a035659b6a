"""The one place where per-frame inputs are checked before core code trusts them."""

from __future__ import annotations

import numpy as np

from ride.errors import InvalidInputError
from ride.geometry import validate_K, validate_pose


def validate_rgb(image: np.ndarray, name: str = "image") -> np.ndarray:
    """uint8 [H, W, 3] RGB, at least 16×16 px."""
    if not isinstance(image, np.ndarray):
        raise InvalidInputError(f"{name} must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise InvalidInputError(f"{name} must be uint8 RGB, got dtype {image.dtype}")
    if image.ndim != 3 or image.shape[2] != 3:
        raise InvalidInputError(f"{name} must be [H, W, 3] RGB, got shape {image.shape}")
    if image.shape[0] < 16 or image.shape[1] < 16:
        raise InvalidInputError(f"{name} is {image.shape[1]}x{image.shape[0]}; at least 16x16 is needed")
    return image


def validate_frame(image: np.ndarray, T_cw: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A query frame: RGB image, a rigid world → camera pose and intrinsics consistent with the
    image size. Returns them as (uint8 image, float64 T_cw, float64 K)."""
    image = validate_rgb(image, "image")
    H, W = image.shape[:2]
    return image, validate_pose(T_cw, "T_cw"), validate_K(K, W, H)
