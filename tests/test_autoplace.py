"""AutoPlace (variant autoplace): the radar image by hand, shapes, the sequence, NO rotation invariance."""
import math

import pytest
import torch

import models
from models.autoplace import AutoPlace, VGGEncoder, radar_image, spatial_size
from models.errors import ModelError

TINY = models.config_for("autoplace", "tiny")   # 2 m/px over +-100 m: 100 x 100 image, T = 2


def _points(xy_rcs):
    p = torch.zeros(len(xy_rcs), len(models.RADAR_FEATURES))
    for i, (x, y, r) in enumerate(xy_rcs):
        p[i, 0], p[i, 1], p[i, 4] = x, y, r
    return p


def test_radar_image_by_hand():
    cfg = models.config_for("autoplace", "tiny")      # cell 2 m, half range 100 m
    pts = _points([(0.5, 0.5, -5.0), (1.5, 1.0, 5.0), (-99.0, 99.9, 15.0), (150.0, 0.0, 99.0), (10.0, -20.0, 0.0)])
    b = torch.tensor([0, 0, 0, 0, 1])
    img = radar_image(pts, b, 2, cfg)
    assert img.shape == (2, 1, 100, 100)
    # sample 0: rcs -5, 5, 15 inside (150 m is outside and not part of the min-max) -> 0, 0.5, 1
    # points 0 and 1 share pixel (50, 50): the larger value stays
    assert img[0, 0, 50, 50] == pytest.approx(0.5)
    assert img[0, 0, 0, 99] == pytest.approx(1.0)
    assert int((img[0] > 0).sum()) == 2
    # sample 1: one point, all RCS equal -> 0; occupancy draws it as 1
    assert img[1].sum() == 0
    occ = radar_image(pts, b, 2, cfg.replace(radar_image_value="occupancy"))
    assert occ[1, 0, 55, 40] == 1 and int(occ.sum()) == 3  # (50, 50) holds two points


def test_paper_shapes_9216():
    cfg = models.config_for("autoplace", "paper")
    assert spatial_size(cfg) == 6 and models.PRESETS["paper"].radar_image_cell == 1.0
    assert AutoPlace(cfg.replace(sequence_length=1)).dim == 256 * 6 * 6 == 9216
    # a 200 x 200 image really gives 6 x 6 after the VGG blocks and the extra pool
    assert VGGEncoder((2, 2, 2, 3))(torch.zeros(1, 1, 200, 200)).shape == (1, 3, 6, 6)


@pytest.mark.parametrize("steps", [1, 2, 3])
def test_forward_backward_and_dims(steps):
    torch.manual_seed(0)
    net = models.build_model("autoplace", TINY, sequence_length=steps).train()
    batch = models.example_batch(net.config, batch_size=2)
    out = net(batch)
    d = out["descriptor"]
    dim = net.config.lstm_hidden if steps > 1 else 8 * 3 * 3
    assert d.shape == (2, dim) == (2, net.descriptor_dim)
    torch.testing.assert_close(d.norm(dim=1), torch.ones(2))
    assert out["yaw_signature"] is None and out["bev"] is None and out["depth"] is None
    (d[0] - d[1]).square().sum().backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing, missing


def _with_history(batch, points, index, steps):
    batch.history_points, batch.history_index, batch.history_steps = points, index, steps
    return batch


def test_history_is_used_and_the_first_frame_rule_holds():
    torch.manual_seed(0)
    net = models.build_model("autoplace", TINY, sequence_length=3).eval()
    b = models.example_batch(net.config, batch_size=2, seed=1)
    with torch.no_grad():
        alone = net(b)["descriptor"]
        # history = the current frame twice: the same as no history (a scene's first frame)
        idx = torch.cat([b.radar_batch * 2, b.radar_batch * 2 + 1])
        same = net(_with_history(models.example_batch(net.config, 2, seed=1), torch.cat([b.radar_points] * 2), idx, 2))
        torch.testing.assert_close(same["descriptor"], alone)
        # other previous frames change the descriptor
        o = models.example_batch(net.config, batch_size=4, seed=7)
        other = net(_with_history(models.example_batch(net.config, 2, seed=1), o.radar_points, o.radar_batch, 2))
        # (an untrained LSTM forgets much: the change is small, but far above float noise)
        assert (other["descriptor"] - alone).abs().max() > 1e-5
        with pytest.raises(ModelError, match="previous frames"):
            net(_with_history(models.example_batch(net.config, 2, seed=1), o.radar_points, o.radar_batch, 1))


def test_not_rotation_invariant():
    """AutoPlace's descriptor changes when the ego turns (unlike the DFT head of vDiSCO/CRPlace).

    Conv biases are zeroed so that the untrained net's output comes from the points, not from
    the constant response to empty pixels (which would hide any input dependence)."""
    torch.manual_seed(0)
    net = models.build_model("autoplace", TINY, sequence_length=1).eval()
    for m in net.modules():
        if isinstance(m, torch.nn.Conv2d):
            torch.nn.init.zeros_(m.bias)
    b = models.example_batch(net.config, batch_size=1, seed=2)
    with torch.no_grad():
        d0 = net(b)["descriptor"]
        x, y = b.radar_points[:, 0].clone(), b.radar_points[:, 1].clone()
        b.radar_points[:, 0], b.radar_points[:, 1] = -y, x          # content turned +90 degrees
        d90 = net(b)["descriptor"]
        b.radar_points[:, 0], b.radar_points[:, 1] = x, y           # and back: the same again
        torch.testing.assert_close(net(b)["descriptor"], d0)
    assert float((d0 * d90).sum()) < 0.99


def test_config_errors():
    with pytest.raises(ModelError, match="radar_image_value"):
        models.config_for("autoplace", "tiny", radar_image_value="doppler")
    with pytest.raises(ModelError, match="too small"):
        models.config_for("autoplace", "tiny", radar_image_range=20.0)
    with pytest.raises(ModelError, match="sequence_length"):
        models.config_for("autoplace", "tiny", sequence_length=0)
