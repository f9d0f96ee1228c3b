"""benchmarks/camera_path_recall.py: descriptors read along the camera stream."""
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import models

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from camera_path_recall import ORACLE_STAGES, STAGES, forward_stages, lifted_maps, stage_descriptors  # noqa: E402


def tiny_net_and_batch(**overrides):
    """An untrained tiny crplace (seed 0, eval mode) and an example batch of 2 (with depth)."""
    torch.manual_seed(0)
    net = models.build_model("crplace", preset="tiny", **overrides).eval()
    return net, models.example_batch(models.config_for("crplace", "tiny"), batch_size=2, seed=1)


def test_each_camera_has_its_own_block_and_every_stage_one_row_per_sample():
    net, batch = tiny_net_and_batch()
    a = stage_descriptors(net, batch)
    assert batch.depth is not None  # example batches carry LiDAR depth, so the oracle stages come too
    assert set(a) == set(STAGES + ORACLE_STAGES) and all(v.shape[0] == 2 for v in a.values())
    n = batch.images.shape[1]
    for k in ("backbone", "fpn", "camera_bev", "radar_bev", "fused_bev"):
        assert np.allclose(np.linalg.norm(a[k], axis=1), np.sqrt(n) if k in ("backbone", "fpn") else 1.0, atol=1e-4), k
    # changing the images of camera 1 of sample 0 changes only camera 1's block of sample 0
    batch.images[0, 1] = torch.rand(batch.images[0, 1].shape, generator=torch.Generator().manual_seed(5))
    b = stage_descriptors(net, batch)
    for k in ("backbone", "fpn"):
        blocks = lambda v: v.reshape(2, n, -1)
        changed = ~np.isclose(blocks(a[k]), blocks(b[k]), atol=1e-6).all(-1)
        assert changed.tolist() == [[c == 1 for c in range(n)], [False] * n], k
    assert not np.allclose(a["camera_bev"][0], b["camera_bev"][0]) and np.allclose(a["camera_bev"][1], b["camera_bev"][1], atol=1e-5)
    # the images move the camera and fused BEVs but never the radar BEV
    assert not np.allclose(a["fused_bev"][0], b["fused_bev"][0]) and np.allclose(a["fused_bev"][1], b["fused_bev"][1], atol=1e-5)
    assert np.allclose(a["radar_bev"], b["radar_bev"], atol=1e-6)
    # and the radar points move the radar BEV of their own sample
    batch.radar_points[batch.radar_batch == 0, :2] += 5.0
    c = stage_descriptors(net, batch)
    assert not np.allclose(b["radar_bev"][0], c["radar_bev"][0]) and np.allclose(b["radar_bev"][1], c["radar_bev"][1], atol=1e-6)


def test_a_camera_only_model_has_no_radar_stage():
    torch.manual_seed(0)
    net = models.build_model("bevfusion-c", preset="tiny").eval()
    a = stage_descriptors(net, models.example_batch(models.config_for("bevfusion-c", "tiny"), batch_size=2, seed=1))
    assert "radar_bev" not in a and {"camera_bev", "fused_bev", "polar_maps", "model"} <= set(a)
    assert "camera_head" not in a and "radar_head" not in a


@pytest.mark.parametrize("heads", ["none", "separate"])
def test_the_stream_head_stages_are_each_bev_through_the_head_it_was_trained_with(heads):
    torch.manual_seed(0)
    net = models.build_model("crplace", preset="tiny", stream_heads=heads).eval()
    batch = models.example_batch(models.config_for("crplace", "tiny"), batch_size=2, seed=1)
    a = stage_descriptors(net, batch)
    with torch.no_grad():
        cam, radar = net.camera(batch)["bev"], net.radar_bev(batch)
        used = net.stream_head_modules if heads == "separate" else (net.head, net.head)
        for name, head, x in (("camera_head", used[0], cam), ("radar_head", used[1], radar)):
            assert np.allclose(a[name], head(x.float())[0].numpy(), atol=1e-5), name
    assert not np.allclose(a["camera_head"], a["radar_head"], atol=1e-3)


def test_polar_maps_are_the_dft_heads_own_and_absent_for_other_heads():
    net, batch = tiny_net_and_batch()
    a = stage_descriptors(net, batch)
    with torch.no_grad():
        pm = net.head.polar_map(net(batch)["bev"].float()).float().reshape(2, -1)
    pm = pm - pm.mean(1, keepdim=True)
    assert np.allclose(a["polar_maps"], (pm / pm.norm(dim=1, keepdim=True)).numpy(), atol=1e-5)
    gem, _ = tiny_net_and_batch(aggregator="gem")
    assert "polar_maps" not in stage_descriptors(gem, batch)


def test_the_oracle_lift_reads_the_lidar_depth_and_the_plain_lift_does_not():
    net, batch = tiny_net_and_batch()
    fpn = forward_stages(net, batch)[0]["fpn"]          # the images do not change below
    a = lifted_maps(net, batch, fpn)
    assert a["lift"].shape == a["lift_oracle"].shape and a["lift"].shape[0] == 2
    assert not torch.allclose(a["lift"], a["lift_oracle"])
    # halving sample 0's depths moves its oracle map only; the depth net never sees depth maps
    batch.depth[0] = batch.depth[0] / 2
    b = lifted_maps(net, batch, fpn)
    assert not torch.allclose(a["lift_oracle"][0], b["lift_oracle"][0])
    assert torch.allclose(a["lift_oracle"][1], b["lift_oracle"][1], atol=1e-6)
    assert torch.allclose(a["lift"], b["lift"], atol=1e-6)
    # without any depth every cell's distribution is uniform: the lift of all-zero depth logits
    batch.depth.zero_()
    c = lifted_maps(net, batch, fpn)
    cam = net.camera
    with torch.no_grad():
        logits, context, index = cam.view_transform(fpn, batch)
        uniform = cam.pool(torch.zeros_like(logits), context, index, 2).float()
    assert torch.allclose(c["lift_oracle"], uniform, atol=1e-5)
