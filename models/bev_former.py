"""vDiSCO's camera stream (Xu et al., 2023): BEVFormer-style spatial cross-attention, variant `vdisco`.

images -> backbone (strides 8/16/32) -> FPN (stride 8) -> 1x1 projection to `bev_channels`
-> `former_layers` x [deformable self-attention on the BEV queries, spatial cross-attention into
the images, FFN], each with a residual and LayerNorm -> BEV [B, bev_channels, G, G] on
`cfg.grid` -> the same polar-DFT head as CRPlace (models/descriptor.py).

Where this differs from BEVFusion's LSS camera stream (models/camera.py), choice by choice:
- No depth: no depth net, no depth bins (`dbound` unused), no depth loss. LSS lifts every
  feature pixel along its ray with a predicted depth distribution and splats it (push);
  here every BEV cell pulls image features (pull).
- BEV queries: one learnable embedding per BEV cell plus a learnable positional embedding
  (vDiSCO's code: both initialised 0.1 * N(0, 1)), where LSS has no queries at all.
- Pillar anchors: each cell is a pillar with 3-D anchors at the heights `former_heights`
  (BEVFormer's four, evenly spaced over z in [-5, 3] m); each anchor is projected into every
  camera (cam2lidar, intrinsics, img_aug) and is a reference point where it lands in front of
  the camera and inside the image.
- Spatial cross-attention: per camera, deformable attention with `former_points` learned
  offsets per anchor and head around those reference points, softmax weights over all anchors'
  points; the results are averaged over the cameras that see the query (any anchor inside the
  image), then one output projection. Cells no camera sees get nothing from the images.
- Self-attention: deformable attention of the BEV queries over the BEV itself (BEVFormer's
  temporal self-attention without a previous BEV: single frames).
- The BEV is produced directly on the fused grid `cfg.grid` (no camera grid, no strided conv
  downsample): the queries sit at its cells.
Shared with LSS: the backbone, the FPN and the image normalisation (models/camera.py) and the
deformable-attention sampling (models/deform_attn.py).
"""
from __future__ import annotations

import torch
from torch import nn

from .backbones import build_backbone, run_backbone
from .camera import FPN, ImageNorm
from .deform_attn import DeformableAttention, deform_attn_core, reference_points

EPS_DEPTH = 1e-2   # an anchor must lie at least this far (m) in front of the camera


def pillar_anchors(grid, heights) -> torch.Tensor:
    """[G * G, Z, 3] LiDAR xyz of each BEV cell's centre at each height, in query order ix * G + iy."""
    g = grid.size
    c = (torch.arange(g, dtype=torch.float32) + 0.5) * grid.cell - grid.half_range
    xx, yy = torch.meshgrid(c, c, indexing="ij")
    z = torch.tensor(heights, dtype=torch.float32)
    xy = torch.stack([xx.reshape(-1), yy.reshape(-1)], -1)[:, None, :].expand(-1, len(z), 2)
    return torch.cat([xy, z.view(1, -1, 1).expand(xy.shape[0], -1, 1)], -1)


def project_anchors(anchors: torch.Tensor, intrinsics, cam2lidar, img_aug, image_size):
    """Anchors [L, Z, 3] -> (normalised (u, v) [B, N, L, Z, 2], visible [B, N, L, Z] bool).

    camera point = R^T (p - t); model pixel = A K (camera point) / depth; normalised with the
    image edges at 0 and 1 (pixel centres at integers: (u + 0.5) / W), as grid_sample's
    align_corners=False reads a feature map of any stride.
    """
    h, w = image_size
    R, t = cam2lidar[..., :3, :3].float(), cam2lidar[..., :3, 3].float()        # [B, N, 3, 3], [B, N, 3]
    P = img_aug.float() @ intrinsics.float()                                    # [B, N, 3, 3]
    cam = torch.einsum("bnji,bnlzj->bnlzi", R, anchors[None, None] - t[:, :, None, None, :])
    pix = torch.einsum("bnij,bnlzj->bnlzi", P, cam)
    depth = pix[..., 2]
    uv = pix[..., :2] / depth.clamp(min=EPS_DEPTH)[..., None]
    norm = (uv + 0.5) / uv.new_tensor((w, h))
    visible = (depth > EPS_DEPTH) & (norm > 0).all(-1) & (norm < 1).all(-1)
    return norm, visible


