"""The one input type of every network: what the data layer fills, what `models/` consumes.

All geometry is in the LIDAR_TOP frame of the sample's key frame (see `models/grid.py`).
Cameras are in nuScenes order: CAM_FRONT, CAM_FRONT_RIGHT, CAM_FRONT_LEFT, CAM_BACK,
CAM_BACK_LEFT, CAM_BACK_RIGHT.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import torch

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
RADARS = ("RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT", "RADAR_BACK_RIGHT")
# Per-point radar features the network sees (paper §III-A), in this column order.
RADAR_FEATURES = ("x", "y", "vx_comp", "vy_comp", "rcs", "dyn_prop", "invalid_state", "time_lag")


@dataclass
class Batch:
    """A batch of B samples.

    images:         [B, N, 3, H, W] float32 in [0, 1], at model resolution (after resize + crop).
    intrinsics:     [B, N, 3, 3] camera matrix of the *source* image (as in calibrated_sensor).
    cam2lidar:      [B, N, 4, 4] camera frame -> LiDAR frame.
    img_aug:        [B, N, 3, 3] source pixel -> model-input pixel, homogeneous 2-D
                    ([u', v', 1] = A @ [u, v, 1]); holds the resize and the crop.
    radar_points:   [P, 8] static radar points of all samples, columns `RADAR_FEATURES`.
    radar_batch:    [P] long, sample index of each static point.
    dynamic_points: [Q, 2] x, y of the dynamic radar points (they feed BAMG only).
    dynamic_batch:  [Q] long.
    depth:          optional [B, N, H, W] sparse LiDAR depth (metres) at model resolution, 0 = none.
    history_points: optional [S, 8] static radar points of the `history_steps` previous key frames
                    of each sample (each in its own frame's LiDAR coordinates), for sequence models
                    (AutoPlace's LSTM; filled by crplace_cli/sequence.py).
    history_index:  [S] long, b * history_steps + j: sample b's j-th previous frame, oldest first.
    history_steps:  previous frames per sample (0 = no history).
    """

    images: torch.Tensor
    intrinsics: torch.Tensor
    cam2lidar: torch.Tensor
    img_aug: torch.Tensor
    radar_points: torch.Tensor
    radar_batch: torch.Tensor
    dynamic_points: torch.Tensor
    dynamic_batch: torch.Tensor
    depth: torch.Tensor | None = None
    history_points: torch.Tensor | None = None
    history_index: torch.Tensor | None = None
    history_steps: int = 0

    @property
    def batch_size(self) -> int:
        return self.images.shape[0]

    def to(self, device, non_blocking: bool = False) -> "Batch":
        return self._map(lambda v: v.to(device, non_blocking=non_blocking))

    def pin_memory(self) -> "Batch":
        """Page-locked copy (what `DataLoader(pin_memory=True)` calls), for async copies to CUDA."""
        return self._map(lambda v: v.pin_memory())

    def _map(self, fn) -> "Batch":
        return Batch(**{f.name: (fn(v) if isinstance(v := getattr(self, f.name), torch.Tensor) else v) for f in fields(self)})
