"""Optical flow both ways, forward–backward error, uncertainty, confidence and the warp B
(the paper's flow branch, Eq. 12–13), with OpenCV DIS standing in for SEA-RAFT
(ARCHITECTURE.md §4).

Sign convention: ``b_t = flow(I_t → I_{t−1})``, so pixel u of frame t sits at u + b_t(u) in
frame t−1; ``f_t = flow(I_{t−1} → I_t)``. Pixels follow ARCHITECTURE.md §3 (the centre of
pixel (row i, column j) is (u, v) = (j, i); resizing by s maps u' = s(u + 0.5) − 0.5, so flow
vectors scale by s). Maps that are warped are channel-first ``[C, h, w]`` (the latent state's
layout) or single-channel ``[h, w]``; flows are ``[h, w, 2]`` (dx, dy) in pixels of that size.

The uncertainty U_t (SEA-RAFT's is not available) is a predicted endpoint error in pixels,
calibrated by least squares against true flow on ICL living room (docs/RESULTS.md, "Flow"):

    U_t = k_grad · box_15(‖∇b_t‖_F) + k_photo · box_15^{m_b}(|Ĩ_t − B(Ĩ_{t−1}, u + b_t)|)

where ‖∇b_t‖_F is the Frobenius norm of the flow's 2×2 Jacobian (px/px, Sobel), Ĩ = I − box_7(I)
is the grey image in [0, 1] with its local mean removed (robust to exposure offsets), and
box^{m_b} averages over in-bounds pixels only. k_grad = 6.4 px and k_photo = 17 px come from
``fit_uncertainty_weights`` (least squares against the true EPE, so U_t reads as px). The
flow-gradient term carries most of the signal (true errors sit on motion boundaries and where
DIS patches straddle depth edges); the photometric term adds a little on clean data (more at
5 frames apart) and rises on cuts and failures.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import cv2
import numba as nb
import numpy as np

from ride.errors import ConfigError, InvalidInputError
from ride.validation import check_shape, validate_rgb

DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


@dataclass(frozen=True, slots=True, kw_only=True)
class FlowConfig:
    """Flow settings. Defaults chosen by measurement on ICL living room (docs/RESULTS.md, "Flow")."""

    preset: str = "medium"  # DIS preset: medium at full size, 0.21 px median EPE at 1 frame
    compute_scale: float = 1.0  # images are resized by this before DIS (1 = full size)
    fb_scale_px: float = 3.0  # Eq. 12: exp(−(e_fb / fb_scale_px)²)
    uncertainty_scale_px: float = 5.0  # Eq. 12: exp(−U_t / uncertainty_scale_px)
    uncertainty_window_px: int = 15  # box filter of both uncertainty terms
    uncertainty_grad_px: float = 6.4  # k_grad: px of predicted error per unit ‖∇b‖_F (px/px)
    uncertainty_photo_px: float = 17.0  # k_photo: px of predicted error per unit |ΔI_hp| (I in [0, 1])
    photo_highpass_px: int = 7  # local mean removed over this window before the residual
    confident_min: float = 0.5  # a pixel with c_t above this counts as confident
    cut_min_confident_frac: float = 0.2  # below this share of confident pixels the flow is missing

    def __post_init__(self) -> None:
        if self.preset not in DIS_PRESETS:
            raise ConfigError(f"flow.preset must be one of {sorted(DIS_PRESETS)}, got {self.preset!r}")
        if not 0.1 <= self.compute_scale <= 1.0:
            raise ConfigError(f"flow.compute_scale must be in [0.1, 1], got {self.compute_scale}")
        for name in ("fb_scale_px", "uncertainty_scale_px"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"flow.{name} must be > 0, got {getattr(self, name)}")
        for name in ("uncertainty_grad_px", "uncertainty_photo_px"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"flow.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("uncertainty_window_px", "photo_highpass_px"):
            k = getattr(self, name)
            if not isinstance(k, int) or k < 1 or k % 2 == 0:
                raise ConfigError(f"flow.{name} must be an odd int >= 1, got {k!r}")
        for name in ("confident_min", "cut_min_confident_frac"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"flow.{name} must be in [0, 1], got {getattr(self, name)}")


@dataclass(frozen=True, slots=True)
class FlowResult:
    """Both flows of a frame pair and what Eq. 12 derives from them. All [H, W] of frame t."""

    backward: np.ndarray  # [H, W, 2] float32 px, b_t: u in frame t → u + b_t(u) in frame t−1
    forward: np.ndarray  # [H, W, 2] float32 px, f_t: frame t−1 → frame t
    fb_error: np.ndarray  # [H, W] float32 px, ‖b_t + B(f_t, u + b_t)‖ (meaningful where in_bounds)
    uncertainty: np.ndarray  # [H, W] float32 px ≥ 0, U_t (predicted endpoint error)
    in_bounds: np.ndarray  # [H, W] bool, m_b: u + b_t inside frame t−1's pixel-centre hull
    confidence: np.ndarray  # [H, W] float32 in [0, 1], c_t (Eq. 12)

    def confident_frac(self, confident_min: float) -> float:
        """Share of pixels with c_t > confident_min."""
        return float(np.mean(self.confidence > confident_min))


def _check_flow(flow: np.ndarray, name: str = "flow") -> np.ndarray:
    check_shape(flow, "h, w, 2", name)
    if not np.all(np.isfinite(flow)):
        raise InvalidInputError(f"{name} has non-finite values")
    return flow


def in_bounds(flow: np.ndarray) -> np.ndarray:
    """m_b: [h, w] bool, u + flow(u) inside the pixel-centre hull [0, w−1] × [0, h−1] of the
    target frame, where bilinear sampling uses only real pixels."""
    h, w = flow.shape[:2]
    x = np.arange(w, dtype=np.float64)[None, :] + flow[..., 0]
    y = np.arange(h, dtype=np.float64)[:, None] + flow[..., 1]
    return (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)


@nb.njit(cache=True, parallel=True, nogil=True)
def _warp_kernel(xs, flow, out):  # xs [C, h, w] f32, flow [h, w, 2] f32, out [C, h, w] f32
    C, h, w = xs.shape
    for i in nb.prange(h):
        for j in range(w):
            x = j + np.float64(flow[i, j, 0])
            y = i + np.float64(flow[i, j, 1])
            x0 = np.floor(x)
            y0 = np.floor(y)
            fx = x - x0
            fy = y - y0
            xi0 = int(x0)
            yi0 = int(y0)
            for c in range(C):
                out[c, i, j] = 0.0
            for dy in range(2):
                yi = yi0 + dy
                if yi < 0 or yi >= h:
                    continue
                wy = fy if dy else 1.0 - fy
                for dx in range(2):
                    xi = xi0 + dx
                    if xi < 0 or xi >= w:
                        continue
                    wgt = wy * (fx if dx else 1.0 - fx)
                    for c in range(C):
                        out[c, i, j] += np.float32(wgt * xs[c, yi, xi])


def _as_chw(x_prev: np.ndarray, flow: np.ndarray) -> tuple[np.ndarray, bool]:
    _check_flow(flow)
    x_prev = np.asarray(x_prev)
    squeeze = x_prev.ndim == 2
    xs = x_prev[None] if squeeze else x_prev
    if xs.ndim != 3 or xs.shape[1:] != flow.shape[:2]:
        raise InvalidInputError(
            f"warp: map {x_prev.shape} must be [h, w] or [C, h, w] with (h, w) = flow's {flow.shape[:2]}"
        )
    return xs, squeeze


def warp(
    x_prev: np.ndarray,  # [h, w] or [C, h, w], a map of frame t−1
    flow: np.ndarray,  # [h, w, 2] px, b_t at this resolution
) -> np.ndarray:
    """The operator B: bilinear sampling of ``x_prev`` at u + flow(u), zero outside.

    Each of the four bilinear taps that falls outside the map contributes zero (zero padding, as
    ``cv2.remap`` with ``BORDER_CONSTANT`` and ``grid_sample(padding_mode="zeros")``), so
    samples within one pixel outside the hull fade out. Weights are exact (float64;
    ``cv2.remap`` quantises them to 1/32 px). Returns float32 of ``x_prev``'s shape.
    """
    xs, squeeze = _as_chw(x_prev, flow)
    out = _warp_chw(xs, flow)
    return out[0] if squeeze else out


def _warp_chw(xs: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """``warp`` without the checks, for callers whose maps and flow are already known to be
    [C, h, w] and finite [h, w, 2] (compute_flow, align_history)."""
    xs = np.ascontiguousarray(xs, dtype=np.float32)
    out = np.empty(xs.shape, dtype=np.float32)
    _warp_kernel(xs, np.ascontiguousarray(flow, dtype=np.float32), out)
    return out


def warp_reference(x_prev: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """Slow, obviously-correct numpy version of ``warp`` (same arguments), for parity tests."""
    xs, squeeze = _as_chw(x_prev, flow)
    C, h, w = xs.shape
    x = np.arange(w, dtype=np.float64)[None, :] + flow[..., 0].astype(np.float64)
    y = np.arange(h, dtype=np.float64)[:, None] + flow[..., 1].astype(np.float64)
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    flat = xs.reshape(C, h * w).astype(np.float64)
    out = np.zeros((C, h * w))
    for dy in (0, 1):
        for dx in (0, 1):
            xi, yi = x0 + dx, y0 + dy
            wgt = (fx if dx else 1.0 - fx) * (fy if dy else 1.0 - fy)
            wgt = np.where((xi >= 0) & (xi < w) & (yi >= 0) & (yi < h), wgt, 0.0)
            idx = (np.clip(yi, 0, h - 1) * w + np.clip(xi, 0, w - 1)).ravel()
            out += flat[:, idx] * wgt.ravel()
    out = out.reshape(C, h, w).astype(np.float32)
    return out[0] if squeeze else out


def _resize_map(x: np.ndarray, h: int, w: int) -> np.ndarray:
    """[H, W] or [H, W, k] float32 → (h, w) with the half-pixel convention: area averaging when
    shrinking (integer factors give box means centred on the new pixel), bilinear otherwise."""
    H, W = x.shape[:2]
    if (h, w) == (H, W):
        return x.astype(np.float32, copy=True)
    interp = cv2.INTER_AREA if (h <= H and w <= W) else cv2.INTER_LINEAR
    return cv2.resize(x.astype(np.float32, copy=False), (w, h), interpolation=interp)


def resize_flow(
    flow: np.ndarray,  # [H, W, 2] px at H×W
    h: int,
    w: int,
) -> np.ndarray:
    """Flow at another resolution: [h, w, 2] px of h×w. The field is resampled at the new pixel
    centres (u' = s(u + 0.5) − 0.5) and vectors scale by (w/W, h/H)."""
    _check_flow(flow)
    if h < 1 or w < 1:
        raise InvalidInputError(f"resize_flow: target size must be positive, got {w}x{h}")
    return _resize_flow(flow, h, w)


def _resize_flow(flow: np.ndarray, h: int, w: int) -> np.ndarray:
    """``resize_flow`` without the checks (DIS output may hold NaN, cleaned by the caller)."""
    H, W = flow.shape[:2]
    out = _resize_map(flow, h, w)
    out[..., 0] *= w / W
    out[..., 1] *= h / H
    return out


_THREAD_LOCAL = threading.local()


def _dis_instance(preset: str) -> cv2.DISOpticalFlow:
    """One DIS object per thread and preset. It is a buffer cache, not state: each calc starts
    from scratch (no initial flow passed), but a fresh object re-allocates its pyramids
    (measured +4 ms per call at 640x480) and one object is not safe to share across threads."""
    cache = getattr(_THREAD_LOCAL, "dis", None)
    if cache is None:
        cache = _THREAD_LOCAL.dis = {}
    if preset not in cache:
        cache[preset] = cv2.DISOpticalFlow_create(DIS_PRESETS[preset])
    return cache[preset]


def _dis(gray0: np.ndarray, gray1: np.ndarray, config: FlowConfig) -> np.ndarray:
    """DIS flow from gray0 to gray1 ([H, W] uint8): gray0(u) ≈ gray1(u + flow(u)). [H, W, 2] px."""
    dis = _dis_instance(config.preset)
    H, W = gray0.shape
    if config.compute_scale == 1.0:
        return dis.calc(gray0, gray1, None)
    h, w = max(8, round(H * config.compute_scale)), max(8, round(W * config.compute_scale))
    small = [cv2.resize(g, (w, h), interpolation=cv2.INTER_AREA) for g in (gray0, gray1)]
    return _resize_flow(dis.calc(small[0], small[1], None), H, W)


def _box(x: np.ndarray, k: int, mask: np.ndarray | None = None) -> np.ndarray:
    """k×k box mean; with a mask, the mean over masked pixels only (normalised convolution)."""
    if mask is None:
        return cv2.blur(x, (k, k))
    m = mask.astype(np.float32)
    return cv2.blur(x * m, (k, k)) / np.maximum(cv2.blur(m, (k, k)), 1e-6)


def _uncertainty_terms(
    gray_t: np.ndarray, gray_prev: np.ndarray, backward: np.ndarray, m_b: np.ndarray, config: FlowConfig
) -> tuple[np.ndarray, np.ndarray]:
    """(box ‖∇b‖_F [px/px], masked box of the high-pass photometric residual [intensity in
    [0, 1]]), both [H, W]. gray_* are uint8 [H, W]."""
    k = config.uncertainty_window_px
    jac = [
        cv2.Sobel(backward[..., c], cv2.CV_32F, dx, 1 - dx, ksize=3) / 8.0  # /8: Sobel → px/px
        for c in range(2)
        for dx in (0, 1)
    ]
    grad = np.sqrt(sum(j * j for j in jac))
    # High-pass (local mean removed) residual: an exposure or white-balance offset between the
    # frames does not read as flow error (a 30 % darker frame keeps 83 % of pixels confident
    # instead of 18 % with the raw residual, at equal accuracy; docs/RESULTS.md, "Flow").
    kh = config.photo_highpass_px
    hp = [g.astype(np.float32) / 255.0 for g in (gray_t, gray_prev)]
    hp = [g - cv2.blur(g, (kh, kh)) for g in hp]
    resid = np.abs(hp[0] - _warp_chw(hp[1][None], backward)[0])
    return _box(grad, k), _box(resid, k, m_b)


def compute_flow(
    image_t: np.ndarray,  # [H, W, 3] uint8 RGB, frame t
    image_prev: np.ndarray,  # [H, W, 3] uint8 RGB, frame t−1
    config: FlowConfig = FlowConfig(),
) -> FlowResult:
    """DIS flow both ways, forward–backward error, uncertainty and confidence (Eq. 12)."""
    image_t = validate_rgb(image_t, "image_t")
    image_prev = validate_rgb(image_prev, "image_prev")
    if image_t.shape != image_prev.shape:
        raise InvalidInputError(f"image_t {image_t.shape} and image_prev {image_prev.shape} must share a shape")
    g_t = cv2.cvtColor(image_t, cv2.COLOR_RGB2GRAY)
    g_prev = cv2.cvtColor(image_prev, cv2.COLOR_RGB2GRAY)
    b = np.nan_to_num(_dis(g_t, g_prev, config)).astype(np.float32)
    f = np.nan_to_num(_dis(g_prev, g_t, config)).astype(np.float32)
    m_b = in_bounds(b)
    f_hat = np.moveaxis(_warp_chw(np.moveaxis(f, -1, 0), b), 0, -1)  # f̂_t = B(f_t, u + b_t)
    e_fb = np.linalg.norm(b + f_hat, axis=2).astype(np.float32)
    grad, photo = _uncertainty_terms(g_t, g_prev, b, m_b, config)
    U = (config.uncertainty_grad_px * grad + config.uncertainty_photo_px * photo).astype(np.float32)
    # Eq. 12: c_t = m_b · exp(−(e_fb/3)²) · exp(−U_t/5)
    c = m_b * np.exp(-((e_fb / config.fb_scale_px) ** 2)) * np.exp(-U / config.uncertainty_scale_px)
    return FlowResult(
        backward=b,
        forward=f,
        fb_error=e_fb,
        uncertainty=U,
        in_bounds=m_b,
        confidence=np.clip(c, 0.0, 1.0).astype(np.float32),
    )


def detect_cut(flow: FlowResult, config: FlowConfig = FlowConfig()) -> bool:
    """True when the flow should be treated as missing (a scene cut or a flow failure): fewer
    than ``cut_min_confident_frac`` of the pixels have c_t > ``confident_min``."""
    return flow.confident_frac(config.confident_min) < config.cut_min_confident_frac


def align_history(
    H_prev: np.ndarray,  # [C, h, w] latent state of frame t−1
    flow: FlowResult | None,  # full-resolution flow of (t, t−1); None = missing
) -> np.ndarray:
    """Eq. 13 at the feature resolution: H̃_{t−1}(u) = c_t(u) m_b(u) B(H_{t−1}, u + b_t(u)).

    b_t is brought to h×w by ``resize_flow``, c_t by area averaging, and m_b is recomputed from
    the resized flow. Missing flow (None: first frame, a cut) gives zeros: "missing flow zeros
    the warped history" — the global scale memory is the caller's. Returns float32 [C, h, w].
    """
    H_prev = np.asarray(H_prev)
    check_shape(H_prev, "C, h, w", "align_history: H_prev")
    if flow is None:
        return np.zeros(H_prev.shape, dtype=np.float32)
    _, h, w = H_prev.shape
    b = _resize_flow(flow.backward, h, w)  # compute_flow's output: finite, [H, W, 2]
    c = _resize_map(flow.confidence, h, w)
    return (c * in_bounds(b)) * _warp_chw(H_prev, b)


def flow_from_depth(
    depth_t: np.ndarray,  # [H, W] m, z-depth of frame t, 0 = invalid
    K: np.ndarray,  # [3, 3] intrinsics of both frames
    T_cw_prev: np.ndarray,  # [4, 4] world → camera of frame t−1
    T_wc_t: np.ndarray,  # [4, 4] camera → world of frame t
    depth_prev: np.ndarray | None = None,  # [H, W] m, for the occlusion check
    occlusion_rel_tol: float = 0.03,  # |z_proj − z_prev| ≤ tol · z_proj
) -> tuple[np.ndarray, np.ndarray]:
    """True backward flow of a static scene: unproject u with depth_t, move it by
    T_cw_prev @ T_wc_t, project. Returns (b_t [H, W, 2] float32 px, valid [H, W] bool: valid
    depth, in front of and inside frame t−1, and — given depth_prev — not occluded there)."""
    H, W = depth_t.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    z = depth_t.astype(np.float64)
    p = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1)
    T = np.asarray(T_cw_prev, np.float64) @ np.asarray(T_wc_t, np.float64)
    q = p @ T[:3, :3].T + T[:3, 3]
    zq = q[..., 2]
    ok = (depth_t > 0) & (zq > 1e-3)
    zs = np.where(ok, zq, 1.0)
    x = K[0, 0] * q[..., 0] / zs + K[0, 2]
    y = K[1, 1] * q[..., 1] / zs + K[1, 2]
    ok &= (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)
    if depth_prev is not None:
        xi = np.clip(np.rint(x), 0, W - 1).astype(np.int64)
        yi = np.clip(np.rint(y), 0, H - 1).astype(np.int64)
        zp = depth_prev[yi, xi]
        ok &= (zp > 0) & (np.abs(zp - zq) <= occlusion_rel_tol * zq)
    b = np.stack([x - u, y - v], axis=-1)
    return np.where(ok[..., None], b, 0.0).astype(np.float32), ok


