"""The training-data protocol (§3.3, §4.1): anchors from registered metric depth at detected
features, held-out supervision anchors, input dropout, count caps, structured outliers,
Stage-3 chunk cases and 5-frame causal clips over ``ride synth`` sequences.

Per frame (numpy until the batching boundary):

    candidates   Shi–Tomasi corners of the RGB (sub-pixel), on valid GT depth 0.3–20 m;
                 z = bilinear GT at the sub-pixel position, kept only where all four taps
                 are valid and agree within ``edge_rel_tol`` (no depth-edge mixtures)
    split        ~20 % held out before the forward pass, disjoint from the input
    dropout      keep ratio ~ U[0.2, 0.8] of the input set (exact count, rounded)
    cap          count cap drawn uniformly from {32, 64, 128, 256}
    outliers     0–30 % structured outliers (models/outliers.py), labels: inlier = 1

Per 5-frame clip (Stage 3): one case of ``CHUNK_KINDS`` applied to the whole clip.
Held-out anchors, dense depth and outlier labels are supervision only, never inputs.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import torch

from models.calibrator import IMAGE_MULTIPLE, CalibratorInputs
from models.outliers import OutlierConfig, OutlierKind, cluster_disk, inject_outliers
from models.temporal import FlowInputs
from ride.errors import ConfigError, InvalidInputError
from ride.hints import unknown_name_error
from ride.validation import check_shape, validate_rgb

log = logging.getLogger(__name__)

MAX_ANCHORS = 256  # input anchor slots per frame (ARCHITECTURE.md §1: |A| ≤ 256)
MAX_HELDOUT = 256  # held-out anchor slots per frame (≈ 0.2 · 1024 candidates fit)


@dataclass(frozen=True, slots=True, kw_only=True)
class AnchorProtocolConfig:
    """Anchor sampling and augmentation of one frame (§4.1)."""

    min_depth_m: float = 0.3  # valid registered depth range
    max_depth_m: float = 20.0
    max_candidates: int = 1024  # candidates per frame before the split
    feature_quality: float = 0.005  # Shi–Tomasi quality level (relative to the best corner)
    feature_min_distance_px: float = 2.0  # minimum corner spacing
    subpix_half_window_px: int = 2  # cornerSubPix half window (0 = integer corners)
    edge_rel_tol: float = 0.05  # bilinear taps must satisfy max/min ≤ 1 + this
    heldout_frac: float = 0.2  # share held out for supervision
    keep_range: tuple[float, float] = (0.2, 0.8)  # input dropout keep ratio ~ U[lo, hi]
    count_caps: tuple[int, ...] = (32, 64, 128, 256)  # cap drawn uniformly from these
    outliers: OutlierConfig = field(default_factory=OutlierConfig)

    def __post_init__(self) -> None:
        if not 0.0 < self.min_depth_m < self.max_depth_m:
            raise ConfigError(
                f"anchors: need 0 < min_depth_m < max_depth_m, got {self.min_depth_m}, {self.max_depth_m}"
            )
        if not isinstance(self.max_candidates, int) or self.max_candidates < 1:
            raise ConfigError(f"anchors.max_candidates must be an int >= 1, got {self.max_candidates!r}")
        if not 0.0 < self.feature_quality < 1.0 or not self.feature_min_distance_px >= 0:
            raise ConfigError(
                f"anchors: feature_quality in (0, 1) and feature_min_distance_px >= 0, got "
                f"{self.feature_quality}, {self.feature_min_distance_px}"
            )
        if not isinstance(self.subpix_half_window_px, int) or self.subpix_half_window_px < 0:
            raise ConfigError(f"anchors.subpix_half_window_px must be an int >= 0, got {self.subpix_half_window_px!r}")
        if not self.edge_rel_tol >= 0:
            raise ConfigError(f"anchors.edge_rel_tol must be >= 0, got {self.edge_rel_tol}")
        if not 0.0 <= self.heldout_frac < 1.0:
            raise ConfigError(f"anchors.heldout_frac must be in [0, 1), got {self.heldout_frac}")
        lo, hi = self.keep_range
        if not 0.0 < lo <= hi <= 1.0:
            raise ConfigError(f"anchors.keep_range must satisfy 0 < lo <= hi <= 1, got {self.keep_range}")
        caps = self.count_caps
        if not caps or any(not isinstance(c, int) or not 1 <= c <= MAX_ANCHORS for c in caps):
            raise ConfigError(f"anchors.count_caps must be ints in [1, {MAX_ANCHORS}], got {caps!r}")
        if not isinstance(self.outliers, OutlierConfig):
            raise ConfigError(f"anchors.outliers must be an OutlierConfig, got {type(self.outliers).__name__}")

    @property
    def depth_range_m(self) -> tuple[float, float]:
        return (self.min_depth_m, self.max_depth_m)


def valid_depth(depth_gt: np.ndarray, config: AnchorProtocolConfig = AnchorProtocolConfig()) -> np.ndarray:
    """[H, W] bool: registered depth within [min_depth_m, max_depth_m]."""
    return (depth_gt >= config.min_depth_m) & (depth_gt <= config.max_depth_m)


def bilinear_depth(
    depth_gt: np.ndarray,  # [H, W] m
    uv: np.ndarray,  # [N, 2] px, inside [0, W−1] × [0, H−1]
) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear depth at uv and the four taps: (z [N] float64 m, taps [N, 4] m)."""
    H, W = depth_gt.shape
    x0 = np.clip(np.floor(uv[:, 0]), 0, W - 2).astype(np.int64)
    y0 = np.clip(np.floor(uv[:, 1]), 0, H - 2).astype(np.int64)
    fx, fy = uv[:, 0] - x0, uv[:, 1] - y0
    d = depth_gt.astype(np.float64)
    taps = np.stack([d[y0, x0], d[y0, x0 + 1], d[y0 + 1, x0], d[y0 + 1, x0 + 1]], 1)
    wts = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
    return (taps * wts).sum(1), taps


