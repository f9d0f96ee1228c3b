"""The assembled network for every variant (paper Fig. 2 and the baselines of Tables I-III).

| variant          | camera | radar | BAMG | fusion                         |
|------------------|--------|-------|------|--------------------------------|
| crplace          | yes    | yes   | yes  | BSF with the background mask   |
| crplace-no-bamg  | yes    | yes   | no   | BSF, all-ones mask             |
| bamg-convfuser   | yes    | yes   | yes  | mask x both maps, ConvFuser    |
| bevfusion-cr     | yes    | yes   | no   | ConvFuser                      |
| bevfusion-c      | yes    | no    | no   | camera BEV                     |
| bevfusion-r      | no     | yes   | no   | radar BEV                      |
| netvlad-front    | front camera backbone features + NetVLAD, no BEV               |
| autoplace        | no     | radar image + VGG + LSTM (models/autoplace.py), no BEV |
| vdisco           | BEVFormer spatial cross-attention (models/bev_former.py), no radar; DFT head |

`forward(batch)` returns a dict: `descriptor` [B, D] (L2-normalised), `yaw_signature`
[B, rings, S] (None for netvlad-front and autoplace, which have no BEV of the grid), `depth`
(depth logits [B*N, D, h, w], None without an LSS camera stream), `mask` ([B, 1, G, G]
background mask, None without BAMG) and `bev` (the fused BEV [B, C, G, G], None for
netvlad-front and autoplace), `radar_bev` (F_R before fusion, None without radar) and
`stream_descriptors` (the per-stream descriptors of `stream_heads` in training mode, else ()).
"""
from __future__ import annotations

import torch
from torch import nn

from .bamg import BAMG
from .batch import Batch
from .blocks import residual_blocks
from .bsf import BSF
from .config import ModelConfig
from .descriptor import CameraGlobalHead, NetVLADHead, Whitening, build_head, full_precision, join_descriptors
from .errors import ModelError
from .fusers import ConvFuser
from .radar import RadarStream

USES_CAMERA = {"crplace", "crplace-no-bamg", "bamg-convfuser", "bevfusion-cr", "bevfusion-c"}
USES_RADAR = {"crplace", "crplace-no-bamg", "bamg-convfuser", "bevfusion-cr", "bevfusion-r"}   # a radar BEV stream
READS_RADAR = USES_RADAR | {"autoplace"}                           # radar points in any form (AutoPlace: its own image)
USES_BAMG = {"crplace", "bamg-convfuser"}
USES_BSF = {"crplace", "crplace-no-bamg"}
USES_CONVFUSER = {"bamg-convfuser", "bevfusion-cr"}
HAS_IMAGE_BACKBONE = USES_CAMERA | {"netvlad-front", "vdisco"}   # what `backbone_frozen` applies to


def bev_encoder(cfg: ModelConfig) -> nn.Module:
    """Optional BEV encoder between fusion and head: `cfg.bev_encoder_blocks` residual blocks
    (models/blocks.py; 0 in the paper's CRPlace, which feeds the fused map to the head directly)."""
    return residual_blocks(cfg.bev_channels, cfg.bev_encoder_blocks)


