"""BEV pooling equals a naive Python scatter (generic pooling and the fused LSS lift + splat)."""
import math

import pytest
import torch

from models.bev_pool import bev_pool, flat_cell_index, lss_pool, lss_pool_index_add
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


def lss_inputs(seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    L, D, h, w, C = 4, 5, 3, 4, 6                 # 2 samples x 2 cameras
    prob = torch.rand(L, D, h, w, generator=g, dtype=dtype).softmax(1).requires_grad_()
    ctx = torch.randn(L, h, w, C, generator=g, dtype=dtype).requires_grad_()
    xyz = (torch.rand(L, D, h, w, 2, generator=g) - 0.5) * 10.0
    cam_b = torch.tensor([0, 0, 1, 1]).view(L, 1, 1, 1)
    valid = torch.rand(L, D, h, w, generator=g) > 0.2        # e.g. the height band
    return prob, ctx, xyz, cam_b, valid, flat_cell_index(xyz, cam_b, GRID, valid)


@pytest.mark.parametrize("pool", [lss_pool, lss_pool_index_add])
def test_lss_pool_equals_naive_outer_product_scatter(pool):
    prob, ctx, xyz, cam_b, valid, index = lss_inputs()
    L, D, h, w = prob.shape
    kw = {"chunk_elements": 2 * L * h * w * ctx.shape[-1]} if pool is lss_pool_index_add else {}
    out = pool(prob, ctx, index, GRID, 2, **kw)   # index_add: 2 depth bins a chunk, uneven last
    feats, pts, bs = [], [], []
    for l in range(L):
        for d in range(D):
            for i in range(h):
                for j in range(w):
                    if valid[l, d, i, j]:
                        feats.append((prob[l, d, i, j] * ctx[l, i, j]).detach())
                        pts.append(xyz[l, d, i, j])
                        bs.append(int(cam_b[l, 0, 0, 0]))
    ref = naive_scatter(torch.stack(feats), torch.stack(pts), torch.tensor(bs), GRID, 2)
    assert out.shape == (2, 6, 8, 8)
    torch.testing.assert_close(out.double().detach(), ref, atol=1e-5, rtol=1e-5)


def test_lss_pool_gradient():
    prob, ctx, xyz, cam_b, valid, index = lss_inputs(seed=1)
    weight = torch.randn(2, 6, 8, 8)
    (lss_pool(prob, ctx, index, GRID, 2) * weight).sum().backward()
    g_prob, g_ctx = prob.grad.clone(), ctx.grad.clone()
    prob.grad = ctx.grad = None
    (lss_pool_index_add(prob, ctx, index, GRID, 2) * weight).sum().backward()
    torch.testing.assert_close(g_prob, prob.grad)
    torch.testing.assert_close(g_ctx, ctx.grad)
    kept = index >= 0                            # valid and inside the grid
    assert not kept[~valid].any() and (~kept[valid]).any()
    assert g_prob[~kept].abs().max() == 0 and g_prob[kept].abs().min() > 0
    # and against finite differences, in float64
    prob, ctx, *_, index = lss_inputs(seed=2, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda p, c: lss_pool(p, c, index, GRID, 2), (prob, ctx), fast_mode=True)