def sample_anchor_candidates(
    rgb: np.ndarray,  # [H, W, 3] uint8 RGB
    depth_gt: np.ndarray,  # [H, W] float32 m, 0 = invalid
    rng: np.random.Generator,
    *,
    max_candidates: int | None = None,
    config: AnchorProtocolConfig = AnchorProtocolConfig(),
) -> tuple[np.ndarray, np.ndarray]:
    """Anchor candidates at detected features: (uv [N, 2] float32 px, z [N] float32 m), N ≤ max_candidates.

    Shi–Tomasi corners (``cv2.goodFeaturesToTrack`` masked to valid depth, refined by
    ``cornerSubPix``) stand in for the matcher's keypoints. z is the bilinear GT depth at the
    sub-pixel uv, kept only where all four taps are in range and max/min ≤ 1 + edge_rel_tol,
    so no candidate mixes two surfaces. When more corners pass, a random subset is kept.
    """
    validate_rgb(rgb, "sample_anchor_candidates: rgb", min_side_px=1)
    check_shape(depth_gt, "H, W", "sample_anchor_candidates: depth_gt", dict(zip("HW", rgb.shape[:2])))
    cfg = config
    n_max = cfg.max_candidates if max_candidates is None else int(max_candidates)
    H, W = depth_gt.shape
    valid = valid_depth(depth_gt, cfg)
    empty = (np.zeros((0, 2), np.float32), np.zeros(0, np.float32))
    if n_max < 1 or not valid.any():
        return empty
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    pts = cv2.goodFeaturesToTrack(
        gray,
        maxCorners=2 * n_max,
        qualityLevel=cfg.feature_quality,
        minDistance=cfg.feature_min_distance_px,
        mask=valid.astype(np.uint8) * 255,
    )
    if pts is None:
        return empty
    if cfg.subpix_half_window_px > 0:
        w = cfg.subpix_half_window_px
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 20, 0.01)
        pts = cv2.cornerSubPix(gray, np.ascontiguousarray(pts, np.float32), (w, w), (-1, -1), crit)
    uv = pts.reshape(-1, 2).astype(np.float64)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
    uv = uv[inside]
    z, taps = bilinear_depth(depth_gt, uv)
    ok = np.all((taps >= cfg.min_depth_m) & (taps <= cfg.max_depth_m), 1)
    ok &= taps.max(1) <= (1.0 + cfg.edge_rel_tol) * taps.min(1)
    uv, z = uv[ok], z[ok]
    if len(z) > n_max:
        keep = np.sort(rng.choice(len(z), n_max, replace=False))
        uv, z = uv[keep], z[keep]
    return uv.astype(np.float32), z.astype(np.float32)


def split_anchors(
    uv: np.ndarray,  # [N, 2] px
    z: np.ndarray,  # [N] m
    rng: np.random.Generator,
    *,
    heldout_frac: float = 0.2,
) -> tuple[np.ndarray, np.ndarray]:
    """Hold out round(heldout_frac · N) candidates for supervision before the forward pass.
    Returns (input_idx, heldout_idx), disjoint, sorted int64 arrays covering 0..N−1."""
    N = len(z)
    if uv.shape != (N, 2):
        raise InvalidInputError(f"split_anchors: uv [N, 2] and z [N], got {uv.shape}, {z.shape}")
    if not 0.0 <= heldout_frac < 1.0:
        raise ConfigError(f"split_anchors: heldout_frac must be in [0, 1), got {heldout_frac}")
    perm = rng.permutation(N)
    n_held = int(round(heldout_frac * N))
    return np.sort(perm[n_held:]), np.sort(perm[:n_held])