class FrontCameraNetVLAD(nn.Module):
    """netvlad-front: backbone features (stride 32) of CAM_FRONT -> 3x3 conv -> NetVLAD."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        from .backbones import build_backbone
        from .camera import ImageNorm

        self.frozen = cfg.backbone_frozen
        self.backbone = build_backbone(cfg.backbone, cfg.backbone_weights)
        self.head = NetVLADHead(cfg, in_channels=self.backbone.out_channels[-1])
        self.image_norm = ImageNorm(cfg.image_norm)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        from .backbones import run_backbone

        feats = run_backbone(self.backbone, self.image_norm(images[:, 0]), self.frozen)[-1]
        with full_precision(feats):
            return self.head(feats.float(), with_signature=False)[0]


class CRPlaceNet(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        cfg.validate()
        self.config = cfg
        v = cfg.variant
        self.has_camera = v in USES_CAMERA          # camera BEV stream (depth logits, depth loss)
        self.front = FrontCameraNetVLAD(cfg) if v == "netvlad-front" else None
        self.autoplace = None
        if v == "autoplace":
            from .autoplace import AutoPlace

            self.autoplace = AutoPlace(cfg)
        self.former = None
        if v == "vdisco":
            from .bev_former import BEVFormerStream

            self.former = BEVFormerStream(cfg)
        if self.has_camera:
            from .camera import CameraStream

            self.camera = CameraStream(cfg)
        else:
            self.camera = None
        self.radar = RadarStream(cfg) if v in USES_RADAR else None
        self.bamg = BAMG(cfg) if v in USES_BAMG else None
        self.bsf = BSF(cfg) if v in USES_BSF else None
        self.fuser = ConvFuser(2 * cfg.bev_channels, cfg.bev_channels) if v in USES_CONVFUSER else None
        # fusion_residual: the camera BEV passes through and the fusion adds to it, from nothing
        # at initialisation (ReZero's zero-initialised scale), so training starts from the camera
        # model and fusion cannot lose the camera map (issue 9, finding 108; not in the paper)
        two_streams = self.camera is not None and self.radar is not None
        if cfg.fusion_residual and not two_streams:
            raise ModelError(f"fusion_residual needs a camera and a radar BEV stream, which {v} does not have")
        self.fusion_scale = nn.Parameter(torch.zeros(1, cfg.bev_channels, 1, 1)) if cfg.fusion_residual else None
        self.bev_encoder = bev_encoder(cfg) if self.front is None and self.autoplace is None and cfg.bev_encoder_blocks else None
        self.head = build_head(cfg) if self.front is None and self.autoplace is None else None
        if cfg.camera_global != "none" and self.camera is None:
            raise ModelError(f"camera_global needs the LSS camera stream, which {v} does not have")
        if cfg.backbone_frozen and v not in HAS_IMAGE_BACKBONE:
            raise ModelError(f"backbone_frozen needs an image backbone, which {v} does not have")
        if cfg.stream_heads != "none" and not two_streams:
            raise ModelError(f"stream_heads needs a camera and a radar BEV stream, which {v} does not have")
        # auxiliary training-only heads on F_C and F_R (`stream_descriptors`; crplace_cli/train.py)
        self.stream_head_modules = (nn.ModuleList([build_head(cfg), build_head(cfg)])
                                    if cfg.stream_heads == "separate" else None)
        if cfg.stream_join and cfg.stream_heads != "separate":
            raise ModelError("stream_join (late fusion) needs stream_heads=separate: the descriptor joins the two stream heads'")
        self.camera_global = (CameraGlobalHead(cfg, self.camera.backbone.out_channels[-1])
                              if cfg.camera_global != "none" else None)
        # the descriptor PCA-whitened, fitted after training (`crplace whiten`; issue 9, finding 123)
        self.whitening = None
        if cfg.whiten_dims:
            if cfg.whiten_dims > self.raw_descriptor_dim:
                raise ModelError(f"whiten_dims {cfg.whiten_dims} exceeds the descriptor's {self.raw_descriptor_dim} dims")
            self.whitening = Whitening(self.raw_descriptor_dim, cfg.whiten_dims)

    @property
    def descriptor_dim(self) -> int:
        return self.config.whiten_dims or self.raw_descriptor_dim

    @property
    def raw_descriptor_dim(self) -> int:
        """The descriptor's size before any whitening."""
        if self.autoplace is not None:
            return self.autoplace.dim
        if self.front is not None:
            return self.front.head.dim
        if self.config.stream_join:
            return 2 * self.head.dim
        return self.head.dim + (self.camera_global.dim if self.camera_global is not None else 0)

    @property
    def needs(self) -> dict:
        """What `forward` reads of a Batch, so a loader can skip the rest: `cameras`, how many
        leading cameras (images and geometry; 0 = none, netvlad-front only CAM_FRONT), `radar`."""
        v = self.config.variant
        cameras = 1 if v == "netvlad-front" else (self.config.cameras if (self.has_camera or self.former is not None) else 0)
        return {"cameras": cameras, "radar": v in READS_RADAR}

    # -- stages (kept separate for benchmarks) -----------------------------------------------
    def radar_bev(self, batch: Batch) -> torch.Tensor:
        return self.radar(batch.radar_points, batch.radar_batch, batch.batch_size)

    def background_mask(self, batch: Batch) -> torch.Tensor:
        return self.bamg(batch.dynamic_points[:, :2], batch.dynamic_batch, batch.batch_size)

    def fuse(self, cam: torch.Tensor | None, radar: torch.Tensor | None, mask: torch.Tensor | None) -> torch.Tensor:
        if self.bsf is not None:
            fused = self.bsf(cam, radar, mask)
        elif self.fuser is not None:
            fused = self.fuser(cam * mask, radar * mask) if mask is not None else self.fuser(cam, radar)
        else:
            return cam if cam is not None else radar
        return fused if self.fusion_scale is None else cam + self.fusion_scale * fused

    def forward(self, batch: Batch) -> dict:
        out = self.raw_forward(batch)
        if self.whitening is not None:
            with full_precision(out["descriptor"]):
                out["descriptor"] = self.whitening(out["descriptor"].float())
        return out

    def raw_forward(self, batch: Batch) -> dict:
        """forward without the whitening (`whiten_dims`): what the network itself computes."""
        if self.front is not None:
            return {"descriptor": self.front(batch.images), "yaw_signature": None, "depth": None, "mask": None, "bev": None,
                    "radar_bev": None}
        if self.autoplace is not None:
            return {"descriptor": self.autoplace(batch), "yaw_signature": None, "depth": None, "mask": None, "bev": None,
                    "radar_bev": None}
        cam = depth = radar = mask = image_feats = None
        if self.former is not None:
            cam = self.former(batch)
        if self.camera is not None:
            out = self.camera(batch)
            cam, depth, image_feats = out["bev"], out["depth"], out["image_features"]
        if self.radar is not None:
            radar = self.radar_bev(batch)
        if self.config.stream_join:
            return self.late_fusion(cam, radar, depth)
        if self.bamg is not None:
            mask = self.background_mask(batch)
        bev = self.fuse(cam, radar, mask)
        if self.bev_encoder is not None:
            bev = self.bev_encoder(bev)
        with full_precision(bev):
            descriptor, signature = self.head(bev.float())
            if self.camera_global is not None:
                descriptor = join_descriptors(descriptor, self.camera_global(image_feats),
                                              self.config.camera_global_weight)
        # radar_bev: F_R before BAMG / BSF (the bev-align re-ranking of db/rerank.py reads it)
        return {"descriptor": descriptor, "yaw_signature": signature, "depth": depth, "mask": mask, "bev": bev,
                "radar_bev": radar, "stream_descriptors": self.stream_descriptors(cam, radar)}

    def late_fusion(self, cam: torch.Tensor, radar: torch.Tensor, depth) -> dict:
        """`stream_join` w > 0: no BEV fusion; each stream's BEV through its own head, the two
        descriptors joined as [d_C, w d_R] / sqrt(1 + w^2) (not in the paper: issue 9, finding 115,
        where joining separately trained camera and radar models' descriptors beat both). The yaw
        signature is the camera head's; `bev` is F_C."""
        heads = self.stream_heads()
        with full_precision(cam):
            d_cam, signature = heads[0](cam.float())
            d_radar = heads[1](radar.float())[0]
            descriptor = join_descriptors(d_cam, d_radar, self.config.stream_join)
        return {"descriptor": descriptor, "yaw_signature": signature, "depth": depth, "mask": None, "bev": cam,
                "radar_bev": radar, "stream_descriptors": (d_cam, d_radar) if self.training else ()}

    def stream_descriptors(self, cam: torch.Tensor | None, radar: torch.Tensor | None) -> tuple:
        """Descriptors of F_C and F_R on their own, in training mode with `stream_heads` (else ()):
        an auxiliary loss on them keeps each stream a place descriptor by itself, so the fusion
        has two good inputs to combine (not in the paper). "shared" runs the main head on each
        stream, "separate" a head of its own (unused at inference)."""
        if self.config.stream_heads == "none" or not self.training:
            return ()
        with full_precision(cam):
            return tuple(h(x.float())[0] for h, x in zip(self.stream_heads(), (cam, radar)))

    def stream_heads(self) -> tuple:
        """(camera head, radar head) that make the per-stream descriptors: the stream heads of
        `stream_heads=separate`, else the main head for both."""
        return tuple(self.stream_head_modules) if self.stream_head_modules is not None else (self.head, self.head)
