"""Camera stream: frustum geometry, lift + splat, forward/backward, backbone weight files."""
import math

import numpy as np
import pytest
import torch
import torchvision

from models.backbones import build_backbone
from models.batch import CAMERAS, Batch
from models.camera import CameraStream, frustum, frustum_to_lidar
from models.config import preset
from models.errors import ModelError

# nuScenes-like rig: yaw of each camera (degrees, LiDAR frame) in nuScenes order.
YAW = {"CAM_FRONT": 0, "CAM_FRONT_RIGHT": -55, "CAM_FRONT_LEFT": 55, "CAM_BACK": 180,
       "CAM_BACK_LEFT": 110, "CAM_BACK_RIGHT": -110}


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def nuscenes_rig(cfg, batch_size=1, seed=0, cameras=CAMERAS):
    """(intrinsics, cam2lidar, img_aug), each [B, N, ...], for 1600 x 900 sources resized and
    cropped to cfg.image_size like BEVFusion's test-time augmentation (DESIGN §6)."""
    g = torch.Generator().manual_seed(seed)
    H, W = cfg.image_size
    s = 0.48 * W / 704                          # 1600 -> 768 for 704-wide inputs
    top, left = 900 * s - H, (1600 * s - W) / 2
    A = torch.tensor([[s, 0, -left], [0, s, -top], [0, 0, 1.0]])
    Ks, Ts, As = [], [], []
    for _ in range(batch_size):
        for name in cameras:
            f = 1266.0 + 10 * torch.randn(1, generator=g).item()
            Ks.append(torch.tensor([[f, 0, 800 + 20 * torch.rand(1, generator=g).item()],
                                    [0, f, 450 + 20 * torch.rand(1, generator=g).item()], [0, 0, 1.0]]))
            yaw = math.radians(YAW[name]) + 0.02 * torch.randn(1, generator=g).item()
            # camera axes (x right, y down, z forward) as columns in the LiDAR frame
            base = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
            R = rot_z(yaw) @ base @ rot_x(0.03 * torch.randn(1, generator=g).item())
            T = torch.eye(4)
            T[:3, :3] = R
            T[:3, 3] = torch.tensor([1.0 * math.cos(yaw) + 0.5, 0.6 * math.sin(yaw), -0.3])
            Ts.append(T)
            As.append(A)
    shape = (batch_size, len(cameras))
    return (torch.stack(Ks).view(*shape, 3, 3), torch.stack(Ts).view(*shape, 4, 4),
            torch.stack(As).view(*shape, 3, 3))


def make_batch(cfg, batch_size=1, cameras=CAMERAS, seed=0):
    K, T, A = nuscenes_rig(cfg, batch_size, seed, cameras)
    H, W = cfg.image_size
    g = torch.Generator().manual_seed(seed)
    return Batch(images=torch.rand(batch_size, len(cameras), 3, H, W, generator=g), intrinsics=K,
                 cam2lidar=T, img_aug=A, radar_points=torch.zeros(0, 8),
                 radar_batch=torch.zeros(0, dtype=torch.long), dynamic_points=torch.zeros(0, 2),
                 dynamic_batch=torch.zeros(0, dtype=torch.long))


def project(xyz, K, T, A):
    """LiDAR points [P, 3] -> model pixels (u', v') and depth, via K, cam2lidar^-1 and img_aug."""
    lidar2cam = torch.linalg.inv(T.double())
    pc = xyz.double() @ lidar2cam[:3, :3].T + lidar2cam[:3, 3]
    uv = pc @ K.double().T
    uv = uv / uv[:, 2:3]
    uv = uv @ A.double().T
    return uv[:, 0], uv[:, 1], pc[:, 2]


