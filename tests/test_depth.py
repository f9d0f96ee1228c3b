"""Depth targets (BEVDepth min-pool + one-hot) and the depth loss."""
import math

import pytest
import torch

from models.config import preset
from models.depth import depth_loss, depth_targets
from models.errors import ModelError

CFG = preset("tiny")   # stride 8, dbound (1, 57, 7) -> D = 8 bins [1,8), [8,15), ..., [50,57)


def example_depth():
    """[1, 1, 16, 24]: 2 x 3 feature cells of 8 x 8 pixels."""
    d = torch.zeros(1, 1, 16, 24)
    d[0, 0, 1, 2], d[0, 0, 5, 7], d[0, 0, 0, 0] = 10.0, 5.0, 0.0     # cell (0,0): min 5 -> bin 0
    # cell (0,1): no depth
    d[0, 0, 3, 17], d[0, 0, 6, 20] = 60.0, 30.0                        # cell (0,2): min 30 -> bin 4
    d[0, 0, 9, 1] = 70.0                                               # cell (1,0): 70 m, outside
    d[0, 0, 12, 12], d[0, 0, 15, 8] = 21.9, 22.5                       # cell (1,1): 21.9 -> bin 2
    d[0, 0, 8, 16], d[0, 0, 9, 17] = 0.5, 40.0                         # cell (1,2): min 0.5 < 1 m -> none
    return d


def test_depth_targets_hand_example():
    t = depth_targets(example_depth(), CFG)
    assert t.shape == (1, 2, 3, 8)
    expected = torch.zeros(1, 2, 3, 8)
    expected[0, 0, 0, 0] = 1       # 5 m
    expected[0, 0, 2, 4] = 1       # floor((30 - 1) / 7) = 4
    expected[0, 1, 1, 2] = 1       # floor((21.9 - 1) / 7) = 2
    assert torch.equal(t, expected)


def test_depth_targets_bad_size():
    with pytest.raises(ModelError, match="feature stride"):
        depth_targets(torch.zeros(1, 1, 12, 24), CFG)


def test_depth_loss_counts_only_pixels_with_depth():
    torch.manual_seed(0)
    depth = example_depth()
    logits = torch.randn(1, 8, 2, 3, requires_grad=True)
    loss = depth_loss(logits, depth, CFG)
    # by hand: BCE of softmax over the 3 pixels with a target, summed over bins, mean, x3
    p = logits.detach().softmax(1)
    total = 0.0
    for (i, j, k) in [(0, 0, 0), (0, 2, 4), (1, 1, 2)]:
        for b in range(8):
            q = p[0, b, i, j].item()
            total += -math.log(q) if b == k else -math.log(1 - q)
    assert loss.item() == pytest.approx(3.0 * total / 3, rel=1e-5)
    loss.backward()
    g = logits.grad[0].abs().sum(0)
    assert (g[[0, 0, 1], [0, 2, 1]] > 0).all()
    assert g[0, 1] == 0 and g[1, 0] == 0 and g[1, 2] == 0     # no depth / outside / too near
    # changing logits at pixels without depth leaves the loss unchanged
    other = logits.detach().clone()
    other[0, :, 0, 1] += torch.randn(8) * 5
    other[0, :, 1, 0] += torch.randn(8) * 5
    assert depth_loss(other, depth, CFG).item() == pytest.approx(loss.item(), rel=1e-6)
    other[0, :, 1, 1] += torch.randn(8) * 5
    assert depth_loss(other, depth, CFG).item() != pytest.approx(loss.item(), rel=1e-6)


def test_depth_loss_without_depth_is_zero():
    logits = torch.randn(2, 8, 2, 3, requires_grad=True)
    loss = depth_loss(logits, torch.zeros(1, 2, 16, 24), CFG)
    assert loss.item() == 0
    loss.backward()
    assert logits.grad.abs().sum() == 0
