"""Bidirectional Spatial Fusion (paper §III-C): N blocks of deformable attention + conv fusion.

One block, with camera map F_C, radar map F_R and background mask M (values are multiplied by M
before sampling, so dynamic cells are never attended to; M = None means all ones):
  1. DSA on the camera queries:   c = LN(F_C + DefAttn(F_C + pos, p, M * F_C))
     DSA on the radar queries:    r = LN(F_R + DefAttn(F_R + pos, p, M * F_R))
  2. R2I (camera queries, radar values):  c' = LN(c + DefAttn(c + pos, p, M * r))
     I2R (radar queries, camera values):  r' = LN(r + DefAttn(r + pos, p, M * c))
  3. F_out = H(c' (+) r'), H = 3x3 conv + BN + ReLU on the concatenated maps;
     the radar input of the next block is Linear(r'), its camera input is F_out (the last
     block has no such Linear).
`pos` is a fixed sine embedding of the cell's BEV coordinates (DETR style); `p` is the cell's own
position (reference point).
"""
from __future__ import annotations

import math

import torch
from torch import nn

from .deform_attn import DeformableAttention, reference_points


def sine_position_embedding(h: int, w: int, dim: int, temperature: float = 10000.0) -> torch.Tensor:
    """[1, H * W, dim] sine/cosine embedding of normalised (h, w) cell coordinates."""
    per_axis = dim // 2
    n_freq = max(per_axis // 2, 1)
    freqs = temperature ** (-torch.arange(n_freq, dtype=torch.float32) / n_freq)
    ref = reference_points(h, w)[0] * (2.0 * math.pi)  # [HW, 2] (w, h)
    parts = []
    for axis in (1, 0):  # h first, then w
        ang = ref[:, axis:axis + 1] * freqs[None]
        parts += [ang.sin(), ang.cos()]
    emb = torch.cat(parts, dim=-1)
    if emb.shape[1] < dim:
        emb = torch.cat([emb, emb.new_zeros(emb.shape[0], dim - emb.shape[1])], dim=-1)
    return emb[None, :, :dim]


def _tokens(x: torch.Tensor) -> torch.Tensor:
    return x.flatten(2).transpose(1, 2)


def _map(t: torch.Tensor, h: int, w: int) -> torch.Tensor:
    return t.transpose(1, 2).reshape(t.shape[0], t.shape[2], h, w)


class BSFBlock(nn.Module):
    def __init__(self, dim: int, heads: int, points: int, last: bool = False):
        super().__init__()
        self.cam_self = DeformableAttention(dim, heads, points)
        self.radar_self = DeformableAttention(dim, heads, points)
        self.r2i = DeformableAttention(dim, heads, points)
        self.i2r = DeformableAttention(dim, heads, points)
        self.norms = nn.ModuleList(nn.LayerNorm(dim) for _ in range(4))
        self.fuse = nn.Sequential(nn.Conv2d(2 * dim, dim, 3, padding=1, bias=False), nn.BatchNorm2d(dim), nn.ReLU(inplace=True))
        self.radar_next = None if last else nn.Linear(dim, dim)  # the last block has no next radar input

    def forward(self, cam, radar, mask, pos, ref):
        """cam, radar: [B, C, H, W]; mask: [B, 1, H, W] or None. Returns (F_out, next radar map)."""
        _, _, h, w = cam.shape
        qc, qr = _tokens(cam), _tokens(radar)
        c = self.norms[0](qc + self.cam_self(qc + pos, ref, cam, mask))
        r = self.norms[1](qr + self.radar_self(qr + pos, ref, radar, mask))
        c_map, r_map = _map(c, h, w), _map(r, h, w)
        c2 = self.norms[2](c + self.r2i(c + pos, ref, r_map, mask))
        r2 = self.norms[3](r + self.i2r(r + pos, ref, c_map, mask))
        out = self.fuse(torch.cat([_map(c2, h, w), _map(r2, h, w)], dim=1))
        return out, (None if self.radar_next is None else _map(self.radar_next(r2), h, w))


class BSF(nn.Module):
    """Camera map, radar map, mask -> fused BEV [B, C, H, W] (output of the last block)."""

    def __init__(self, cfg):
        super().__init__()
        g = cfg.grid.size
        n = cfg.bsf_blocks
        self.blocks = nn.ModuleList(BSFBlock(cfg.bev_channels, cfg.attn_heads, cfg.attn_points, last=i == n - 1) for i in range(n))
        self.register_buffer("pos", sine_position_embedding(g, g, cfg.bev_channels), persistent=False)
        self.register_buffer("ref", reference_points(g, g), persistent=False)

    def forward(self, cam: torch.Tensor, radar: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        out = cam
        for block in self.blocks:
            out, radar = block(out, radar, mask, self.pos, self.ref)
        return out
