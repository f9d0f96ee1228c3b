"""Every variant and aggregator builds, runs forward and backward; the paper preset runs once."""
import pytest
import torch

import models
from models.depth import depth_loss

# tiny, cut further for speed (the backbone dominates): 2 cameras of 32 x 96.
TINY = models.PRESETS["tiny"].replace(cameras=2, image_size=(32, 96))
# Every variant with the paper's DFT head (autoplace has its own head: tests/test_autoplace.py), and every aggregator on a camera+radar and a radar-only model.
COMBOS = [(v, "dft") for v in models.VARIANTS if v not in ("netvlad-front", "autoplace")] + [("netvlad-front", "netvlad")] + \
    [(v, a) for v in ("crplace", "bevfusion-r") for a in ("gem", "netvlad")]


@pytest.fixture(scope="module")
def batch():
    return models.example_batch(TINY, batch_size=2, seed=0)


@pytest.mark.parametrize("variant,aggregator", COMBOS)
def test_forward_backward_tiny(variant, aggregator, batch):
    torch.manual_seed(0)
    net = models.build_model(variant, TINY, aggregator=aggregator).train()
    out = net(batch)
    d = out["descriptor"]
    assert d.shape == (2, net.descriptor_dim) and torch.isfinite(d).all()
    torch.testing.assert_close(d.norm(dim=1), torch.ones(2))
    g = net.config.grid.size
    if variant == "netvlad-front":
        assert out["bev"] is None and out["yaw_signature"] is None and out["depth"] is None
    else:
        assert out["bev"].shape == (2, net.config.bev_channels, g, g)
        assert out["yaw_signature"].shape == (2, net.config.polar_rings, net.config.polar_sectors)
    assert (out["mask"] is not None) == (variant in ("crplace", "bamg-convfuser"))
    assert (out["depth"] is not None) == net.has_camera
    loss = (d[0] - d[1]).square().sum()
    if out["depth"] is not None:
        loss = loss + depth_loss(out["depth"], batch.depth, net.config)
    loss.backward()
    missing = [n for n, p in net.named_parameters() if p.requires_grad and (p.grad is None or not torch.isfinite(p.grad).all())]
    assert not missing, missing  # every parameter takes part


def test_training_forward_uses_the_hard_inference_mask_with_a_gradient(batch):
    net = models.build_model("crplace", TINY)
    train_mask = net.train()(batch)["mask"]
    with torch.no_grad():
        hard = net.eval()(batch)["mask"]
    assert set(hard.unique().tolist()) == {0.0, 1.0}
    assert torch.equal(train_mask.detach(), hard)
    assert train_mask.requires_grad  # straight-through: r still learns


def test_bamg_mask_changes_crplace_descriptor_but_not_no_bamg(batch):
    with torch.no_grad():
        for variant, should_change in (("crplace", True), ("crplace-no-bamg", False)):
            torch.manual_seed(0)
            net = models.build_model(variant, TINY).eval()
            d0 = net(batch)["descriptor"]
            moved = models.example_batch(TINY, batch_size=2, seed=0)
            moved.dynamic_points = moved.dynamic_points * 0.5
            changed = not torch.allclose(net(moved)["descriptor"], d0)
            assert changed == should_change, variant


def test_example_batch_geometry():
    cfg = models.PRESETS["tiny"]
    b = models.example_batch("tiny", batch_size=3, seed=1)
    assert b.images.shape == (3, cfg.cameras, 3, *cfg.image_size)
    assert b.depth.shape == (3, cfg.cameras, *cfg.image_size)
    has = b.depth > 0
    assert has.any(dim=(-2, -1)).all()  # every camera sees some depth
    lo, hi, _ = cfg.dbound
    assert (b.depth[has] >= lo).all() and (b.depth[has] < hi).all()
    assert b.radar_points.shape[1] == len(models.RADAR_FEATURES)
    assert set(b.radar_batch.tolist()) == set(b.dynamic_batch.tolist()) == {0, 1, 2}
    # the same seed gives the same batch
    torch.testing.assert_close(models.example_batch("tiny", batch_size=3, seed=1).dynamic_points, b.dynamic_points)


def test_unknown_names_are_model_errors():
    with pytest.raises(models.ModelError, match="unknown model"):
        models.build_model("nope", "tiny")
    with pytest.raises(models.ModelError, match="unknown preset"):
        models.build_model("crplace", "huge")
    with pytest.raises(models.ModelError, match="unknown config keys"):
        models.build_model("crplace", "tiny", not_a_field=1)


