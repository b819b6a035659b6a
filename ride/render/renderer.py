"""CPU rasteriser for 3D Gaussian Splatting maps (numba, tile-binned, front-to-back).

The rules are the INRIA 3DGS ones, stated so that they do not depend on tiling:

- A Gaussian is culled when its camera-frame depth is ≤ ``near_m``.
- Its 2D covariance is the EWA projection J W Σ Wᵀ Jᵀ (the Jacobian evaluated at the centre,
  clamped to 1.3× the field of view as INRIA does) plus ``dilation_px2`` on the diagonal.
- At a pixel centre at offset d from the projected mean, p = ½ dᵀ Σ₂⁻¹ d,
  α = min(α_max, o · exp(−p)). The Gaussian contributes only where p ≤ ½ · sigma_cutoff²
  (its 3σ ellipse; INRIA uses a 3σ square for tile assignment, which makes the footprint depend
  on the tiling) and α ≥ α_min = 1/255.
- Compositing is front to back by camera depth (ties by index); a pixel stops before the
  Gaussian that would bring its transmittance below ``T_min`` = 1e-4.
- Colour is SH (degree ≤ 3) at the viewing direction, +0.5, clamped at 0.
- Depth is the expected depth Σ wᵢ zᵢ / Σ wᵢ with wᵢ = αᵢ Tᵢ and zᵢ the centre's z-depth;
  0 where nothing was hit. alpha = Σ wᵢ = 1 − T.

``render_reference`` in ``ride.render.reference`` implements the same rules pixel by pixel in
numpy and is used only by the parity tests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from ride.errors import ConfigError
from ride.render.gaussians import GaussianMap
from ride.render.sh import sh_colour
from ride.validation import validate_K, validate_pose


@dataclass(frozen=True, slots=True, kw_only=True)
class RenderConfig:
    near_m: float = 0.2  # Gaussians at z ≤ near are culled (INRIA: 0.2)
    tile_px: int = 16  # tile edge; lists are built per tile
    alpha_min: float = 1.0 / 255.0  # contributions below this are skipped
    alpha_max: float = 0.99  # per-Gaussian alpha clamp
    T_min: float = 1e-4  # stop compositing a pixel below this transmittance
    dilation_px2: float = 0.3  # low-pass filter added to the 2D covariance diagonal (px²)
    sigma_cutoff: float = 3.0  # footprint radius in standard deviations
    fov_clamp: float = 1.3  # Jacobian evaluated at centres clamped to 1.3× the FOV

    def __post_init__(self) -> None:
        if self.near_m <= 0:
            raise ConfigError(f"render.near_m must be > 0, got {self.near_m}")
        if not 4 <= self.tile_px <= 64:
            raise ConfigError(f"render.tile_px must be in [4, 64], got {self.tile_px}")
        if not 0 < self.alpha_min < self.alpha_max <= 1:
            raise ConfigError(
                f"render alpha bounds need 0 < alpha_min < alpha_max ≤ 1, got {self.alpha_min}, {self.alpha_max}"
            )
        if not 0 < self.T_min < 1:
            raise ConfigError(f"render.T_min must be in (0, 1), got {self.T_min}")
        if self.dilation_px2 < 0 or self.sigma_cutoff <= 0 or self.fov_clamp <= 0:
            raise ConfigError("render.dilation_px2 must be ≥ 0, sigma_cutoff and fov_clamp > 0")


@dataclass(frozen=True, slots=True)
class RenderOutput:
    rgb: np.ndarray  # [H, W, 3] float32 in [0, 1] (background where uncovered)
    depth: np.ndarray  # [H, W] float32 metres, expected depth, 0 where nothing was hit
    alpha: np.ndarray  # [H, W] float32 accumulated opacity in [0, 1]
    n_visible: int  # Gaussians that survived culling and touched the image


@nb.njit(cache=True, parallel=True, fastmath=True, nogil=True)
def _project(
    means,
    cov3d,
    opac,
    sh,
    R,
    t,
    campos,
    fx,
    fy,
    cx,
    cy,
    W,
    H,
    near,
    dilation,
    cutoff,
    fov_clamp,
    alpha_min,
    out_geo,
    out_rgb,
    out_box,
):
    """Per-Gaussian projection. out_geo [N, 6] = (u, v, z, conic a, b, c); out_rgb [N, 3];
    out_box [N, 4] = pixel bbox (x0, y0, x1, y1) inclusive, x1 < x0 when culled; also
    the p threshold is stored in out_geo's opacity-aware slot via out_rgb? no: see out_geo."""
    n = means.shape[0]
    lim_x = fov_clamp * (0.5 * W / fx)
    lim_y = fov_clamp * (0.5 * H / fy)
    for i in nb.prange(n):
        out_box[i, 0] = 1
        out_box[i, 2] = 0
        mx, my, mz = means[i, 0], means[i, 1], means[i, 2]
        x = R[0, 0] * mx + R[0, 1] * my + R[0, 2] * mz + t[0]
        y = R[1, 0] * mx + R[1, 1] * my + R[1, 2] * mz + t[1]
        z = R[2, 0] * mx + R[2, 1] * my + R[2, 2] * mz + t[2]
        o = opac[i]
        if z <= near or o < alpha_min:
            continue
        inv_z = 1.0 / z
        tx = min(lim_x, max(-lim_x, x * inv_z)) * z
        ty = min(lim_y, max(-lim_y, y * inv_z)) * z
        # J (2x3) = [[fx/z, 0, -fx tx/z²], [0, fy/z, -fy ty/z²]]; M = J R (2x3)
        j00, j02 = fx * inv_z, -fx * tx * inv_z * inv_z
        j11, j12 = fy * inv_z, -fy * ty * inv_z * inv_z
        m00 = j00 * R[0, 0] + j02 * R[2, 0]
        m01 = j00 * R[0, 1] + j02 * R[2, 1]
        m02 = j00 * R[0, 2] + j02 * R[2, 2]
        m10 = j11 * R[1, 0] + j12 * R[2, 0]
        m11 = j11 * R[1, 1] + j12 * R[2, 1]
        m12 = j11 * R[1, 2] + j12 * R[2, 2]
        s00, s01, s02 = cov3d[i, 0], cov3d[i, 1], cov3d[i, 2]
        s11, s12, s22 = cov3d[i, 3], cov3d[i, 4], cov3d[i, 5]
        # rows of M Σ
        a0 = m00 * s00 + m01 * s01 + m02 * s02
        a1 = m00 * s01 + m01 * s11 + m02 * s12
        a2 = m00 * s02 + m01 * s12 + m02 * s22
        b0 = m10 * s00 + m11 * s01 + m12 * s02
        b1 = m10 * s01 + m11 * s11 + m12 * s12
        b2 = m10 * s02 + m11 * s12 + m12 * s22
        ca = a0 * m00 + a1 * m01 + a2 * m02 + dilation
        cb = a0 * m10 + a1 * m11 + a2 * m12
        cc = b0 * m10 + b1 * m11 + b2 * m12 + dilation
        det = ca * cc - cb * cb
        if det <= 0.0:
            continue
        u = fx * x * inv_z + cx
        v = fy * y * inv_z + cy
        # Opacity-aware footprint: beyond p = ln(o/alpha_min) alpha < alpha_min anyway, so the
        # box around that ellipse loses nothing and is much smaller for faint Gaussians.
        pmax = min(0.5 * cutoff * cutoff, math.log(o / alpha_min))
        ex = math.sqrt(2.0 * pmax * ca) + 1e-3
        ey = math.sqrt(2.0 * pmax * cc) + 1e-3
        x0 = max(0, int(math.ceil(u - ex)))
        x1 = min(W - 1, int(math.floor(u + ex)))
        y0 = max(0, int(math.ceil(v - ey)))
        y1 = min(H - 1, int(math.floor(v + ey)))
        if x1 < x0 or y1 < y0:
            continue
        out_box[i, 0], out_box[i, 1], out_box[i, 2], out_box[i, 3] = x0, y0, x1, y1
        inv_det = 1.0 / det
        out_geo[i, 0], out_geo[i, 1], out_geo[i, 2] = u, v, z
        out_geo[i, 3], out_geo[i, 4], out_geo[i, 5] = cc * inv_det, -cb * inv_det, ca * inv_det
        dx, dy, dz = mx - campos[0], my - campos[1], mz - campos[2]
        nrm = 1.0 / math.sqrt(dx * dx + dy * dy + dz * dz + 1e-30)
        for c in range(3):
            out_rgb[i, c] = max(0.0, sh_colour(sh[i], dx * nrm, dy * nrm, dz * nrm, c) + 0.5)


