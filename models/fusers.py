"""BEVFusion's ConvFuser for the baselines: concatenate the BEV maps, 3x3 conv + BN + ReLU."""
from __future__ import annotations

import torch
from torch import nn


class ConvFuser(nn.Module):
    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.fuse = nn.Sequential(nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=False),
                                  nn.BatchNorm2d(out_channels), nn.ReLU(inplace=True))

    def forward(self, *maps: torch.Tensor) -> torch.Tensor:
        return self.fuse(torch.cat(maps, dim=1))
