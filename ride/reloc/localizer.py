"""``relocalize``: render the map at a coarse pose, match the render to the query, lift matched
rendered pixels to map points (Eq. 1), refine the pose with PnP-RANSAC and turn the inliers into
metric anchors (Eq. 2). Algorithmic failures are results with a status, never exceptions."""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from ride.errors import ConfigError
from ride.geometry import invert_pose, pose_error, scale_intrinsics
from ride.reloc.anchors import AnchorConfig, Anchors, select_anchors
from ride.reloc.pnp import PnPConfig, PoseQuality, pose_quality, solve_pnp
from ride.render.gaussians import GaussianMap
from ride.render.renderer import RenderConfig, render
from ride.validation import validate_frame


class RelocStatus(str, enum.Enum):
    OK = "OK"
    TOO_FEW_MATCHES = "TOO_FEW_MATCHES"  # not enough matches on rendered surface
    TOO_FEW_INLIERS = "TOO_FEW_INLIERS"  # PnP-RANSAC kept fewer than pnp.min_inliers
    PNP_FAILED = "PNP_FAILED"  # the solver returned no pose
    IMPLAUSIBLE_JUMP = "IMPLAUSIBLE_JUMP"  # refined pose too far from the coarse one
    DEGENERATE = "DEGENERATE"  # pose poorly constrained (covariance too large)


@dataclass(frozen=True, slots=True, kw_only=True)
class LocalizerConfig:
    render: RenderConfig = field(default_factory=RenderConfig)
    pnp: PnPConfig = field(default_factory=PnPConfig)
    anchors: AnchorConfig = field(default_factory=AnchorConfig)
    surface_alpha_min: float = 0.5  # render pixels below this alpha are "no surface"
    edge_rel_depth: float = 0.02  # lifted depth rejected when its 2×2 neighbours differ by more
    min_matches: int = 20  # below this: TOO_FEW_MATCHES
    max_jump_m: float = 0.5  # refined vs coarse camera centre
    max_jump_deg: float = 15.0  # refined vs coarse rotation
    max_position_std_m: float = 0.10  # largest positional σ from the covariance: above is DEGENERATE
    second_pass: bool = False  # render again at the refined pose and re-match
    render_scale: float = 1.0  # render at this share of the query size, upsampled for matching
    surface_samples: int = 2048  # map points sampled from the render on a grid (RelocResult.surface)
    # (the matcher detects at ≤ 480 px anyway; the render scales with pixels)

    def __post_init__(self) -> None:
        if not 0 < self.surface_alpha_min < 1:
            raise ConfigError(f"reloc.surface_alpha_min must be in (0, 1), got {self.surface_alpha_min}")
        if self.edge_rel_depth <= 0 or self.max_jump_m <= 0 or self.max_jump_deg <= 0:
            raise ConfigError("reloc.edge_rel_depth, max_jump_m and max_jump_deg must be > 0")
        if self.min_matches < 4 or self.max_position_std_m <= 0:
            raise ConfigError("reloc.min_matches must be ≥ 4 and max_position_std_m > 0")
        if not 0.25 <= self.render_scale <= 1.0:
            raise ConfigError(f"reloc.render_scale must be in [0.25, 1], got {self.render_scale}")


@dataclass(frozen=True, slots=True)
class RelocResult:
    T_cw: np.ndarray  # [4, 4] refined pose, or the coarse one when status is not OK
    T_cw_coarse: np.ndarray  # [4, 4] the pose the frame came with
    status: RelocStatus
    message: str  # why, in words, with the numbers
    anchors: Anchors  # empty unless status is OK
    quality: PoseQuality | None
    timings_ms: dict[str, float]
    # [N, 3] float32 world points of the rendered surface on a grid over the frame (no depth edges):
    # what the map says is in view, for anchors of the frames tracked after this one
    surface: np.ndarray | None = None

    @property
    def ok(self) -> bool:
        return self.status is RelocStatus.OK


