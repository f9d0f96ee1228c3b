"""accumulate_radar against hand-computed transforms, filters, time lags, and both dynamic rules."""
from __future__ import annotations

import numpy as np
import pytest

from crplace_cli.nuscenes import NuScenesWriter, open_dataset
from crplace_cli.radar import RADARS, accumulate_radar, ransac_static_mask
from conftest import LIDAR_CALIB, RADAR_CALIB, SCENES, ego_at, rot_z


@pytest.fixture(scope="module")
def ds(nusc_tiny):
    return open_dataset(nusc_tiny.root, nusc_tiny.version)


def expected_points(ds, nusc_tiny, sample_token, nsweeps, filtered=True):
    """Hand-composed chain from the generating parameters (not from the dataset's quaternions)."""
    spec = SCENES[0]
    ref_t = ds.sample_data(sample_token, "LIDAR_TOP")["timestamp"]
    te_ref, Re_ref = ego_at(spec, ref_t)
    Rl, tl = rot_z(LIDAR_CALIB[1]), np.array(LIDAR_CALIB[0])
    rows = []
    for ci, ch in enumerate(RADARS):
        Rc, tc = rot_z(RADAR_CALIB[ch][1]), np.array(RADAR_CALIB[ch][0])
        sd = ds.sample_data(sample_token, ch)
        for si in range(nsweeps):
            te, Re = ego_at(spec, sd["timestamp"])
            for p in nusc_tiny.radar_points[sd["token"]]:
                if filtered and not (p[14] == 0 and 0 <= p[3] <= 6 and p[11] == 3):
                    continue
                q = Rl.T @ (Re_ref.T @ (Re @ (Rc @ p[:3] + tc) + te - te_ref) - tl)
                v = Rl.T @ Re_ref.T @ Re @ Rc @ np.array([p[8], p[9], 0.0])
                radial = (p[8] * p[0] + p[9] * p[1]) / np.hypot(p[0], p[1])
                rows.append([*q, v[0], v[1], p[5], p[3], p[14], (ref_t - sd["timestamp"]) / 1e6,
                             abs(radial) > 1.0, ci, si])
            if not sd["prev"]:
                break
            sd = ds.get("sample_data", sd["prev"])
    return np.array(rows)


KEYS = ("x", "y", "z", "vx_comp", "vy_comp", "rcs", "dyn_prop", "invalid_state", "time_lag", "dynamic", "channel", "sweep")


@pytest.mark.parametrize("k", [0, 1, 2])
def test_accumulation_matches_hand_computed_chain(ds, nusc_tiny, k):
    token = nusc_tiny.sample_tokens["scene-0001"][k]
    out = accumulate_radar(ds, token, nsweeps=6)
    exp = expected_points(ds, nusc_tiny, token, 6)
    assert set(KEYS) <= set(out) and all(len(out[key]) == len(exp) for key in KEYS)
    got = np.stack([out[key].astype(float) for key in KEYS], axis=1)
    np.testing.assert_allclose(got[:, :3], exp[:, :3], atol=1e-9)
    np.testing.assert_allclose(got[:, 3:5], exp[:, 3:5], atol=1e-9)
    np.testing.assert_array_equal(got[:, 5:8], exp[:, 5:8])
    np.testing.assert_allclose(got[:, 8], exp[:, 8], atol=1e-9)
    np.testing.assert_array_equal(got[:, 9:], exp[:, 9:])
    assert out["dynamic"].dtype == bool
    assert set(out["sweep"]) == (set(range(3)) if k == 0 else set(range(6)))   # fewer at scene start
    assert out["time_lag"].min() > -0.05 and out["time_lag"].max() < 0.6   # radar key frames trail LiDAR by ms


def test_filters_nsweeps_and_min_distance(ds, nusc_tiny):
    token = nusc_tiny.sample_tokens["scene-0001"][2]
    raw = accumulate_radar(ds, token, nsweeps=6, filters="none")
    assert len(raw["x"]) == len(expected_points(ds, nusc_tiny, token, 6, filtered=False))
    assert len(accumulate_radar(ds, token)["x"]) < len(raw["x"])
    one = accumulate_radar(ds, token, nsweeps=1)
    assert set(one["sweep"]) == {0} and len(one["x"]) == len(expected_points(ds, nusc_tiny, token, 1))
    loose = accumulate_radar(ds, token, filters={"dynprop_states": range(8)})
    assert len(loose["x"]) > len(accumulate_radar(ds, token)["x"])
    near = accumulate_radar(ds, token, filters="none", min_distance=15.0)
    close = (np.abs(raw["x"]) < 15.0) & (np.abs(raw["y"]) < 15.0)
    assert 0 < close.sum() and len(near["x"]) == (~close).sum()
    np.testing.assert_array_equal(near["x"], raw["x"][~close])
    assert not accumulate_radar(ds, token, speed_threshold=1e9)["dynamic"].any()
    with pytest.raises(ValueError):
        accumulate_radar(ds, token, dynamic_rule="magic")


