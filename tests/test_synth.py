"""`crplace synth`: the tiny preset as a dataset (tables, chains, conditions, split, velocities,
sensor geometry read back through the calibrations), determinism, and the command's contract."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from crplace_cli.nuscenes.geometry import apply
from crplace_cli.nuscenes.lidar import read_lidar_bin
from crplace_cli.nuscenes.pcd import COL, read_radar_pcd
from crplace_cli.nuscenes.tables import TABLES, open_dataset
from crplace_cli.split import split_datasets
from crplace_cli.synth import generate as G

CHANNELS = G.S.CAMERAS + G.S.RADARS + ("LIDAR_TOP",)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth") / "city"
    res = G.generate(root, G.SynthOptions(preset="tiny", seed=0, workers=2))
    return root, res


def test_tiny_tables_resolve_and_chain(tiny):
    root, res = tiny
    ds = open_dataset(root, "v1.0-mini")             # checks every token reference and required field
    assert {t: len(ds.table(t)) for t in TABLES} == res["tables"]
    assert res["tables"]["sample"] == 50 and res["tables"]["scene"] == 5
    sd_index = {r["token"]: r for r in ds.table("sample_data")}
    for scene in ds.scenes():
        samples = ds.scene_samples(scene)
        assert len(samples) == scene["nbr_samples"] and samples[-1]["token"] == scene["last_sample_token"]
        assert all(a["timestamp"] < b["timestamp"] for a, b in zip(samples, samples[1:]))
        assert all(b["prev"] == a["token"] for a, b in zip(samples, samples[1:]))
        for s in samples:
            assert set(s["data"]) == set(CHANNELS)
    # per (scene, channel): one chain, strictly increasing time, key frames inside it
    heads = [r for r in ds.table("sample_data") if not r["prev"]]
    assert len(heads) == 5 * len(CHANNELS)
    seen = 0
    for h in heads:
        chain, r = [h], h
        while r["next"]:
            nxt = sd_index[r["next"]]
            assert nxt["prev"] == r["token"] and nxt["timestamp"] > r["timestamp"] and nxt["channel"] == h["channel"]
            chain.append(nxt)
            r = nxt
        seen += len(chain)
        scenes = {ds.get("sample", c["sample_token"])["scene_token"] for c in chain}
        assert len(scenes) == 1
        if h["channel"].startswith("RADAR"):      # ~13 Hz: 5-8 sweeps per 0.5 s
            gaps = np.diff([c["timestamp"] for c in chain])
            assert 60_000 < np.median(gaps) < 95_000
    assert seen == len(ds.table("sample_data"))
    for inst in ds.table("instance"):
        n, tok = 0, inst["first_annotation_token"]
        while tok:
            n += 1
            last, tok = tok, ds.get("sample_annotation", tok)["next"]
        assert n == inst["nbr_annotations"] and last == inst["last_annotation_token"]
    for sd in ds.table("sample_data"):
        assert ds.path(sd).is_file()
        if sd["channel"].startswith("CAM"):
            assert (sd["width"], sd["height"]) == tuple(res["image_size"])


def test_tiny_locations_dates_and_split(tiny):
    root, res = tiny
    ds = open_dataset(root, "v1.0-mini")
    locs = {ds.location(s) for s in ds.scenes()}
    assert locs == {"boston-seaport", "singapore-onenorth"}
    ts = [s["timestamp"] for s in ds.table("sample")
          if ds.location(ds.get("scene", s["scene_token"])) == "boston-seaport"]
    assert (max(ts) - min(ts)) / 86400e6 > 105
    split, _ = split_datasets([ds])
    for name in ("database", "train", "val", "test"):
        assert len(split["sets"][name]) > 0, name
        assert res["split"][name]["n"] == len(split["sets"][name])


def test_rain_and_night_flags_and_looks(tiny):
    from PIL import Image

    root, res = tiny
    ds = open_dataset(root, "v1.0-mini")
    cond = {s["token"]: ds.conditions(s) for s in ds.scenes()}
    assert sum(c["rain"] for c in cond.values()) == res["conditions"]["rain_scenes"] > 0
    assert sum(c["night"] for c in cond.values()) == res["conditions"]["night_scenes"] > 0
    for s in ds.scenes():
        d = s["description"]
        assert d.startswith("Rain") == (cond[s["token"]]["rain"] and not cond[s["token"]]["night"])
        assert d.startswith("Night") == cond[s["token"]]["night"]
    stats = {"clear": [], "rain": [], "night": []}
    for s in ds.scenes():
        c = cond[s["token"]]
        key = "night" if c["night"] else "rain" if c["rain"] else "clear"
        for smp in ds.scene_samples(s)[::3]:
            g = np.asarray(Image.open(ds.path(ds.sample_data(smp, "CAM_FRONT"))).convert("L"), np.float32)
            stats[key].append((g.mean(), g[: g.shape[0] // 2].std()))
    m = {k: np.mean(v, axis=0) for k, v in stats.items()}
    assert m["night"][0] < 0.5 * m["clear"][0]            # night is dark
    assert m["rain"][1] < m["clear"][1]                     # rain lowers contrast


def _sensor_world_velocity(ds, sd):
    """Global velocity of a radar from the neighbouring sweeps' ego poses (finite differences)."""
    other = sd["next"] or sd["prev"]
    o = ds.get("sample_data", other)
    T0 = ds.ego_to_global(sd) @ ds.sensor_to_ego(sd)
    T1 = ds.ego_to_global(o) @ ds.sensor_to_ego(o)
    dt = (o["timestamp"] - sd["timestamp"]) / 1e6
    return (T1[:3, 3] - T0[:3, 3]) / dt, T0[:3, :3]


