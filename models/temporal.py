"""Flow-guided temporal correction (Eq. 13–14): align H_{t−1}, ConvGRU, heads, δ_tmp.

``align_history`` is the torch twin of ``ride.flow.align_history`` (tested on random cases):
b_t is area-averaged to h×w and its vectors scaled by (w/W, h/H), c_t is area-averaged, m_b is
recomputed from the resized flow, and H_{t−1} is sampled bilinearly at u + b_t(u) with zero
padding per tap (``grid_sample(align_corners=True, padding_mode="zeros")``; with
align_corners=True pixel index x maps to the normalised coordinate 2x/(w−1) − 1, the exact
pixel-centre convention of ``ride.flow.warp``).

The proposal is bounded before upsampling, v = g · 0.3 tanh q_tmp at stride 8, and the
"guided" upsampling U is a learned convex 2× upsampling (RAFT-style: softmax weights over the
3×3 low-res neighbourhood, predicted from H_t) to stride 4, then bilinear to H×W. Both are
convex combinations, so |δ_tmp| ≤ max |v| < 0.3 holds pixelwise.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models.spatial import N_PROMPTS

TEMPORAL_BOUND = 0.3   # Eq. 14
UPSAMPLE = 2           # learned convex upsampling factor (stride 8 → 4)


def resize_flow(flow: Tensor, out_hw: tuple[int, int]) -> Tensor:
    """[B, 2, H, W] px → [B, 2, h, w] px of h×w: area average (integer factors), vectors scaled."""
    H, W = flow.shape[-2:]
    h, w = out_hw
    b = F.adaptive_avg_pool2d(flow, (h, w))
    return b * torch.tensor([w / W, h / H], dtype=flow.dtype, device=flow.device).view(1, 2, 1, 1)


def warp(x_prev: Tensor,  # [B, C, h, w] map of frame t−1
         flow: Tensor,    # [B, 2, h, w] px, b_t at this resolution
         ) -> Tensor:
    """The operator B: bilinear samples of x_prev at u + flow(u), zero outside (per tap)."""
    B, _, h, w = x_prev.shape
    ys = torch.arange(h, dtype=flow.dtype, device=flow.device).view(1, h, 1)
    xs = torch.arange(w, dtype=flow.dtype, device=flow.device).view(1, 1, w)
    gx = 2.0 * (xs + flow[:, 0]) / max(w - 1, 1) - 1.0
    gy = 2.0 * (ys + flow[:, 1]) / max(h - 1, 1) - 1.0
    grid = torch.stack([gx, gy], -1)                                          # [B, h, w, 2]
    return F.grid_sample(x_prev, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


def in_bounds(flow: Tensor) -> Tensor:
    """m_b [B, 1, h, w] bool: u + flow(u) inside the pixel-centre hull [0, w−1] × [0, h−1]."""
    h, w = flow.shape[-2:]
    x = torch.arange(w, dtype=flow.dtype, device=flow.device).view(1, 1, w) + flow[:, 0]
    y = torch.arange(h, dtype=flow.dtype, device=flow.device).view(1, h, 1) + flow[:, 1]
    return ((x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)).unsqueeze(1)


def align_history(hidden: Tensor,      # [B, C, h, w] H_{t−1}
                  backward: Tensor,    # [B, 2, H, W] px, b_t at full resolution
                  confidence: Tensor,  # [B, 1, H, W] c_t in [0, 1]
                  ) -> Tensor:
    """Eq. 13: H̃_{t−1}(u) = c_t(u) m_b(u) B(H_{t−1}, u + b_t(u)) at h×w. Returns [B, C, h, w]."""
    hw = hidden.shape[-2:]
    b = resize_flow(backward, hw)
    c = F.adaptive_avg_pool2d(confidence, hw)
    return c * in_bounds(b).to(hidden.dtype) * warp(hidden, b)


def convex_upsample(x: Tensor,      # [B, 1, h, w]
                    logits: Tensor,  # [B, 9·s², h, w]
                    s: int = UPSAMPLE) -> Tensor:
    """s× upsampling where each fine pixel is a softmax-weighted mean of its coarse pixel's 3×3
    neighbourhood (replicate padding). Returns [B, 1, s·h, s·w]."""
    B, _, h, w = x.shape
    mask = torch.softmax(logits.view(B, 1, 9, s, s, h, w), dim=2)
    nb = F.unfold(F.pad(x, (1, 1, 1, 1), mode="replicate"), 3).view(B, 1, 9, 1, 1, h, w)
    up = (mask * nb).sum(2)                                                   # [B, 1, s, s, h, w]
    return up.permute(0, 1, 4, 2, 5, 3).reshape(B, 1, s * h, s * w)


class FlowInputs(NamedTuple):
    """Current-to-previous flow of frame t at full resolution."""
    backward: Tensor    # [B, 2, H, W] px, b_t
    confidence: Tensor  # [B, 1, H, W] c_t in [0, 1] (Eq. 12); 0 for a sample whose flow is missing
    in_bounds: Tensor   # [B, 1, H, W] bool, m_b


class TemporalOutput(NamedTuple):
    delta_tmp: Tensor   # [B, 1, H, W] Eq. 14
    hidden: Tensor      # [B, C, h, w] H_t
    aligned: Tensor     # [B, C, h, w] H̃_{t−1} (Eq. 13)
    gate: Tensor        # [B, 1, h, w] g_t in [0, 1]
    q_tmp: Tensor       # [B, 1, h, w] proposal logits


class ConvGRU(nn.Module):
    """Convolutional GRU cell, 3×3 gates."""

    def __init__(self, c_in: int, c_hidden: int):
        super().__init__()
        self.gates = nn.Conv2d(c_in + c_hidden, 2 * c_hidden, 3, padding=1)
        self.cand = nn.Conv2d(c_in + c_hidden, c_hidden, 3, padding=1)

    def forward(self, x: Tensor, h: Tensor) -> Tensor:
        z, r = torch.sigmoid(self.gates(torch.cat([x, h], 1))).chunk(2, 1)
        h_new = torch.tanh(self.cand(torch.cat([x, r * h], 1)))
        return (1.0 - z) * h + z * h_new


class TemporalModule(nn.Module):
    """Eq. 13–14 at stride 8. GRU inputs: F², log P, anchor prompts, α_global, q_sp, c_t, m_b."""

    def __init__(self, feat_channels: int = 24, n_prompts: int = N_PROMPTS, hidden: int = 16):
        super().__init__()
        self.hidden = hidden
        self.gru = ConvGRU(feat_channels + 1 + n_prompts + 1 + 1 + 2, hidden)
        self.heads = nn.Conv2d(hidden, 2, 3, padding=1)                       # q_tmp, gate logit
        self.up_mask = nn.Conv2d(hidden, 9 * UPSAMPLE ** 2, 3, padding=1)

    def forward(self, hidden_prev: Tensor,     # [B, C, h, w] H_{t−1} (state)
                has_prev: Tensor,             # [B] bool (state)
                flow: FlowInputs | None,      # None = missing flow: the warped history is zero
                f2: Tensor,                   # [B, c2, h, w] F²
                log_prior: Tensor,            # [B, 1, h, w] normalised log P at h×w
                prompts: Tensor,              # [B, 5, h, w] anchor prompts at h×w
                alpha_global: Tensor,         # [B]
                q_sp: Tensor,                 # [B, 1, h, w] spatial logits at h×w
                out_hw: tuple[int, int],      # (H, W) of δ_tmp
                ) -> TemporalOutput:
        B, _, h, w = hidden_prev.shape
        if flow is None:
            aligned = torch.zeros_like(hidden_prev)
            cues = hidden_prev.new_zeros(B, 2, h, w)
        else:
            aligned = align_history(hidden_prev, flow.backward, flow.confidence)
            cues = torch.cat([F.adaptive_avg_pool2d(flow.confidence, (h, w)),
                              F.adaptive_avg_pool2d(flow.in_bounds.to(f2.dtype), (h, w))], 1)
        aligned = aligned * has_prev.to(aligned.dtype).view(B, 1, 1, 1)
        a = alpha_global.view(B, 1, 1, 1).expand(B, 1, h, w)
        x = torch.cat([f2, log_prior, prompts, a, q_sp, cues], 1)
        hidden = self.gru(x, aligned)
        q_tmp, g_logit = self.heads(hidden).chunk(2, 1)
        gate = torch.sigmoid(g_logit)
        v = gate * TEMPORAL_BOUND * torch.tanh(q_tmp)                          # Eq. 14, before U
        v4 = convex_upsample(v, self.up_mask(hidden))
        delta = F.interpolate(v4, size=out_hw, mode="bilinear", align_corners=False)
        return TemporalOutput(delta, hidden, aligned, gate, q_tmp)
