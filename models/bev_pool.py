"""BEV pooling ("splat" of Lift-Splat-Shoot) in plain PyTorch.

Points are summed into BEV cells with `index_add_` on one flattened (b, ix, iy) index
(DESIGN §6: about 12x faster on CPU than LSS's cumsum trick). Points outside the grid go to one
extra "dump" row that is cut off at the end, so no boolean compaction (and no host sync on CUDA)
is needed.

- `flat_cell_index`: metres -> flattened cell index (dump row for points outside).
- `bev_pool`: generic sum pooling of [M, C] features (radar pillars, tests, ...).
- `lss_pool`: the camera case, fusing the LSS outer product (depth x context) with the pooling
  in chunks of depth bins, so the 6 x 118 x 32 x 88 x 80 frustum tensor never exists whole.
"""
from __future__ import annotations

import torch

from .grid import BEVGrid

# Elements of one outer-product chunk in `lss_pool` (2 M floats = 8 MB): small chunks stay in
# cache between the product and the `index_add_`. Measured at `paper` size (2 M frustum points
# x 80 channels, 2 threads): one depth bin per chunk 0.09 s, 64 MB chunks 0.4 s; a CSR sparse
# matmul (sort by cell + `S @ context`) was no faster (0.085 s) and needs a custom backward.
CHUNK_ELEMENTS = 1 << 21


def flat_cell_index(xy: torch.Tensor, batch_idx: torch.Tensor, grid: BEVGrid,
                    valid: torch.Tensor | None = None) -> torch.Tensor:
    """Flattened index (b * NX + ix) * NY + iy of points `xy` [..., 2] (metres, LiDAR frame).

    `batch_idx` broadcasts against `xy[..., 0]`. Points outside the grid, or where `valid` is
    False, get -1 (`lss_pool` sends them to its dump row).
    """
    ix, iy, inside = grid.cell_index(xy)
    if valid is not None:
        inside = inside & valid
    n = grid.size
    flat = (batch_idx.long() * n + ix) * n + iy
    return torch.where(inside, flat, torch.full_like(flat, -1))


def _to_dump(flat: torch.Tensor, dump: int) -> torch.Tensor:
    return flat.masked_fill(flat < 0, dump)


def _unflatten(acc: torch.Tensor, batch_size: int, n: int) -> torch.Tensor:
    """[B * NX * NY + 1, C] accumulator -> [B, C, NX, NY] view, channels last in memory
    (drops the dump row; no copy)."""
    c = acc.shape[1]
    return acc[: batch_size * n * n].view(batch_size, n, n, c).permute(0, 3, 1, 2)


def bev_pool(feats: torch.Tensor, coords: torch.Tensor, batch_idx: torch.Tensor, grid: BEVGrid,
             batch_size: int) -> torch.Tensor:
    """Sum-pool point features into the BEV grid.

    feats:     [M, C] point features.
    coords:    [M, 2] float x, y in metres (LiDAR frame), or [M, 2] long (ix, iy) cell indices.
    batch_idx: [M] sample index of each point.
    Returns [B, C, NX, NY]; points outside the grid (or with batch index outside [0, B)) are dropped.
    """
    n = grid.size
    if coords.is_floating_point():
        ix, iy, inside = grid.cell_index(coords)
    else:
        ix, iy = coords[:, 0].long(), coords[:, 1].long()
        inside = (ix >= 0) & (ix < n) & (iy >= 0) & (iy < n)
    b = batch_idx.long()
    inside = inside & (b >= 0) & (b < batch_size)
    dump = batch_size * n * n
    flat = torch.where(inside, (b * n + ix) * n + iy, torch.full_like(ix, dump))
    acc = feats.new_zeros(dump + 1, feats.shape[1])
    acc.index_add_(0, flat, feats)
    return _unflatten(acc, batch_size, n).contiguous()


def lss_pool(depth_prob: torch.Tensor, context: torch.Tensor, flat_index: torch.Tensor, grid: BEVGrid,
             batch_size: int, chunk_elements: int = CHUNK_ELEMENTS) -> torch.Tensor:
    """Lift (outer product of depth distribution and context) and splat (sum pooling), fused.

    depth_prob: [L, D, h, w] depth distribution of each of the L = B * N images.
    context:    [L, h, w, C] context features (channels last).
    flat_index: [L, D, h, w] long, output of `flat_cell_index` (-1 = dropped).
    Returns [B, C, NX, NY] = sum over frustum points of depth_prob * context in each cell, as a
    channels-last view (convs take it as is; `.contiguous()` if a plain layout is needed).

    The outer product is built `chunk_elements` at a time over the depth axis, and each chunk is
    freed after its `index_add_`; autograd keeps only depth_prob and context, so the peak memory
    is one chunk also in training.
    """
    L, D, h, w = depth_prob.shape
    C = context.shape[-1]
    n = grid.size
    dump = batch_size * n * n
    # depth axis first, so each chunk's index is a contiguous slice (one 2 M-element copy here
    # instead of one per chunk)
    index = _to_dump(flat_index, dump).transpose(0, 1).contiguous()   # [D, L, h, w]
    prob = depth_prob.transpose(0, 1)                                  # [D, L, h, w] view
    acc = context.new_zeros(dump + 1, C, dtype=torch.float32)
    step = max(1, chunk_elements // max(1, L * h * w * C))
    for d0 in range(0, D, step):
        d1 = min(D, d0 + step)
        src = prob[d0:d1].unsqueeze(-1) * context                     # [d, L, h, w, C]
        acc.index_add_(0, index[d0:d1].reshape(-1), src.reshape(-1, C).float())
    return _unflatten(acc, batch_size, n)
