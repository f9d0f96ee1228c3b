"""Shared fixtures. `nusc_tiny`: a small nuScenes-format dataset written with NuScenesWriter.

Two scenes (Boston, description 'Night, RAIN after dusk'; Singapore, 'Parked cars'), 3 samples
each 0.5 s apart. Every sample has LIDAR_TOP (yaw -90 deg, like nuScenes), 6 cameras (90x160
JPEGs), 5 radars and one annotated car (one instance per scene). Radars sweep every 100 ms from 200 ms before the first sample, so the first
sample has only 3 sweeps per radar and later ones more than 6. The ego drives a curve with
changing yaw and pitch; every sample_data has its own ego pose at its timestamp (`ego_at`).
Radar values are float32-exact, so `radar_points[sd_token]` equals what a reader must return
(unfiltered). One RADAR_BACK_LEFT sweep is empty (written as the NaN point).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from crplace_cli.nuscenes import NuScenesWriter
from crplace_cli.nuscenes.geometry import rot_to_quat

RADARS = ("RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT", "RADAR_BACK_RIGHT")
CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
RADAR_CALIB = {"RADAR_FRONT": ((3.41, 0.0, 0.55), 0.01), "RADAR_FRONT_LEFT": ((2.42, 0.8, 0.52), 1.54),
               "RADAR_FRONT_RIGHT": ((2.42, -0.8, 0.52), -1.56), "RADAR_BACK_LEFT": ((-0.56, 0.61, 0.53), 3.08),
               "RADAR_BACK_RIGHT": ((-0.56, -0.61, 0.53), -3.1)}
LIDAR_CALIB = ((0.94, 0.0, 1.84), -np.pi / 2)
CAM_YAW = dict(zip(CAMERAS, (0.0, -0.96, 0.96, np.pi, 1.9, -1.9)))
K = np.array([[100.0, 0.0, 80.0], [0.0, 100.0, 45.0], [0.0, 0.0, 1.0]])
IMAGE_HW = (90, 160)
SAMPLE_DT = 500_000
RADAR_DT = 100_000
EMPTY_SWEEP = ("RADAR_BACK_LEFT", 1)    # (channel, sample index) whose key frame is empty


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def cam_rotation(yaw: float) -> np.ndarray:
    """Camera (x right, y down, z forward) -> ego, looking along ego yaw `yaw`."""
    return rot_z(yaw) @ np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass
class SceneSpec:
    name: str
    location: str
    description: str
    t0: int                  # first sample time, µs
    n_samples: int = 3


@dataclass
class TinyNusc:
    root: object
    version: str
    scenes: tuple
    sample_tokens: dict = field(default_factory=dict)   # scene name -> [sample tokens in order]
    radar_points: dict = field(default_factory=dict)    # radar sd token -> (N, 18) float64, as written
    lidar_points: dict = field(default_factory=dict)    # lidar sd token -> (N, 5) float32
    images: dict = field(default_factory=dict)          # camera sd token -> uint8 HxWx3 (before JPEG)


SCENES = (SceneSpec("scene-0001", "boston-seaport", "Night, RAIN after dusk", 1_533_000_000_000_000),
          SceneSpec("scene-0002", "singapore-onenorth", "Parked cars", 1_534_000_000_000_000))


def ego_at(spec: SceneSpec, t_us: int) -> tuple[np.ndarray, np.ndarray]:
    """Ego -> global (translation, 3x3 rotation) at time t: a curve with changing yaw and pitch."""
    dt = (t_us - spec.t0) / 1e6
    trans = np.array([100.0 + 8.0 * dt, -50.0 + 0.5 * dt * dt, 0.3 + 0.1 * dt])
    return trans, rot_z(0.3 + 0.2 * dt) @ rot_y(0.02 * np.sin(3 * dt))


def radar_sweep_points(rng, n: int) -> np.ndarray:
    """(n, 18) plausible radar points, float32-exact, states drawn so every filter matters."""
    p = np.zeros((n, 18))
    p[:, 0] = rng.uniform(1, 60, n)
    p[:, 1] = rng.uniform(-20, 20, n)
    p[:, 2] = rng.uniform(-1, 1, n)
    p[:, 3] = rng.integers(0, 8, n)                     # dyn_prop 0..7 (7 is filtered out)
    p[:, 4] = rng.integers(0, 300, n)                   # id
    p[:, 5] = rng.uniform(-10, 30, n)                   # rcs
    p[:, 6:8] = rng.normal(0, 6, (n, 2))                # vx, vy
    p[:, 8:10] = rng.normal(0, 2, (n, 2))               # vx_comp, vy_comp
    p[:, 10] = 1
    p[:, 11] = rng.choice([3, 3, 3, 1, 4], n)           # ambig_state
    p[:, 12:14] = rng.integers(0, 20, (n, 2))
    p[:, 14] = rng.choice([0, 0, 0, 1, 4, 17], n)       # invalid_state
    p[:, 15] = rng.integers(0, 8, n)
    p[:, 16:18] = rng.integers(0, 20, (n, 2))
    return p.astype(np.float32).astype(np.float64)


def make_tiny_dataset(root, version: str = "v1.0-mini", scenes=SCENES, seed: int = 0) -> TinyNusc:
    rng = np.random.default_rng(seed)
    out = TinyNusc(root=root, version=version, scenes=tuple(scenes))
    w = NuScenesWriter(root, version)
    w.add_calibrated_sensor("LIDAR_TOP", LIDAR_CALIB[0], rot_z(LIDAR_CALIB[1]))
    for ch, (t, yaw) in RADAR_CALIB.items():
        w.add_calibrated_sensor(ch, t, rot_z(yaw))
    for ch in CAMERAS:
        w.add_calibrated_sensor(ch, (1.0, 0.0, 1.5), cam_rotation(CAM_YAW[ch]), camera_intrinsic=K)
    car = w.add_category("vehicle.car", "Vehicle designed primarily for personal use.")
    moving = w.add_attribute("vehicle.moving")
    visible = w.add_visibility("4", "visibility of whole object is between 80 and 100%")
    for si, spec in enumerate(scenes):
        log = w.add_log(spec.location, date_captured="2018-08-0%d" % (si + 1))
        scene = w.add_scene(log, spec.name, spec.description)
        tokens = [w.add_sample(scene, spec.t0 + k * SAMPLE_DT) for k in range(spec.n_samples)]
        out.sample_tokens[spec.name] = tokens
        inst = w.add_instance(car)
        for k, tok in enumerate(tokens):
            w.add_sample_annotation(tok, inst, (110.0 + 4 * k, -45.0, 1.0), (1.9, 4.5, 1.6), rot_z(0.3),
                                    visibility_token=visible, attribute_tokens=[moving], num_radar_pts=2)

        def pose(t):
            tr, R = ego_at(spec, t)
            return tr, rot_to_quat(R)

        for k, tok in enumerate(tokens):
            ts = spec.t0 + k * SAMPLE_DT
            pts = rng.normal(0, 10, (40, 5)).astype(np.float32)
            sd = w.add_sample_data(tok, "LIDAR_TOP", ts, ego_pose=pose(ts), data=pts)
            out.lidar_points[sd] = pts
            for ci, ch in enumerate(CAMERAS):
                img = rng.integers(0, 256, IMAGE_HW + (3,), dtype=np.uint8)
                sd = w.add_sample_data(tok, ch, ts + 3000 * ci, ego_pose=pose(ts + 3000 * ci), data=img)
                out.images[sd] = img
        for ci, ch in enumerate(RADARS):
            t = spec.t0 - 2 * RADAR_DT + 7000 * ci
            for k, tok in enumerate(tokens):
                key_t = spec.t0 + k * SAMPLE_DT + 7000 * ci
                while t <= key_t:
                    is_key = t == key_t
                    n = 0 if (is_key and (ch, k) == EMPTY_SWEEP and si == 0) else int(rng.integers(5, 15))
                    pts = radar_sweep_points(rng, n)
                    sd = w.add_sample_data(tok, ch, t, ego_pose=pose(t), is_key_frame=is_key, data=pts)
                    out.radar_points[sd] = pts
                    t += RADAR_DT
    w.close()
    return out


@pytest.fixture(scope="session")
def nusc_tiny(tmp_path_factory) -> TinyNusc:
    """The tiny dataset above (session-wide: do not modify it; copy it first)."""
    return make_tiny_dataset(tmp_path_factory.mktemp("nusc_tiny") / "nuscenes")


def assert_multisweep_matches_devkit(ds, samples, dump, atol: float) -> int:
    """Our accumulate_radar positions and time lags equal the devkit's from_file_multisweep dump
    (tests/devkit_dump.py) for every radar of `samples`; returns the number of points compared."""
    from crplace_cli.radar import RADARS, accumulate_radar

    total = 0
    for sample in samples:
        out = accumulate_radar(ds, sample["token"], nsweeps=6)
        for ci, ch in enumerate(RADARS):
            ref = dump[f"multi/{sample['token']}/{ch}"]
            sel = out["channel"] == ci
            ours = np.stack([out["x"][sel], out["y"][sel], out["z"][sel]])
            assert ours.shape == ref[:3].shape
            np.testing.assert_allclose(ours, ref[:3], rtol=0, atol=atol)
            np.testing.assert_allclose(out["time_lag"][sel], dump[f"times/{sample['token']}/{ch}"], rtol=0, atol=1e-6)
            np.testing.assert_array_equal(out["rcs"][sel], ref[5])
            total += int(sel.sum())
    return total
