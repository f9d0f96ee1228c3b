"""BEV pooling equals a naive Python scatter (generic pooling and the fused LSS lift + splat)."""
import math

import torch

from models.bev_pool import bev_pool, flat_cell_index, lss_pool
from models.grid import BEVGrid

GRID = BEVGrid(half_range=4.0, cell=1.0)   # 8 x 8


def naive_scatter(feats, xy, batch_idx, grid, batch_size):
    n = grid.size
    out = torch.zeros(batch_size, feats.shape[1], n, n, dtype=torch.float64)
    for f, (x, y), b in zip(feats.tolist(), xy.tolist(), batch_idx.tolist()):
        ix = math.floor((x + grid.half_range) / grid.cell)
        iy = math.floor((y + grid.half_range) / grid.cell)
        if 0 <= ix < n and 0 <= iy < n and 0 <= b < batch_size:
            out[b, :, ix, iy] += torch.tensor(f, dtype=torch.float64)
    return out


def random_points(m, batch_size, seed):
    g = torch.Generator().manual_seed(seed)
    xy = (torch.rand(m, 2, generator=g) - 0.5) * 11.0          # some outside +-4 m
    b = torch.randint(0, batch_size, (m,), generator=g)
    feats = torch.randn(m, 5, generator=g)
    return feats, xy, b


def test_bev_pool_equals_naive_scatter():
    feats, xy, b = random_points(300, 3, seed=0)
    out = bev_pool(feats, xy, b, GRID, batch_size=3)
    ref = naive_scatter(feats, xy, b, GRID, 3)
    assert out.shape == (3, 5, 8, 8)
    assert ref.abs().sum() > 0 and (ref == 0).any()
    torch.testing.assert_close(out.double(), ref, atol=1e-5, rtol=1e-5)


def test_bev_pool_cell_indices_and_bad_batch_dropped():
    feats, xy, b = random_points(200, 2, seed=1)
    ix, iy, _ = GRID.cell_index(xy)
    by_index = bev_pool(feats, torch.stack([ix, iy], 1), b, GRID, batch_size=2)
    torch.testing.assert_close(by_index, bev_pool(feats, xy, b, GRID, batch_size=2))
    # a sample index outside [0, B) is dropped, not written elsewhere
    b_bad = b.clone()
    b_bad[:50] = 2
    ref = naive_scatter(feats, xy, b_bad, GRID, 2)
    torch.testing.assert_close(bev_pool(feats, xy, b_bad, GRID, batch_size=2).double(), ref, atol=1e-5, rtol=1e-5)


def test_bev_pool_layout_is_b_c_ix_iy():
    # one point at x = 2.5, y = -3.5 -> ix = floor(6.5) = 6, iy = floor(0.5) = 0
    out = bev_pool(torch.tensor([[1.0, 2.0]]), torch.tensor([[2.5, -3.5]]), torch.tensor([1]), GRID, 2)
    assert out[1, :, 6, 0].tolist() == [1.0, 2.0]
    assert out.sum().item() == 3.0


def test_lss_pool_equals_naive_outer_product_scatter():
    torch.manual_seed(0)
    L, D, h, w, C, B = 4, 5, 3, 4, 6, 2            # 2 samples x 2 cameras
    prob = torch.rand(L, D, h, w).softmax(1).requires_grad_()
    ctx = torch.randn(L, h, w, C, requires_grad=True)
    xyz = (torch.rand(L, D, h, w, 2) - 0.5) * 10.0
    cam_b = torch.tensor([0, 0, 1, 1]).view(L, 1, 1, 1)
    valid = torch.rand(L, D, h, w) > 0.2            # e.g. the height band
    index = flat_cell_index(xyz, cam_b, GRID, valid)
    # chunk of 2 depth bins (uneven last chunk) against the naive loop
    out = lss_pool(prob, ctx, index, GRID, B, chunk_elements=2 * L * h * w * C)
    feats, pts, bs = [], [], []
    for l in range(L):
        for d in range(D):
            for i in range(h):
                for j in range(w):
                    if valid[l, d, i, j]:
                        feats.append((prob[l, d, i, j] * ctx[l, i, j]).detach())
                        pts.append(xyz[l, d, i, j])
                        bs.append(int(cam_b[l, 0, 0, 0]))
    ref = naive_scatter(torch.stack(feats), torch.stack(pts), torch.tensor(bs), GRID, B)
    torch.testing.assert_close(out.double().detach(), ref, atol=1e-5, rtol=1e-5)
    # the gradient equals that of the unchunked dense version
    weight = torch.randn_like(out)
    (out * weight).sum().backward()
    g_prob, g_ctx = prob.grad.clone(), ctx.grad.clone()
    prob.grad = ctx.grad = None
    dense = lss_pool(prob, ctx, index, GRID, B, chunk_elements=10**9)
    (dense * weight).sum().backward()
    torch.testing.assert_close(g_prob, prob.grad)
    torch.testing.assert_close(g_ctx, ctx.grad)
    assert g_prob[~valid].abs().max() == 0            # dropped points get no gradient
