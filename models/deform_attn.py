"""Deformable attention (Deformable DETR's multi-scale deformable attention with one level).

For every query, linear layers predict per head `points` sampling offsets (in cells) around the
query's reference point and their softmaxed weights; the projected values are sampled there
bilinearly (`grid_sample`, zero padding, align_corners=False) and summed with those weights; an
output projection mixes the heads. For the masked variants of BSF the value map is multiplied by
the background mask before sampling, so dynamic cells contribute nothing.

Conventions: a value map is [B, C, H, W] (for BEV: H = NX, W = NY); the flattened query index is
h * W + w; reference points and sampling locations are normalised (w, h) in [0, 1], where the
centre of cell (h, w) is ((w + 0.5) / W, (h + 0.5) / H).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def reference_points(h: int, w: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """[1, H * W, 2] normalised (w, h) cell centres in query order."""
    ys = (torch.arange(h, device=device, dtype=dtype) + 0.5) / h
    xs = (torch.arange(w, device=device, dtype=dtype) + 0.5) / w
    hh, ww = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([ww.reshape(-1), hh.reshape(-1)], dim=-1)[None]


def deform_attn_core(value: torch.Tensor, locations: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Weighted bilinear sampling.

    value: [B, heads, Ch, H, W]; locations: [B, L, heads, P, 2] normalised (w, h);
    weights: [B, L, heads, P]. Returns [B, L, heads * Ch].
    """
    b, nh, ch, h, w = value.shape
    _, l, _, p, _ = locations.shape
    grid = (2.0 * locations - 1.0).permute(0, 2, 1, 3, 4).reshape(b * nh, l, p, 2)
    sampled = F.grid_sample(value.reshape(b * nh, ch, h, w), grid, mode="bilinear",
                            padding_mode="zeros", align_corners=False)  # [B*nh, Ch, L, P]
    wts = weights.permute(0, 2, 1, 3).reshape(b * nh, 1, l, p)
    out = (sampled * wts).sum(-1)  # [B*nh, Ch, L]
    return out.view(b, nh * ch, l).transpose(1, 2)


class DeformableAttention(nn.Module):
    """Single-level deformable attention: query [B, L, C] attends to a value map [B, C, H, W]."""

    def __init__(self, dim: int, heads: int, points: int):
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} must be divisible by heads {heads}")
        self.dim, self.heads, self.points = dim, heads, points
        self.sampling_offsets = nn.Linear(dim, heads * points * 2)
        self.attention_weights = nn.Linear(dim, heads * points)
        self.value_proj = nn.Linear(dim, dim)
        self.output_proj = nn.Linear(dim, dim)
        self.reset_parameters()

    def reset_parameters(self):
        # Deformable DETR init: zero offset weights, biases on a ring of directions per head
        # (point k at k+1 cells), uniform attention, xavier projections.
        nn.init.zeros_(self.sampling_offsets.weight)
        theta = torch.arange(self.heads, dtype=torch.float32) * (2.0 * math.pi / self.heads)
        dirs = torch.stack([theta.cos(), theta.sin()], -1)
        dirs = dirs / dirs.abs().max(-1, keepdim=True)[0]
        bias = dirs[:, None, :] * torch.arange(1, self.points + 1, dtype=torch.float32)[None, :, None]
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(bias.reshape(-1))
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        for lin in (self.value_proj, self.output_proj):
            nn.init.xavier_uniform_(lin.weight)
            nn.init.zeros_(lin.bias)

    def sampling(self, query: torch.Tensor, reference: torch.Tensor, hw: tuple[int, int]):
        """(locations [B, L, heads, P, 2] normalised (w, h), weights [B, L, heads, P])."""
        b, l, _ = query.shape
        h, w = hw
        off = self.sampling_offsets(query).view(b, l, self.heads, self.points, 2)
        locations = reference[:, :, None, None, :] + off / off.new_tensor((w, h))
        weights = self.attention_weights(query).view(b, l, self.heads, self.points).softmax(-1)
        return locations, weights

    def forward(self, query: torch.Tensor, reference: torch.Tensor, value: torch.Tensor,
                value_mask: torch.Tensor | None = None) -> torch.Tensor:
        """query [B, L, C]; reference [B or 1, L, 2]; value [B, C, H, W]; value_mask [B, 1, H, W] or None."""
        b, c, h, w = value.shape
        v = self.value_proj(value.flatten(2).transpose(1, 2))  # [B, HW, C]
        if value_mask is not None:
            v = v * value_mask.flatten(2).transpose(1, 2)
        v = v.transpose(1, 2).reshape(b, self.heads, c // self.heads, h, w)
        locations, weights = self.sampling(query, reference.expand(b, -1, -1), (h, w))
        return self.output_proj(deform_attn_core(v, locations, weights))
