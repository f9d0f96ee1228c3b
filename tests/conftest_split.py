"""A tiny nuScenes-format dataset for the split/preprocess tests, made with NuScenesWriter.

Boston scenes driven along the same street at known times (early ones before day 105, late ones
after), plus one Singapore scene that the location filter must drop. Every sample has 6 cameras
(small JPEGs), 5 radars (key frame + sweeps) and LIDAR_TOP; every sample_data has its own ego
pose at its timestamp, from `ego_at(scene_index, t)`.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from crplace_cli.nuscenes import NuScenesWriter, yaw_to_quat
from crplace_cli.nuscenes.pcd import RADAR_FIELDS

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
RADARS = ("RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT", "RADAR_BACK_RIGHT")
CAM_YAW = {"CAM_FRONT": 0.0, "CAM_FRONT_RIGHT": -0.96, "CAM_FRONT_LEFT": 0.96, "CAM_BACK": np.pi,
           "CAM_BACK_LEFT": 1.9, "CAM_BACK_RIGHT": -1.9}
RADAR_POSE = {"RADAR_FRONT": ((3.4, 0, 0.5), 0.0), "RADAR_FRONT_LEFT": ((2.4, 0.8, 0.5), 1.5),
              "RADAR_FRONT_RIGHT": ((2.4, -0.8, 0.5), -1.5), "RADAR_BACK_LEFT": ((-0.5, 0.9, 0.5), 3.0),
              "RADAR_BACK_RIGHT": ((-0.5, -0.9, 0.5), -3.0)}
DAY_US = 86400 * 1_000_000
T0 = 1_533_000_000 * 1_000_000
SRC_HW = (180, 320)
K = np.array([[200.0, 0, 160.0], [0, 200.0, 90.0], [0, 0, 1]])


def cam_rotation(yaw: float) -> np.ndarray:
    """Camera (x right, y down, z forward) -> ego, looking along ego yaw `yaw`."""
    base = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # cam z -> ego x, cam x -> -ego y
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return Rz @ base


LIDAR_ROT = np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1]], float)  # lidar x = ego -y (like nuScenes, yaw -90°)
LIDAR_T = (0.9, 0.0, 1.8)


@dataclass
class SceneSpec:
    name: str
    location: str
    start_day: float
    y: float = 0.0            # lateral offset of the drive (m)
    speed: float = 5.0        # m/s along +x
    description: str = ""
    n_samples: int = 7


@dataclass
class Fixture:
    root: object
    version: str
    scenes: list
    sample_tokens: dict = field(default_factory=dict)   # scene name -> [tokens in order]
    lidar_points: dict = field(default_factory=dict)    # token -> (N, 5)


def ego_at(spec: SceneSpec, t_us: int):
    """Translation and yaw of the ego at time t (µs)."""
    start = T0 + int(spec.start_day * DAY_US)
    dt = (t_us - start) / 1e6
    return np.array([spec.speed * dt, spec.y + 0.05 * dt, 0.0]), 0.01 * dt


DEFAULT_SCENES = (
    SceneSpec("scene-0001", "boston-seaport", 0.0),
    SceneSpec("scene-0002", "boston-seaport", 10.0, y=0.4, description="Rain, parked cars"),
    SceneSpec("scene-0003", "singapore-onenorth", 50.0),
    SceneSpec("scene-0004", "boston-seaport", 120.0, y=2.0, description="Night, quiet street"),
    SceneSpec("scene-0005", "boston-seaport", 130.0, y=30.0, description="night and rain"),  # > 9 m away: dropped
    SceneSpec("scene-0006", "boston-seaport", 140.0, y=-1.0),
)


def make_dataset(root, version="v1.0-mini", scenes=DEFAULT_SCENES, nsweeps=3, lidar_points=300, seed=0) -> Fixture:
    rng = np.random.default_rng(seed)
    fx = Fixture(root, version, list(scenes))
    w = NuScenesWriter(root, version)
    for cam in CAMERAS:
        w.add_calibrated_sensor(cam, (1.0, 0.0, 1.5), cam_rotation(CAM_YAW[cam]), K)
    for r, (t, yaw) in RADAR_POSE.items():
        w.add_calibrated_sensor(r, t, yaw_to_quat(yaw))
    w.add_calibrated_sensor("LIDAR_TOP", LIDAR_T, LIDAR_ROT)
    logs = {}
    yy, xx = np.mgrid[0:SRC_HW[0], 0:SRC_HW[1]]
    for si, spec in enumerate(scenes):
        if spec.location not in logs:
            logs[spec.location] = w.add_log(spec.location, date_captured="2018-08-01")
        scene = w.add_scene(logs[spec.location], spec.name, spec.description)
        start = T0 + int(spec.start_day * DAY_US)
        toks = []
        for k in range(spec.n_samples):
            ts = start + k * 500_000
            s = w.add_sample(scene, ts)
            toks.append(s)
            for ci, cam in enumerate(CAMERAS):
                tc = ts + 10_000 * ci
                t, yaw = ego_at(spec, tc)
                img = np.stack([(xx + 17 * k) % 256, (yy * 2 + 30 * ci) % 256, np.full_like(xx, 40 * si % 256)], -1)
                w.add_sample_data(s, cam, tc, ego_pose=(t, yaw_to_quat(yaw)), data=img.astype(np.uint8))
            for ri, r in enumerate(RADARS):
                for j in range(nsweeps):
                    tr = ts - 5_000 * ri - 75_000 * j
                    if k == 0 and j > 0:
                        break  # no sweeps before the scene start
                    t, yaw = ego_at(spec, tr)
                    n = 4 + (k + ri + j) % 3
                    pts = np.zeros((n, len(RADAR_FIELDS)))
                    pts[:, 0] = rng.uniform(2, 40, n)
                    pts[:, 1] = rng.uniform(-10, 10, n)
                    pts[:, 3] = rng.integers(0, 7, n)
                    pts[:, 4] = np.arange(n)
                    pts[:, 5] = rng.uniform(-5, 20, n)
                    pts[:, 6:10] = rng.normal(0, 2, (n, 4))
                    pts[:, 11] = 3
                    w.add_sample_data(s, r, tr, ego_pose=(t, yaw_to_quat(yaw)), is_key_frame=(j == 0), data=pts)
            t, yaw = ego_at(spec, ts)
            lp = np.zeros((lidar_points, 5), np.float32)
            lp[:, 0] = rng.uniform(-30, 30, lidar_points)
            lp[:, 1] = rng.uniform(-30, 30, lidar_points)
            lp[:, 2] = rng.uniform(-1.5, 2, lidar_points)
            lp[0, :3] = (0.0, 10.0, -0.3)  # in front of the car (lidar y = ego x): on CAM_FRONT's axis
            fx.lidar_points[s] = lp
            w.add_sample_data(s, "LIDAR_TOP", ts, ego_pose=(t, yaw_to_quat(yaw)), data=lp)
        fx.sample_tokens[spec.name] = toks
    w.close()
    return fx
