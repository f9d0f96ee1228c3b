"""Radar stream (paper §III-A): PillarFeatureNet over the static radar points -> F_R.

Each static point gets its 8 features (`RADAR_FEATURES`) plus its offset from the centre of its
pillar and from the mean of the points in its pillar (PointPillars' augmentation), goes through
linear-BN-ReLU, and the pillar keeps the per-channel maximum over its points. Pillars are the
cells of `cfg.grid` (0.8 m x 0.8 m, z collapsed in the paper), so the scattered pseudo-image is
already on the fused grid; a 1x1 conv ("linear transformation") maps it to `cfg.bev_channels`,
giving F_R the shape of F_C. Dynamic points never enter here (they feed BAMG only).
Not in the paper: `radar_blocks` residual 3x3 blocks on that map (models/blocks.py), the 2-D
backbone PointPillars runs on its pseudo-image, so each cell sees its neighbours' pillars.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .bev_pool import flat_cell_index
from .blocks import residual_blocks
from .grid import BEVGrid

POINT_FEATURES_EXTRA = 4  # (dx, dy) to the pillar centre, (dx, dy) to the pillar's point mean


def decorate_points(points: torch.Tensor, flat: torch.Tensor, n_pillars: int, grid: BEVGrid) -> torch.Tensor:
    """[P, F + 4]: features, offset from the pillar centre, offset from the pillar's point mean."""
    xy = points[:, :2]
    g = grid.size
    cell = flat % (g * g)
    centre = torch.stack([cell // g, cell % g], dim=1).to(xy.dtype) * grid.cell + (0.5 * grid.cell - grid.half_range)
    sums = xy.new_zeros(n_pillars, 2).index_add_(0, flat, xy)
    counts = xy.new_zeros(n_pillars).index_add_(0, flat, torch.ones_like(xy[:, 0]))
    mean = sums[flat] / counts[flat, None]
    return torch.cat([points, xy - centre, xy - mean], dim=1)


class RadarStream(nn.Module):
    """Static radar points -> F_R [B, bev_channels, G, G] on `cfg.grid`."""

    def __init__(self, cfg):
        super().__init__()
        self.grid = cfg.grid
        self.linear = nn.Linear(cfg.radar_features + POINT_FEATURES_EXTRA, cfg.pillar_channels, bias=False)
        self.norm = nn.BatchNorm1d(cfg.pillar_channels)
        self.project = nn.Conv2d(cfg.pillar_channels, cfg.bev_channels, kernel_size=1)
        self.blocks = residual_blocks(cfg.bev_channels, cfg.radar_blocks)

    def forward(self, points: torch.Tensor, batch_idx: torch.Tensor, batch_size: int) -> torch.Tensor:
        g = self.grid.size
        n_pillars = batch_size * g * g
        c = self.linear.out_features
        flat = flat_cell_index(points[:, :2], batch_idx, self.grid)  # pillar id, -1 outside
        inside = flat >= 0
        points, flat = points[inside], flat[inside]
        x = self.linear(decorate_points(points, flat, n_pillars, self.grid))
        # BatchNorm needs two values per channel to form batch statistics; with fewer points
        # (an empty scene) fall back to the running statistics.
        use_batch_stats = self.training and x.shape[0] > 1
        x = F.relu(F.batch_norm(x, self.norm.running_mean, self.norm.running_var, self.norm.weight, self.norm.bias,
                                use_batch_stats, self.norm.momentum, self.norm.eps))
        # Max over the points of each pillar; features are >= 0 after ReLU, so zero-initialised
        # pillars (including empty ones) are correct with include_self.
        pillars = x.new_zeros(n_pillars, c).scatter_reduce(0, flat[:, None].expand(-1, c), x, reduce="amax")
        bev = pillars.view(batch_size, g, g, c).permute(0, 3, 1, 2).contiguous()
        return self.blocks(self.project(bev))