def dropout_and_cap(
    n: int, rng: np.random.Generator, config: AnchorProtocolConfig = AnchorProtocolConfig()
) -> tuple[np.ndarray, float, int]:
    """Input dropout then count cap over n input anchors: keep round(r · n), r ~ U[keep_range],
    then at most a cap drawn from count_caps. Returns (kept indices [n'] sorted, r, cap)."""
    r = float(rng.uniform(*config.keep_range))
    cap = int(rng.choice(np.asarray(config.count_caps)))
    n_keep = min(int(round(r * n)), cap)
    return np.sort(rng.choice(n, n_keep, replace=False)), r, cap


@dataclass(slots=True)
class AnchorSample:
    """One frame's anchors after the protocol (numpy)."""

    uv: np.ndarray  # [M, 2] float32 px, input anchors
    z: np.ndarray  # [M] float32 m, input depths (outliers included)
    z_clean: np.ndarray  # [M] float32 m, their true depths
    kind: np.ndarray  # [M] int8 OutlierKind (0 = clean)
    heldout_uv: np.ndarray  # [K, 2] float32 px, clean supervision anchors
    heldout_z: np.ndarray  # [K] float32 m

    @property
    def inlier(self) -> np.ndarray:
        """[M] float32, 1 = clean (Stage 1's reliability BCE target)."""
        return (self.kind == OutlierKind.CLEAN).astype(np.float32)


def build_anchor_sample(
    rgb: np.ndarray,
    depth_gt: np.ndarray,
    rng: np.random.Generator,
    config: AnchorProtocolConfig = AnchorProtocolConfig(),
) -> AnchorSample:
    """candidates → split → dropout + cap → outliers, for one frame (rgb [H, W, 3] uint8, depth_gt [H, W] m)."""
    uv, z = sample_anchor_candidates(rgb, depth_gt, rng, config=config)
    inp, held = split_anchors(uv, z, rng, heldout_frac=config.heldout_frac)
    held = held[:MAX_HELDOUT]
    keep, _, _ = dropout_and_cap(len(inp), rng, config)
    uv_in, z_in = uv[inp][keep], z[inp][keep]
    z_out, kind = inject_outliers(uv_in, z_in, depth_gt, rng, config.outliers, depth_range_m=config.depth_range_m)
    return AnchorSample(uv_in, z_out, z_in, kind, uv[held], z[held])


# ------------------------------------------------------------------ Stage-3 chunk cases

CHUNK_KINDS = ("clean", "anchor_outage", "prior_flicker", "persistent_outlier", "flow_failure")


