"""Camera stream of CRPlace (paper §III-A, BEVFusion's LSS camera branch; DESIGN §6).

images -> backbone (strides 8/16/32) -> FPN (stride 8) -> depth net (D bins + C context)
-> lift (softmax depth x context) at frustum points -> splat onto the camera grid (sum, z
collapsed; or `camera_z_bins` height slices stacked as channels) -> conv / strided conv / conv
block -> F_C [B, bev_channels, G, G] on `cfg.grid`.

Geometry: a frustum point is a model-input pixel (u', v') and a depth d along the camera z axis.
`img_aug` A maps source pixels to model pixels, so the source pixel is A^-1 [u', v', 1], the
camera point is d K^-1 A^-1 [u', v', 1], and `cam2lidar` takes it to the LiDAR frame.
The frustum (u', v', d) is fixed per image size; per batch only 3x3 / 4x4 matrices change.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .backbones import build_backbone, run_backbone
from .batch import Batch
from .bev_pool import flat_cell_index, lss_pool
from .config import ModelConfig

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class ImageNorm(nn.Module):
    """Normalisation of images in [0, 1] before the backbone.

    imagenet: torchvision's ImageNet mean/std, as its (pretrained) backbones expect.
    instance: each image, each colour channel, to zero mean and unit std over its pixels: a global
    brightness or contrast change (dusk, rain haze) no longer reaches the backbone, as the
    non-learned thumbnail baseline (crplace_cli/baselines.py) normalises its thumbnails.
    """

    def __init__(self, mode: str = "imagenet"):
        super().__init__()
        self.mode = mode
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.mode == "instance":
            mean = x.mean((-2, -1), keepdim=True)
            return (x - mean) / (x.std((-2, -1), keepdim=True) + 1e-3)
        return (x - self.mean.to(x.dtype)) / self.std.to(x.dtype)
Z_RANGE = (-10.0, 10.0)   # frustum points outside this height band (metres, LiDAR z) are dropped


# ---------------------------------------------------------------------------------- geometry

def depth_values(dbound, device=None) -> torch.Tensor:
    """[D] depth of each bin: the bin centres lo + (k + 0.5) * step."""
    lo, hi, step = dbound
    d = int(round((hi - lo) / step))
    return lo + (torch.arange(d, device=device, dtype=torch.float32) + 0.5) * step


def feature_pixels(image_size, stride: int, device=None) -> torch.Tensor:
    """[h, w, 2] model-input pixel (u', v') at the centre of each feature cell.

    Feature cell j covers pixels [j * s, (j + 1) * s); with pixel centres at integers its centre
    is j * s + (s - 1) / 2.
    """
    H, W = image_size
    off = (stride - 1) / 2
    v = torch.arange(H // stride, device=device, dtype=torch.float32) * stride + off
    u = torch.arange(W // stride, device=device, dtype=torch.float32) * stride + off
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([uu, vv], -1)


def frustum(image_size, stride: int, dbound, device=None) -> torch.Tensor:
    """[D, h, w, 3] frustum points (u', v', d) in model-input pixels and metres."""
    uv = feature_pixels(image_size, stride, device)
    d = depth_values(dbound, device)
    D, (h, w) = d.shape[0], uv.shape[:2]
    return torch.cat([uv.expand(D, h, w, 2), d.view(D, 1, 1, 1).expand(D, h, w, 1)], -1)


def pixel_to_lidar(intrinsics: torch.Tensor, cam2lidar: torch.Tensor, img_aug: torch.Tensor):
    """(M [..., 3, 3], t [..., 3]) with LiDAR xyz = d * M @ [u', v', 1] + t.

    M = R K^-1 A^-1 (computed in float64, returned in float32); t = camera origin in LiDAR frame.
    """
    k = intrinsics.double()
    a = img_aug.double()
    T = cam2lidar.double()
    M = T[..., :3, :3] @ torch.linalg.inv(k) @ torch.linalg.inv(a)
    return M.float(), T[..., :3, 3].float()


def frustum_to_lidar(uvd: torch.Tensor, intrinsics: torch.Tensor, cam2lidar: torch.Tensor,
                     img_aug: torch.Tensor) -> torch.Tensor:
    """LiDAR xyz of model-input pixels (u', v') at camera depth d.

    uvd: [*S, 3] points (e.g. `frustum(...)`), shared by all cameras; matrices [*L, 3, 3] /
    [*L, 4, 4] (L may be empty). Returns [*L, *S, 3].
    """
    M, t = pixel_to_lidar(intrinsics, cam2lidar, img_aug)
    lead, shape = M.shape[:-2], uvd.shape[:-1]
    p = uvd.reshape(-1, 3).float()
    ray = torch.cat([p[:, :2], torch.ones_like(p[:, :1])], -1) * p[:, 2:3]            # [P, 3]
    xyz = torch.einsum("lij,pj->lpi", M.reshape(-1, 3, 3), ray) + t.reshape(-1, 1, 3)
    return xyz.reshape(*lead, *shape, 3)


# ---------------------------------------------------------------------------------- modules

def conv_bn_relu(cin: int, cout: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class FPN(nn.Module):
    """Fuses strides 8/16/32 into one stride-8 map of `out_channels`.

    1x1 lateral conv per level, top-down bilinear upsample + add, then a depthwise-separable 3x3
    smoothing conv (a dense 3x3 at 256 channels on 6 x 32 x 88 would cost ~20 GFLOP alone).
    """

    def __init__(self, in_channels, out_channels: int):
        super().__init__()
        self.lateral = nn.ModuleList(conv_bn_relu(c, out_channels, 1) for c in in_channels)
        self.smooth = nn.Sequential(
            nn.Conv2d(out_channels, out_channels, 3, 1, 1, groups=out_channels, bias=False),
            conv_bn_relu(out_channels, out_channels, 1),
        )

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        x = self.lateral[-1](feats[-1])
        for i in range(len(feats) - 2, -1, -1):
            y = self.lateral[i](feats[i])
            x = y + F.interpolate(x, size=y.shape[-2:], mode="bilinear", align_corners=False)
        return self.smooth(x)


class BEVDownsample(nn.Module):
    """conv -> strided conv -> conv (BEVFusion's camera downsample): camera grid -> fused grid."""

    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.block = nn.Sequential(conv_bn_relu(cin, cout), conv_bn_relu(cout, cout, 3, stride), conv_bn_relu(cout, cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.block(x)


class BEVPoolDownsample(nn.Module):
    """Average pool -> 1x1 conv: camera grid -> fused grid without spatial filters (model option
    `camera_downsample="pool"`, not BEVFusion's). Each fused cell is the mean of the camera cells
    it covers, projected: what the lift put where stays there. Issue 9, findings 103-104 (demo
    city, the tables' budget with the depth loss and `camera_pool=mean`, seed 0, val R@1 of the
    maps flattened): the lifted map held .59 and the conv downsample's output .45; with the pool
    the camera BEV held .55, but the fused map .45 and the descriptor .39 (conv: .44)."""

    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.pool = nn.AvgPool2d(stride)
        self.proj = conv_bn_relu(cin, cout, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(self.pool(x))


class CameraStream(nn.Module):
    """Images of a `Batch` -> camera BEV feature F_C on `cfg.grid`, plus depth logits.

    The stages are separate methods so benchmarks can time them: `backbone_features`, `neck`,
    `view_transform` (depth net + frustum geometry), `pool` (lift + splat), `downsample`.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = build_backbone(cfg.backbone, cfg.backbone_weights)
        self.fpn = FPN(self.backbone.out_channels, cfg.fpn_channels)
        self.D, self.C = cfg.depth_bins, cfg.context_channels
        self.depth_net = nn.Conv2d(cfg.fpn_channels, self.D + self.C, 1)
        self.Z = cfg.camera_z_bins
        down = BEVPoolDownsample if cfg.camera_downsample == "pool" else BEVDownsample
        self.bev_down = down(self.C * self.Z, cfg.bev_channels, cfg.bev_downsample)
        self.image_norm = ImageNorm(cfg.image_norm)
        self.register_buffer("depths", depth_values(cfg.dbound), persistent=False)
        self._pixels: dict = {}

    # -- stages ------------------------------------------------------------------------------
    def backbone_features(self, images: torch.Tensor) -> list[torch.Tensor]:
        """[B, N, 3, H, W] (or [L, 3, H, W]) images in [0, 1] -> features at strides 8/16/32."""
        x = images.flatten(0, 1) if images.dim() == 5 else images
        return run_backbone(self.backbone, self.image_norm(x), self.cfg.backbone_frozen)

    def neck(self, feats: list[torch.Tensor]) -> torch.Tensor:
        """[L, fpn_channels, H/8, W/8]."""
        return self.fpn(feats)

    def view_transform(self, x: torch.Tensor, batch: Batch):
        """Depth net and frustum geometry.

        Returns depth logits [L, D, h, w], context [L, h, w, C] (channels last, as the pooling
        wants it) and the flattened camera-grid cell of every frustum point [L, D, h, w]
        (-1 = outside the grid or the height band; a view that is pixel-major in memory).
        """
        out = self.depth_net(x)
        depth = out[:, : self.D].contiguous()                           # plain NCHW
        context = out[:, self.D:].permute(0, 2, 3, 1).contiguous()
        index = self.frustum_cells(batch, x.shape[-2:])
        return depth, context, index

    def pool(self, depth_logits: torch.Tensor, context: torch.Tensor, index: torch.Tensor,
             batch_size: int) -> torch.Tensor:
        """Lift (softmax depth x context) and splat: [B, C, NX, NY] on `cfg.camera_grid`
        (a channels-last view, which the downsampling convs take as is).

        camera_pool "sum" is LSS's sum over the frustum points of a cell. "mean" divides it by
        the cell's summed depth probability (a depth-weighted mean; empty cells stay 0): with sum,
        the fixed frustum geometry (many points near the ego, few far away) puts the same
        density pattern into every sample's map, which the polar DFT head then describes.

        With `camera_z_bins` Z > 1 each sample's frustum points are splatted into Z height slices
        of Z_RANGE (`frustum_cells` gives slice z of sample b the pseudo-sample b * Z + z), and the
        slices are stacked as channels, [B, Z * C, NX, NY] (slice-major): the sum over a whole
        column otherwise mixes a facade's ground floor with its roofline and the ground with what
        stands on it.
        """
        prob = depth_logits.softmax(1)
        rows = batch_size * self.Z
        if self.cfg.camera_pool == "sum":
            pooled = lss_pool(prob, context, index, self.cfg.camera_grid, rows)
        else:  # one splat of [context, 1]: the last channel is the cell's summed depth probability
            pooled = lss_pool(prob, torch.cat([context, torch.ones_like(context[..., :1])], -1), index,
                              self.cfg.camera_grid, rows)
            pooled = pooled[:, :-1] / (pooled[:, -1:] + 1e-2)
        if self.Z == 1:
            return pooled
        n = pooled.shape[-1]
        return pooled.reshape(batch_size, self.Z * pooled.shape[1], n, n)

    def downsample(self, bev: torch.Tensor) -> torch.Tensor:
        """Camera grid -> fused grid `cfg.grid`, `cfg.bev_channels` channels (contiguous NCHW)."""
        return self.bev_down(bev).contiguous()

    def lift_splat(self, x: torch.Tensor, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """FPN features -> (F_C, depth logits): view transform, pool and downsample, the part
        after the neck (one unit for activation checkpointing)."""
        depth, context, index = self.view_transform(x, batch)
        return self.downsample(self.pool(depth, context, index, batch.images.shape[0])), depth

    def forward(self, batch: Batch) -> dict:
        """{"bev": F_C, "depth": depth logits, "image_features": the backbone's stride-32 features
        [L, C, H/32, W/32] (for the optional per-camera descriptor, models/descriptor.py)}."""
        feats = self.backbone_features(batch.images)
        bev, depth = self.lift_splat(self.neck(feats), batch)
        return {"bev": bev, "depth": depth, "image_features": feats[-1]}

    # -- geometry ----------------------------------------------------------------------------
    def feature_pixels(self, hw, device) -> torch.Tensor:
        """Cached [h, w, 2] model pixels of the feature cells for this image size."""
        s = self.cfg.feature_stride
        key = (int(hw[0]), int(hw[1]), str(device))
        if key not in self._pixels:
            self._pixels[key] = feature_pixels((key[0] * s, key[1] * s), s, device)
        return self._pixels[key]

    def frustum_points(self, batch: Batch, hw) -> torch.Tensor:
        """[L, D, h, w, 3] LiDAR xyz of the frustum points of every image (L = B * N)."""
        uv = self.feature_pixels(hw, batch.intrinsics.device)
        with torch.autocast(device_type=uv.device.type, enabled=False):
            M, t = pixel_to_lidar(batch.intrinsics.flatten(0, 1), batch.cam2lidar.flatten(0, 1),
                                  batch.img_aug.flatten(0, 1))
            uv1 = torch.cat([uv, torch.ones_like(uv[..., :1])], -1)                     # [h, w, 3]
            rays = torch.einsum("lij,hwj->lhwi", M, uv1)                                # [L, h, w, 3]
            d = self.depths.float().view(1, 1, 1, -1, 1)
            # built pixel-major in memory ([L, h, w, D, 3]) and returned as a [L, D, h, w] view:
            # the cell index inherits that layout, which is the order `lss_pool` wants
            xyz = rays.unsqueeze(3) * d + t.view(-1, 1, 1, 1, 3)
            return xyz.permute(0, 3, 1, 2, 4)

    def frustum_cells(self, batch: Batch, hw) -> torch.Tensor:
        """[L, D, h, w] flattened (b, ix, iy) camera-grid cell of each frustum point, -1 = dropped.

        With Z = `camera_z_bins` > 1, b is b * Z + (height slice of the point), Z equal slices of
        Z_RANGE (see `pool`)."""
        xyz = self.frustum_points(batch, hw)
        B, N = batch.intrinsics.shape[:2]
        b = torch.arange(B, device=xyz.device).repeat_interleave(N).view(-1, 1, 1, 1)
        z = xyz[..., 2]
        if self.Z > 1:
            lo, hi = Z_RANGE
            iz = torch.floor((z - lo) * (self.Z / (hi - lo))).long().clamp_(0, self.Z - 1)
            b = b * self.Z + iz
        return flat_cell_index(xyz[..., :2], b, self.cfg.camera_grid, (z > Z_RANGE[0]) & (z < Z_RANGE[1]))
