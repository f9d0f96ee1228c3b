"""Training augmentation: the yaw turn is one rigid rotation of every sensor; the rest is bounded."""
import math

import pytest
import torch

import models
from crplace_cli.augment import Augment, augment_batch, rotate_batch
from crplace_cli.errors import CRPlaceError
from models.camera import CameraStream

CFG = models.config_for("crplace", "tiny")


def _batch(seed=0, b=2):
    return models.example_batch(CFG, batch_size=b, seed=seed)


def test_quarter_turn_rotates_radar_points_velocities_and_the_camera_frustum():
    batch = _batch()
    cam = CameraStream(CFG).eval()
    hw = (CFG.image_size[0] // CFG.feature_stride, CFG.image_size[1] // CFG.feature_stride)
    before = cam.frustum_points(batch, hw)
    pts, dyn = batch.radar_points.clone(), batch.dynamic_points.clone()
    turned = rotate_batch(batch, torch.tensor([math.pi / 2, -math.pi / 2]))
    # +90 deg: (x, y) -> (-y, x) for sample 0; -90 deg: (x, y) -> (y, -x) for sample 1
    want = pts.clone()
    for b, sign in ((0, 1.0), (1, -1.0)):
        sel = batch.radar_batch == b
        for c in (0, 2):  # (x, y) and (vx_comp, vy_comp)
            want[sel, c], want[sel, c + 1] = -sign * pts[sel, c + 1], sign * pts[sel, c]
    torch.testing.assert_close(turned.radar_points, want, atol=1e-5, rtol=0)
    torch.testing.assert_close(turned.radar_points[:, 4:], pts[:, 4:])  # rcs, dyn_prop, ... untouched
    for b, sign in ((0, 1.0), (1, -1.0)):
        sel = batch.dynamic_batch == b
        torch.testing.assert_close(turned.dynamic_points[sel], torch.stack([-sign * dyn[sel, 1], sign * dyn[sel, 0]], 1), atol=1e-5, rtol=0)
    after = cam.frustum_points(turned, hw)  # [L, D, h, w, 3], L = B * N
    n = CFG.cameras
    for b, sign in ((0, 1.0), (1, -1.0)):
        x, y, z = before[b * n:(b + 1) * n].unbind(-1)
        torch.testing.assert_close(after[b * n:(b + 1) * n], torch.stack([-sign * y, sign * x, z], -1), atol=1e-4, rtol=0)


def test_quarter_turn_turns_the_radar_bev_by_a_quarter():
    net = models.build_model("bevfusion-r", CFG).eval()
    batch = _batch(seed=1, b=1)
    # keep the pillar features that are not positions/velocities, whose values rotate
    batch.radar_points[:, 2:4] = 0.0
    with torch.no_grad():
        bev = net.radar_bev(batch)
        # pillar features include x, y themselves, so compare occupancy, which must turn exactly
        occ = bev.abs().sum(1) > 0
        occ_turned = net.radar_bev(rotate_batch(batch, torch.tensor([math.pi / 2]))).abs().sum(1) > 0
    assert occ.any()
    assert torch.equal(occ_turned, torch.rot90(occ, 1, dims=(-2, -1)))


def test_photometric_and_dropouts_are_bounded_reproducible_and_respect_modalities():
    aug = Augment.parse("photometric=1,camera_dropout=0.5,radar_dropout=0.3,radar_jitter=0.2")
    out1 = augment_batch(_batch(seed=2, b=8), aug, torch.Generator().manual_seed(7))
    out2 = augment_batch(_batch(seed=2, b=8), aug, torch.Generator().manual_seed(7))
    ref = _batch(seed=2, b=8)
    assert torch.equal(out1.images, out2.images) and torch.equal(out1.radar_points, out2.radar_points)
    assert out1.images.min() >= 0 and out1.images.max() <= 1
    assert not torch.equal(out1.images, ref.images)
    blank = out1.images.flatten(1).amax(1) == 0
    assert 0 < blank.sum() < 8  # some samples lost their cameras, not all
    kept = len(out1.radar_points) / len(ref.radar_points)
    assert 0.5 < kept < 0.9
    # a camera-only model never gets its images blanked (it would have no input at all)
    cam_only = augment_batch(_batch(seed=2, b=8), Augment.parse("camera_dropout=1"), torch.Generator().manual_seed(7), has_radar=False)
    assert torch.equal(cam_only.images, ref.images)
    # nothing active: the batch is returned untouched
    same = augment_batch(_batch(seed=2, b=8), Augment.parse("none"), torch.Generator())
    assert torch.equal(same.images, ref.images) and torch.equal(same.radar_points, ref.radar_points)


def test_parse_errors_are_one_line_user_errors():
    assert Augment.parse("yaw,photometric=0.5") == Augment(yaw=True, photometric=0.5)
    assert Augment.parse({"radar_jitter": 0.1}).radar_jitter == 0.1
    for bad in ("spin=1", "photometric=abc", "camera_dropout=1.5"):
        with pytest.raises(CRPlaceError):
            Augment.parse(bad)


def test_radar_blank_drops_whole_samples_never_with_their_cameras_and_keeps_other_draws():
    ref = _batch(seed=3, b=16)
    n_ref = torch.bincount(ref.radar_batch, minlength=16)
    assert (n_ref > 0).all()
    out = augment_batch(_batch(seed=3, b=16), Augment.parse("camera_dropout=0.4,radar_blank=0.5"), torch.Generator().manual_seed(1))
    n = torch.bincount(out.radar_batch, minlength=16)
    no_radar = n == 0
    no_camera = out.images.flatten(1).amax(1) == 0
    assert 0 < no_radar.sum() < 16 and 0 < no_camera.sum() < 16
    assert not (no_radar & no_camera).any()                  # a sample keeps one modality
    assert torch.equal(n[~no_radar], n_ref[~no_radar])       # the others keep every point
    kept = ~no_radar[ref.radar_batch]
    assert torch.equal(out.radar_points, ref.radar_points[kept])
    assert torch.equal(out.dynamic_points, ref.dynamic_points)  # BAMG's input is left alone
    # the camera draws are those of a run without it
    cam = augment_batch(_batch(seed=3, b=16), Augment.parse("camera_dropout=0.4"), torch.Generator().manual_seed(1))
    assert torch.equal(cam.images, out.images)
    # a radar-only model never loses its radar to it
    r_only = augment_batch(_batch(seed=3, b=16), Augment.parse("radar_blank=1"), torch.Generator().manual_seed(1), has_camera=False)
    assert torch.equal(r_only.radar_points, ref.radar_points)
    everything = augment_batch(_batch(seed=3, b=16), Augment.parse("radar_blank=1"), torch.Generator().manual_seed(1))
    assert len(everything.radar_points) == 0


def test_parse_refuses_values_it_would_misread():
    """`yaw=maybe` and `yaw=0.5` read as false (augmentation silently off), `photometric=` as 1.0."""
    from crplace_cli.errors import CRPlaceError

    assert Augment.parse("yaw").yaw and Augment.parse("yaw=on").yaw and not Augment.parse("yaw=0").yaw
    assert Augment.parse({"yaw": True}).yaw and Augment.parse({"yaw": 1.0}).yaw and not Augment.parse({"yaw": False}).yaw
    assert Augment.parse("photometric").photometric == 1.0 and Augment.parse("photometric=0.25").photometric == 0.25
    for bad, msg in (("yaw=maybe", "not true or false"), ("yaw=0.5", "not true or false"),
                     ("photometric=", "give a value"), ("photometric=nan", "out of range"), ("photometric=x", "not a number")):
        with pytest.raises(CRPlaceError, match=msg):
            Augment.parse(bad)