def lift_matches(
    uv_render: np.ndarray,  # [M, 2] px, rendered image
    depth_render: np.ndarray,  # [H, W] m, expected depth, 0 = no surface
    K: np.ndarray,  # [3, 3]
    T_wc: np.ndarray,  # [4, 4] coarse camera-to-world
    edge_rel_depth: float = 0.02,
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 1: lift rendered pixels to world points with bilinear rendered depth. Pixels whose
    four neighbours disagree by more than ``edge_rel_depth`` (a depth edge, where the expected
    depth blends two surfaces) or include no-surface pixels are invalid.
    Returns (p_w [M, 3] m, valid [M])."""
    H, W = depth_render.shape
    u, v = uv_render[:, 0].astype(np.float64), uv_render[:, 1].astype(np.float64)
    u0 = np.clip(np.floor(u).astype(np.int64), 0, W - 2)
    v0 = np.clip(np.floor(v).astype(np.int64), 0, H - 2)
    fu, fv = np.clip(u - u0, 0, 1), np.clip(v - v0, 0, 1)
    d = np.stack(
        [depth_render[v0, u0], depth_render[v0, u0 + 1], depth_render[v0 + 1, u0], depth_render[v0 + 1, u0 + 1]], 1
    ).astype(np.float64)
    z = d[:, 0] * (1 - fu) * (1 - fv) + d[:, 1] * fu * (1 - fv) + d[:, 2] * (1 - fu) * fv + d[:, 3] * fu * fv
    dmin, dmax = d.min(1), d.max(1)
    valid = (dmin > 0) & ((dmax - dmin) <= edge_rel_depth * dmin)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    p_c = np.stack([x, y, z], 1)
    return p_c @ T_wc[:3, :3].T + T_wc[:3, 3], valid


def _fail(T_cw, status, message, timings, quality=None) -> RelocResult:
    return RelocResult(T_cw.copy(), T_cw.copy(), status, message, Anchors.empty(), quality, timings)


def relocalize(
    image: np.ndarray,  # [H, W, 3] uint8 RGB query
    T_cw_coarse: np.ndarray,  # [4, 4] coarse world → camera
    gmap: GaussianMap,
    K: np.ndarray,  # [3, 3] for the query's size
    matcher,  # ride.reloc.matching.Matcher
    config: LocalizerConfig = LocalizerConfig(),
) -> RelocResult:
    """Refine a coarse pose against the map and extract metric anchors (paper §3.1)."""
    image, T_cw_coarse, K = validate_frame(image, T_cw_coarse, K)
    t_start = time.perf_counter()
    res = _one_pass(image, T_cw_coarse, T_cw_coarse, gmap, K, matcher, config)
    if config.second_pass and res.ok:
        res2 = _one_pass(image, res.T_cw, T_cw_coarse, gmap, K, matcher, config)
        if res2.ok:
            t = {k: res.timings_ms[k] + res2.timings_ms[k] for k in res.timings_ms}
            res = replace(res2, T_cw_coarse=T_cw_coarse, timings_ms=t)
    res.timings_ms["total"] = (time.perf_counter() - t_start) * 1e3
    return res


def _render_at(
    gmap: GaussianMap,
    T_cw: np.ndarray,
    K: np.ndarray,
    W: int,
    H: int,
    config: LocalizerConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The render at the query size W×H: (uint8 RGB, depth m, alpha). With ``render_scale`` < 1
    it is rendered at the scaled size and upsampled (RGB and alpha bilinear, depth nearest so
    that no depth is invented across an edge)."""
    s = config.render_scale
    w, h = (W, H) if s == 1.0 else (max(16, int(round(W * s))), max(16, int(round(H * s))))
    Kr = K if (w, h) == (W, H) else scale_intrinsics(K, w / W, h / H)
    ren = render(gmap, T_cw, Kr, w, h, config=config.render)
    rgb = (ren.rgb * 255.0 + 0.5).astype(np.uint8)
    if (w, h) == (W, H):
        return rgb, ren.depth, ren.alpha
    return (
        cv2.resize(rgb, (W, H), interpolation=cv2.INTER_LINEAR),
        cv2.resize(ren.depth, (W, H), interpolation=cv2.INTER_NEAREST),
        cv2.resize(ren.alpha, (W, H), interpolation=cv2.INTER_LINEAR),
    )


def _one_pass(image, T_cw_render, T_cw_coarse, gmap, K, matcher, config) -> RelocResult:
    H, W = image.shape[:2]
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    render_rgb, depth_r, alpha_r = _render_at(gmap, T_cw_render, K, W, H, config)
    mask = (alpha_r > config.surface_alpha_min) & (depth_r > 0)
    t1 = time.perf_counter()
    m = matcher.match(image, render_rgb, mask)
    t2 = time.perf_counter()
    timings["render"], timings["match"] = (t1 - t0) * 1e3, (t2 - t1) * 1e3
    p_w, valid = lift_matches(m.uv_render, depth_r, K, invert_pose(T_cw_render), config.edge_rel_depth)
    uv, p_w, score = m.uv_query[valid].astype(np.float64), p_w[valid], m.scores[valid]
    timings["pnp"] = 0.0
    if len(uv) < config.min_matches:
        return _fail(
            T_cw_coarse,
            RelocStatus.TOO_FEW_MATCHES,
            f"{len(uv)} matches on rendered surface ({len(m.scores)} in all), {config.min_matches} needed",
            timings,
        )
    T_cw, inl = solve_pnp(uv, p_w, K, T_cw_render, config.pnp)
    timings["pnp"] = (time.perf_counter() - t2) * 1e3
    if T_cw is None:
        return _fail(T_cw_coarse, RelocStatus.PNP_FAILED, f"PnP-RANSAC found no pose from {len(uv)} matches", timings)
    if len(inl) < config.pnp.min_inliers:
        return _fail(
            T_cw_coarse,
            RelocStatus.TOO_FEW_INLIERS,
            f"{len(inl)} inliers of {len(uv)} matches, {config.pnp.min_inliers} needed",
            timings,
        )
    dt, dr = pose_error(T_cw, T_cw_coarse)
    if dt > config.max_jump_m or dr > config.max_jump_deg:
        return _fail(
            T_cw_coarse,
            RelocStatus.IMPLAUSIBLE_JUMP,
            f"refined pose is {dt:.3f} m / {dr:.2f}° from the coarse pose "
            f"(bounds {config.max_jump_m} m / {config.max_jump_deg}°)",
            timings,
        )
    quality = pose_quality(T_cw, uv, p_w, inl, K, len(uv))
    pos_std = float(np.sqrt(np.max(np.diag(quality.covariance)[:3])))
    if not np.isfinite(pos_std) or pos_std > config.max_position_std_m:
        return _fail(
            T_cw_coarse,
            RelocStatus.DEGENERATE,
            f"pose poorly constrained: positional σ {pos_std:.3f} m > {config.max_position_std_m} m",
            timings,
            quality,
        )
    anchors = select_anchors(uv[inl], p_w[inl], score[inl], T_cw, W, H, config.anchors)
    return RelocResult(
        T_cw,
        T_cw_coarse,
        RelocStatus.OK,
        f"{len(inl)}/{len(uv)} inliers, {quality.reproj_err_px_mean:.2f} px",
        anchors,
        quality,
        timings,
        surface=sample_surface(depth_r, mask, K, T_cw_render, config),
    )


def sample_surface(
    depth: np.ndarray, mask: np.ndarray, K: np.ndarray, T_cw_render: np.ndarray, config: LocalizerConfig
) -> np.ndarray | None:
    """About ``config.surface_samples`` world points of the render (depth at the query size,
    rendered at ``T_cw_render``) on a regular grid, off depth edges. None when 0 are asked for."""
    if config.surface_samples <= 0:
        return None
    H, W = depth.shape
    step = max(1.0, float(np.sqrt(H * W / config.surface_samples)))
    us, vs = np.arange(step / 2, W, step), np.arange(step / 2, H, step)
    uv = np.stack(np.meshgrid(us, vs), -1).reshape(-1, 2)
    ui, vi = uv.astype(np.int64).T
    uv = uv[mask[vi, ui]]
    p_w, valid = lift_matches(uv, depth, K, invert_pose(T_cw_render), config.edge_rel_depth)
    return p_w[valid].astype(np.float32)
