"""LIDAR_TOP `.pcd.bin` files: float32 x 5 per point (x, y, z, intensity, ring index)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from crplace_cli.errors import CRPlaceError
from crplace_cli.nuscenes._files import atomic_write_bytes, read_bytes

LIDAR_DIMS = 5


def read_lidar_bin(path) -> np.ndarray:
    """(N, 5) float32 points of a nuScenes LiDAR `.pcd.bin` file."""
    buf = read_bytes(path)
    if len(buf) % (4 * LIDAR_DIMS):
        raise CRPlaceError(f"{path}: truncated LiDAR .pcd.bin ({len(buf)} bytes is not a multiple of "
                           f"{4 * LIDAR_DIMS})")
    pts = np.frombuffer(buf, dtype="<f4").reshape(-1, LIDAR_DIMS).astype(np.float32)
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():  # no real sweep holds NaN / inf: the file is damaged
        raise CRPlaceError(f"{path}: damaged LiDAR .pcd.bin ({int(bad.sum())} of {len(pts)} points not finite, "
                           f"first at point {int(np.flatnonzero(bad)[0])})")
    return pts


def write_lidar_bin(path, points) -> Path:
    """Write (N, 5) points (x, y, z, intensity, ring) as float32 `.pcd.bin`; (N, 4) gets ring 0."""
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] not in (4, LIDAR_DIMS):
        raise ValueError(f"LiDAR points must be (N, 5) or (N, 4), got {points.shape}")
    if points.shape[1] == 4:
        points = np.concatenate([points, np.zeros((len(points), 1), np.float32)], axis=1)
    return atomic_write_bytes(path, points.astype("<f4").tobytes())
