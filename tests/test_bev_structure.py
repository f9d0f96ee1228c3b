"""benchmarks/bev_structure.py: the spatial read-out of BEV maps."""
import sys
from pathlib import Path

import numpy as np
import torch

import models

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from bev_structure import constant_share, radius_shares, self_shift_cosine, shift_tolerant_nearest  # noqa: E402
from camera_path_recall import bev_maps, forward_stages  # noqa: E402


def test_constant_share_is_one_for_equal_maps_and_zero_for_opposite_ones():
    x = np.random.default_rng(0).normal(size=(1, 3, 8, 8))
    assert np.isclose(constant_share(np.repeat(x, 5, 0)), 1.0)
    assert np.isclose(constant_share(np.concatenate([x, -x])), 0.0)
    # a fixed map of energy 4 plus +-1 noise of energy 1 per sample: 4 / 5
    fixed = np.full((1, 1, 2, 2), 1.0)
    noise = np.zeros((2, 1, 2, 2))
    noise[0, 0, 0, 0], noise[1, 0, 0, 0] = 1.0, -1.0
    assert np.isclose(constant_share(fixed + noise), 4 / 5)


def test_radius_shares_put_the_variance_in_its_ring():
    rng = np.random.default_rng(1)
    maps = np.zeros((6, 2, 16, 16))
    maps[:, :, 7:9, 7:9] = rng.normal(size=(6, 2, 2, 2))          # the four centre cells only
    shares = radius_shares(maps, band=4)
    assert np.isclose(shares[0], 1.0) and np.isclose(sum(shares), 1.0)
    maps[:] = 0
    maps[:, 0, 0, 0] = rng.normal(size=6)                          # a corner cell: the outermost ring
    shares = radius_shares(maps, band=4)
    assert np.isclose(shares[-1], 1.0) and len(shares) == int(np.hypot(7.5, 7.5) // 4) + 1


def test_self_shift_cosine_tells_smooth_maps_from_sharp_ones():
    rng = np.random.default_rng(2)
    rows = rng.normal(size=(20, 3, 12, 1))
    smooth = np.repeat(rows, 12, -1)                               # constant along x
    assert np.isclose(self_shift_cosine(smooth, 1), 1.0, atol=1e-6)
    assert abs(self_shift_cosine(rng.normal(size=(20, 3, 12, 12)), 1)) < 0.1


def test_shift_tolerant_matching_finds_shifted_and_turned_maps():
    rng = np.random.default_rng(3)
    db = rng.normal(size=(12, 2, 16, 16)).astype(np.float32)
    shifted = np.roll(db, (1, -1), axis=(-2, -1))                   # each query = a database map moved one cell
    truth = np.arange(12)
    assert (shift_tolerant_nearest(shifted, db, 1) == truth).all()
    assert (shift_tolerant_nearest(shifted, db, 0) == truth).mean() < 0.5
    turned = db[..., ::-1, ::-1].copy()                             # each query = a database map turned 180 degrees
    assert (shift_tolerant_nearest(turned, db, 1, flip=True) == truth).all()
    assert (shift_tolerant_nearest(turned, db, 1) == truth).mean() < 0.5
    assert (shift_tolerant_nearest(db, db, 0) == truth).all()


def test_bev_maps_are_the_streams_maps_of_one_forward_pass():
    cfg = models.config_for("crplace", "tiny")
    torch.manual_seed(0)
    net = models.build_model("crplace", preset="tiny").eval()
    batch = models.example_batch(cfg, batch_size=2, seed=1)
    maps = bev_maps(*forward_stages(net, batch))
    assert set(maps) == {"camera_bev", "radar_bev", "fused_bev"}
    with torch.no_grad():
        cam, whole = net.camera(batch)["bev"], net(batch)["bev"]
        radar = net.radar(batch.radar_points, batch.radar_batch, batch.batch_size)
    for k, ref in (("camera_bev", cam), ("radar_bev", radar), ("fused_bev", whole)):
        assert maps[k].shape == ref.shape and maps[k].dim() == 4 and torch.allclose(maps[k], ref.float(), atol=1e-5), k