# --- evaluation on an RGB-D sequence with poses (regenerates docs/RESULTS.md, "Flow") ---------


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation of two [N] arrays (ties broken by order; N is large here)."""
    ra = np.empty(len(a))
    rb = np.empty(len(b))
    ra[np.argsort(a, kind="stable")] = np.arange(len(a))
    rb[np.argsort(b, kind="stable")] = np.arange(len(b))
    with np.errstate(invalid="ignore", divide="ignore"):  # a constant input gives NaN, not a warning
        return float(np.corrcoef(ra, rb)[0, 1])


def _pearson(a: np.ndarray, b: np.ndarray) -> float:
    with np.errstate(invalid="ignore", divide="ignore"):  # NaN for a constant input (U ≡ 0)
        return float(np.corrcoef(a, b)[0, 1])


def _true_error(seq, t: int, t_prev: int, flow: FlowResult) -> tuple[np.ndarray, np.ndarray]:
    """(true endpoint error of b_t [H, W] px, pixels where it is defined and m_b holds)."""
    b_true, valid = flow_from_depth(
        seq.load_depth(t), seq.camera.K, seq[t_prev].T_cw, seq[t].T_wc, seq.load_depth(t_prev)
    )
    return np.linalg.norm(flow.backward - b_true, axis=2), valid & flow.in_bounds


def evaluate_flow_on_sequence(
    seq,  # ride.data.sequence.Sequence with depth and poses
    pairs: list[tuple[int, int]],  # (t, t_prev) frame indices
    config: FlowConfig = FlowConfig(),
    samples_per_pair: int = 20000,  # pixels per pair for the correlations
) -> dict:
    """Flow accuracy against the true flow from depth and poses (static scene), time per frame,
    and how well U_t and c_t rank the true error. Returns a dict of floats (EPE in px)."""
    rng = np.random.default_rng(0)
    errs, ms, fracs, sample = [], [], [], {"err": [], "U": [], "c": []}
    compute_flow(seq.load_rgb(pairs[0][0]), seq.load_rgb(pairs[0][1]), config)  # warm-up: numba cache load
    for t, t_prev in pairs:
        img_t, img_prev = seq.load_rgb(t), seq.load_rgb(t_prev)
        t0 = time.perf_counter()
        flow = compute_flow(img_t, img_prev, config)
        ms.append(1000.0 * (time.perf_counter() - t0))
        err, m = _true_error(seq, t, t_prev, flow)
        errs.append(err[m])
        fracs.append(flow.confident_frac(config.confident_min))
        idx = np.flatnonzero(m.ravel())
        idx = rng.choice(idx, min(samples_per_pair, len(idx)), replace=False)
        for key, arr in (("err", err), ("U", flow.uncertainty), ("c", flow.confidence)):
            sample[key].append(arr.ravel()[idx])
    e_all = np.concatenate(errs)
    s = {k: np.concatenate(v) for k, v in sample.items()}
    top = s["c"] > np.median(s["c"])
    return {
        "preset": config.preset,
        "compute_scale": config.compute_scale,
        "pairs": len(pairs),
        "epe_median_px": float(np.median(e_all)),
        "epe_mean_px": float(e_all.mean()),
        "ms_per_frame_median": float(np.median(ms)),
        "spearman_U_err": spearman(s["U"], s["err"]),
        "pearson_U_err": _pearson(s["U"], s["err"]),
        "spearman_c_err": spearman(s["c"], s["err"]),
        "epe_mean_top_conf_half_px": float(s["err"][top].mean()),
        "epe_mean_bottom_conf_half_px": float(s["err"][~top].mean()),
        "confident_frac_mean": float(np.mean(fracs)),
    }


def fit_uncertainty_weights(
    seq,
    pairs: list[tuple[int, int]],
    config: FlowConfig = FlowConfig(),
    samples_per_pair: int = 20000,
    max_err_px: float = 10.0,
) -> tuple[float, float]:
    """Least-squares fit through the origin of (k_grad, k_photo) [px] so that U_t predicts the
    true endpoint error (clipped at max_err_px: a few gross failures must not set the scale) on
    in-bounds pixels with a defined true flow. The default weights come from this fit."""
    rng = np.random.default_rng(0)
    X, y = [], []
    for t, t_prev in pairs:
        img_t, img_prev = seq.load_rgb(t), seq.load_rgb(t_prev)
        flow = compute_flow(img_t, img_prev, config)
        err, m = _true_error(seq, t, t_prev, flow)
        grad, photo = _uncertainty_terms(
            *(cv2.cvtColor(i, cv2.COLOR_RGB2GRAY) for i in (img_t, img_prev)), flow.backward, flow.in_bounds, config
        )
        idx = np.flatnonzero(m.ravel())
        idx = rng.choice(idx, min(samples_per_pair, len(idx)), replace=False)
        X.append(np.stack([grad.ravel()[idx], photo.ravel()[idx]], axis=1))
        y.append(np.minimum(err.ravel()[idx], max_err_px))
    coef, *_ = np.linalg.lstsq(np.concatenate(X).astype(np.float64), np.concatenate(y), rcond=None)
    return float(coef[0]), float(coef[1])


def flow_table(
    seq,
    gaps: tuple[int, ...] = (1, 5),
    frames: range = range(10, 211, 20),
    variants: tuple[tuple[str, float], ...] = (
        ("ultrafast", 1.0),
        ("fast", 1.0),
        ("medium", 1.0),
        ("ultrafast", 0.5),
        ("fast", 0.5),
        ("medium", 0.5),
    ),
) -> str:
    """The flow table of docs/RESULTS.md: every (preset, compute_scale) at every gap."""
    lines = [
        "| preset | scale | gap | median EPE px | mean EPE px | ms/frame | Spearman(U, err) | "
        "Spearman(c, err) | mean EPE top-c half / bottom half px | confident share |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---|---:|",
    ]
    for gap in gaps:
        pairs = [(t, t - gap) for t in frames if t - gap >= 0]
        for preset, scale in variants:
            r = evaluate_flow_on_sequence(seq, pairs, FlowConfig(preset=preset, compute_scale=scale))
            lines.append(
                f"| {preset} | {scale:g} | {gap} | {r['epe_median_px']:.3f} | {r['epe_mean_px']:.3f} | "
                f"{r['ms_per_frame_median']:.0f} | {r['spearman_U_err']:.3f} | {r['spearman_c_err']:.3f} | "
                f"{r['epe_mean_top_conf_half_px']:.2f} / {r['epe_mean_bottom_conf_half_px']:.2f} | "
                f"{r['confident_frac_mean']:.3f} |"
            )
    return "\n".join(lines)
