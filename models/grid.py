"""The BEV grid shared by every stream, BAMG and the descriptor head.

Convention (used everywhere in the project):
- points are in the LIDAR_TOP frame of the sample's key frame (z up; on the nuScenes car the
  LiDAR's x axis points to the right and y forward, as its calibration says — nothing here assumes
  which way the car faces);
- a BEV tensor is `[B, C, NX, NY]`, element `[b, c, ix, iy]` covers
  x in [-R + ix * cell, -R + (ix + 1) * cell) and y in [-R + iy * cell, -R + (iy + 1) * cell),
  with R = `half_range` (51.2 m in the paper). The ego (LiDAR origin) sits at the grid centre.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class BEVGrid:
    half_range: float = 51.2
    cell: float = 0.8

    @property
    def size(self) -> int:
        """Cells per side (128 for ±51.2 m at 0.8 m)."""
        return int(round(2 * self.half_range / self.cell))

    def cell_index(self, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(ix, iy, inside) for points `xy` [..., 2]; `inside` marks points within the grid."""
        ij = torch.floor((xy + self.half_range) / self.cell).long()
        ix, iy = ij[..., 0], ij[..., 1]
        inside = (ix >= 0) & (ix < self.size) & (iy >= 0) & (iy < self.size)
        return ix, iy, inside
