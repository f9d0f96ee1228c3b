"""BEV pooling ("splat" of Lift-Splat-Shoot) in plain PyTorch.

Points outside the grid go to one extra "dump" row that is cut off at the end, so no boolean
compaction (and no host sync on CUDA) is needed.

- `flat_cell_index`: metres -> flattened (b, ix, iy) cell index (-1 for dropped points).
- `bev_pool`: generic sum pooling of [M, C] point features with `index_add_` (DESIGN §6).
- `lss_pool`: the camera case, lift (depth x context outer product) and splat fused into one
  sparse matrix product: pooled = S @ context, where S[cell, pixel] holds the depth
  probabilities of that pixel's frustum points in that cell. The 6 x 118 x 32 x 88 x 80 frustum
  tensor (640 MB) is never built, and the work is one sort + one sparse matmul.
- `lss_pool_index_add`: the same result by chunked outer products + `index_add_` (reference).

Measured at `paper` size (2 M frustum points x 80 channels, 2 threads, batch 1): CSR 0.085 s,
chunked index_add 0.09 s on an idle machine; with the 2 cores oversubscribed by other jobs the
CSR path stayed at 0.3-0.6 s while index_add_ (a parallel radix sort per chunk) took 2.6-9 s.
"""
from __future__ import annotations

import warnings

import torch

from .grid import BEVGrid

# Elements of one outer-product / gather chunk (2 M floats = 8 MB; small chunks stay in cache).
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


def _csr(crow, col, values, shape):
    with warnings.catch_warnings():       # "sparse CSR support is in beta"
        warnings.simplefilter("ignore")
        return torch.sparse_csr_tensor(crow, col, values, shape, check_invariants=False)


class _SplatCSR(torch.autograd.Function):
    """out[r] = sum_e val[e] * ctx[e // D] over frustum points e with cell[e] = r.

    Entries are pixel-major (e = pixel * D + d). Forward: sort by cell -> CSR S [R, P], S @ ctx.
    Backward: grad ctx = S^T @ grad (S^T is CSR as is: each pixel has D consecutive entries),
    grad val[e] = <grad[cell[e]], ctx[e // D]> by chunked gathers.
    """

    @staticmethod
    def forward(fctx, val, ctx, cell, rows: int, depth_bins: int):
        P, C = ctx.shape
        itype = cell.dtype
        with torch.autocast(device_type=val.device.type, enabled=False):
            srt, perm = torch.sort(cell)
            crow = torch.searchsorted(srt, torch.arange(rows + 1, device=val.device, dtype=itype),
                                      out_int32=itype == torch.int32)
            S = _csr(crow, (perm // depth_bins).to(itype), val[perm], (rows, P))
            out = S @ ctx
        fctx.save_for_backward(val, ctx, cell)
        fctx.rows, fctx.depth_bins = rows, depth_bins
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(fctx, grad):
        val, ctx, cell = fctx.saved_tensors
        D, (P, C) = fctx.depth_bins, ctx.shape
        grad = grad.to(val.dtype).contiguous()
        g_val = g_ctx = None
        with torch.autocast(device_type=val.device.type, enabled=False):
            if fctx.needs_input_grad[1]:
                crow = torch.arange(0, P * D + 1, D, device=val.device, dtype=cell.dtype)
                g_ctx = _csr(crow, cell, val, (P, fctx.rows)) @ grad
            if fctx.needs_input_grad[0]:
                g_val = torch.empty_like(val)
                step = max(1, CHUNK_ELEMENTS // (D * C))
                for p0 in range(0, P, step):
                    p1 = min(P, p0 + step)
                    g = grad.index_select(0, cell[p0 * D: p1 * D]).view(p1 - p0, D, C)
                    g_val[p0 * D: p1 * D] = torch.bmm(g, ctx[p0:p1].unsqueeze(-1)).view(-1)
        return g_val, g_ctx, None, None, None


def lss_pool(depth_prob: torch.Tensor, context: torch.Tensor, flat_index: torch.Tensor, grid: BEVGrid,
             batch_size: int) -> torch.Tensor:
    """Lift (outer product of depth distribution and context) and splat (sum pooling), fused.

    depth_prob: [L, D, h, w] depth distribution of each of the L = B * N images.
    context:    [L, h, w, C] context features (channels last).
    flat_index: [L, D, h, w] long, output of `flat_cell_index` (-1 = dropped).
    Returns [B, C, NX, NY] (float32, or float64 for float64 inputs) = sum over frustum points of
    depth_prob * context in each cell, as a channels-last view (convs take it as is;
    `.contiguous()` where a plain layout is needed). Differentiable in depth_prob and context.
    """
    L, D, h, w = depth_prob.shape
    C = context.shape[-1]
    n = grid.size
    dump = batch_size * n * n
    dtype = torch.promote_types(depth_prob.dtype, torch.float32)
    # pixel-major entries: e = ((l * h + i) * w + j) * D + d (free when the index was built in
    # that memory order, as CameraStream.frustum_cells does)
    cell = flat_index.permute(0, 2, 3, 1).reshape(-1)
    # int32 keys sort about 2x faster, and CSR takes int32 indices
    cell = cell.to(torch.int32 if L * D * h * w < 2**31 and dump < 2**31 else torch.long, copy=True)
    cell.masked_fill_(cell < 0, dump)
    val = depth_prob.permute(0, 2, 3, 1).reshape(-1).to(dtype)
    ctx = context.reshape(L * h * w, C).to(dtype)
    out = _SplatCSR.apply(val, ctx, cell, dump + 1, D)
    return _unflatten(out, batch_size, n)


def lss_pool_index_add(depth_prob: torch.Tensor, context: torch.Tensor, flat_index: torch.Tensor,
                       grid: BEVGrid, batch_size: int, chunk_elements: int = CHUNK_ELEMENTS) -> torch.Tensor:
    """`lss_pool` by outer products of a few depth bins at a time + `index_add_` (reference).

    Each chunk is freed after its `index_add_`; autograd keeps only depth_prob and context.
    """
    L, D, h, w = depth_prob.shape
    C = context.shape[-1]
    n = grid.size
    dump = batch_size * n * n
    index = _to_dump(flat_index, dump).transpose(0, 1).contiguous()   # [D, L, h, w]
    prob = depth_prob.transpose(0, 1).contiguous()                     # [D, L, h, w]
    context = context.contiguous()
    acc = context.new_zeros(dump + 1, C, dtype=torch.promote_types(context.dtype, torch.float32))
    step = max(1, chunk_elements // max(1, L * h * w * C))
    for d0 in range(0, D, step):
        d1 = min(D, d0 + step)
        src = prob[d0:d1].unsqueeze(-1) * context                     # [d, L, h, w, C]
        acc.index_add_(0, index[d0:d1].reshape(-1), src.reshape(-1, C).to(acc.dtype))
    return _unflatten(acc, batch_size, n)