@nb.njit(cache=True, nogil=True)
def _depth_order(vis, depth):
    """Indices ``vis`` sorted by ``depth`` (all > 0), stable: an LSD radix sort on the float32
    bit patterns (positive IEEE floats order like their bits), 3 passes of 11 bits."""
    n = vis.shape[0]
    keys = np.empty(n, np.uint32)
    for k in range(n):
        keys[k] = np.uint32(np.float32(depth[vis[k]]).view(np.uint32))
    idx = vis.astype(np.int32)
    tmp_k = np.empty_like(keys)
    tmp_i = np.empty_like(idx)
    for shift in (0, 11, 22):
        count = np.zeros(2049, np.int64)
        for k in range(n):
            count[((keys[k] >> shift) & 2047) + 1] += 1
        for b in range(2048):
            count[b + 1] += count[b]
        for k in range(n):
            d = (keys[k] >> shift) & 2047
            j = count[d]
            tmp_k[j] = keys[k]
            tmp_i[j] = idx[k]
            count[d] = j + 1
        keys, tmp_k = tmp_k, keys
        idx, tmp_i = tmp_i, idx
    return idx


_BIN_CHUNKS = 8  # binning runs over this many slices of the depth order in parallel


@nb.njit(cache=True, parallel=True, nogil=True)
def _bin(order, box, tile, n_tx, n_ty):
    """Tile lists from depth-ordered visible Gaussians. Returns (offsets [n_tiles+1], ids).

    The order is cut into slices binned in parallel; within a tile, slice c's entries are placed
    before slice c+1's, so every list stays in depth order."""
    n = order.shape[0]
    n_tiles = n_tx * n_ty
    step = (n + _BIN_CHUNKS - 1) // _BIN_CHUNKS
    counts = np.zeros((_BIN_CHUNKS, n_tiles), np.int64)
    for c in nb.prange(_BIN_CHUNKS):
        for k in range(c * step, min(n, (c + 1) * step)):
            i = order[k]
            for ty in range(box[i, 1] // tile, box[i, 3] // tile + 1):
                for tx in range(box[i, 0] // tile, box[i, 2] // tile + 1):
                    counts[c, ty * n_tx + tx] += 1
    offsets = np.empty(n_tiles + 1, np.int64)
    fill = np.empty((_BIN_CHUNKS, n_tiles), np.int64)
    acc = 0
    for j in range(n_tiles):
        offsets[j] = acc
        for c in range(_BIN_CHUNKS):
            fill[c, j] = acc
            acc += counts[c, j]
    offsets[n_tiles] = acc
    ids = np.empty(acc, np.int32)
    for c in nb.prange(_BIN_CHUNKS):
        for k in range(c * step, min(n, (c + 1) * step)):
            i = order[k]
            for ty in range(box[i, 1] // tile, box[i, 3] // tile + 1):
                for tx in range(box[i, 0] // tile, box[i, 2] // tile + 1):
                    j = ty * n_tx + tx
                    ids[fill[c, j]] = i
                    fill[c, j] += 1
    return offsets, ids


@nb.njit(cache=True, parallel=True, fastmath=True, nogil=True)
def _rasterise(
    offsets,
    ids,
    geo,
    rgb,
    box,
    opac,
    tile,
    n_tx,
    n_ty,
    W,
    H,
    cutoff,
    alpha_min,
    alpha_max,
    T_min,
    out_rgb,
    out_depth,
    out_T,
):
    # float32 throughout the per-pixel loop (expf instead of exp, half the bandwidth); the
    # per-Gaussian values are cast once per tile entry.
    n_tiles = n_tx * n_ty
    pcut = np.float32(0.5 * cutoff * cutoff)
    a_min, a_max, t_min = np.float32(alpha_min), np.float32(alpha_max), np.float32(T_min)
    one, half = np.float32(1.0), np.float32(0.5)
    for ti in nb.prange(n_tiles):
        tx0 = (ti % n_tx) * tile
        ty0 = (ti // n_tx) * tile
        tw = min(tile, W - tx0)
        th = min(tile, H - ty0)
        T = np.ones((th, tw), np.float32)
        C = np.zeros((3, th, tw), np.float32)
        D = np.zeros((th, tw), np.float32)
        n_left = th * tw
        for k in range(offsets[ti], offsets[ti + 1]):
            i = ids[k]
            x0 = max(box[i, 0], tx0) - tx0
            x1 = min(box[i, 2], tx0 + tw - 1) - tx0
            y0 = max(box[i, 1], ty0) - ty0
            y1 = min(box[i, 3], ty0 + th - 1) - ty0
            u = np.float32(geo[i, 0] - tx0)  # centre relative to the tile origin
            v = np.float32(geo[i, 1] - ty0)
            z = np.float32(geo[i, 2])
            ca, cb, cc = np.float32(geo[i, 3]), np.float32(geo[i, 4]), np.float32(geo[i, 5])
            o = opac[i]
            r, g, b = rgb[i, 0], rgb[i, 1], rgb[i, 2]
            for py in range(y0, y1 + 1):
                dy = np.float32(py) - v
                hy = half * cc * dy * dy
                by = cb * dy
                for px in range(x0, x1 + 1):
                    t_old = T[py, px]
                    if t_old < t_min:
                        continue  # saturated pixel (T is set to 0 when it stops)
                    dx = np.float32(px) - u
                    p = half * ca * dx * dx + hy + by * dx
                    if p > pcut:
                        continue
                    a = min(a_max, o * math.exp(-p))
                    if a < a_min:
                        continue
                    t_new = t_old * (one - a)
                    if t_new < t_min:
                        T[py, px] = -t_old  # stopped; the sign keeps its final transmittance
                        n_left -= 1
                        continue
                    w = a * t_old
                    C[0, py, px] += w * r
                    C[1, py, px] += w * g
                    C[2, py, px] += w * b
                    D[py, px] += w * z
                    T[py, px] = t_new
            if n_left == 0:
                break  # per-tile early termination: every pixel is saturated
        for py in range(th):
            for px in range(tw):
                out_rgb[ty0 + py, tx0 + px, 0] = C[0, py, px]
                out_rgb[ty0 + py, tx0 + px, 1] = C[1, py, px]
                out_rgb[ty0 + py, tx0 + px, 2] = C[2, py, px]
                out_depth[ty0 + py, tx0 + px] = D[py, px]
                out_T[ty0 + py, tx0 + px] = abs(T[py, px])


def render(
    gmap: GaussianMap,
    T_cw: np.ndarray,  # [4, 4] world → camera
    K: np.ndarray,  # [3, 3] intrinsics for width × height
    width: int,
    height: int,
    *,
    background: tuple[float, float, float] = (0.0, 0.0, 0.0),
    config: RenderConfig = RenderConfig(),
) -> RenderOutput:
    """Render RGB, expected depth (m) and alpha of a 3DGS map at ``T_cw`` on the CPU."""
    T_cw = validate_pose(T_cw, "T_cw")
    K = validate_K(K, width, height)
    n = len(gmap)
    R = np.ascontiguousarray(T_cw[:3, :3])
    t = np.ascontiguousarray(T_cw[:3, 3])
    campos = -R.T @ t
    geo = np.empty((n, 6), np.float64)
    col = np.empty((n, 3), np.float32)
    box = np.empty((n, 4), np.int32)
    _project(
        gmap.means,
        gmap.cov3d,
        gmap.opacities,
        gmap.sh,
        R,
        t,
        campos,
        K[0, 0],
        K[1, 1],
        K[0, 2],
        K[1, 2],
        width,
        height,
        config.near_m,
        config.dilation_px2,
        config.sigma_cutoff,
        config.fov_clamp,
        config.alpha_min,
        geo,
        col,
        box,
    )
    vis = np.flatnonzero(box[:, 2] >= box[:, 0])
    # Front to back; a stable sort keeps index order among equal depths (the reference's rule).
    order = _depth_order(vis, geo[:, 2])
    tile = config.tile_px
    n_tx, n_ty = -(-width // tile), -(-height // tile)
    offsets, ids = _bin(order, box, tile, n_tx, n_ty)
    rgb = np.empty((height, width, 3), np.float32)
    depth = np.empty((height, width), np.float32)
    T = np.empty((height, width), np.float32)
    _rasterise(
        offsets,
        ids,
        geo,
        col,
        box,
        gmap.opacities,
        tile,
        n_tx,
        n_ty,
        width,
        height,
        config.sigma_cutoff,
        config.alpha_min,
        config.alpha_max,
        config.T_min,
        rgb,
        depth,
        T,
    )
    alpha = 1.0 - T
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(alpha > 1e-6, depth / np.maximum(alpha, 1e-12), 0.0).astype(np.float32)
    rgb += T[..., None] * np.asarray(background, np.float32)
    return RenderOutput(np.clip(rgb, 0.0, 1.0), depth, alpha.astype(np.float32), int(vis.size))