def test_radar_order_is_the_model_order():
    from models.batch import RADARS as MODEL_RADARS
    assert RADARS == MODEL_RADARS


def make_moving_scene(root):
    """One radar, one previous sweep, pure translation: a case small enough to work by hand.
    Ego drives +x at 10 m/s; radar 2 m ahead of the ego origin; LiDAR turned +90 deg (x = ego y)."""
    w = NuScenesWriter(root, "v1.0-mini")
    w.add_calibrated_sensor("LIDAR_TOP", (1.0, 0.0, 2.0), rot_z(np.pi / 2))
    w.add_calibrated_sensor("RADAR_FRONT", (2.0, 0.0, 0.5), np.eye(3))
    s = w.add_sample(w.add_scene(w.add_log("boston-seaport"), "hand"), 1_000_000)
    w.add_sample_data(s, "LIDAR_TOP", 1_000_000, ego_pose=((0, 0, 0), np.eye(3)), data=np.zeros((1, 5)))
    rng = np.random.default_rng(0)
    theta = rng.uniform(-0.8, 0.8, 40)
    rng_r = rng.uniform(5, 50, 40)
    vr = -10.0 * np.cos(theta)                 # static points approach at the ego speed's projection
    movers = np.zeros(40, bool)
    movers[:6] = True
    vr[movers] += rng.choice([-6.0, 6.0], 6)
    pts = np.zeros((40, 18))
    pts[:, 0], pts[:, 1] = rng_r * np.cos(theta), rng_r * np.sin(theta)
    pts[:, 6], pts[:, 7] = vr * np.cos(theta), vr * np.sin(theta)
    comp = vr + 10.0 * np.cos(theta)
    pts[:, 8], pts[:, 9] = comp * np.cos(theta), comp * np.sin(theta)
    pts[:, 11] = 3
    pts = pts.astype(np.float32).astype(np.float64)
    w.add_sample_data(s, "RADAR_FRONT", 1_000_000, ego_pose=((0, 0, 0), np.eye(3)), data=pts)
    prev = np.zeros((1, 18))
    prev[0, [0, 8, 11]] = (10.0, 1.0, 3)
    w.add_sample_data(s, "RADAR_FRONT", 900_000, ego_pose=((-1.0, 0, 0), np.eye(3)), is_key_frame=False, data=prev)
    w.close()
    return s, movers


def test_hand_case_and_ransac_rule(tmp_path):
    token, movers = make_moving_scene(tmp_path)
    ds = open_dataset(tmp_path, "v1.0-mini")
    out = accumulate_radar(ds, token, channels=("RADAR_FRONT",))
    old = out["sweep"] == 1
    assert old.sum() == 1
    # radar (10,0,0) -> ego (12,0,0.5) at t-0.1 s -> global (11,0,0.5) -> ego (11,0,0.5) -> lidar (0,-10,-1.5)
    np.testing.assert_allclose([out["x"][old][0], out["y"][old][0], out["z"][old][0]], [0.0, -10.0, -1.5], atol=1e-6)
    np.testing.assert_allclose([out["vx_comp"][old][0], out["vy_comp"][old][0]], [0.0, -1.0], atol=1e-6)
    np.testing.assert_allclose(out["time_lag"][old], 0.1, atol=1e-9)
    key = out["sweep"] == 0
    np.testing.assert_array_equal(out["dynamic"][key], movers)        # compensated speeds: 0 or 6 m/s
    ransac = accumulate_radar(ds, token, channels=("RADAR_FRONT",), dynamic_rule="ransac")
    np.testing.assert_array_equal(ransac["dynamic"][ransac["sweep"] == 0], movers)
    np.testing.assert_array_equal(ransac["x"], out["x"])


def test_ransac_standing_shortcut_and_tolerance():
    theta = np.linspace(-1, 1, 20)
    vr = np.zeros(20)
    vr[:3] = 4.0                                   # mostly standing: |v_r| < 1 is static
    np.testing.assert_array_equal(ransac_static_mask(theta, vr), np.abs(vr) < 1)
    vr = 8.0 * np.cos(theta - 0.2)
    vr[5] += 8.0 * 0.5                              # far off the profile: dynamic
    vr[6] += 8.0 * 0.05                             # within 0.15 x speed: static
    mask = ransac_static_mask(theta, vr)
    assert not mask[5] and mask[6] and mask.sum() == 19
    assert ransac_static_mask(theta, vr, tolerance=0.01).sum() < 19       # the tolerance matters
    assert ransac_static_mask(np.zeros(0), np.zeros(0)).shape == (0,)
