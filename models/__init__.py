"""The CRPlace network, its baselines, presets and checkpoints.

    import models
    net = models.build_model("crplace", preset="small", bsf_blocks=1)
    out = net(models.example_batch("small", batch_size=2))   # descriptor, yaw_signature, depth, mask, bev
    models.save_checkpoint("run/best.pt", net, epoch=3)
    net = models.load_checkpoint("run/best.pt")               # net.config is the embedded ModelConfig
"""
from __future__ import annotations

import math

import torch

from .batch import CAMERAS, RADAR_FEATURES, RADARS, Batch
from .checkpoint import load_checkpoint, save_checkpoint
from .config import AGGREGATORS, PRESETS, VARIANTS, ModelConfig, preset as _preset
from .descriptor import estimate_yaw
from .errors import ModelError

__all__ = ["AGGREGATORS", "Batch", "CAMERAS", "ModelConfig", "ModelError", "PRESETS", "RADARS", "RADAR_FEATURES",
           "VARIANTS", "build_model", "config_for", "estimate_yaw", "example_batch", "load_checkpoint", "save_checkpoint"]


def config_for(name: str, preset="small", **overrides) -> ModelConfig:
    """The validated config of variant `name` on `preset` (a preset name or a ModelConfig)."""
    if isinstance(preset, ModelConfig):
        return preset.replace(variant=name, **overrides)
    return _preset(preset, variant=name, **overrides)


def build_model(name: str, preset="small", **overrides):
    """A freshly initialised CRPlaceNet for variant `name` (see VARIANTS) with `preset` + overrides."""
    from .network import CRPlaceNet

    return CRPlaceNet(config_for(name, preset, **overrides))


# ------------------------------------------------------------------------- example batches

# Approximate nuScenes rig in the LiDAR frame: (x, y, z) position and yaw (degrees) of the optical
# axis from +x towards +y, in CAMERAS order; source images 1600 x 900.
_RIG = ((0.8, 0.0, -0.3, 0.0), (0.5, -0.5, -0.3, -55.0), (0.5, 0.5, -0.3, 55.0),
        (-1.0, 0.0, -0.3, 180.0), (-0.1, 0.5, -0.3, 110.0), (-0.1, -0.5, -0.3, -110.0))
_SRC_HW = (900, 1600)


def no_decay_parameters(model) -> list[str]:
    """Names of parameters that weight decay must not pull towards 0: BAMG's radius r (a length
    in grid cells whose value, not its size, matters)."""
    return [n for n, _ in model.named_parameters() if n.endswith("bamg.radius")]


@torch.no_grad()
def constrain_parameters(model) -> None:
    """Project parameters back into their valid range after an optimiser step (BAMG: r >= 0)."""
    bamg = getattr(model, "bamg", None)
    if bamg is not None:
        bamg.radius.clamp_(min=0.0)


def _camera_geometry(cfg: ModelConfig):
    """(intrinsics [N,3,3], cam2lidar [N,4,4], img_aug [N,3,3]) of the example rig."""
    n = cfg.cameras
    K = torch.zeros(n, 3, 3)
    T = torch.zeros(n, 4, 4)
    for i in range(n):
        x, y, z, yaw = _RIG[i % len(_RIG)]
        f = 800.0 if i % len(_RIG) == 3 else 1260.0
        K[i] = torch.tensor([[f, 0.0, 800.0], [0.0, f, 450.0], [0.0, 0.0, 1.0]])
        a = math.radians(yaw)
        fwd = torch.tensor([math.cos(a), math.sin(a), 0.0])
        right = torch.tensor([math.sin(a), -math.cos(a), 0.0])
        down = torch.tensor([0.0, 0.0, -1.0])
        T[i, :3, :3] = torch.stack([right, down, fwd], dim=1)  # columns: camera x, y, z in LiDAR axes
        T[i, :3, 3] = torch.tensor([x, y, z])
        T[i, 3, 3] = 1.0
    # BEVFusion's test-time resize + crop (as crplace_cli/nuscenes/images.py computes it).
    out_h, out_w = cfg.image_size
    scale = out_w * (768 / 704) / _SRC_HW[1]
    new_h, new_w = int(_SRC_HW[0] * scale), int(_SRC_HW[1] * scale)
    top, left = new_h - out_h, int(max(0, new_w - out_w) / 2)
    A = torch.tensor([[scale, 0.0, -left], [0.0, scale, -top], [0.0, 0.0, 1.0]]).expand(n, 3, 3).clone()
    return K, T, A


