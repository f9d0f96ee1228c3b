"""BSF: the background mask keeps dynamic cells out of every attention; shapes; gradients."""
import torch

import models
from models.bsf import BSF, BSFBlock, sine_position_embedding
from models.deform_attn import reference_points

CFG = models.PRESETS["tiny"].replace(bsf_blocks=1, attn_points=3)


def _block_out(block, cam, radar, mask):
    g = cam.shape[-1]
    pos = sine_position_embedding(g, g, cam.shape[1])
    return block(cam, radar, mask, pos, reference_points(g, g))[0]


def _masked_cell_case(seed, cell, last, perturb):
    """A block, camera and radar maps, a mask with `cell` masked, and the `perturb` map ("cam" or
    "radar") changed at that cell by a random vector (not a constant shift: LayerNorm would remove it)."""
    torch.manual_seed(seed)
    c, g = CFG.bev_channels, CFG.grid.size
    block = BSFBlock(c, CFG.attn_heads, CFG.attn_points, last=last).eval()
    cam, radar = torch.randn(1, c, g, g), torch.randn(1, c, g, g)
    mask = torch.ones(1, 1, g, g)
    mask[0, 0, cell[0], cell[1]] = 0
    changed = (cam if perturb == "cam" else radar).clone()
    changed[0, :, cell[0], cell[1]] += 5.0 * torch.randn(c)
    return block, cam, radar, mask, changed


def test_masked_radar_cell_only_reaches_its_conv_neighbourhood():
    block, cam, radar, mask, radar2 = _masked_cell_case(0, (7, 9), last=True, perturb="radar")
    g = CFG.grid.size
    with torch.no_grad():
        diff = (_block_out(block, cam, radar2, mask) - _block_out(block, cam, radar, mask)).abs().amax(1)[0]
        near = torch.zeros(g, g, dtype=torch.bool)
        near[6:9, 8:11] = True  # the 3x3 fusion conv around the cell: its own query changes
        assert diff[~near].max() < 1e-5
        assert diff[near].max() > 1e-3
        # control: without the mask the change spreads through the attention's sampling points
        diff_open = (_block_out(block, cam, radar2, None) - _block_out(block, cam, radar, None)).abs().amax(1)[0]
        assert diff_open[~near].max() > 1e-3


def test_masked_camera_cell_only_reaches_its_conv_neighbourhood():
    """The camera twin of the test above: fails when camera DSA or I2R ignores the mask (a masked
    camera value would then reach other cells' queries through the sampling points)."""
    block, cam, radar, mask, cam2 = _masked_cell_case(3, (4, 11), last=False, perturb="cam")
    c, g = CFG.bev_channels, CFG.grid.size
    pos = sine_position_embedding(g, g, c)
    ref = reference_points(g, g)
    near = torch.zeros(g, g, dtype=torch.bool)
    near[3:6, 10:13] = True
    with torch.no_grad():
        out1, next1 = block(cam, radar, mask, pos, ref)
        out2, next2 = block(cam2, radar, mask, pos, ref)
        diff = (out2 - out1).abs().amax(1)[0]
        assert diff[~near].max() < 1e-5 and diff[near].max() > 1e-3
        # the radar branch (through I2R) never sees the masked camera value, not even at its cell
        torch.testing.assert_close(next2, next1, atol=1e-5, rtol=0)
        open1, onext1 = block(cam, radar, None, pos, ref)
        open2, onext2 = block(cam2, radar, None, pos, ref)
        assert (open2 - open1).abs().amax(1)[0][~near].max() > 1e-3
        assert (onext2 - onext1).abs().max() > 1e-3


def test_all_ones_mask_equals_no_mask():
    torch.manual_seed(1)
    bsf = BSF(CFG.replace(bsf_blocks=2)).eval()
    g, c = CFG.grid.size, CFG.bev_channels
    cam, radar = torch.randn(2, c, g, g), torch.randn(2, c, g, g)
    with torch.no_grad():
        torch.testing.assert_close(bsf(cam, radar, torch.ones(2, 1, g, g)), bsf(cam, radar, None))


def test_shapes_and_gradients():
    torch.manual_seed(2)
    bsf = BSF(CFG.replace(bsf_blocks=2)).train()
    g, c = CFG.grid.size, CFG.bev_channels
    cam = torch.randn(2, c, g, g, requires_grad=True)
    radar = torch.randn(2, c, g, g, requires_grad=True)
    out = bsf(cam, radar, (torch.rand(2, 1, g, g) > 0.2).float())
    assert out.shape == (2, c, g, g)
    out.square().mean().backward()
    assert cam.grad.abs().sum() > 0 and radar.grad.abs().sum() > 0
    assert all(p.grad is not None for p in bsf.parameters())
    assert bsf.blocks[0].radar_next is not None and bsf.blocks[1].radar_next is None


def test_position_embedding_distinguishes_cells():
    pe = sine_position_embedding(6, 6, 8)[0]
    assert pe.shape == (36, 8)
    assert torch.cdist(pe, pe).add(torch.eye(36) * 10).min() > 1e-3  # all cells distinct