def test_radar_velocities_consistent_with_ego_motion(tiny):
    root, _ = tiny
    ds = open_dataset(root, "v1.0-mini")
    n_checked = n_static = n_moving = 0
    for sd in ds.table("sample_data"):
        if not sd["channel"].startswith("RADAR"):
            continue
        pts = read_radar_pcd(ds.path(sd), filtered=False)
        if len(pts) == 0:
            continue
        assert np.all(pts[:, COL["z"]] == 0)
        v_s, R = _sensor_world_velocity(ds, sd)
        v_local = R.T @ v_s                                   # sensor velocity in the radar frame
        r = pts[:, :2] / np.linalg.norm(pts[:, :2], axis=1, keepdims=True)
        meas = pts[:, [COL["vx"], COL["vy"]]]
        comp = pts[:, [COL["vx_comp"], COL["vy_comp"]]]
        # both are radial vectors
        assert np.allclose(np.cross(np.c_[r, np.zeros(len(r))], np.c_[meas, np.zeros(len(r))])[:, 2], 0, atol=1e-3)
        # measured = compensated - (sensor velocity . r) r
        ego_term = -(r @ v_local[:2])[:, None] * r
        np.testing.assert_allclose(meas - comp, ego_term, atol=0.35)
        n_checked += len(pts)
        stat = np.isin(pts[:, COL["dyn_prop"]], (1, 3)) & (pts[:, COL["ambig_state"]] == 3)
        mov = np.isin(pts[:, COL["dyn_prop"]], (0, 2, 6))
        assert np.all(np.linalg.norm(comp[stat], axis=1) < 0.5)
        assert np.all(np.linalg.norm(comp[mov], axis=1) > 0.0)
        n_static += stat.sum()
        n_moving += mov.sum()
        assert len(pts) <= 125
    assert n_checked > 2000 and n_static > 1000 and n_moving > 10


def _in_box(xyz, ann, margin):
    from crplace_cli.nuscenes.geometry import quat_to_rot

    R = quat_to_rot(ann["rotation"])
    local = (xyz - np.asarray(ann["translation"])) @ R
    w, l, h = ann["size"]
    return (np.abs(local[:, 0]) <= l / 2 + margin) & (np.abs(local[:, 1]) <= w / 2 + margin) & (np.abs(local[:, 2]) <= h / 2 + margin)


def test_lidar_and_radar_hit_the_annotated_boxes(tiny):
    """Read back through calibrated_sensor and ego_pose, the LiDAR points of an object fall in its
    annotated box, and so do its radar returns."""
    root, _ = tiny
    ds = open_dataset(root, "v1.0-mini")
    checked_l = checked_r = 0
    for smp in ds.table("sample")[::4]:
        lsd = ds.sample_data(smp, "LIDAR_TOP")
        pts = read_lidar_bin(ds.path(lsd))
        assert pts.shape[1] == 5 and set(np.unique(pts[:, 4])) <= set(range(32))
        xyz = apply(ds.ego_to_global(lsd) @ ds.sensor_to_ego(lsd), pts[:, :3].astype(np.float64))
        radar = []
        for ch in G.S.RADARS:
            sd = ds.sample_data(smp, ch)
            rp = read_radar_pcd(ds.path(sd), filtered=False)
            radar.append(apply(ds.ego_to_global(sd) @ ds.sensor_to_ego(sd), rp[:, :3]) if len(rp) else np.zeros((0, 3)))
        radar = np.concatenate(radar)
        radar[:, 2] = 0.0
        for tok in smp["anns"]:
            ann = ds.get("sample_annotation", tok)
            if ann["num_lidar_pts"] >= 10:
                inside = _in_box(xyz, ann, 0.15).sum()
                assert inside >= 0.9 * ann["num_lidar_pts"], (ann["num_lidar_pts"], inside)
                checked_l += 1
            if ann["num_radar_pts"] >= 1:
                flat = dict(ann, translation=[ann["translation"][0], ann["translation"][1], 0.0])
                assert _in_box(radar, flat, 1.0).sum() >= 1
                checked_r += 1
    assert checked_l >= 10 and checked_r >= 3


