"""Anchor prompt maps and the spatial decoder (Eq. 10): δ_sp = 0.3 tanh q_sp.

Prompts are rasterised at the working resolution of F¹ (stride 4). Each scale-valid anchor
lands in the cell that contains its pixel, cell = ⌊(u + 0.5) · w / W⌋ (the half-pixel
convention of ARCHITECTURE.md §3), and the five channels are

    0  Σ w_i (r_i − α_global)   weighted residual left after the global scale (w = η κ, Eq. 6)
    1  mean η_i of the cell
    2  occupancy (1 where any anchor)
    3  neighbourhood support: 5×5 box mean of the occupancy
    4  the prior-floor mask, area-averaged to the cell

The decoder is top-down over F³ → F² → F¹ with the prompts (average-pooled to each level) and
the normalised log prior; q_sp comes out at stride 4 and is bilinearly upsampled to H×W before
the tanh, so the bound |δ_sp| < 0.3 holds pixelwise.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models.encoder import SeparableConv

N_PROMPTS = 5
SPATIAL_BOUND = 0.3   # Eq. 10
SUPPORT_BOX = 5       # cells of the neighbourhood-support box (20 px at stride 4)


def rasterise(uv: Tensor,        # [B, M, 2] px in the H×W frame
              values: Tensor,    # [B, M, K] per-anchor values
              live: Tensor,      # [B, M] bool, anchors that are drawn
              image_hw: tuple[int, int],
              out_hw: tuple[int, int],
              ) -> tuple[Tensor, Tensor]:
    """Sum each live anchor's values into its cell of an out_hw grid.
    Returns (sums [B, K, h, w], counts [B, 1, h, w])."""
    (H, W), (h, w) = image_hw, out_hw
    B, M, K = values.shape
    live = live & torch.isfinite(uv).all(-1)
    uvf = torch.where(torch.isfinite(uv), uv, 0.0)
    cx = torch.floor((uvf[..., 0] + 0.5) * (w / W)).long().clamp(0, w - 1)
    cy = torch.floor((uvf[..., 1] + 0.5) * (h / H)).long().clamp(0, h - 1)
    idx = (cy * w + cx).unsqueeze(1)                                         # [B, 1, M]
    lv = live.to(values.dtype).unsqueeze(1)                                  # [B, 1, M]
    vals = values.transpose(1, 2) * lv                                       # [B, K, M]
    sums = vals.new_zeros(B, K, h * w).scatter_add(2, idx.expand(B, K, M), vals)
    counts = lv.new_zeros(B, 1, h * w).scatter_add(2, idx, lv)
    return sums.view(B, K, h, w), counts.view(B, 1, h, w)


def anchor_prompts(uv: Tensor,            # [B, M, 2] px
                   r: Tensor,             # [B, M] log residuals (Eq. 4)
                   valid: Tensor,         # [B, M] bool, scale-valid
                   weights: Tensor,       # [B, M] w = η κ (Eq. 6)
                   eta: Tensor,           # [B, M]
                   alpha_global: Tensor,  # [B]
                   floor_mask: Tensor,    # [B, 1, H, W] bool
                   out_hw: tuple[int, int],
                   ) -> Tensor:
    """The five prompt maps of the module docstring, [B, 5, h, w]."""
    H, W = floor_mask.shape[-2:]
    h, w = out_hw
    vals = torch.stack([weights * (r - alpha_global.unsqueeze(-1)), eta], -1)
    sums, counts = rasterise(uv, vals, valid, (H, W), out_hw)
    occ = (counts > 0).to(sums.dtype)
    support = F.avg_pool2d(occ, SUPPORT_BOX, stride=1, padding=SUPPORT_BOX // 2)
    floor = F.adaptive_avg_pool2d(floor_mask.to(sums.dtype), (h, w))
    return torch.cat([sums[:, :1], sums[:, 1:] / counts.clamp_min(1.0), occ, support, floor], 1)


class SpatialDecoder(nn.Module):
    """Eq. 10: prompts + log prior + F¹…F³ → q_sp (stride 4) → bilinear → δ_sp = 0.3 tanh q_sp."""

    def __init__(self, feat_channels: tuple[int, int, int] = (16, 24, 32), widths: tuple[int, int] = (24, 16)):
        super().__init__()
        c1, c2, c3 = feat_channels
        d_hi, d_lo = widths
        self.lat3 = nn.Conv2d(c3 + N_PROMPTS, d_hi, 1)
        self.blk3 = SeparableConv(d_hi, d_hi)
        self.lat2 = nn.Conv2d(d_hi + c2 + N_PROMPTS, d_hi, 1)
        self.blk2 = SeparableConv(d_hi, d_hi)
        self.lat1 = nn.Conv2d(d_hi + c1 + N_PROMPTS + 1, d_lo, 1)
        self.blk1 = SeparableConv(d_lo, d_lo)
        self.out = nn.Conv2d(d_lo, 1, 3, padding=1)

    def forward(self, prompts: Tensor,    # [B, 5, H/4, W/4] anchor_prompts at F¹'s size
                log_prior: Tensor,        # [B, 1, H, W] normalised log P
                feats: tuple[Tensor, Tensor, Tensor],  # F¹, F², F³
                ) -> tuple[Tensor, Tensor]:
        """Returns (q_sp at stride 4 [B, 1, H/4, W/4], δ_sp [B, 1, H, W])."""
        f1, f2, f3 = feats
        p8 = F.avg_pool2d(prompts, 2)
        p16 = F.avg_pool2d(p8, 2)
        lp4 = F.adaptive_avg_pool2d(log_prior, f1.shape[-2:])
        x = self.blk3(torch.relu(self.lat3(torch.cat([f3, p16], 1))))
        x = _up(x, f2)
        x = self.blk2(torch.relu(self.lat2(torch.cat([x, f2, p8], 1))))
        x = _up(x, f1)
        x = self.blk1(torch.relu(self.lat1(torch.cat([x, f1, prompts, lp4], 1))))
        q_low = self.out(x)
        q = F.interpolate(q_low, size=log_prior.shape[-2:], mode="bilinear", align_corners=False)
        return q_low, SPATIAL_BOUND * torch.tanh(q)


def _up(x: Tensor, like: Tensor) -> Tensor:
    """Bilinear (half-pixel centres) to ``like``'s spatial size."""
    return F.interpolate(x, size=like.shape[-2:], mode="bilinear", align_corners=False)
