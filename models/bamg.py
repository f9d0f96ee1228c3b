"""Background-Attentive Mask Generation (paper §III-B).

The dynamic radar points are voxelized onto the fused BEV grid; a cell is "dynamic" when at
least one dynamic point falls in it. The background mask M is 0 at cells whose centre lies within
Euclidean distance r (in grid cells) of a dynamic cell's centre and 1 elsewhere (paper eq. 2).
r is learnable (init `cfg.bamg_radius_init` = 0.5 cells, so at init only the dynamic cells
themselves are masked) and kept >= 0 (clamped in the forward pass; the optimiser must not decay it,
see `no_decay_parameters`). The hard threshold has no gradient, so the forward pass uses the hard
mask d > r in training AND at inference, and the gradient reaches r through the soft mask
sigmoid((d - r) / tau) (tau = `cfg.bamg_temperature`): a straight-through estimator,
mask = hard + (soft - soft.detach()). Training therefore sees exactly the mask inference uses.

The distance d from every cell to the nearest dynamic cell is an exact Euclidean distance
transform, computed separably (min over rows, then over columns) with dense [G, G, G] tensors:
O(G^3) per sample, vectorised, independent of the number of dynamic cells.
"""
from __future__ import annotations

import torch
from torch import nn

from .bev_pool import flat_cell_index
from .grid import BEVGrid


def voxelize(xy: torch.Tensor, batch_idx: torch.Tensor, grid: BEVGrid, batch_size: int) -> torch.Tensor:
    """Occupancy [B, G, G] (bool) of points `xy` [Q, 2] (metres) on `grid`; outside points dropped."""
    g = grid.size
    flat = flat_cell_index(xy, batch_idx, grid)
    occ = torch.zeros(batch_size * g * g, dtype=torch.bool, device=xy.device)
    occ[flat[flat >= 0]] = True
    return occ.view(batch_size, g, g)


def distance_to_occupied(occ: torch.Tensor, chunk: int = 4) -> torch.Tensor:
    """Exact Euclidean distance (in cells) from every cell to the nearest occupied cell.

    occ: [B, NX, NY] bool. Returns float [B, NX, NY]; +inf where a sample has no occupied cell.
    d^2(x, y) = min_{y'} [ (y - y')^2 + min_{x' : occ(x', y')} (x - x')^2 ].
    """
    b, nx, ny = occ.shape
    dev = occ.device
    ax = torch.arange(nx, device=dev, dtype=torch.float32)
    ay = torch.arange(ny, device=dev, dtype=torch.float32)
    dx2 = (ax[:, None] - ax[None, :]) ** 2  # [x, x']
    dy2 = (ay[:, None] - ay[None, :]) ** 2  # [y, y']
    out = []
    for s in range(0, b, chunk):
        o = occ[s:s + chunk]
        inf = torch.full((), float("inf"), device=dev)
        # stage 1: per column y', squared distance along x to the nearest occupied cell.
        col = torch.where(o[:, None, :, :], dx2[None, :, :, None], inf)  # [b, x, x', y']
        g = col.amin(dim=2)  # [b, x, y']
        # stage 2: combine along y.
        d2 = (g[:, :, None, :] + dy2[None, None, :, :]).amin(dim=3)  # [b, x, y]
        out.append(d2.sqrt())
    return torch.cat(out) if out else occ.new_zeros(occ.shape, dtype=torch.float32)


class BAMG(nn.Module):
    """Dynamic points -> background mask M [B, 1, G, G] (1 = background, 0 = dynamic)."""

    def __init__(self, cfg):
        super().__init__()
        self.grid = cfg.grid
        self.radius = nn.Parameter(torch.tensor(float(cfg.bamg_radius_init)))
        self.temperature = float(cfg.bamg_temperature)

    def distances(self, xy: torch.Tensor, batch_idx: torch.Tensor, batch_size: int) -> torch.Tensor:
        """[B, G, G] distance (cells) to the nearest dynamic cell (+inf when none)."""
        return distance_to_occupied(voxelize(xy, batch_idx, self.grid, batch_size))

    @property
    def r(self) -> torch.Tensor:
        """The radius actually used (cells), r >= 0."""
        return self.radius.clamp(min=0.0)

    def forward(self, xy: torch.Tensor, batch_idx: torch.Tensor, batch_size: int) -> torch.Tensor:
        d = self.distances(xy, batch_idx, batch_size)[:, None]
        hard = (d > self.r.detach()).to(torch.float32)
        if not (self.training and torch.is_grad_enabled()):
            return hard
        # Clamp +inf to a finite far distance so that sigmoid's gradient stays finite (it is 0).
        # The raw parameter (not the clamped one) keeps a gradient at r = 0.
        soft = torch.sigmoid((d.clamp(max=4.0 * self.grid.size) - self.radius) / self.temperature)
        return hard + (soft - soft.detach())  # value: exactly the hard mask; gradient: the soft mask's
