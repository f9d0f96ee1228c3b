"""Deformable attention equals a naive loop-based reference (explicit bilinear interpolation)."""
import math

import torch

from models.deform_attn import DeformableAttention, deform_attn_core, reference_points


def naive_bilinear(img, lx, ly):
    """img [C, H, W]; (lx, ly) normalised (w, h) location; zero padding, align_corners=False."""
    c, h, w = img.shape
    x, y = lx * w - 0.5, ly * h - 0.5
    x0, y0 = math.floor(x), math.floor(y)
    out = torch.zeros(c, dtype=img.dtype)
    for yy in (y0, y0 + 1):
        for xx in (x0, x0 + 1):
            wt = (1 - abs(x - xx)) * (1 - abs(y - yy))
            if 0 <= xx < w and 0 <= yy < h:
                out += wt * img[:, yy, xx]
    return out


def naive_core(value, locations, weights):
    b, nh, ch, h, w = value.shape
    _, l, _, p, _ = locations.shape
    out = torch.zeros(b, l, nh * ch, dtype=value.dtype)
    for bi in range(b):
        for q in range(l):
            for hd in range(nh):
                acc = torch.zeros(ch, dtype=value.dtype)
                for k in range(p):
                    lx, ly = locations[bi, q, hd, k].tolist()
                    acc += weights[bi, q, hd, k] * naive_bilinear(value[bi, hd], lx, ly)
                out[bi, q, hd * ch:(hd + 1) * ch] = acc
    return out


def test_core_equals_naive_loops():
    g = torch.Generator().manual_seed(0)
    value = torch.randn(2, 2, 3, 5, 6, generator=g, dtype=torch.float64)
    loc = torch.rand(2, 7, 2, 3, 2, generator=g, dtype=torch.float64) * 1.4 - 0.2  # includes outside
    wts = torch.rand(2, 7, 2, 3, generator=g, dtype=torch.float64)
    torch.testing.assert_close(deform_attn_core(value, loc, wts), naive_core(value, loc, wts), atol=1e-10, rtol=0)


def test_reference_points_are_cell_centres():
    ref = reference_points(3, 4)[0]
    assert ref.shape == (12, 2)
    # query index h * W + w -> ((w + .5) / W, (h + .5) / H)
    torch.testing.assert_close(ref[1 * 4 + 2], torch.tensor([2.5 / 4, 1.5 / 3]))


def test_module_equals_naive_composition_with_mask():
    torch.manual_seed(0)
    b, c, h, w, heads, points = 2, 4, 5, 6, 2, 3
    m = DeformableAttention(c, heads, points).double()
    with torch.no_grad():  # non-trivial offsets and weights (the init has zero weight matrices)
        for p in m.parameters():
            p.copy_(torch.randn_like(p) * 0.7)
    value = torch.randn(b, c, h, w, dtype=torch.float64)
    query = torch.randn(b, h * w, c, dtype=torch.float64)
    mask = (torch.rand(b, 1, h, w) > 0.4).double()
    ref = reference_points(h, w, dtype=torch.float64)
    got = m(query, ref, value, mask)

    # naive: every step written out from the module's weights
    v = value.flatten(2).transpose(1, 2) @ m.value_proj.weight.T + m.value_proj.bias
    v = v * mask.flatten(2).transpose(1, 2)
    v = v.transpose(1, 2).reshape(b, heads, c // heads, h, w)
    off = (query @ m.sampling_offsets.weight.T + m.sampling_offsets.bias).view(b, h * w, heads, points, 2)
    loc = ref[:, :, None, None, :] + off / torch.tensor([w, h], dtype=torch.float64)
    logits = (query @ m.attention_weights.weight.T + m.attention_weights.bias).view(b, h * w, heads, points)
    wts = torch.exp(logits) / torch.exp(logits).sum(-1, keepdim=True)
    want = naive_core(v, loc, wts) @ m.output_proj.weight.T + m.output_proj.bias
    torch.testing.assert_close(got, want, atol=1e-9, rtol=0)


def test_masked_cells_do_not_contribute():
    torch.manual_seed(1)
    m = DeformableAttention(8, 2, 4)
    value = torch.randn(1, 8, 6, 6)
    query = torch.randn(1, 36, 8)
    ref = reference_points(6, 6)
    mask = torch.ones(1, 1, 6, 6)
    mask[0, 0, 2, 3] = 0
    out = m(query, ref, value, mask)
    value2 = value.clone()
    value2[0, :, 2, 3] += 100.0
    torch.testing.assert_close(m(query, ref, value2, mask), out)
    assert not torch.allclose(m(query, ref, value2, None), m(query, ref, value, None))  # control: unmasked it matters


def test_gradients_reach_offsets_and_weights():
    torch.manual_seed(2)
    m = DeformableAttention(8, 2, 2)
    value = torch.randn(1, 8, 5, 5)
    out = m(torch.randn(1, 25, 8), reference_points(5, 5), value)
    out.square().sum().backward()
    for name in ("sampling_offsets", "attention_weights", "value_proj", "output_proj"):
        assert getattr(m, name).weight.grad.abs().sum() > 0, name