def test_paper_preset_forward_once():
    torch.manual_seed(0)
    net = models.build_model("crplace", "paper").eval()
    cfg = net.config
    assert (cfg.image_size, cfg.backbone, cfg.depth_bins, cfg.grid.size, cfg.bev_channels, cfg.bsf_blocks) == ((256, 704), "swin_t", 118, 128, 80, 3)
    with torch.no_grad():
        out = net(models.example_batch("paper", batch_size=1))
    assert out["descriptor"].shape == (1, 256)
    assert out["bev"].shape == (1, 80, 128, 128) and out["mask"].shape == (1, 1, 128, 128)
    assert out["depth"].shape == (6, 118, 32, 88)
    assert torch.isfinite(out["descriptor"]).all()


@pytest.mark.parametrize("variant", ["crplace", "netvlad-front", "autoplace"])
def test_descriptor_stage_runs_in_fp32_under_bf16_autocast(variant):
    """Mixed precision (crplace_cli/train.py _autocast) leaves the descriptor stage in fp32: the
    descriptor is float32, and for CRPlace it equals the head applied in fp32 to the (bf16-made)
    BEV; a bf16 head would round it to an 8-bit mantissa."""
    torch.manual_seed(0)
    cfg = models.config_for("autoplace", "tiny") if variant == "autoplace" else TINY
    net = models.build_model(variant, cfg).eval()
    b = models.example_batch(net.config, batch_size=2, seed=0)
    with torch.no_grad():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = net(b)
        assert out["descriptor"].dtype == torch.float32
        if variant == "crplace":
            assert out["bev"].dtype == torch.bfloat16  # the BEV stages did run in bf16
            torch.testing.assert_close(out["descriptor"], net.head(out["bev"].float())[0], rtol=0, atol=0)


@pytest.mark.parametrize("mode", ["ordered", "cyclic"])
def test_camera_global_joins_the_image_descriptor_and_trains_it(mode, batch):
    """camera_global: the descriptor is [BEV descriptor, camera part] / sqrt(2), the camera part
    changes with one camera's image, and its projection gets a gradient from the descriptor."""
    torch.manual_seed(0)
    plain = models.build_model("crplace", TINY).eval()
    torch.manual_seed(0)
    net = models.build_model("crplace", TINY, camera_global=mode).eval()
    assert net.descriptor_dim == plain.descriptor_dim + net.camera_global.dim
    d = net(batch)["descriptor"]
    torch.testing.assert_close(d.norm(dim=1), torch.ones(2))
    bev_part = d[:, :plain.descriptor_dim] * 2 ** 0.5
    torch.testing.assert_close(bev_part, plain(batch)["descriptor"])      # same init, same BEV path
    other = batch.images.clone()
    other[0, 1] = other[0, 1].flip(-1)
    from dataclasses import replace
    d2 = net(replace(batch, images=other))["descriptor"]
    assert (d2[0, plain.descriptor_dim:] - d[0, plain.descriptor_dim:]).abs().max() > 1e-4
    torch.testing.assert_close(d2[1], d[1])
    net.train()
    out = net(batch)["descriptor"]
    (out[0] - out[1]).square().sum().backward()
    assert net.camera_global.proj.weight.grad is not None and net.camera_global.proj.weight.grad.abs().sum() > 0


def test_backbone_frozen_gets_no_gradient_and_keeps_its_statistics(batch):
    torch.manual_seed(0)
    net = models.build_model("crplace", TINY, backbone_frozen=True, camera_global="ordered").train()
    before = {k: v.clone() for k, v in net.camera.backbone.state_dict().items()}
    out = net(batch)
    loss = (out["descriptor"][0] - out["descriptor"][1]).square().sum() + depth_loss(out["depth"], batch.depth, net.config)
    loss.backward()
    assert all(p.grad is None for p in net.camera.backbone.parameters())
    assert net.camera.fpn.parameters().__next__().grad is not None
    after = net.camera.backbone.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)      # running BatchNorm statistics too
    torch.manual_seed(0)
    trained = models.build_model("crplace", TINY, camera_global="ordered").train()
    trained(batch)
    assert any(not torch.equal(before[k], v) for k, v in trained.camera.backbone.state_dict().items())


def test_camera_global_unknown_mode_is_a_model_error():
    with pytest.raises(models.ModelError, match="camera_global"):
        models.build_model("crplace", TINY, camera_global="mean")
    for variant in ("bevfusion-r", "vdisco", "autoplace"):
        with pytest.raises(models.ModelError, match="camera_global needs the LSS camera stream"):
            models.build_model(variant, TINY, camera_global="ordered")


def test_backbone_frozen_without_an_image_backbone_is_a_model_error():
    for variant in ("bevfusion-r", "autoplace"):
        with pytest.raises(models.ModelError, match="backbone_frozen needs an image backbone"):
            models.build_model(variant, TINY, backbone_frozen=True)


