"""Residual 3x3 conv blocks on a BEV map (not in the paper's CRPlace).

Used after fusion (`bev_encoder_blocks`, like the BEV decoder BEVFusion runs after its fuser) and
on the radar map before fusion (`radar_blocks`, like the 2-D backbone PointPillars runs on its
pseudo-image): they let sparse maps spread to neighbouring cells and learn translation-tolerant
features before the polar resampling of the head."""
from __future__ import annotations

import torch
from torch import nn


class Residual(nn.Module):
    """x -> relu(x + BN(conv(relu(BN(conv(x))))))."""

    def __init__(self, channels: int):
        super().__init__()
        c = channels
        self.body = nn.Sequential(nn.Conv2d(c, c, 3, padding=1, bias=False), nn.BatchNorm2d(c), nn.ReLU(inplace=True),
                                  nn.Conv2d(c, c, 3, padding=1, bias=False), nn.BatchNorm2d(c))

    def forward(self, x):
        return torch.relu(x + self.body(x))


def residual_blocks(channels: int, n: int) -> nn.Sequential:
    """`n` residual blocks of `channels` (an empty Sequential, the identity, for n = 0)."""
    return nn.Sequential(*[Residual(channels) for _ in range(n)])
