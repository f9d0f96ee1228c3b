"""Training-time augmentation of a `models.batch.Batch` (not in the paper; off in its recipe).

Why: on small datasets the descriptor keys on appearance (rain queries retrieve rain database
frames) and on the exact pose of a drive. Each augmentation here changes what a place looks like
without changing where it is, so the triplet loss can only be lowered by what stays:

- `yaw`: a random rotation of the whole sample about the LiDAR z axis, applied consistently to
  the radar points (positions and velocities), the dynamic points and the cameras' extrinsics
  (cam2lidar), so the camera BEV turns with the radar BEV. The DFT head is invariant to such a
  rotation by construction; the layers before it are not, and learn to be robust to it.
- `photometric` (probability per sample): one global change shared by the six cameras, as
  weather and lighting are global: brightness (log-uniform, down to night-like darkness),
  contrast, fog (blend towards a grey level), a 3x3 blur, Gaussian noise.
- `camera_dropout` (probability per sample, fusion models only): the six images are blanked,
  so the fusion must lean on radar when the images fail.
- `radar_blank` (probability per sample, fusion models only, never a sample whose cameras were
  blanked): every static radar point is dropped, so the camera stream must carry the descriptor
  alone. A fused model trained without it learns to ignore its cameras: blanking them at
  inference did not change its validation recall (issue 9, finding 31), because the radar
  stream lowers the triplet loss first and the camera stream then gets little gradient. With
  radar_blank=0.3 (whole frames, three extra cities, finding 32) blanking the cameras cost 5-11 of
  71 val queries instead of 1-2, but val R@1 over two seeds was level with the model without it
  (+1.4 points): it is off everywhere by default.
- `radar_dropout` (fraction of static radar points dropped per sample) and `radar_jitter`
  (std in metres of a Gaussian offset of each static point's x, y).

Every draw comes from the `torch.Generator` passed in, so a training run stays reproducible.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

from .errors import CRPlaceError


BOOL_WORDS = {"1": True, "true": True, "yes": True, "on": True, "0": False, "false": False, "no": False, "off": False}


@dataclass
class Augment:
    yaw: bool = False
    photometric: float = 0.0
    camera_dropout: float = 0.0
    radar_dropout: float = 0.0
    radar_jitter: float = 0.0
    radar_blank: float = 0.0

    @property
    def active(self) -> bool:
        return bool(self.yaw or self.photometric or self.camera_dropout or self.radar_dropout or self.radar_jitter
                    or self.radar_blank)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def parse(cls, spec) -> "Augment":
        """From a dict or from `key=value,key=value` (a bare key means true / 1.0); "none" is empty."""
        if isinstance(spec, Augment):
            return spec
        if isinstance(spec, dict):
            items = dict(spec)
        else:
            items = {}
            for part in [p.strip() for p in str(spec or "").split(",") if p.strip() and p.strip() != "none"]:
                k, sep, v = part.partition("=")
                if sep and not v.strip():
                    raise CRPlaceError(f"augmentation {part!r}: give a value after '=' (or the bare key for true / 1.0)")
                items[k.strip().replace("-", "_")] = v.strip() if sep else "1"
        known = {f.name: f for f in fields(cls)}
        out = {}
        for k, v in items.items():
            if k not in known:
                raise CRPlaceError(f"unknown augmentation {k!r}; choose from {', '.join(known)}")
            if known[k].type in (bool, "bool"):
                word = str(int(v)) if isinstance(v, (bool, int, float)) and v in (0, 1) else str(v).strip().lower()
                if word not in BOOL_WORDS:
                    raise CRPlaceError(f"augmentation {k}={v!r}: not true or false (1/0, yes/no, on/off)")
                out[k] = BOOL_WORDS[word]
                continue
            try:
                val = float(v)
            except ValueError:
                raise CRPlaceError(f"augmentation {k}={v!r}: not a number") from None
            if not (0.0 <= val <= (10.0 if k == "radar_jitter" else 1.0)):     # (nan fails too)
                raise CRPlaceError(f"augmentation {k}={v}: out of range")
            out[k] = val
        return cls(**out)


def _rot_z(theta):
    import torch

    c, s = torch.cos(theta), torch.sin(theta)
    z, o = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack([torch.stack([c, -s, z]), torch.stack([s, c, z]), torch.stack([z, z, o])]).permute(2, 0, 1)


def rotate_batch(batch, theta):
    """The batch with sample b turned by theta[b] radians about z (counter-clockwise from +x)."""
    import torch

    R = _rot_z(theta.to(batch.cam2lidar.dtype))                         # [B, 3, 3]
    T = torch.eye(4, dtype=R.dtype).repeat(len(theta), 1, 1)
    T[:, :3, :3] = R
    batch.cam2lidar = T[:, None] @ batch.cam2lidar
    pts = batch.radar_points.clone()
    Rp = R[batch.radar_batch, :2, :2]                                   # [P, 2, 2]
    pts[:, 0:2] = (Rp @ pts[:, 0:2, None])[..., 0]
    pts[:, 2:4] = (Rp @ pts[:, 2:4, None])[..., 0]                      # vx_comp, vy_comp
    batch.radar_points = pts
    if len(batch.dynamic_points):
        Rd = R[batch.dynamic_batch, :2, :2]
        batch.dynamic_points = (Rd @ batch.dynamic_points[:, :, None])[..., 0]
    return batch


def photometric(images, gen):
    """[B, N, 3, H, W] in [0, 1] -> one random global change per sample (see module doc)."""
    import torch
    import torch.nn.functional as F

    B = images.shape[0]

    def u(lo, hi):
        return (lo + (hi - lo) * torch.rand(B, generator=gen)).view(B, 1, 1, 1, 1)

    x = images * torch.exp(u(math.log(0.2), math.log(1.4)))            # brightness, down to night
    mean = x.mean(dim=(1, 2, 3, 4), keepdim=True)
    x = mean + (x - mean) * u(0.5, 1.3)                                # contrast
    fog = u(0.0, 0.5)
    x = x * (1 - fog) + fog * u(0.3, 0.8)                              # fog / haze
    blur = (torch.rand(B, generator=gen) < 0.5).view(B, 1, 1, 1, 1)
    flat = x.flatten(0, 1)
    blurred = F.avg_pool2d(F.pad(flat, (1, 1, 1, 1), mode="replicate"), 3, stride=1).view_as(x)
    x = torch.where(blur, blurred, x)
    x = x + torch.randn(x.shape, generator=gen) * u(0.0, 0.05)        # sensor noise
    return x.clamp_(0.0, 1.0)


def augment_batch(batch, aug: Augment, gen, *, has_camera: bool = True, has_radar: bool = True):
    """Apply `aug` to a CPU batch in place and return it. `gen` is a torch.Generator."""
    import torch

    if not aug.active:
        return batch
    B = batch.batch_size
    cameras_blanked = torch.zeros(B, dtype=torch.bool)
    if aug.yaw:
        batch = rotate_batch(batch, (torch.rand(B, generator=gen, dtype=torch.float64) * 2 * math.pi).float())
    if has_camera and batch.images.numel():
        imgs = batch.images
        if aug.photometric > 0:
            pick = torch.rand(B, generator=gen) < aug.photometric
            if pick.any():
                imgs = imgs.clone()
                imgs[pick] = photometric(imgs[pick], gen)
        if aug.camera_dropout > 0 and has_radar:
            drop = torch.rand(B, generator=gen) < aug.camera_dropout
            if drop.any():
                imgs = imgs.clone()
                imgs[drop] = 0.0
            cameras_blanked = drop
        batch.images = imgs
    # drawn only when asked for, so that runs without it keep their other draws
    radar_blanked = (torch.rand(B, generator=gen) < aug.radar_blank) & ~cameras_blanked \
        if aug.radar_blank > 0 and has_camera and batch.images.numel() else None
    if has_radar and len(batch.radar_points):
        pts, bi = batch.radar_points, batch.radar_batch
        if aug.radar_dropout > 0:
            keep = torch.rand(len(pts), generator=gen) >= aug.radar_dropout
            pts, bi = pts[keep], bi[keep]
        if radar_blanked is not None and radar_blanked.any():
            keep = ~radar_blanked[bi]
            pts, bi = pts[keep], bi[keep]
        if aug.radar_jitter > 0:
            pts = pts.clone()
            pts[:, :2] += torch.randn(len(pts), 2, generator=gen) * aug.radar_jitter
        batch.radar_points, batch.radar_batch = pts, bi
    return batch
