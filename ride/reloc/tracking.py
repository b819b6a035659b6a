"""The pose between relocalizations: the last frame's anchors tracked into this frame.

    track = track_anchors(prev_gray, gray, prev_anchors, T_cw_prev, T_cw_coarse, K, config)

Relocalization (render the map, match, PnP) costs most of a frame. Its anchors are map points
seen at known pixels, so the next frame can find them again without the map: pyramidal
Lucas–Kanade carries each anchor's pixel from the previous full-resolution frame to this one
(kept only when tracking back lands within ``fb_max_px`` of where it started), and PnP-RANSAC on
the tracked pixels and their unchanged map points gives this frame's pose — in the map's metric
frame, with no drift beyond what the tracked pixels carry, since every point is still a map
point. The inliers at that pose are this frame's anchors (z from the map point, Eq. 2) and the
points tracked into the next frame.

``plan`` decides per frame: relocalize on a schedule (at least every ``reloc_interval`` frames),
when nothing is tracked yet, and — adaptively — whenever tracking fails its checks (too few
inliers, too few of the relocalized anchors left, the pose implausibly far from the previous or
the coarse one, or poorly constrained): the step then relocalizes the same frame.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from ride.errors import ConfigError
from ride.geometry import pose_error
from ride.reloc.anchors import Anchors, spread_select
from ride.reloc.pnp import PnPConfig, PoseQuality, pose_quality, solve_pnp


@dataclass(frozen=True, slots=True)
class TrackingConfig:
    enabled: bool = True  # False: relocalize every frame (the paper's protocol)
    reloc_interval: int = 8  # relocalize at least every this many frames
    min_inliers: int = 40  # fewer tracked PnP inliers: relocalize this frame instead
    min_kept: float = 0.4  # fewer than this share of the last relocalization's anchors: relocalize
    lk_window_px: int = 21  # Lucas–Kanade window at the frame's size
    lk_levels: int = 3  # pyramid levels above the frame (motion up to ~2^levels · window / 2 px)
    normalize: bool = True  # LK on frames standardised to one mean and contrast (``to_gray``), so that
    # auto-exposure between frames does not break it; False = raw intensities
    fb_max_px: float = 0.5  # forward–backward disagreement above this drops a point
    reproj_thresh_px: float = 2.0  # PnP-RANSAC inlier threshold on tracked pixels
    max_step_m: float = 0.3  # tracked pose vs the previous frame's: above is a failure
    max_step_deg: float = 10.0
    max_position_std_m: float = 0.05  # largest positional σ of the tracked pose: above is a failure
    feed_anchors: bool = True  # tracked frames give the calibrator anchors (False: none, its scale
    # memory carries the scale to the next relocalization)
    surface_on_reloc: bool = True  # relocalized frames too take their anchors from the map surface
    # at the refined pose instead of the matched inliers

    def __post_init__(self) -> None:
        if self.reloc_interval < 1:
            raise ConfigError(f"tracking.reloc_interval must be ≥ 1, got {self.reloc_interval}")
        if self.min_inliers < 6:
            raise ConfigError(f"tracking.min_inliers must be ≥ 6, got {self.min_inliers}")
        if not 0 <= self.min_kept <= 1:
            raise ConfigError(f"tracking.min_kept must be in [0, 1], got {self.min_kept}")
        if self.lk_window_px < 5 or self.lk_window_px % 2 == 0:
            raise ConfigError(f"tracking.lk_window_px must be odd and ≥ 5, got {self.lk_window_px}")
        if not 0 <= self.lk_levels <= 6:
            raise ConfigError(f"tracking.lk_levels must be in [0, 6], got {self.lk_levels}")
        if min(self.fb_max_px, self.reproj_thresh_px, self.max_step_m, self.max_step_deg) <= 0:
            raise ConfigError("tracking.fb_max_px, reproj_thresh_px, max_step_m and max_step_deg must be > 0")
        if self.max_position_std_m <= 0:
            raise ConfigError("tracking.max_position_std_m must be > 0")


@dataclass(frozen=True, slots=True)
class TrackResult:
    ok: bool
    T_cw: np.ndarray  # [4, 4] tracked pose (meaningful when ok)
    anchors: Anchors  # the inliers at T_cw: this frame's anchors and the next frame's points
    quality: PoseQuality | None
    message: str  # why, in words, with the numbers
    ms: float


def plan(config: TrackingConfig, *, has_track: bool, since_reloc: int) -> str | None:
    """Why this frame relocalizes without trying to track (None: track first). ``since_reloc``
    counts the frames since the last relocalization, that one being 0."""
    if not config.enabled:
        return "tracking disabled"
    if not has_track:
        return "nothing tracked"
    if since_reloc + 1 >= config.reloc_interval:
        return f"scheduled (every {config.reloc_interval} frames)"
    return None


def seed_points(anchors: Anchors, T_cw: np.ndarray, K: np.ndarray) -> Anchors:
    """The points to track from a relocalized frame: each anchor's map point moved onto the ray
    of its pixel at the refined pose, keeping its depth z. A map point lifted from the render sits
    ~2 px from where the query pixel sees it (the match's error in the render); on the ray, the
    points agree with this frame's pixels at its pose, so the poses tracked from them continue the
    relocalized one instead of refitting the match errors with fewer points each frame."""
    uv = anchors.uv.astype(np.float64)
    rays = np.linalg.solve(K, np.vstack([uv.T, np.ones(len(uv))]))
    p_c = rays * anchors.z.astype(np.float64)
    R, t = T_cw[:3, :3], T_cw[:3, 3:4]
    p_w = (R.T @ (p_c - t)).T.astype(np.float32)
    return Anchors(uv=anchors.uv, z=anchors.z, score=anchors.score, p_w=p_w)


def warp_anchors(points: Anchors, T_cw: np.ndarray, K: np.ndarray, width: int, height: int) -> Anchors:
    """The last relocalization's anchors seen from pose ``T_cw``: each point projected (pixel, z),
    kept when it lands inside the frame in front of the camera. Over the few frames between
    relocalizations the view changes little, so occlusion is not modelled."""
    p_w = points.p_w.astype(np.float64)
    p_c = p_w @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = p_c[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = p_c @ K.T
        uv = uvw[:, :2] / uvw[:, 2:3]
    keep = (z > 1e-3) & (uv[:, 0] >= -0.5) & (uv[:, 1] >= -0.5) & (uv[:, 0] < width - 0.5) & (uv[:, 1] < height - 0.5)
    return Anchors(
        uv=uv[keep].astype(np.float32),
        z=z[keep].astype(np.float32),
        score=points.score[keep],
        p_w=points.p_w[keep],
    )


def surface_anchors(
    surface: np.ndarray,  # [N, 3] float32 world points (RelocResult.surface)
    T_cw: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    *,
    k: int,  # at most this many anchors
    seed: int,  # picks this frame's subset
    cell_px: int = 8,
    occlusion_rel: float = 0.05,
) -> Anchors:
    """A tracked frame's anchors: the map surface sampled at the last relocalization, seen from
    the tracked pose (pixel and z from the projection, so no match error), with points behind
    a nearer one in the same ``cell_px`` cell dropped (the view moved), and a spread subset of
    at most ``k`` that differs from frame to frame, as fresh matches would."""
    n = len(surface)
    pts = Anchors(np.zeros((n, 2), np.float32), np.zeros(n, np.float32), np.ones(n, np.float32), surface)
    seen = warp_anchors(pts, T_cw, K, width, height)
    if len(seen) == 0:
        return seen
    cx = np.clip((seen.uv[:, 0] + 0.5) // cell_px, 0, None).astype(np.int64)
    cy = np.clip((seen.uv[:, 1] + 0.5) // cell_px, 0, None).astype(np.int64)
    cell = cy * (width // cell_px + 1) + cx
    zmin = np.full(cell.max() + 1, np.inf)
    np.minimum.at(zmin, cell, seen.z)
    front = seen.z <= zmin[cell] * (1 + occlusion_rel)
    rng = np.random.default_rng(seed)
    score = rng.random(len(seen)).astype(np.float32)
    idx = np.flatnonzero(front)
    pick = idx[spread_select(seen.uv[idx], score[idx], width, height, k, 16, 12)]
    return Anchors(uv=seen.uv[pick], z=seen.z[pick], score=np.ones(len(pick), np.float32), p_w=seen.p_w[pick])


NORMALIZED_MEAN, NORMALIZED_STD = 128.0, 48.0  # grey levels of a standardised frame


def to_gray(image: np.ndarray, normalize: bool = False) -> np.ndarray:
    """The frame as the tracker reads it: uint8 luminance at the frame's size; with ``normalize``,
    standardised to mean 128 and standard deviation 48 over the frame. An exposure change between
    two frames is close to one gain and offset over the image, which this removes; a local
    normalisation would also remove the coarse structure that LK's pyramid tracks large motion on."""
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    if not normalize:
        return gray
    mean, std = cv2.meanStdDev(gray)
    gain = NORMALIZED_STD / max(float(std[0, 0]), 1.0)
    return cv2.addWeighted(gray, gain, gray, 0.0, NORMALIZED_MEAN - gain * float(mean[0, 0]))  # saturates


def track_anchors(
    prev_gray: np.ndarray,  # [H, W] uint8 previous frame
    gray: np.ndarray,  # [H, W] uint8 this frame
    prev: Anchors,  # the previous frame's anchors (pixels there, their map points)
    n_reloc: int,  # anchors of the last relocalization (for ``min_kept``)
    T_cw_prev: np.ndarray,  # [4, 4] the previous frame's pose
    T_cw_coarse: np.ndarray,  # [4, 4] this frame's coarse pose
    K: np.ndarray,  # [3, 3]
    config: TrackingConfig,
    *,
    max_jump_m: float,
    max_jump_deg: float,  # the localizer's bounds on refined vs coarse
) -> TrackResult:
    """This frame's pose and anchors from ``prev`` tracked into ``gray``; ``ok`` False with the
    reason when any check fails (the caller relocalizes)."""
    t0 = time.perf_counter()
    H, W = gray.shape

    def fail(msg: str, quality: PoseQuality | None = None) -> TrackResult:
        return TrackResult(False, T_cw_prev, Anchors.empty(), quality, msg, (time.perf_counter() - t0) * 1e3)

    if len(prev) < config.min_inliers:
        return fail(f"{len(prev)} points to track, {config.min_inliers} needed")
    p0 = prev.uv.reshape(-1, 1, 2).astype(np.float32)
    lk = {
        "winSize": (config.lk_window_px, config.lk_window_px),
        "maxLevel": config.lk_levels,
        "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03),
    }
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(prev_gray, gray, p0, None, **lk)
    p0b, st2, _ = cv2.calcOpticalFlowPyrLK(gray, prev_gray, p1, None, **lk)
    p1, p0b = p1.reshape(-1, 2), p0b.reshape(-1, 2)
    fb = np.linalg.norm(p0b - prev.uv, axis=1)
    inside = (p1[:, 0] >= 0) & (p1[:, 1] >= 0) & (p1[:, 0] <= W - 1) & (p1[:, 1] <= H - 1)
    keep = (st1.reshape(-1) == 1) & (st2.reshape(-1) == 1) & (fb < config.fb_max_px) & inside
    n_kept = int(keep.sum())
    if n_kept < max(config.min_inliers, config.min_kept * n_reloc):
        return fail(
            f"{n_kept} of {len(prev)} points tracked (need {config.min_inliers} and "
            f"{config.min_kept:.0%} of the {n_reloc} relocalized)"
        )
    uv, p_w, score = p1[keep].astype(np.float64), prev.p_w[keep].astype(np.float64), prev.score[keep]
    pnp = PnPConfig(reproj_thresh_px=config.reproj_thresh_px, max_iters=200, min_inliers=config.min_inliers)
    T_cw, inl = solve_pnp(uv, p_w, K, T_cw_prev, pnp)
    if T_cw is None or len(inl) < config.min_inliers:
        return fail(f"PnP on {n_kept} tracked points: {0 if T_cw is None else len(inl)} inliers")
    dt, dr = pose_error(T_cw, T_cw_prev)
    if dt > config.max_step_m or dr > config.max_step_deg:
        return fail(f"tracked pose moved {dt:.3f} m / {dr:.2f}° from the last frame's")
    dt, dr = pose_error(T_cw, T_cw_coarse)
    if dt > max_jump_m or dr > max_jump_deg:
        return fail(f"tracked pose is {dt:.3f} m / {dr:.2f}° from the coarse pose")
    quality = pose_quality(T_cw, uv, p_w, inl, K, n_kept)
    pos_std = float(np.sqrt(np.max(np.diag(quality.covariance)[:3])))
    if not np.isfinite(pos_std) or pos_std > config.max_position_std_m:
        return fail(f"tracked pose poorly constrained: positional σ {pos_std:.3f} m", quality)
    p_c = p_w[inl] @ T_cw[:3, :3].T + T_cw[:3, 3]
    front = p_c[:, 2] > 1e-3
    inl = inl[front]
    anchors = Anchors(
        uv=uv[inl].astype(np.float32),
        z=p_c[front, 2].astype(np.float32),
        score=score[inl].astype(np.float32),
        p_w=p_w[inl].astype(np.float32),
    )
    return TrackResult(
        True,
        T_cw,
        anchors,
        quality,
        f"tracked {len(inl)}/{n_kept} inliers of {len(prev)} points, {quality.reproj_err_px_mean:.2f} px",
        (time.perf_counter() - t0) * 1e3,
    )
