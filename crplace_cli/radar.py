"""Radar accumulation and dynamic points (paper §III-A, DESIGN §4).

Per sample, the five radars' key-frame sweeps and their previous sweeps (`nsweeps` per radar) are
moved with ground-truth ego motion into the LIDAR_TOP frame at the key frame's time:
sensor -> ego(sweep time) -> global -> ego(key frame) -> LiDAR, the devkit's
`RadarPointCloud.from_file_multisweep(..., ref_chan='LIDAR_TOP', min_distance=0)` order, so the
positions equal the devkit's. Compensated velocities are rotated with the same rotation.

Dynamic points (they feed BAMG; the radar BEV stream sees the static ones):
- "speed" (default): ego-motion-compensated radial speed |v_comp . r_hat| > speed_threshold
  (1.0 m/s, AutoPlace's threshold), r_hat the unit direction from the radar to the point.
- "ransac": AutoPlace's rule. Per sweep, fit the radial-velocity profile of static points,
  v_r(theta) = a cos(theta) + b sin(theta) (= v_s cos(alpha - theta)), to the raw radial
  velocities by RANSAC (5-point samples, 10 iterations, inliers within 0.15 x the fitted speed);
  inliers are static. Shortcut: when more than half the points have |v_r| < 1 m/s the vehicle is
  taken as standing and the points with |v_r| < 1 are static. Seeded, so results repeat.
"""
from __future__ import annotations

import os

import numpy as np

from crplace_cli.nuscenes.pcd import (COL, DEFAULT_AMBIG_STATES, DEFAULT_DYNPROP_STATES, DEFAULT_INVALID_STATES,
                                      read_radar_pcd)
from crplace_cli.nuscenes.tables import Dataset

# Same order as models.batch.RADARS (kept here so that reading data does not import torch).
RADARS = ("RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT", "RADAR_BACK_RIGHT")
REF_CHANNEL = "LIDAR_TOP"
POINT_KEYS = ("x", "y", "z", "vx_comp", "vy_comp", "rcs", "dyn_prop", "invalid_state", "time_lag", "dynamic",
              "channel", "sweep")
_FLOAT_KEYS = ("x", "y", "z", "vx_comp", "vy_comp", "rcs", "time_lag")


def _filter_states(filters) -> dict | None:
    """Keyword arguments for read_radar_pcd's state filters, or None for no filtering."""
    if filters == "default":
        return dict(invalid_states=DEFAULT_INVALID_STATES, dynprop_states=DEFAULT_DYNPROP_STATES,
                    ambig_states=DEFAULT_AMBIG_STATES)
    if filters in ("none", None, False):
        return None
    if isinstance(filters, dict):
        unknown = set(filters) - {"invalid_states", "dynprop_states", "ambig_states"}
        if unknown:
            raise ValueError(f"unknown radar filter keys {sorted(unknown)}")
        return {**_filter_states("default"), **filters}
    raise ValueError(f"filters must be 'default', 'none' or a dict of states, got {filters!r}")


def radial_velocity(x, y, vx, vy) -> np.ndarray:
    """Component of (vx, vy) along the direction from the sensor to (x, y) (sensor frame)."""
    r = np.hypot(x, y)
    zero = r == 0
    vr = (vx * x + vy * y) / np.where(zero, 1.0, r)
    if zero.any():                      # a point at the sensor origin: take the speed itself
        vr[zero] = np.hypot(vx, vy)[zero]
    return vr


def ransac_static_mask(theta, vr, *, iterations: int = 10, sample_size: int = 5, tolerance: float = 0.15,
                       standing_speed: float = 1.0, seed: int = 0) -> np.ndarray:
    """AutoPlace's stationary-point test for one sweep: True where a point fits the ego-motion
    radial-velocity profile (see the module docstring)."""
    theta, vr = np.asarray(theta, np.float64), np.asarray(vr, np.float64)
    n = len(vr)
    slow = np.abs(vr) < standing_speed
    if n == 0 or slow.mean() > 0.5 or n < 2:
        return slow
    A = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    rng = np.random.default_rng(seed)
    best, best_count = slow, -1
    for _ in range(iterations):
        idx = rng.choice(n, size=min(sample_size, n), replace=False)
        ab, *_ = np.linalg.lstsq(A[idx], vr[idx], rcond=None)
        speed = np.hypot(ab[0], ab[1])
        mask = np.abs(vr - A @ ab) < tolerance * speed
        count = int(mask.sum())
        if count > best_count:
            best, best_count = mask, count
    return best