@dataclass(frozen=True, slots=True, kw_only=True)
class ChunkCaseConfig:
    """The fixed mixture of Stage-3 chunk cases and their parameters."""

    probs: tuple[float, ...] = (0.4, 0.15, 0.15, 0.15, 0.15)  # over CHUNK_KINDS, relative
    max_outage_frames: int = 3  # anchor_outage: 1..this frames (never the first)
    flicker_log_std: float = 0.15  # prior_flicker: P_t ← P_t · exp(ε_t), ε_t ~ N(0, σ²), frame 0 ε = 0
    persistent_radius_frac: tuple[float, float] = (0.08, 0.2)  # disk radius, fraction of width
    persistent_factor: tuple[float, float] = (0.7, 1.3)  # common multiplicative error, |s−1| ≥ 0.05
    max_flow_fail_frames: int = 3  # flow_failure: 1..this frames (among frames 1..T−1)

    def __post_init__(self) -> None:
        p = self.probs
        if len(p) != len(CHUNK_KINDS) or any(not np.isfinite(x) or x < 0 for x in p) or sum(p) <= 0:
            raise ConfigError(
                f"chunks.probs must be {len(CHUNK_KINDS)} weights >= 0 ({', '.join(CHUNK_KINDS)}) "
                f"with a positive sum, got {p!r}"
            )
        for name in ("max_outage_frames", "max_flow_fail_frames"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ConfigError(f"chunks.{name} must be an int >= 1, got {v!r}")
        if not self.flicker_log_std >= 0:
            raise ConfigError(f"chunks.flicker_log_std must be >= 0, got {self.flicker_log_std}")
        r0, r1 = self.persistent_radius_frac
        f0, f1 = self.persistent_factor
        if not 0 < r0 <= r1 <= 1 or not 0 < f0 <= 0.95 <= 1.05 <= f1:
            raise ConfigError(
                f"chunks: persistent_radius_frac 0 < lo <= hi <= 1 and persistent_factor "
                f"lo <= 0.95, hi >= 1.05; got {(r0, r1)}, {(f0, f1)}"
            )


def sample_chunk_kind(rng: np.random.Generator, config: ChunkCaseConfig = ChunkCaseConfig()) -> str:
    """One of CHUNK_KINDS drawn with the configured probabilities."""
    p = np.asarray(config.probs, np.float64)
    return CHUNK_KINDS[int(rng.choice(len(p), p=p / p.sum()))]


@dataclass(slots=True)
class FrameSample:
    """One frame of a clip, numpy, all maps [H, W] of the (cropped) image."""

    rgb: np.ndarray  # [H, W, 3] uint8
    depth_gt: np.ndarray  # [H, W] float32 m, 0 = invalid
    prior: np.ndarray  # [H, W] float32 P_t > 0 (Eq. 3)
    floor_mask: np.ndarray  # [H, W] bool
    flow_backward: np.ndarray  # [H, W, 2] float32 px, b_t (0 when missing)
    flow_confidence: np.ndarray  # [H, W] float32 c_t (0 when missing)
    flow_in_bounds: np.ndarray  # [H, W] bool m_b (False when missing)
    anchors: AnchorSample
    prior_factor: float = 1.0  # prior_flicker: the multiplicative factor applied to P_t
    tgm_backward: np.ndarray | None = None  # [H, W, 2] float32 px: reference correspondences to t−1 (L_TGM only)
    tgm_ok: np.ndarray | None = None  # [H, W] bool: where they are defined (static, visible, in bounds)


def _empty_anchors(a: AnchorSample) -> AnchorSample:
    return AnchorSample(a.uv[:0], a.z[:0], a.z_clean[:0], a.kind[:0], a.heldout_uv, a.heldout_z)


def _later_frames(T: int, max_n: int, rng: np.random.Generator) -> np.ndarray:
    """A contiguous run of 1..max_n frames within 1..T−1 (frame 0 stays intact so memory can initialise)."""
    if T < 2:
        return np.zeros(0, np.int64)
    n = int(rng.integers(1, min(max_n, T - 1) + 1))
    start = int(rng.integers(1, T - n + 1))
    return np.arange(start, start + n)


def make_chunk_case(
    kind: str, frames: list[FrameSample], rng: np.random.Generator, config: ChunkCaseConfig = ChunkCaseConfig()
) -> tuple[list[FrameSample], np.ndarray]:
    """Apply a Stage-3 case to a causal clip; returns (new frames, affected frame indices [k]).

    clean               nothing changes.
    anchor_outage       a run of frames (never frame 0) has no input anchors.
    prior_flicker       P_t ← P_t · exp(ε_t) per frame, ε_0 = 0 (``prior_factor`` records it).
    persistent_outlier  one image disk (centred on a frame-0 anchor) multiplies the depth of every
                        clean input anchor inside it by one factor in every frame (labelled CLUSTERED).
    flow_failure        a run of frames (never frame 0) has its flow dropped: b = 0, c = 0, m_b = False.
    The input frames are not modified.
    """
    if kind not in CHUNK_KINDS:
        raise unknown_name_error("chunk case", kind, CHUNK_KINDS)
    out = [replace(f, anchors=replace(f.anchors)) for f in frames]
    T = len(out)
    if kind == "clean" or T == 0:
        return out, np.zeros(0, np.int64)
    if kind == "anchor_outage":
        idx = _later_frames(T, config.max_outage_frames, rng)
        for t in idx:
            out[t].anchors = _empty_anchors(out[t].anchors)
        return out, idx
    if kind == "flow_failure":
        idx = _later_frames(T, config.max_flow_fail_frames, rng)
        for t in idx:
            f = out[t]
            f.flow_backward = np.zeros_like(f.flow_backward)
            f.flow_confidence = np.zeros_like(f.flow_confidence)
            f.flow_in_bounds = np.zeros_like(f.flow_in_bounds)
        return out, idx
    if kind == "prior_flicker":
        eps = rng.normal(0.0, config.flicker_log_std, T)
        eps[0] = 0.0
        for t, f in enumerate(out):
            f.prior_factor = float(np.exp(eps[t]))
            f.prior = (f.prior * np.float32(f.prior_factor)).astype(np.float32)
        return out, np.arange(1, T)
    # persistent_outlier
    W = out[0].rgb.shape[1]
    src = out[0].anchors if len(out[0].anchors.z) else next((f.anchors for f in out if len(f.anchors.z)), None)
    if src is None:
        return out, np.zeros(0, np.int64)
    centre = src.uv[int(rng.integers(len(src.z)))].astype(np.float64)
    radius = float(rng.uniform(*config.persistent_radius_frac)) * W
    f0, f1 = config.persistent_factor
    s = float(rng.uniform(f0, 0.95)) if rng.random() < 0.5 else float(rng.uniform(1.05, f1))
    hit = []
    for t, f in enumerate(out):
        a = f.anchors
        a.z, a.kind = a.z.copy(), a.kind.copy()
        if cluster_disk(a.uv.astype(np.float64), a.z, a.kind, centre, radius, s, len(a.z)):
            hit.append(t)
    return out, np.asarray(hit, np.int64)


# ------------------------------------------------------------------ seeds and clips


def split_seeds(
    seeds: int | list[int], fractions: tuple[float, float, float] = (0.8, 0.1, 0.1), *, shuffle_seed: int = 0
) -> dict[str, list[int]]:
    """Scene-disjoint train/val/test seeds. ``seeds``: a count n (seeds 0..n−1) or a list of
    distinct seeds. Every seed lands in exactly one split; each split with a positive fraction
    gets at least one seed when there are enough. Returns {"train", "val", "test"} → sorted lists."""
    pool = list(range(int(seeds))) if isinstance(seeds, (int, np.integer)) else [int(s) for s in seeds]
    if len(set(pool)) != len(pool):
        raise ConfigError("split_seeds: seeds must be distinct (one seed = one scene)")
    f = np.asarray(fractions, np.float64)
    if f.shape != (3,) or np.any(f < 0) or f.sum() <= 0:
        raise ConfigError(f"split_seeds: fractions must be 3 numbers >= 0 with a positive sum, got {fractions!r}")
    f = f / f.sum()
    n = len(pool)
    counts = np.floor(f * n).astype(int)
    for i in np.argsort(-(f * n - counts), kind="stable")[: n - counts.sum()]:
        counts[i] += 1
    for i in range(3):  # a requested split is never empty while another has seeds to spare
        if f[i] > 0 and counts[i] == 0:
            j = int(np.argmax(counts))
            if counts[j] > 1:
                counts[j] -= 1
                counts[i] += 1
    perm = [pool[i] for i in np.random.default_rng(shuffle_seed).permutation(n)]
    cuts = np.cumsum(counts)
    parts = (perm[: cuts[0]], perm[cuts[0] : cuts[1]], perm[cuts[1] : cuts[2]])
    return {name: sorted(p) for name, p in zip(("train", "val", "test"), parts)}


def crop_box(H: int, W: int, multiple: int = IMAGE_MULTIPLE) -> tuple[int, int, int, int]:
    """Centre crop to the largest multiples of ``multiple``: (top, left, h, w)."""
    h, w = (H // multiple) * multiple, (W // multiple) * multiple
    if h == 0 or w == 0:
        raise InvalidInputError(f"image {W}x{H} is smaller than {multiple} px")
    return (H - h) // 2, (W - w) // 2, h, w


def anchors_to_tensors(
    a: AnchorSample, max_anchors: int = MAX_ANCHORS, max_heldout: int = MAX_HELDOUT
) -> dict[str, torch.Tensor]:
    """Pad one frame's anchors: uv [M, 2], z [M], pad [M] bool (True = padding), inlier [M],
    outlier_kind [M] int64, heldout_uv [K, 2], heldout_z [K], heldout_pad [K] bool."""
    M, K = len(a.z), len(a.heldout_z)
    if M > max_anchors or K > max_heldout:
        raise InvalidInputError(f"anchors_to_tensors: {M} inputs / {K} held out exceed {max_anchors} / {max_heldout}")

    def pad(x: np.ndarray, n: int, *tail: int, dtype=torch.float32) -> torch.Tensor:
        t = torch.zeros((n, *tail), dtype=dtype)
        t[: len(x)] = torch.as_tensor(np.asarray(x), dtype=dtype)
        return t

    return {
        "uv": pad(a.uv, max_anchors, 2),
        "z": pad(a.z, max_anchors),
        "pad": torch.arange(max_anchors) >= M,
        "inlier": pad(a.inlier, max_anchors),
        "outlier_kind": pad(a.kind, max_anchors, dtype=torch.int64),
        "heldout_uv": pad(a.heldout_uv, max_heldout, 2),
        "heldout_z": pad(a.heldout_z, max_heldout),
        "heldout_pad": torch.arange(max_heldout) >= K,
    }


def frames_to_tensors(frames: list[FrameSample]) -> dict[str, torch.Tensor]:
    """Stack a clip's frames along a leading time axis T (keys of ``clip_step_inputs`` plus targets):
    image [T, 3, H, W] in [0, 1], prior / floor_mask [T, 1, H, W], flow_backward [T, 2, H, W],
    flow_confidence / flow_in_bounds [T, 1, H, W], depth_gt / depth_valid [T, 1, H, W],
    prior_factor [T], the padded anchors of ``anchors_to_tensors`` with a T axis, and with
    reference correspondences tgm_backward [T, 2, H, W] / tgm_ok [T, 1, H, W]."""
    per = []
    for f in frames:
        d = anchors_to_tensors(f.anchors)
        d["image"] = torch.from_numpy(f.rgb).permute(2, 0, 1).float() / 255.0
        d["prior"] = torch.from_numpy(f.prior)[None]
        d["floor_mask"] = torch.from_numpy(f.floor_mask)[None]
        d["flow_backward"] = torch.from_numpy(f.flow_backward).permute(2, 0, 1).contiguous()
        d["flow_confidence"] = torch.from_numpy(f.flow_confidence)[None]
        d["flow_in_bounds"] = torch.from_numpy(f.flow_in_bounds)[None]
        d["depth_gt"] = torch.from_numpy(f.depth_gt)[None]
        d["depth_valid"] = d["depth_gt"] > 0
        d["prior_factor"] = torch.tensor(f.prior_factor, dtype=torch.float32)
        if f.tgm_backward is not None:
            d["tgm_backward"] = torch.from_numpy(f.tgm_backward).permute(2, 0, 1).contiguous()
            d["tgm_ok"] = torch.from_numpy(f.tgm_ok)[None]
        per.append(d)
    if len({frozenset(d) for d in per}) != 1:
        raise ConfigError("frames_to_tensors: every frame of a clip needs the same fields (tgm_backward)")
    return {k: torch.stack([d[k] for d in per]) for k in per[0]}


def clip_step_inputs(batch: dict[str, torch.Tensor], t: int) -> CalibratorInputs:
    """CalibratorInputs of time step t from a batched clip dict (keys [B, T, ...], as a
    DataLoader's default collate stacks ``ClipDataset`` items)."""
    g = {k: v[:, t] for k, v in batch.items() if isinstance(v, torch.Tensor) and v.ndim >= 2}
    flow = FlowInputs(g["flow_backward"], g["flow_confidence"], g["flow_in_bounds"])
    return CalibratorInputs(
        image=g["image"], prior=g["prior"], floor_mask=g["floor_mask"], uv=g["uv"], z=g["z"], pad=g["pad"], flow=flow
    )


PRIOR_KINDS = ("simulated", "map", "onnx")
# part of every cached prior's file name: bumped when a backend's numbers change, so a training
# cache is never mixed across them (2: quantized ONNX priors run exactly, ride.prior.onnx_prior)
PRIOR_CACHE_VERSION = 2
TGM_CORRESPONDENCES = ("flow", "reference")


@dataclass(frozen=True, slots=True)
class WorldSpec:
    """One training world's camera and motion (``WorldSpread.draw``)."""

    width: int
    height: int
    route: str  # ride.synth.route.ROUTE_STYLES
    fps: float
    focal_px_at_640: float


@dataclass(frozen=True, slots=True, kw_only=True)
class WorldSpread:
    """How the generated worlds differ from one another, drawn once per scene seed: the frame
    size (hence aspect ratio; a calibrator working size, so no world is resized to train),
    how the camera is carried (robot or head-mounted), the frame rate (the motion between
    frames) and the focal length (another camera). The default is no spread: every world at
    the TrainConfig size on the robot route at 15 Hz with a 525 px focal length at 640 px."""

    sizes: tuple[tuple[int, int], ...] | None = None  # (W, H) choices; None = (TrainConfig.width, height)
    head_share: float = 0.0  # share of worlds on the head-mounted route
    fps: tuple[float, float] = (15.0, 15.0)  # uniform range, Hz
    focal_px_at_640: tuple[float, float] = (525.0, 525.0)  # uniform range, px at 640 px width
    seed: int = 0  # mixed with the scene seed

    def __post_init__(self) -> None:
        if self.sizes is not None:
            if not self.sizes or any(
                len(wh) != 2 or any(not isinstance(v, int) or v < IMAGE_MULTIPLE or v % IMAGE_MULTIPLE for v in wh)
                for wh in self.sizes
            ):
                raise ConfigError(
                    f"spread.sizes must be (W, H) pairs in multiples of {IMAGE_MULTIPLE}, got {self.sizes!r}"
                )
        if not 0.0 <= self.head_share <= 1.0:
            raise ConfigError(f"spread.head_share must be in [0, 1], got {self.head_share!r}")
        for name in ("fps", "focal_px_at_640"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ConfigError(f"spread.{name} must be a range 0 < lo <= hi, got {(lo, hi)!r}")

    def draw(self, scene_seed: int, width: int, height: int) -> WorldSpec:
        """The world of ``scene_seed`` (the same for every run with this spread)."""
        sizes = self.sizes or ((width, height),)
        rng = np.random.default_rng([int(scene_seed), 0x5EED, int(self.seed)])
        k = int(rng.integers(len(sizes)))
        head = bool(rng.random() < self.head_share)
        fps = float(rng.uniform(*self.fps)) if self.fps[1] > self.fps[0] else float(self.fps[0])
        lo, hi = self.focal_px_at_640
        focal = float(rng.uniform(lo, hi)) if hi > lo else float(lo)
        return WorldSpec(
            int(sizes[k][0]), int(sizes[k][1]), "head" if head else "robot", round(fps, 3), round(focal, 2)
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class PriorMixConfig:
    """Which prior backend a clip uses ("train on a mixture of them"); one backend per clip."""

    weights: tuple[float, float, float] = (1.0, 0.0, 0.0)  # simulated, map, onnx (relative)
    onnx_path: str | None = None  # needed when the onnx weight is > 0

    def __post_init__(self) -> None:
        w = self.weights
        if len(w) != 3 or any(not np.isfinite(x) or x < 0 for x in w) or sum(w) <= 0:
            raise ConfigError(
                f"priors.weights must be 3 weights >= 0 (simulated, map, onnx) with a positive sum, got {w!r}"
            )
        if w[2] > 0 and not self.onnx_path:
            raise ConfigError("priors.onnx_path is required when the onnx weight is > 0")


@dataclass(frozen=True, slots=True, kw_only=True)
class ClipConfig:
    """Causal clips over sequences on disk."""

    clip_len: int = 5  # frames per clip, ending at the target frame
    clip_stride: int = 1  # step between target frames
    anchors: AnchorProtocolConfig = field(default_factory=AnchorProtocolConfig)
    chunks: ChunkCaseConfig | None = None  # Stage-3 case mixture; None = clean clips (Stages 1–2)
    priors: PriorMixConfig = field(default_factory=PriorMixConfig)
    cache: bool = True  # prior / flow per frame to <seq>/train_cache/*.npz
    tgm_correspondences: str = "flow"  # L_TGM pairs: "flow" (the input b_t) | "reference" (depth + poses)

    def __post_init__(self) -> None:
        for name in ("clip_len", "clip_stride"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ConfigError(f"clips.{name} must be an int >= 1, got {v!r}")
        if self.tgm_correspondences not in TGM_CORRESPONDENCES:
            raise ConfigError(
                f"clips.tgm_correspondences must be one of {TGM_CORRESPONDENCES}, got {self.tgm_correspondences!r}"
            )


class ClipDataset(torch.utils.data.Dataset):
    """Causal clips of ``clip_len`` frames over TUM-layout sequences (``ride synth`` folders).

    Item i is a dict of tensors with a leading time axis (``frames_to_tensors``) plus
    ``case`` (index into CHUNK_KINDS), ``prior_kind`` (index into PRIOR_KINDS), ``seq_index``
    and ``end_frame``. Images are centre-cropped to multiples of 16 (the calibrator's stride);
    priors run on the full frame and are cropped, flow runs on the cropped frames. Frame 0 of
    a sequence has missing flow (c = 0). Augmentation is a function of (seed, epoch, i).
    """

    def __init__(self, roots: list[str | Path], config: ClipConfig = ClipConfig(), *, seed: int = 0):
        from ride.data.sequence import Sequence

        self.config = config
        self.seed = int(seed)
        self.epoch = 0
        self.seqs = [Sequence(r) for r in roots]
        L, s = config.clip_len, config.clip_stride
        self.index = [(si, end) for si, q in enumerate(self.seqs) for end in range(L - 1, len(q), s)]
        self._backends: dict[tuple[str, int], object] = {}
        self._maps: dict[int, object] = {}
        log.info("ClipDataset: %d sequences, %d clips of %d frames", len(self.seqs), len(self.index), L)

    def set_epoch(self, epoch: int) -> None:
        """Draw fresh augmentations for a new epoch."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.index)

    def _scene_seed(self, si: int) -> int:
        meta = self.seqs[si].root / "synth.json"
        try:
            return int(json.loads(meta.read_text())["seed"]) if meta.is_file() else si
        except (ValueError, KeyError, TypeError):
            return si

    def _backend(self, kind: str, si: int):
        from ride.prior import make_prior

        key = (kind, si if kind == "simulated" else -1)
        if key not in self._backends:
            spec = {
                "simulated": f"simulated:{self._scene_seed(si)}",
                "map": "map",
                "onnx": f"onnx:{self.config.priors.onnx_path}",
            }[kind]
            self._backends[key] = make_prior(spec)
        return self._backends[key]

    def _gmap(self, si: int):
        if si not in self._maps:
            from ride.render.ply import read_ply

            self._maps[si] = read_ply(self.seqs[si].root / "map.ply")
        return self._maps[si]

    def _cached(self, si: int, name: str, compute) -> dict[str, np.ndarray]:
        path = self.seqs[si].root / "train_cache" / f"{name}.npz"
        if self.config.cache and path.is_file():
            with np.load(path, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        out = compute()
        if self.config.cache:
            try:
                path.parent.mkdir(exist_ok=True)
                np.savez_compressed(path, **out)
            except OSError as e:  # a read-only dataset still trains, only slower
                log.warning("cannot write cache %s (%s)", path, e)
        return out

    def _prior(self, si: int, t: int, kind: str, rgb: np.ndarray, depth: np.ndarray, state):
        from ride.prior import FrameContext

        backend = self._backend(kind, si)
        seq = self.seqs[si]
        ctx = FrameContext(
            index=t, depth_gt=depth, gmap=self._gmap(si) if kind == "map" else None, T_cw=seq[t].T_cw, K=seq.camera.K
        )

        def run():
            out, _ = backend.run(rgb, None, frame_ctx=ctx)
            return {"prior": out.prior, "floor_mask": out.floor_mask}

        if backend.init_state() is None:
            name = f"prior_v{PRIOR_CACHE_VERSION}_{backend.name.replace(':', '-').replace('/', '_')}_{t:06d}"
            return self._cached(si, name, run), None
        out, state = backend.run(rgb, state, frame_ctx=ctx)  # stateful: no cache, state from the clip start
        return {"prior": out.prior, "floor_mask": out.floor_mask}, state

    def _flow(self, si: int, t: int, rgb_t: np.ndarray, rgb_prev: np.ndarray | None) -> dict[str, np.ndarray]:
        from ride.flow import compute_flow

        if rgb_prev is None:
            h, w = rgb_t.shape[:2]
            return {
                "backward": np.zeros((h, w, 2), np.float32),
                "confidence": np.zeros((h, w), np.float32),
                "in_bounds": np.zeros((h, w), bool),
            }

        def run():
            f = compute_flow(rgb_t, rgb_prev)
            return {"backward": f.backward, "confidence": f.confidence, "in_bounds": f.in_bounds}

        return self._cached(si, f"flow_{t:06d}", run)

    def _reference_correspondences(
        self, si: int, t: int, depth: np.ndarray, depth_prev: np.ndarray | None, top: int, left: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """(b*_t [h, w, 2], ok [h, w]) of the cropped frame t against t−1 from the reference depth
        and poses (``ride.flow.flow_from_depth``, as the evaluation's Eq. 17 pairs); none on a
        clip's first frame (L_TGM does not use it)."""
        if depth_prev is None:
            return np.zeros(depth.shape + (2,), np.float32), np.zeros(depth.shape, bool)
        from ride.flow import flow_from_depth
        from ride.geometry import invert_pose

        seq = self.seqs[si]
        K = np.array(seq.camera.K, np.float64)
        K[0, 2] -= left
        K[1, 2] -= top
        return flow_from_depth(depth, K, seq[t - 1].T_cw, invert_pose(seq[t].T_cw), depth_prev=depth_prev)

    def load_frames(self, si: int, end: int, rng: np.random.Generator, prior_kind: str) -> list[FrameSample]:
        """The clean clip ending at ``end`` of sequence si, anchors drawn with rng."""
        seq, cfg = self.seqs[si], self.config
        top, left, h, w = crop_box(seq.camera.height, seq.camera.width)
        crop = (slice(top, top + h), slice(left, left + w))
        start = end - cfg.clip_len + 1
        prev = seq.load_rgb(start - 1)[crop] if start >= 1 else None
        state = self._backend(prior_kind, si).init_state()
        frames = []
        depth_prev = None
        for t in range(start, end + 1):
            rgb_full, depth_full = seq.load_rgb(t), seq.load_depth(t)
            p, state = self._prior(si, t, prior_kind, rgb_full, depth_full, state)
            rgb, depth = np.ascontiguousarray(rgb_full[crop]), np.ascontiguousarray(depth_full[crop])
            depth = np.where(valid_depth(depth, cfg.anchors), depth, 0.0).astype(np.float32)
            fl = self._flow(si, t, rgb, prev)
            tgm_b = tgm_ok = None
            if cfg.tgm_correspondences == "reference":
                tgm_b, tgm_ok = self._reference_correspondences(si, t, depth, depth_prev, top, left)
            frames.append(
                FrameSample(
                    rgb=rgb,
                    depth_gt=depth,
                    prior=np.ascontiguousarray(p["prior"][crop]),
                    floor_mask=np.ascontiguousarray(p["floor_mask"][crop]),
                    flow_backward=fl["backward"],
                    flow_confidence=fl["confidence"],
                    flow_in_bounds=fl["in_bounds"],
                    anchors=build_anchor_sample(rgb, depth, rng, cfg.anchors),
                    tgm_backward=tgm_b,
                    tgm_ok=tgm_ok,
                )
            )
            prev, depth_prev = rgb, depth
        return frames

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        si, end = self.index[i]
        cfg = self.config
        rng = np.random.default_rng([self.seed, self.epoch, int(i)])
        w = np.asarray(cfg.priors.weights, np.float64)
        prior_kind = PRIOR_KINDS[int(rng.choice(3, p=w / w.sum()))]
        frames = self.load_frames(si, end, rng, prior_kind)
        case = "clean"
        if cfg.chunks is not None:
            case = sample_chunk_kind(rng, cfg.chunks)
            frames, _ = make_chunk_case(case, frames, rng, cfg.chunks)
        out = frames_to_tensors(frames)
        out.update(
            case=torch.tensor(CHUNK_KINDS.index(case)),
            prior_kind=torch.tensor(PRIOR_KINDS.index(prior_kind)),
            seq_index=torch.tensor(si),
            end_frame=torch.tensor(end),
        )
        return out


__all__ = [
    "WorldSpec",
    "WorldSpread",
    "AnchorProtocolConfig",
    "AnchorSample",
    "CHUNK_KINDS",
    "ChunkCaseConfig",
    "ClipConfig",
    "ClipDataset",
    "FrameSample",
    "PRIOR_KINDS",
    "PriorMixConfig",
    "TGM_CORRESPONDENCES",
    "anchors_to_tensors",
    "build_anchor_sample",
    "clip_step_inputs",
    "crop_box",
    "dropout_and_cap",
    "frames_to_tensors",
    "make_chunk_case",
    "sample_anchor_candidates",
    "sample_chunk_kind",
    "split_anchors",
    "split_seeds",
    "valid_depth",
]
