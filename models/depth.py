"""Depth supervision of the camera stream (BEVDepth, DESIGN §6).

Sparse LiDAR depth at model resolution is min-pooled to the feature stride (zeros = no depth are
ignored), one-hot encoded into the D depth bins (a depth outside [lo, hi) gives no target), and
the softmax depth distribution is trained with binary cross-entropy on the pixels that have a
target, times `cfg.depth_loss_weight` (3.0).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from .config import ModelConfig
from .errors import ModelError


def depth_bin_index(depth: torch.Tensor, cfg: ModelConfig) -> torch.Tensor:
    """Bin k of depth d: floor((d - lo) / step); -1 for depths outside [lo, hi) (and for 0)."""
    lo, _, step = cfg.dbound
    k = torch.floor((depth - lo) / step).long()
    inside = (k >= 0) & (k < cfg.depth_bins)
    return torch.where(inside, k, torch.full_like(k, -1))


def depth_targets(depth_maps: torch.Tensor, cfg: ModelConfig) -> torch.Tensor:
    """[B, N, H, W] sparse depth (metres, 0 = none) -> [B*N, h, w, D] one-hot float targets.

    Each stride x stride block keeps its nearest non-zero depth (as BEVDepth: the minimum is
    taken first, then a depth outside the bins leaves the pixel without a target).
    """
    s = cfg.feature_stride
    B, N, H, W = depth_maps.shape
    if H % s or W % s:
        raise ModelError(f"depth map {H}x{W} is not a multiple of the feature stride {s}")
    d = depth_maps.reshape(B * N, H // s, s, W // s, s).float()
    d = torch.where(d > 0, d, torch.full_like(d, float("inf"))).amin(dim=(2, 4))   # [L, h, w]
    k = depth_bin_index(torch.where(torch.isinf(d), torch.zeros_like(d), d), cfg)
    onehot = F.one_hot(k.clamp(min=0), cfg.depth_bins).to(d.dtype)
    return onehot * (k >= 0).unsqueeze(-1).to(d.dtype)


def depth_loss(depth_logits: torch.Tensor, depth_maps: torch.Tensor, cfg: ModelConfig) -> torch.Tensor:
    """BCE between softmax(depth_logits) [B*N, D, h, w] and the targets of `depth_maps`.

    Summed over bins and averaged over the pixels that have a target (BEVDepth), times
    `cfg.depth_loss_weight`; 0 (with a gradient path) when no pixel has depth.
    """
    target = depth_targets(depth_maps, cfg)                              # [L, h, w, D]
    fg = (target.amax(-1) > 0).to(target.dtype)                          # [L, h, w]
    # binary_cross_entropy refuses autocast; the loss is computed in float32 anyway.
    with torch.autocast(device_type=depth_logits.device.type, enabled=False):
        prob = depth_logits.float().permute(0, 2, 3, 1).softmax(-1)      # [L, h, w, D]
        bce = F.binary_cross_entropy(prob, target, reduction="none").sum(-1)
    loss = (bce * fg).sum() / fg.sum().clamp(min=1)
    return cfg.depth_loss_weight * loss
