"""Depth and image metrics on one frame, and pooling over frames.

Every depth metric takes a boolean ``mask`` [H, W] of the pixels to score (for example
``valid_depth_mask(depth_gt) & (alpha > 0.5)``). A metric over an empty mask is undefined and
returns NaN; callers that aggregate (``ride.map_eval``) leave such frames out rather than
letting the NaN cross a module boundary.
"""

from __future__ import annotations

import numpy as np

from ride.errors import InvalidInputError

EVAL_MIN_DEPTH_M = 0.3   # ARCHITECTURE.md §3: valid range for evaluation 0.3-20 m
EVAL_MAX_DEPTH_M = 20.0
DELTA1_RATIO = 1.25      # δ1: share of pixels with max(d/g, g/d) < 1.25 (Eigen et al.)
PSNR_MAX_DB = 100.0      # PSNR of identical images is +inf; capped so that results stay finite


def _check_same_shape(a: np.ndarray, b: np.ndarray, names: str) -> None:
    if a.shape != b.shape:
        raise InvalidInputError(f"{names} must have the same shape, got {a.shape} and {b.shape}")


def valid_depth_mask(depth_gt: np.ndarray,  # [H, W] m, 0 = invalid
                     min_m: float = EVAL_MIN_DEPTH_M,
                     max_m: float = EVAL_MAX_DEPTH_M) -> np.ndarray:
    """Pixels whose ground-truth depth lies in [min_m, max_m] and is finite. Returns bool [H, W]."""
    d = np.asarray(depth_gt)
    return np.isfinite(d) & (d >= min_m) & (d <= max_m)


def _masked(depth: np.ndarray, depth_gt: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    depth, depth_gt, mask = np.asarray(depth), np.asarray(depth_gt), np.asarray(mask, dtype=bool)
    _check_same_shape(depth, depth_gt, "depth and depth_gt")
    _check_same_shape(depth, mask, "depth and mask")
    return depth[mask].astype(np.float64), depth_gt[mask].astype(np.float64)


def abs_rel(depth: np.ndarray,     # [H, W] m, estimate
            depth_gt: np.ndarray,  # [H, W] m, reference (> 0 where mask)
            mask: np.ndarray,      # [H, W] bool, pixels to score
            ) -> float:
    """Mean absolute relative error mean(|d − g| / g) over the mask; NaN if the mask is empty."""
    d, g = _masked(depth, depth_gt, mask)
    if d.size == 0:
        return float("nan")
    return float(np.mean(np.abs(d - g) / g))


def rmse(depth: np.ndarray, depth_gt: np.ndarray, mask: np.ndarray) -> float:
    """Root mean squared depth error over the mask, metres; NaN if the mask is empty.
    Arguments as in ``abs_rel``."""
    d, g = _masked(depth, depth_gt, mask)
    if d.size == 0:
        return float("nan")
    return float(np.sqrt(np.mean((d - g) ** 2)))


def delta1(depth: np.ndarray, depth_gt: np.ndarray, mask: np.ndarray,
           ratio: float = DELTA1_RATIO) -> float:
    """Share of masked pixels with max(d/g, g/d) < ratio, in [0, 1]; NaN if the mask is empty.
    A non-positive estimate counts as a miss. Arguments as in ``abs_rel``."""
    d, g = _masked(depth, depth_gt, mask)
    if d.size == 0:
        return float("nan")
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.maximum(d / g, g / d)
    return float(np.mean((d > 0) & (r < ratio)))


def coverage(alpha: np.ndarray,  # [H, W] accumulated opacity in [0, 1]
             valid: np.ndarray,  # [H, W] bool, pixels with valid ground truth
             alpha_min: float = 0.5) -> float:
    """Share of valid pixels the map covers (alpha > alpha_min), in [0, 1]; NaN if none valid."""
    alpha, valid = np.asarray(alpha), np.asarray(valid, dtype=bool)
    _check_same_shape(alpha, valid, "alpha and valid")
    n = int(valid.sum())
    if n == 0:
        return float("nan")
    return float(np.count_nonzero(valid & (alpha > alpha_min)) / n)


def psnr(image: np.ndarray,      # [H, W, C] or [H, W], values in [0, max_val]
         image_ref: np.ndarray,  # same shape
         mask: np.ndarray | None = None,  # [H, W] bool, pixels to score; None = all
         max_val: float = 1.0) -> float:
    """Peak signal-to-noise ratio 10·log10(max_val² / MSE) in dB over the masked pixels (all
    channels). Capped at PSNR_MAX_DB for identical images; NaN if the mask is empty."""
    a = np.asarray(image, dtype=np.float64)
    b = np.asarray(image_ref, dtype=np.float64)
    _check_same_shape(a, b, "image and image_ref")
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != a.shape[:2]:
            raise InvalidInputError(f"mask must be {a.shape[:2]}, got {mask.shape}")
        a, b = a[mask], b[mask]
    if a.size == 0:
        return float("nan")
    mse = float(np.mean((a - b) ** 2))
    if mse <= 0:
        return PSNR_MAX_DB
    return float(min(PSNR_MAX_DB, 10.0 * np.log10(max_val * max_val / mse)))


def pooled_mean(values: list[float], weights: list[float]) -> float:
    """Weighted mean of per-frame values (e.g. abs_rel weighted by scored pixel count), leaving
    out NaN entries and zero weights; NaN if nothing is left."""
    v = np.asarray(values, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    ok = np.isfinite(v) & (w > 0)
    if not ok.any():
        return float("nan")
    return float(np.sum(v[ok] * w[ok]) / np.sum(w[ok]))
