"""AutoPlace (Cai et al., ICRA 2022): radar-only place recognition, variant `autoplace`.

Pipeline (facts from the authors' public code, re-implemented here):
1. Radar image: the static radar points of a frame (dynamic points are removed by the cache's
   dynamic flag) are drawn into a BEV image at `radar_image_cell` m/pixel over
   +-`radar_image_range` m (1 m over +-100 m = 200 x 200, ego at the centre, same [ix, iy]
   axes as `models/grid.py`). A pixel holds the frame's RCS min-max normalised to [0, 1]
   (`radar_image_value="rcs"`, over the points inside the image) or 1 (`"occupancy"`). Where
   several points share a pixel it keeps the largest value (the original overwrote in point
   order; the maximum does not depend on it). One channel: the original repeats it three times.
2. Spatial encoder: VGG-style, four blocks of two 3x3 conv + ReLU and a 2x2 max-pool
   (`vgg_channels` 64, 128, 256, 256), L2 normalisation over channels, one more 2x2 max-pool:
   200 -> 12 -> 6, so 256 x 6 x 6 = 9216 values.
3. Temporal encoder (`sequence_length` T > 1): the spatial features of the last T frames of the
   same scene (oldest first, each L2-normalised over channels) go through a one-layer LSTM of
   `lstm_hidden` units; its output at the last step, L2-normalised, is the descriptor. With
   T = 1 the flattened, L2-normalised spatial feature is the descriptor.

The sequence: a `Batch` carries the T - 1 previous key frames of each sample in
`history_points` / `history_index` / `history_steps` (see models/batch.py); the data layer fills
them (crplace_cli/sequence.py) from the cache index with the same rule for database and queries:
the samples of the same scene that precede it by timestamp, and at a scene's first frames the
scene's earliest frame repeated. A batch without history is treated as a scene's first frame
(every step is the current frame).

NOT rotation invariant: the radar image is drawn in the ego's Cartesian frame and the CNN and
the flattening are not rotation equivariant / invariant, so a turned ego gives another
descriptor (the test suite checks this). `yaw_signature` is None: AutoPlace has no polar map.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .bev_pool import flat_cell_index
from .descriptor import full_precision
from .errors import ModelError
from .grid import BEVGrid

RCS_COLUMN = 4   # "rcs" in models.batch.RADAR_FEATURES
IMAGE_VALUES = ("rcs", "occupancy")


def radar_image_grid(cfg) -> BEVGrid:
    return BEVGrid(cfg.radar_image_range, cfg.radar_image_cell)


def validate_autoplace(cfg) -> None:
    """Config checks for the AutoPlace fields (called by ModelConfig.validate)."""
    if cfg.radar_image_value not in IMAGE_VALUES:
        raise ModelError(f"unknown radar_image_value {cfg.radar_image_value!r}; choose one of {', '.join(IMAGE_VALUES)}")
    if len(cfg.vgg_channels) != 4 or min(cfg.vgg_channels) < 1:
        raise ModelError(f"vgg_channels {cfg.vgg_channels} must be four positive channel counts")
    if cfg.sequence_length < 1:
        raise ModelError(f"sequence_length must be >= 1, got {cfg.sequence_length}")
    if cfg.variant == "autoplace" and spatial_size(cfg) < 1:
        raise ModelError(f"radar image of {radar_image_grid(cfg).size} pixels is too small for five 2x2 max-pools")


def history_steps(cfg) -> int:
    """Previous frames per sample the model wants in its Batch (0: none)."""
    return int(cfg.sequence_length) - 1 if cfg.variant == "autoplace" else 0


def spatial_size(cfg) -> int:
    """Side of the spatial feature map: the image side halved five times (floor, as MaxPool2d)."""
    s = radar_image_grid(cfg).size
    for _ in range(5):
        s //= 2
    return s


def normalised_rcs(points: torch.Tensor, batch_idx: torch.Tensor, batch_size: int) -> torch.Tensor:
    """[P] RCS of each point min-max normalised to [0, 1] within its own sample (0 where all equal)."""
    rcs = points[:, RCS_COLUMN]
    lo = rcs.new_full((batch_size,), float("inf")).scatter_reduce(0, batch_idx, rcs, reduce="amin")
    hi = rcs.new_full((batch_size,), float("-inf")).scatter_reduce(0, batch_idx, rcs, reduce="amax")
    span = (hi - lo)[batch_idx]
    return torch.where(span > 0, (rcs - lo[batch_idx]) / span.clamp(min=1e-12), torch.zeros_like(rcs))


def radar_image(points: torch.Tensor, batch_idx: torch.Tensor, batch_size: int, cfg) -> torch.Tensor:
    """Static points [P, F] (columns RADAR_FEATURES) -> radar BEV images [B, 1, S, S] in [0, 1]."""
    grid = radar_image_grid(cfg)
    s = grid.size
    flat = flat_cell_index(points[:, :2], batch_idx, grid)
    inside = flat >= 0
    points, flat, batch_idx = points[inside], flat[inside], batch_idx[inside]
    if cfg.radar_image_value == "occupancy":
        value = torch.ones_like(points[:, 0])
    else:
        value = normalised_rcs(points, batch_idx, batch_size)
    img = points.new_zeros(batch_size * s * s).scatter_reduce(0, flat, value, reduce="amax")
    return img.view(batch_size, 1, s, s)


class VGGEncoder(nn.Module):
    """Four VGG blocks (conv3x3-ReLU x 2, max-pool 2x2), channel L2 norm, one more max-pool."""

    def __init__(self, channels=(64, 128, 256, 256), in_channels: int = 1):
        super().__init__()
        layers, c = [], in_channels
        for out in channels:
            layers += [nn.Conv2d(c, out, 3, padding=1), nn.ReLU(inplace=True),
                       nn.Conv2d(out, out, 3, padding=1), nn.ReLU(inplace=True), nn.MaxPool2d(2)]
            c = out
        self.blocks = nn.Sequential(*layers)
        self.out_channels = c

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.max_pool2d(F.normalize(self.blocks(x), dim=1), 2)


class AutoPlace(nn.Module):
    """Batch -> descriptor [B, D]: D = C * s * s without the LSTM, `lstm_hidden` with it."""

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.encoder = VGGEncoder(cfg.vgg_channels)
        self.steps = int(cfg.sequence_length)
        self.feature_dim = self.encoder.out_channels * spatial_size(cfg) ** 2
        self.lstm = nn.LSTM(self.feature_dim, cfg.lstm_hidden, num_layers=1, batch_first=True) if self.steps > 1 else None

    @property
    def dim(self) -> int:
        return self.cfg.lstm_hidden if self.lstm is not None else self.feature_dim

    def past_images(self, batch) -> torch.Tensor | None:
        """[B, T-1, 1, S, S] radar images of the previous frames, oldest first; None without history."""
        h = int(batch.history_steps or 0)
        if h == 0:
            return None
        if h != self.steps - 1:
            raise ModelError(f"batch holds {h} previous frames per sample; sequence_length {self.steps} needs {self.steps - 1}")
        past = radar_image(batch.history_points, batch.history_index, batch.batch_size * h, self.cfg)
        return past.view(batch.batch_size, h, *past.shape[1:])

    def forward(self, batch) -> torch.Tensor:
        b = batch.batch_size
        current = self.encoder(radar_image(batch.radar_points, batch.radar_batch, b, self.cfg))  # [B, C, s, s]
        if self.lstm is None:
            return F.normalize(current.flatten(1).float(), dim=1)
        past = self.past_images(batch)
        if past is None:  # no history: a scene's first frame, every step is the current frame
            seq = current[:, None].expand(b, self.steps, *current.shape[1:])
        else:
            seq = torch.cat([self.encoder(past.flatten(0, 1)).view(b, self.steps - 1, *current.shape[1:]),
                             current[:, None]], dim=1)
        with full_precision(seq):  # the LSTM's state and the descriptor in fp32 under mixed precision
            out, _ = self.lstm(F.normalize(seq.float(), dim=2).flatten(2))
            return F.normalize(out[:, -1], dim=1)
