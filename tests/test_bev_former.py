"""vDiSCO (variant vdisco): anchor projection against the LSS geometry, cross-attention averaging,
forward/backward and shapes, and the DFT head's rotation invariance."""
import torch

import models
from models.bev_former import SpatialCrossAttention, pillar_anchors, project_anchors
from models.camera import frustum, frustum_to_lidar

TINY = models.PRESETS["tiny"].replace(variant="vdisco", cameras=2, image_size=(32, 96))


def test_anchors_project_back_to_their_pixels():
    """A frustum point (u', v', d) taken to the LiDAR frame by the LSS geometry projects back to
    (u', v') in its own camera: the two directions of the camera model agree."""
    cfg = models.PRESETS["tiny"]
    b = models.example_batch(cfg, batch_size=1)
    h, w = cfg.image_size
    uvd = frustum(cfg.image_size, 8, (2.0, 30.0, 7.0))                         # [D, h, w, 3]
    for cam in range(cfg.cameras):
        xyz = frustum_to_lidar(uvd, b.intrinsics[0, cam], b.cam2lidar[0, cam], b.img_aug[0, cam]).reshape(-1, 1, 3)
        norm, vis = project_anchors(xyz, b.intrinsics[:, cam:cam + 1], b.cam2lidar[:, cam:cam + 1],
                                    b.img_aug[:, cam:cam + 1], (h, w))
        want = (uvd[..., :2].reshape(-1, 2) + 0.5) / torch.tensor([w, h])
        torch.testing.assert_close(norm[0, 0, :, 0], want, atol=1e-4, rtol=0)
        assert vis.all()
    # behind the camera: not visible
    behind = frustum_to_lidar(uvd * torch.tensor([1.0, 1.0, -1.0]), b.intrinsics[0, 0], b.cam2lidar[0, 0], b.img_aug[0, 0])
    _, vis = project_anchors(behind.reshape(-1, 1, 3), b.intrinsics[:, :1], b.cam2lidar[:, :1], b.img_aug[:, :1], (h, w))
    assert not vis.any()


def test_pillar_anchors_order_and_heights():
    grid = models.PRESETS["tiny"].grid                                              # 16 x 16 cells of 6.4 m
    a = pillar_anchors(grid, (-1.0, 2.0))
    assert a.shape == (256, 2, 3)
    q = 3 * 16 + 5                                                                   # query ix * G + iy
    torch.testing.assert_close(a[q, 1], torch.tensor([-51.2 + 3.5 * 6.4, -51.2 + 5.5 * 6.4, 2.0]))


def test_cross_attention_averages_over_the_cameras_that_see():
    torch.manual_seed(0)
    sca = SpatialCrossAttention(8, 2, anchors=2, points_per_anchor=2)
    q = torch.randn(1, 5, 8)
    uv = torch.rand(1, 1, 5, 2, 2)
    feats = torch.randn(1, 1, 8, 4, 6)
    seen = torch.ones(1, 1, 5, 2, dtype=torch.bool)
    one = sca(q, uv, seen, feats)
    # the same camera twice gives the same average; a third camera that sees nothing changes nothing
    two = sca(q, uv.expand(1, 3, 5, 2, 2), torch.cat([seen, seen, ~seen], 1), torch.cat([feats, feats, torch.randn_like(feats)], 1))
    torch.testing.assert_close(two, one)
    # a query no camera sees gets only the output bias
    none = sca(q, uv, ~seen, feats)
    torch.testing.assert_close(none, sca.output_proj.bias.expand(1, 5, 8))


def test_forward_backward_shapes():
    torch.manual_seed(0)
    net = models.build_model("vdisco", TINY).train()
    b = models.example_batch(TINY, batch_size=2)
    out = net(b)
    g = TINY.grid.size
    assert out["bev"].shape == (2, TINY.bev_channels, g, g)
    assert out["descriptor"].shape == (2, TINY.dft_crop ** 2) and out["depth"] is None and out["mask"] is None
    assert out["yaw_signature"].shape == (2, TINY.polar_rings, TINY.polar_sectors)
    assert net.radar is None and net.camera is None and not net.has_camera   # no LSS, no depth loss
    (out["descriptor"][0] - out["descriptor"][1]).square().sum().backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing, missing
    # the images matter
    with torch.no_grad():
        net.eval()
        d = net(b)["descriptor"]
        b.images = b.images.flip(-1)
        assert not torch.allclose(net(b)["descriptor"], d)


def test_dft_head_is_rotation_invariant():
    torch.manual_seed(0)
    net = models.build_model("vdisco", TINY).eval()
    with torch.no_grad():
        bev = net.former(models.example_batch(TINY, batch_size=1))
        d0, _ = net.head(bev)
        for k in (1, 2, 3):
            torch.testing.assert_close(net.head(torch.rot90(bev, k, dims=(-2, -1)))[0], d0, atol=1e-5, rtol=0)
        # a different BEV gives a different descriptor (the check above can fail)
        assert not torch.allclose(net.head(bev.flip(-1) + 0.5 * torch.randn_like(bev))[0], d0, atol=1e-3)