def accumulate_radar(ds: Dataset, sample_token: str, nsweeps: int = 6, filters="default",
                     dynamic_rule: str = "speed", speed_threshold: float = 1.0, *, min_distance: float = 0.0,
                     channels=RADARS, ref_channel: str = REF_CHANNEL) -> dict[str, np.ndarray]:
    """All radar points of a sample in the ref_channel (LIDAR_TOP) frame of its key frame.

    Returns 1-D arrays of equal length: x, y, z, vx_comp, vy_comp, rcs, time_lag (float64; time_lag
    = ref key-frame time - sweep time in seconds, from the integer µs difference, so it is exact
    where the devkit's 1e-6*t_ref - 1e-6*t loses ~1e-7 s; slightly negative for a radar key frame
    taken just after the LiDAR's), dyn_prop, invalid_state (int16), dynamic (bool),
    channel (int8, index into `channels`, default models.batch.RADARS order), sweep (int8, 0 = key
    frame). Points are ordered by channel, then sweep (newest first), then file order.
    filters: 'default' (devkit states), 'none', or a dict overriding invalid/dynprop/ambig_states.
    min_distance > 0 drops points with |x| and |y| both below it (the devkit's remove_close).
    """
    if dynamic_rule not in ("speed", "ransac"):
        raise ValueError(f"dynamic_rule must be 'speed' or 'ransac', got {dynamic_rule!r}")
    if nsweeps < 1:
        raise ValueError(f"nsweeps must be >= 1, got {nsweeps}")
    states = _filter_states(filters)
    sample = ds.get("sample", sample_token)
    ref_sd = ds.sample_data(sample, ref_channel)
    ref_from_global = ds.sensor_to_ego(ref_sd, inverse=True) @ ds.ego_to_global(ref_sd, inverse=True)
    ref_us = ref_sd["timestamp"]
    root = str(ds.dataroot)
    clouds, mats, lags, chans, sweeps, counts = [], [], [], [], [], []
    for ci, channel in enumerate(channels):
        for si, sd in enumerate(ds.sweeps(ds.sample_data(sample, channel), nsweeps)):
            path = os.path.join(root, sd["filename"])         # = ds.path(sd), without pathlib's cost
            pts = read_radar_pcd(path, filtered=False) if states is None else \
                read_radar_pcd(path, filtered=True, **states)
            clouds.append(pts)
            # the devkit's order: ref <- ego(key frame) <- global <- ego(sweep) <- sensor
            mats.append(ref_from_global @ ds.ego_to_global(sd) @ ds.sensor_to_ego(sd))
            lags.append((ref_us - sd["timestamp"]) * 1e-6)
            chans.append(ci)
            sweeps.append(si)
            counts.append(len(pts))
    if not clouds:
        return _empty()
    pts = np.concatenate(clouds)
    which = np.repeat(np.arange(len(clouds)), counts)          # sweep index of every point
    M = np.stack(mats)[which]                                  # (N, 4, 4)
    R = M[:, :3, :3]
    xyz = np.einsum("nij,nj->ni", R, pts[:, :3]) + M[:, :3, 3]
    vxy = np.einsum("nij,nj->ni", R[:, :2, :2], pts[:, [COL["vx_comp"], COL["vy_comp"]]])
    if dynamic_rule == "speed":
        vr = radial_velocity(pts[:, 0], pts[:, 1], pts[:, COL["vx_comp"]], pts[:, COL["vy_comp"]])
        dynamic = np.abs(vr) > speed_threshold
    else:
        vr = radial_velocity(pts[:, 0], pts[:, 1], pts[:, COL["vx"]], pts[:, COL["vy"]])
        theta = np.arctan2(pts[:, 1], pts[:, 0])
        dynamic = np.zeros(len(pts), bool)
        bounds = np.concatenate([[0], np.cumsum(counts)])
        for k, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
            dynamic[a:b] = ~ransac_static_mask(theta[a:b], vr[a:b], seed=sweeps[k])
    out = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "vx_comp": vxy[:, 0], "vy_comp": vxy[:, 1],
           "rcs": pts[:, COL["rcs"]], "dyn_prop": pts[:, COL["dyn_prop"]].astype(np.int16),
           "invalid_state": pts[:, COL["invalid_state"]].astype(np.int16),
           "time_lag": np.asarray(lags)[which], "dynamic": dynamic,
           "channel": np.asarray(chans, np.int8)[which], "sweep": np.asarray(sweeps, np.int8)[which]}
    if min_distance > 0:
        keep = ~((np.abs(out["x"]) < min_distance) & (np.abs(out["y"]) < min_distance))
        out = {k: v[keep] for k, v in out.items()}
    return {k: np.ascontiguousarray(v) for k, v in out.items()}


_DTYPES = {**{k: np.float64 for k in _FLOAT_KEYS}, "dyn_prop": np.int16, "invalid_state": np.int16,
           "dynamic": bool, "channel": np.int8, "sweep": np.int8}


def _empty() -> dict[str, np.ndarray]:
    return {k: np.zeros(0, _DTYPES[k]) for k in POINT_KEYS}