def _project_depth(points: torch.Tensor, K, T, A, hw, dmin: float, dmax: float) -> torch.Tensor:
    """Sparse depth maps [N, H, W] (metres, 0 = none) of LiDAR points [M, 3] in each camera."""
    h, w = hw
    n = K.shape[0]
    out = torch.full((n, h * w), float("inf"))
    for i in range(n):
        R, t = T[i, :3, :3], T[i, :3, 3]
        pc = (points - t) @ R  # LiDAR -> camera: R^T (p - t)
        z = pc[:, 2]
        uv = (A[i] @ K[i] @ pc.T).T
        u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
        ok = (z >= dmin) & (z < dmax) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        idx = v[ok].long() * w + u[ok].long()
        out[i].scatter_reduce_(0, idx, z[ok], reduce="amin")
    out[torch.isinf(out)] = 0.0
    return out.view(n, h, w)


def example_batch(preset="small", batch_size: int = 1, seed: int = 0) -> Batch:
    """A valid random Batch with `preset`'s shapes: random images, a nuScenes-like camera rig with
    BEVFusion's resize/crop, ~200 static radar points and 3 moving objects of 4 dynamic points
    per sample, and sparse depth maps of a synthetic ground plane + walls seen by the rig."""
    cfg = preset if isinstance(preset, ModelConfig) else _preset(preset)
    g = torch.Generator().manual_seed(seed)
    n = cfg.cameras
    h, w = cfg.image_size
    R = cfg.half_range
    K, T, A = _camera_geometry(cfg)
    lo, hi, _ = cfg.dbound
    images, depth, static, sb, dyn, db = [], [], [], [], [], []
    for b in range(batch_size):
        images.append(torch.rand(n, 3, h, w, generator=g))
        ground = torch.cat([(torch.rand(3000, 2, generator=g) * 2 - 1) * R, torch.full((3000, 1), -1.8)], 1)
        walls = []
        for _ in range(6):
            c = (torch.rand(2, generator=g) * 2 - 1) * (0.6 * R)
            d = torch.nn.functional.normalize(torch.randn(2, generator=g), dim=0)
            s = torch.rand(300, 1, generator=g) * 10 - 5
            zz = torch.rand(300, 1, generator=g) * 4 - 1.8
            walls.append(torch.cat([c + s * d, zz], 1))
        depth.append(_project_depth(torch.cat([ground, *walls]), K, T, A, (h, w), lo, hi))
        p = 200
        pts = torch.zeros(p, len(RADAR_FEATURES))
        pts[:, :2] = (torch.rand(p, 2, generator=g) * 2 - 1) * (0.98 * R)
        pts[:, 2:4] = torch.randn(p, 2, generator=g) * 0.2
        pts[:, 4] = torch.rand(p, generator=g) * 25 - 5
        pts[:, 5] = torch.tensor([1.0, 3.0, 5.0, 7.0])[torch.randint(0, 4, (p,), generator=g)]
        pts[:, 7] = torch.rand(p, generator=g) * 0.4
        static.append(pts)
        sb.append(torch.full((p,), b, dtype=torch.long))
        centres = (torch.rand(3, 1, 2, generator=g) * 2 - 1) * (0.6 * R)
        dp = (centres + torch.randn(3, 4, 2, generator=g)).reshape(-1, 2)
        dyn.append(dp)
        db.append(torch.full((dp.shape[0],), b, dtype=torch.long))
    return Batch(images=torch.stack(images), intrinsics=K.expand(batch_size, -1, -1, -1).clone(),
                 cam2lidar=T.expand(batch_size, -1, -1, -1).clone(), img_aug=A.expand(batch_size, -1, -1, -1).clone(),
                 radar_points=torch.cat(static), radar_batch=torch.cat(sb), dynamic_points=torch.cat(dyn),
                 dynamic_batch=torch.cat(db), depth=torch.stack(depth))