@pytest.mark.parametrize("variant,backbone", [("netvlad-front", lambda n: n.front.backbone),
                                              ("vdisco", lambda n: n.former.backbone),
                                              ("bevfusion-c", lambda n: n.camera.backbone)])
def test_backbone_frozen_holds_for_every_image_backbone(batch, variant, backbone):
    for frozen in (True, False):
        torch.manual_seed(0)
        net = models.build_model(variant, TINY, backbone_frozen=frozen).train()
        bb = backbone(net)
        before = {k: v.clone() for k, v in bb.state_dict().items()}
        out = net(batch)["descriptor"]
        (out[0] - out[1]).square().sum().backward()
        grads = [p.grad for p in bb.parameters()]
        kept = all(torch.equal(before[k], v) for k, v in bb.state_dict().items())
        if frozen:
            assert all(g is None for g in grads) and kept
            assert any(p.grad is not None for p in net.parameters())      # the rest still trains
        else:
            assert any(g is not None and g.abs().sum() > 0 for g in grads) and not kept


def test_numpy_scalars_in_overrides_are_taken_as_python_numbers():
    """A sweep written with numpy (np.int64, np.float32, np.bool_) gives the same config as plain
    Python values, and the config's JSON still writes (it could not hold numpy scalars)."""
    import json

    import numpy as np

    from models.config import preset

    a = preset("tiny", bev_channels=np.int64(32), depth_loss_weight=np.float32(0.5), backbone_frozen=np.bool_(True),
               dbound=(np.float64(1.0), 40.0, np.float64(1.0)))
    b = preset("tiny", bev_channels=32, depth_loss_weight=0.5, backbone_frozen=True, dbound=(1.0, 40.0, 1.0))
    assert a == b and type(a.bev_channels) is int and type(a.backbone_frozen) is bool
    assert json.loads(a.to_json()) == json.loads(b.to_json())
    with pytest.raises(models.errors.ModelError, match="bev_channels"):
        preset("tiny", bev_channels=np.float64(2.5))    # still checked after the conversion
    from collections import namedtuple

    size = namedtuple("Size", "h w")
    c = preset("tiny", image_size=np.array([64, 128]), extra={"k": np.int64(3)})
    assert c.image_size == (64, 128) == preset("tiny", image_size=size(64, 128)).image_size
    assert json.loads(c.to_json())["extra"] == {"k": 3}


@pytest.mark.parametrize("variant", ["crplace", "bevfusion-cr"])
def test_fusion_residual_starts_as_the_camera_bev_and_learns_to_add_the_fusion(variant, batch):
    """fused = F_C + a * fusion(F_C, F_R) with a = 0 at initialisation: the head first reads the
    camera BEV, radar points change nothing, and the loss's gradient reaches a (then the fusion)."""
    torch.manual_seed(0)
    net = models.build_model(variant, TINY, fusion_residual=True, bev_encoder_blocks=0).train()
    out = net(batch)
    cam = net.camera(batch)["bev"]
    assert torch.allclose(out["bev"], cam, atol=1e-6)
    out["descriptor"].sum().backward()
    assert float(net.fusion_scale.grad.abs().sum()) > 0
    with torch.no_grad():
        net.fusion_scale.fill_(0.5)
    net.eval()
    with torch.no_grad():
        a = net(batch)["bev"]
        batch.radar_points[:, :2] += 3.0
        b = net(batch)["bev"]
        batch.radar_points[:, :2] -= 3.0
    assert not torch.allclose(a, b, atol=1e-4)
    with pytest.raises(models.ModelError, match="fusion_residual needs a camera and a radar"):
        models.build_model("bevfusion-c", TINY, fusion_residual=True)


def test_stream_join_is_the_late_fusion_of_the_two_stream_heads(batch):
    torch.manual_seed(0)
    net = models.build_model("crplace", TINY, stream_heads="separate", stream_join=2.0).eval()
    assert net.descriptor_dim == 2 * net.head.dim
    with torch.no_grad():
        out = net(batch)
        cam, radar = net.camera(batch)["bev"], net.radar_bev(batch)
        d_cam, d_radar = (h(x)[0] for h, x in zip(net.stream_head_modules, (cam, radar)))
    want = torch.cat([d_cam, 2.0 * d_radar], 1) / 5 ** 0.5
    torch.testing.assert_close(out["descriptor"], want)
    torch.testing.assert_close(out["descriptor"].norm(dim=1), torch.ones(2))
    assert out["stream_descriptors"] == ()
    net.train()
    assert len(net(batch)["stream_descriptors"]) == 2
    with pytest.raises(models.ModelError, match="stream_join .* needs stream_heads=separate"):
        models.build_model("crplace", TINY, stream_join=1.0)
    with pytest.raises(models.ModelError, match="stream_join must be >= 0"):
        models.build_model("crplace", TINY, stream_heads="separate", stream_join=-1.0)