def test_known_box_in_camera_lidar_radar():
    """A box placed 14 m ahead of the car shows up where the calibration says in all three sensors."""
    from dataclasses import replace

    from crplace_cli.synth import render as R, sensors as S, world as W

    city = W.build_city(W.CityConfig(nx=2, ny=2, seed=3))
    empty = replace(city, walls=W.Walls.empty(), cylinders=W.Cylinders.empty(), reflectors=np.zeros((0, 3)))
    ego_xy, ego_yaw = np.array([city.xs[1] + 1.75, city.ys[0] + 30.0]), np.pi / 2 + 0.05
    fwd = np.array([np.cos(ego_yaw), np.sin(ego_yaw)])
    box = W.Objects(np.array([7]), ["vehicle.truck"], (ego_xy + 14 * fwd)[None], np.array([0.3]),
                    np.array([[2.5, 4.0, 3.0]]), np.zeros((1, 2)), np.array([city.truck_mats[1]], np.int32), np.zeros(1, bool))
    ego_T = np.eye(4)
    ego_T[:3, :3] = S.rot_z(ego_yaw)
    ego_T[:2, 3] = ego_xy
    cal = S.rig(320, 180)
    look = R.Look()

    # camera: project the box corners with K and the calibration; the image changes exactly there
    c = cal["CAM_FRONT"]
    cam_T = np.eye(4)
    cam_T[:3, :3], cam_T[:3, 3] = c.rotation, c.translation
    world_to_cam = np.linalg.inv(ego_T @ cam_T)
    poly = W.box_polygon(box.center[0, 0], box.center[0, 1], 0.3, 4.0, 2.5)
    corners = np.array([[x, y, z] for x, y in poly for z in (0.0, 3.0)])
    pc = apply(world_to_cam, corners)
    uv = (c.intrinsic @ pc.T).T
    uv = uv[:, :2] / uv[:, 2:]
    xy, h, yaw = S.sensor_pose(ego_xy, ego_yaw, c)
    walls, cyl = R.scene_geometry(empty, box, xy)
    with_box = R.render_camera(empty, walls, cyl, xy, h, yaw, c.intrinsic, 320, 180, look, 0).astype(int)
    without = R.render_camera(empty, W.Walls.empty(), W.Cylinders.empty(), xy, h, yaw, c.intrinsic, 320, 180, look, 0).astype(int)
    diff = np.abs(with_box - without).sum(2) > 40
    cols = np.flatnonzero(diff.any(0))
    rows = np.flatnonzero(diff.any(1))
    assert abs(cols.min() - uv[:, 0].min()) <= 2 and abs(cols.max() - uv[:, 0].max()) <= 2
    assert abs(rows.min() - uv[:, 1].min()) <= 2 and abs(rows.max() - uv[:, 1].max()) <= 2

    # LiDAR: points of the box, moved to global by the calibration, lie on its faces
    lc = cal["LIDAR_TOP"]
    lxy, lh, lyaw = S.sensor_pose(ego_xy, ego_yaw, lc)
    pts, obj = S.simulate_lidar(empty, walls, cyl, lxy, lh, lyaw, 1080, np.random.default_rng(0))
    lid_T = np.eye(4)
    lid_T[:3, :3], lid_T[:3, 3] = lc.rotation, lc.translation
    g = apply(ego_T @ lid_T, pts[obj == 7, :3].astype(np.float64))
    assert len(g) > 50
    ann = {"translation": [*box.center[0], 1.5], "size": [2.5, 4.0, 3.0], "rotation": [np.cos(0.15), 0, 0, np.sin(0.15)]}
    assert _in_box(g, ann, 0.1).all() and not _in_box(g, ann, -0.1).any()

    # radar: returns of the box are at its position, seen by RADAR_FRONT only
    rc = cal["RADAR_FRONT"]
    rxy, _, ryaw = S.sensor_pose(ego_xy, ego_yaw, rc)
    hits = []
    for seed in range(20):
        rp, rid = S.simulate_radar(empty, W.Walls.empty(), box, rxy, ryaw, fwd * 5.0, np.random.default_rng(seed))
        hits.append(rp[rid == 7, :3])
    hits = np.concatenate(hits)
    rad_T = np.eye(4)
    rad_T[:3, :3], rad_T[:3, 3] = rc.rotation, rc.translation
    g = apply(ego_T @ rad_T, hits)
    g[:, 2] = 1.5
    assert len(g) > 10 and _in_box(g, ann, 0.6).all()