class SpatialCrossAttention(DeformableAttention):
    """BEV queries attend to the camera features at their projected pillar anchors.

    `points` of the parent = anchors x points per anchor; the parent's value/output projections
    and its init are reused, the sampling (several reference points per query and camera) is
    its own.
    """

    def __init__(self, dim: int, heads: int, anchors: int, points_per_anchor: int):
        super().__init__(dim, heads, anchors * points_per_anchor)
        self.anchors, self.per_anchor = anchors, points_per_anchor

    def forward(self, query, anchors_uv, visible, feats):
        """query [B, L, C]; anchors_uv [B, N, L, Z, 2]; visible [B, N, L, Z]; feats [B, N, C, h, w]."""
        b, n, c, h, w = feats.shape
        l, z, p = query.shape[1], self.anchors, self.per_anchor
        v = self.value_proj(feats.flatten(3).transpose(2, 3))                    # [B, N, hw, C]
        v = v.transpose(2, 3).reshape(b * n, self.heads, c // self.heads, h, w)
        off = self.sampling_offsets(query).view(b, 1, l, self.heads, z, p, 2) / query.new_tensor((w, h))
        loc = anchors_uv[:, :, :, None, :, None, :] + off                          # [B, N, L, heads, Z, P, 2]
        wts = self.attention_weights(query).view(b, 1, l, self.heads, z * p).softmax(-1)
        out = deform_attn_core(v, loc.reshape(b * n, l, self.heads, z * p, 2),
                               wts.expand(b, n, l, self.heads, z * p).reshape(b * n, l, self.heads, z * p))
        hit = visible.any(-1).to(out.dtype)                                        # [B, N, L]
        out = (out.view(b, n, l, c) * hit[..., None]).sum(1) / hit.sum(1).clamp(min=1.0)[..., None]
        return self.output_proj(out)


class FormerLayer(nn.Module):
    """Self-attention, spatial cross-attention, FFN; each residual + LayerNorm (post-norm)."""

    def __init__(self, dim: int, heads: int, points: int, anchors: int, per_anchor: int, ffn: int):
        super().__init__()
        self.self_attn = DeformableAttention(dim, heads, points)
        self.cross_attn = SpatialCrossAttention(dim, heads, anchors, per_anchor)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn), nn.ReLU(inplace=True), nn.Linear(ffn, dim))
        self.norms = nn.ModuleList(nn.LayerNorm(dim) for _ in range(3))

    def forward(self, q, pos, ref, g: int, anchors_uv, visible, feats):
        bev = q.transpose(1, 2).reshape(q.shape[0], q.shape[2], g, g)
        q = self.norms[0](q + self.self_attn(q + pos, ref, bev))
        q = self.norms[1](q + self.cross_attn(q + pos, anchors_uv, visible, feats))
        return self.norms[2](q + self.ffn(q))


class BEVFormerStream(nn.Module):
    """Images of a `Batch` -> camera BEV [B, bev_channels, G, G] on `cfg.grid`."""

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        c, g = cfg.bev_channels, cfg.grid.size
        self.backbone = build_backbone(cfg.backbone, cfg.backbone_weights)
        self.fpn = FPN(self.backbone.out_channels, cfg.fpn_channels)
        self.input_proj = nn.Conv2d(cfg.fpn_channels, c, 1)
        self.image_norm = ImageNorm(cfg.image_norm)
        self.queries = nn.Parameter(0.1 * torch.randn(g * g, c))
        self.query_pos = nn.Parameter(0.1 * torch.randn(g * g, c))
        z = len(cfg.former_heights)
        self.layers = nn.ModuleList(FormerLayer(c, cfg.attn_heads, cfg.attn_points, z, cfg.former_points, cfg.former_ffn)
                                    for _ in range(cfg.former_layers))
        self.register_buffer("anchors", pillar_anchors(cfg.grid, cfg.former_heights), persistent=False)
        self.register_buffer("ref", reference_points(g, g), persistent=False)

    def image_features(self, images: torch.Tensor) -> torch.Tensor:
        """[B, N, 3, H, W] in [0, 1] -> [B, N, bev_channels, H/8, W/8]."""
        b, n = images.shape[:2]
        feats = run_backbone(self.backbone, self.image_norm(images.flatten(0, 1)), self.cfg.backbone_frozen)
        x = self.input_proj(self.fpn(feats))
        return x.view(b, n, *x.shape[1:])

    def forward(self, batch) -> torch.Tensor:
        feats = self.image_features(batch.images)
        with torch.autocast(device_type=feats.device.type, enabled=False):
            uv, visible = project_anchors(self.anchors, batch.intrinsics, batch.cam2lidar, batch.img_aug,
                                          batch.images.shape[-2:])
        b, g = feats.shape[0], self.cfg.grid.size
        q = self.queries[None].expand(b, -1, -1)
        pos = self.query_pos[None]
        for layer in self.layers:
            q = layer(q, pos, self.ref, g, uv.to(q.dtype), visible, feats)
        return q.transpose(1, 2).reshape(b, -1, g, g).contiguous()