@pytest.mark.parametrize("preset_name", ["paper", "tiny"])
def test_lidar_point_projected_and_lifted_lands_in_its_cell(preset_name):
    cfg = preset(preset_name)
    H, W = cfg.image_size
    K, T, A = (m[0] for m in nuscenes_rig(cfg, seed=3))
    g = torch.Generator().manual_seed(1)
    grid = cfg.camera_grid
    # points near camera-grid cell centres all around the car, heights -1..3 m
    cells = torch.randint(0, grid.size, (4000, 2), generator=g)
    xy = (cells + 0.5 + 0.6 * (torch.rand(4000, 2, generator=g) - 0.5)) * grid.cell - grid.half_range
    xyz = torch.cat([xy, 4 * torch.rand(4000, 1, generator=g) - 1], 1)
    seen = 0
    for n in range(len(CAMERAS)):
        u, v, d = project(xyz, K[n], T[n], A[n])
        vis = (d > 1.0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        assert vis.sum() > 10, CAMERAS[n]
        uvd = torch.stack([u, v, d], 1)[vis].float()
        lifted = frustum_to_lidar(uvd, K[n], T[n], A[n])
        torch.testing.assert_close(lifted, xyz[vis], atol=2e-3, rtol=0)
        for gr in (cfg.camera_grid, cfg.grid):
            ix0, iy0, _ = gr.cell_index(xyz[vis, :2])
            ix1, iy1, inside = gr.cell_index(lifted[:, :2])
            assert inside.all() and torch.equal(ix0, ix1) and torch.equal(iy0, iy1)
        seen += int(vis.sum())
    assert seen > 1000


def lift_by_hand(uvd, batch):
    """[L, *S, 3] LiDAR xyz of model pixels (u', v') at depth d, in numpy float64 without the
    model code: source pixel A^-1 [u', v', 1], camera point d K^-1 [u, v, 1], then cam2lidar."""
    p = uvd.reshape(-1, 3).double().numpy()
    out = []
    for K, T, A in zip(*(m.flatten(0, 1).double().numpy() for m in (batch.intrinsics, batch.cam2lidar, batch.img_aug))):
        src = np.linalg.solve(A, np.stack([p[:, 0], p[:, 1], np.ones(len(p))]))   # [3, P]
        cam = np.linalg.solve(K, src / src[2]) * p[:, 2]
        out.append((T[:3, :3] @ cam + T[:3, 3:]).T.reshape(*uvd.shape))
    return np.stack(out)


def test_stream_geometry_is_frustum_to_lidar_and_splat_hits_that_cell():
    cfg = preset("tiny")
    cam = CameraStream(cfg).eval()
    batch = make_batch(cfg, batch_size=2, seed=5)
    s = cfg.feature_stride
    hw = (cfg.image_size[0] // s, cfg.image_size[1] // s)
    pts = cam.frustum_points(batch, hw)                          # [L, D, h, w, 3]
    fr = frustum(cfg.image_size, s, cfg.dbound)
    ref = torch.from_numpy(lift_by_hand(fr, batch)).float()
    torch.testing.assert_close(pts, ref, atol=1e-4, rtol=1e-5)
    # one frustum point (sample 1, CAM_BACK, bin 2, feature cell (3, 7)) carries all the mass
    L, D = pts.shape[:2]
    index = cam.frustum_cells(batch, hw)
    l, k, i, j = 1 * 6 + 3, 2, 3, 7
    logits = torch.full((L, D, *hw), -1e4)
    logits[:, 0] = 0.0
    logits[l, 0, i, j], logits[l, k, i, j] = -1e4, 0.0
    context = torch.zeros(L, *hw, cfg.context_channels)
    context[l, i, j] = torch.arange(1.0, cfg.context_channels + 1)
    bev = cam.pool(logits, context, index, batch_size=2)
    ix, iy, inside = cfg.camera_grid.cell_index(ref[l, k, i, j, :2])
    assert inside
    nz = bev.abs().sum(1).nonzero().tolist()
    assert nz == [[1, int(ix), int(iy)]]
    torch.testing.assert_close(bev[1, :, ix, iy], context[l, i, j])
    # a rig 100 m above the LiDAR puts every frustum point above the height band
    high = make_batch(cfg, batch_size=2, seed=5)
    high.cam2lidar[..., 2, 3] += 100.0
    assert (cam.frustum_cells(high, hw) == -1).all()


@pytest.mark.parametrize("backbone,image_size,cameras", [("resnet18", None, CAMERAS[:3]),
                                                         ("resnet10", None, CAMERAS[:2]),
                                                         ("swin_t", (32, 96), CAMERAS[:2])])
def test_forward_backward_shapes(backbone, image_size, cameras):
    torch.manual_seed(0)
    over = {"backbone": backbone} | ({"image_size": image_size} if image_size else {})
    cfg = preset("tiny", **over)
    cam = CameraStream(cfg)
    batch = make_batch(cfg, batch_size=2, cameras=cameras)
    out = cam(batch)
    G, s = cfg.grid.size, cfg.feature_stride
    H, W = cfg.image_size
    assert out["bev"].shape == (2, cfg.bev_channels, G, G)
    assert out["depth"].shape == (2 * len(cameras), cfg.depth_bins, H // s, W // s)
    assert torch.isfinite(out["bev"]).all()
    (out["bev"].square().mean() + out["depth"].mean()).backward()
    for name, mod in [("backbone", cam.backbone), ("fpn", cam.fpn), ("depth_net", cam.depth_net)]:
        grads = [p.grad for p in mod.parameters() if p.requires_grad]
        assert all(g is not None for g in grads) and sum(g.abs().sum() for g in grads) > 0, name


def test_images_are_imagenet_normalised():
    cfg = preset("tiny")
    cam = CameraStream(cfg).eval()
    images = torch.rand(1, 2, 3, *cfg.image_size)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    with torch.no_grad():
        got = cam.backbone_features(images)
        ref = cam.backbone((images[0] - mean) / std)
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b)


def test_backbone_weights_file(tmp_path):
    torch.manual_seed(0)
    tv = torchvision.models.resnet18(weights=None)
    path = tmp_path / "resnet18.pth"
    torch.save(tv.state_dict(), path)
    cam = CameraStream(preset("tiny", backbone_weights=str(path)))
    own = cam.backbone.state_dict()
    for k, v in tv.state_dict().items():
        if not k.startswith("fc."):
            assert torch.equal(own[k], v), k
    fresh = build_backbone("resnet18")
    assert not torch.equal(fresh.conv1.weight, tv.conv1.weight)
    # a state dict of another architecture, a truncated one, a non-torch file, a missing file
    state = tv.state_dict()
    state["layer4.1.conv2.weight"] = torch.zeros(3, 3, 3, 3)
    bad = tmp_path / "bad.pth"
    torch.save(state, bad)
    with pytest.raises(ModelError, match=r"bad\.pth.*wrong shape.*layer4\.1\.conv2\.weight"):
        build_backbone("resnet18", str(bad))
    del state["layer4.1.conv2.weight"]
    torch.save(state, bad)
    with pytest.raises(ModelError, match="missing"):
        build_backbone("resnet18", str(bad))
    with pytest.raises(ModelError, match=r"resnet18\.pth.*swin_t"):
        build_backbone("swin_t", str(path))
    junk = tmp_path / "junk.pth"
    junk.write_text("not a checkpoint")
    with pytest.raises(ModelError, match="junk.pth"):
        build_backbone("resnet18", str(junk))
    with pytest.raises(ModelError, match="nope.pth"):
        build_backbone("resnet18", str(tmp_path / "nope.pth"))


def test_instance_image_norm_cancels_a_per_image_gain_and_offset():
    cfg = preset("tiny", image_norm="instance")
    cam = CameraStream(cfg).eval()
    images = torch.rand(1, 2, 3, *cfg.image_size)
    darker = images.clone()
    darker[0, 0] = 0.3 * darker[0, 0] + 0.05          # dusk on one camera
    darker[0, 1, 2] = 0.6 * darker[0, 1, 2]           # one colour channel of the other
    x = cam.image_norm(images[0])
    torch.testing.assert_close(x.mean((-2, -1)), torch.zeros(2, 3), atol=1e-5, rtol=0)
    torch.testing.assert_close(x.std((-2, -1)), torch.ones(2, 3), atol=5e-3, rtol=0)   # std + 1e-3
    torch.testing.assert_close(cam.image_norm(darker[0]), x, atol=3e-2, rtol=0)
    with torch.no_grad():
        for a, b in zip(cam.backbone_features(darker), cam.backbone_features(images)):
            torch.testing.assert_close(a, b, atol=3e-2, rtol=3e-2)
    # the ImageNet norm does not cancel it (what the option changes)
    inet = CameraStream(preset("tiny")).image_norm
    assert (inet(darker[0]) - inet(images[0])).abs().max() > 0.5
    with pytest.raises(ModelError, match="image_norm"):
        preset("tiny", image_norm="per-pixel").validate()


def tiny_pool_inputs():
    """(tiny config, a batch of two samples, its feature map size h, w) for the splat tests."""
    torch.manual_seed(0)
    cfg = preset("tiny")
    s = cfg.feature_stride
    return cfg, make_batch(cfg, batch_size=2, seed=3), (cfg.image_size[0] // s, cfg.image_size[1] // s)


def test_mean_camera_pool_is_the_depth_weighted_mean_of_each_cell():
    cfg, batch, hw = tiny_pool_inputs()
    summed, meaned = CameraStream(cfg).eval(), CameraStream(cfg.replace(camera_pool="mean")).eval()
    index = summed.frustum_cells(batch, hw)
    L, D = index.shape[:2]
    logits = torch.randn(L, D, *hw)
    context = torch.randn(L, *hw, cfg.context_channels)
    # reference: per cell, sum of p * context over its frustum points / (sum of p + eps)
    p = logits.softmax(1).permute(0, 2, 3, 1)                          # [L, h, w, D]
    cell = index.permute(0, 2, 3, 1)
    n = cfg.camera_grid.size
    num = torch.zeros(2 * n * n, cfg.context_channels)
    den = torch.zeros(2 * n * n)
    ok = cell >= 0
    num.index_add_(0, cell[ok], (p.unsqueeze(-1) * context.unsqueeze(3))[ok])
    den.index_add_(0, cell[ok], p[ok])
    ref = (num / (den[:, None] + 1e-2)).view(2, n, n, -1).permute(0, 3, 1, 2)
    got = meaned.pool(logits, context, index, batch_size=2)
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(summed.pool(logits, context, index, batch_size=2),
                               num.view(2, n, n, -1).permute(0, 3, 1, 2), atol=1e-5, rtol=1e-4)
    # a constant context gives a flat map where cells hold mass: the frustum's density pattern,
    # which the sum keeps in every sample, is gone
    ones = torch.ones_like(context)
    flat, dense = meaned.pool(logits, ones, index, 2), summed.pool(logits, ones, index, 2)
    full = den.view(2, n, n) > 1.0
    assert full.sum() > 10
    assert (flat[:, 0][full] - 1).abs().max() < 0.01 < dense[:, 0][full].std()
    with pytest.raises(ModelError, match="camera_pool"):
        preset("tiny", camera_pool="max").validate()


def test_camera_z_bins_splat_each_height_slice_into_its_own_channels():
    cfg, batch, hw = tiny_pool_inputs()
    Z, C, n = 4, cfg.context_channels, cfg.camera_grid.size
    flat, sliced = CameraStream(cfg).eval(), CameraStream(cfg.replace(camera_z_bins=Z)).eval()
    assert sliced.bev_down.block[0][0].in_channels == Z * C
    index, zindex = flat.frustum_cells(batch, hw), sliced.frustum_cells(batch, hw)
    L, D = index.shape[:2]
    # reference: slice of each point from its LiDAR height, by hand (5 m slices of -10..10 m)
    z = flat.frustum_points(batch, hw)[..., 2]
    iz = ((z + 10.0) // 5.0).long().clamp(0, Z - 1)
    assert len(iz[index >= 0].unique()) >= 2               # the rig sees more than one slice
    ok = index >= 0
    assert torch.equal(zindex < 0, ~ok)
    b, rest = index[ok] // (n * n), index[ok] % (n * n)
    assert torch.equal(zindex[ok], (b * Z + iz[ok]) * n * n + rest)
    logits = torch.randn(L, D, *hw)
    context = torch.randn(L, *hw, C)
    got = sliced.pool(logits, context, zindex, batch_size=2)
    assert got.shape == (2, Z * C, n, n)
    p = logits.softmax(1).permute(0, 2, 3, 1)
    for zz in range(Z):
        m = (iz.permute(0, 2, 3, 1) == zz) & ok.permute(0, 2, 3, 1)
        ref = torch.zeros(2 * n * n, C)
        ref.index_add_(0, index.permute(0, 2, 3, 1)[m], (p.unsqueeze(-1) * context.unsqueeze(3))[m])
        torch.testing.assert_close(got[:, zz * C:(zz + 1) * C], ref.view(2, n, n, C).permute(0, 3, 1, 2),
                                   atol=1e-5, rtol=1e-4)
    # summed over the slices it is the z-collapsed splat
    torch.testing.assert_close(got.view(2, Z, C, n, n).sum(1), flat.pool(logits, context, index, 2),
                               atol=1e-5, rtol=1e-4)
    out = sliced(batch)
    assert out["bev"].shape == (2, cfg.bev_channels, cfg.grid.size, cfg.grid.size)
    with pytest.raises(ModelError, match="camera_z_bins"):
        preset("tiny", camera_z_bins=0)


def test_pool_downsample_keeps_each_fused_cell_to_the_camera_cells_it_covers():
    cfg = preset("tiny")
    n, k = cfg.camera_grid.size, cfg.bev_downsample
    x = torch.randn(1, cfg.context_channels, n, n)
    y = x.clone()
    y[0, :, 5, 6] += 10.0                                  # one camera cell, inside fused cell (5 // k, 6 // k)
    pooled = CameraStream(cfg.replace(camera_downsample="pool")).eval()
    changed = (pooled.downsample(x) - pooled.downsample(y)).abs().amax(1)[0] > 1e-6
    assert changed.shape == (n // k, n // k)
    assert changed.nonzero().tolist() == [[5 // k, 6 // k]]
    # BEVFusion's conv downsample spreads the same change over the neighbouring cells
    conv = CameraStream(cfg).eval()
    assert ((conv.downsample(x) - conv.downsample(y)).abs().amax(1)[0] > 1e-6).sum() > 1
    with pytest.raises(ModelError, match="camera_downsample"):
        preset("tiny", camera_downsample="max").validate()
