"""benchmarks/camera_path_recall.py: descriptors read along the camera stream."""
import sys
from pathlib import Path

import numpy as np
import torch

import models

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from camera_path_recall import STAGES, stage_descriptors  # noqa: E402


def test_each_camera_has_its_own_block_and_every_stage_one_row_per_sample():
    cfg = models.config_for("crplace", "tiny")
    torch.manual_seed(0)
    net = models.build_model("crplace", preset="tiny").eval()
    batch = models.example_batch(cfg, batch_size=2, seed=1)
    a = stage_descriptors(net, batch)
    assert set(a) == set(STAGES) and all(v.shape[0] == 2 for v in a.values())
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
    assert "radar_bev" not in a and {"camera_bev", "fused_bev", "model"} <= set(a)