def _tree_digest(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture
def micro(monkeypatch):
    """The tiny preset cut to 4 short scenes, for tests of the command's behaviour."""
    from dataclasses import replace

    small = replace(G.PRESETS["tiny"], runs=replace(G.PRESETS["tiny"].runs, n_samples=6, singapore_scenes=0))
    monkeypatch.setitem(G.PRESETS, "tiny", small)
    return small


def test_same_seed_same_files_other_seed_differs(tmp_path, micro):
    opts = dict(preset="tiny", image_size=(64, 36))
    G.generate(tmp_path / "a", G.SynthOptions(seed=5, workers=1, **opts))
    G.generate(tmp_path / "b", G.SynthOptions(seed=5, workers=2, **opts))
    a, b = _tree_digest(tmp_path / "a"), _tree_digest(tmp_path / "b")
    assert a == b and len(a) > 300
    plan = lambda seed: [(j.plan.nodes, j.plan.start_s, j.start_us) for j in G.plan_jobs(micro, seed, 64, 36)[1]]
    assert plan(5) == plan(5) and plan(6) != plan(5)


def test_cli_refuses_non_empty_out_and_prints_json(tmp_path, micro):
    from crplace_cli.cli import cli

    out = tmp_path / "city"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    r = CliRunner().invoke(cli, ["synth", str(out), "--preset", "tiny", "--image-size", "48x27"])
    assert r.exit_code == 1 and "not empty" in r.output and len(r.output.strip().splitlines()) == 1
    assert (out / "keep.txt").exists()
    r = CliRunner().invoke(cli, ["synth", str(out), "--preset", "tiny", "--image-size", "48x27", "--overwrite", "--json", "-q"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert not (out / "keep.txt").exists()
    ds = open_dataset(out, "v1.0-mini")
    assert res["tables"] == {t: len(ds.table(t)) for t in TABLES}
    assert set(res["split"]) <= {"database", "train", "val", "test"} and res["split"]["database"]["n"] > 0
    assert res["conditions"]["rain_scenes"] > 0 and res["image_size"] == [48, 27]
    r = CliRunner().invoke(cli, ["synth", str(tmp_path / "x"), "--image-size", "big"])
    assert r.exit_code == 2
    r = CliRunner().invoke(cli, ["synth", str(tmp_path / "x"), "--image-size", "100000x100000"])   # MemoryError before
    assert r.exit_code == 2 and "at most" in r.output
    # --version names the table folder inside OUT: "../escaped" wrote the tables outside it, exit 0
    for v in ("../escaped", "", "a/b", ".."):
        r = CliRunner().invoke(cli, ["synth", str(tmp_path / "y"), "--preset", "tiny", "--version", v])
        assert r.exit_code == 1 and "plain folder name" in r.output and "Traceback" not in r.output, (v, r.output)
        assert not (tmp_path / "y").exists() and not (tmp_path / "escaped").exists()


def test_interrupted_run_leaves_nothing_that_looks_complete(tmp_path, monkeypatch, micro):
    calls = {"n": 0}
    real = G.simulate_scene

    def boom(job):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(job)

    monkeypatch.setattr(G, "simulate_scene", boom)
    with pytest.raises(KeyboardInterrupt):
        G.generate(tmp_path / "city", G.SynthOptions(preset="tiny", image_size=(48, 27), workers=1))
    assert list(tmp_path.iterdir()) == []


def test_preprocess_gives_all_four_sets(tiny, tmp_path):
    from crplace_cli.cli import cli

    root, _ = tiny
    r = CliRunner().invoke(cli, ["preprocess", str(root), "--version", "v1.0-mini", "-o", str(tmp_path / "cache"),
                                 "--image-size", "64x192", "--json", "-q"])
    assert r.exit_code == 0, r.output
    counts = json.loads(r.stdout.strip().splitlines()[-1])["counts"]
    assert all(counts[k] > 0 for k in ("database", "train", "val", "test")), counts
