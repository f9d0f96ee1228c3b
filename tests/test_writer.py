"""NuScenesWriter: layout, linked chains, determinism, atomic close."""
from __future__ import annotations

import json

import numpy as np
import pytest

from crplace_cli.errors import CRPlaceError
from crplace_cli.nuscenes import NuScenesWriter, TABLES, open_dataset, read_radar_pcd
from conftest import RADARS, CAMERAS, IMAGE_HW, make_tiny_dataset


def load(root, version, table):
    return json.loads((root / version / f"{table}.json").read_text())


def test_tables_files_and_links(nusc_tiny):
    root, v = nusc_tiny.root, nusc_tiny.version
    assert sorted(p.stem for p in (root / v).glob("*.json")) == sorted(TABLES)
    assert not list(root.glob(".*tmp*"))
    samples = {s["token"]: s for s in load(root, v, "sample")}
    for scene in load(root, v, "scene"):
        chain, tok = [], scene["first_sample_token"]
        while tok:
            chain.append(tok)
            tok = samples[tok]["next"]
        assert chain == nusc_tiny.sample_tokens[scene["name"]]
        assert scene["nbr_samples"] == 3 and scene["last_sample_token"] == chain[-1]
        assert samples[chain[0]]["prev"] == "" and samples[chain[1]]["prev"] == chain[0]
    sds = load(root, v, "sample_data")
    by_tok = {r["token"]: r for r in sds}
    for r in sds:
        assert (root / r["filename"]).is_file()
        folder, channel = r["filename"].split("/")[:2]
        assert folder == ("samples" if r["is_key_frame"] else "sweeps")
        if r["next"]:
            nxt = by_tok[r["next"]]
            assert nxt["prev"] == r["token"] and nxt["timestamp"] > r["timestamp"]
            assert nxt["filename"].split("/")[1] == channel
        if channel.startswith("CAM"):
            assert (r["height"], r["width"]) == IMAGE_HW and r["fileformat"] == "jpg"
        elif channel.startswith("RADAR"):
            assert r["filename"].endswith(".pcd") and r["fileformat"] == "pcd"
        else:
            assert r["filename"].endswith(".pcd.bin")
    # one chain per (scene, channel): 2 scenes x (1 lidar + 6 cams + 5 radars) chain starts
    assert sum(1 for r in sds if r["prev"] == "") == 2 * (1 + len(CAMERAS) + len(RADARS))
    maps = load(root, v, "map")
    assert {t for m in maps for t in m["log_tokens"]} == {log["token"] for log in load(root, v, "log")}
    assert all((root / m["filename"]).is_file() for m in maps)
    poses = {p["token"]: p for p in load(root, v, "ego_pose")}
    assert all(poses[r["ego_pose_token"]]["timestamp"] == r["timestamp"] for r in sds)


def test_records_added_out_of_order_are_chained_by_time(tmp_path):
    w = NuScenesWriter(tmp_path, "v1.0-test")
    w.add_calibrated_sensor("RADAR_FRONT", (0, 0, 0), (1, 0, 0, 0))
    scene = w.add_scene(w.add_log("boston-seaport"), "s", "")
    s2 = w.add_sample(scene, 2_000_000)
    s1 = w.add_sample(scene, 1_000_000)
    pose = ((0, 0, 0), (1, 0, 0, 0))
    d2 = w.add_sample_data(s2, "RADAR_FRONT", 2_000_000, ego_pose=pose, data=np.zeros((0, 18)))
    d1 = w.add_sample_data(s1, "RADAR_FRONT", 1_000_000, ego_pose=pose, data=np.zeros((0, 18)))
    dm = w.add_sample_data(s2, "RADAR_FRONT", 1_500_000, ego_pose=pose, is_key_frame=False, data=np.zeros((0, 18)))
    cat = w.add_category("vehicle.car")
    inst = w.add_instance(cat)
    a2 = w.add_sample_annotation(s2, inst, (1, 2, 0), (2, 4, 1.5), (1, 0, 0, 0))
    a1 = w.add_sample_annotation(s1, inst, (0, 2, 0), (2, 4, 1.5), (1, 0, 0, 0))
    w.close()
    ds = open_dataset(tmp_path, "v1.0-test")
    assert [s["token"] for s in ds.scene_samples(ds.scenes()[0])] == [s1, s2]
    assert [r["token"] for r in ds.sweeps(d2, 10)] == [d2, dm, d1]
    assert ds.get("instance", inst)["first_annotation_token"] == a1
    assert ds.get("sample_annotation", a1)["next"] == a2 and ds.get("instance", inst)["nbr_annotations"] == 2
    assert ds.get("sample", s2)["anns"] == [a2]
    assert (tmp_path / ds.get("sample_data", dm)["filename"]).parent.name == "RADAR_FRONT"
    assert ds.get("sample_data", dm)["filename"].startswith("sweeps/RADAR_FRONT/")


def test_deterministic_tokens_and_refuses_to_overwrite(tmp_path):
    a = make_tiny_dataset(tmp_path / "a")
    make_tiny_dataset(tmp_path / "b")
    for t in ("sample", "sample_data", "scene"):
        assert load(a.root, a.version, t) == load(tmp_path / "b", a.version, t)
    with pytest.raises(CRPlaceError, match="already exists"):
        NuScenesWriter(a.root, a.version)
    other = NuScenesWriter(a.root, "v1.0-test")     # another version in the same root: new tokens
    assert other.new_token("sample") not in {s["token"] for s in load(a.root, a.version, "sample")}


def test_failed_generation_leaves_no_tables(tmp_path):
    with pytest.raises(RuntimeError):
        with NuScenesWriter(tmp_path, "v1.0-mini") as w:
            w.add_calibrated_sensor("LIDAR_TOP", (0, 0, 0), (1, 0, 0, 0))
            raise RuntimeError("generator crashed")
    assert not (tmp_path / "v1.0-mini").exists()
    w = NuScenesWriter(tmp_path, "v1.0-mini")
    w.add_scene(w.add_log("boston-seaport"), "empty-scene")
    with pytest.raises(CRPlaceError, match="scene empty-scene has no samples"):
        w.close()
    assert not (tmp_path / "v1.0-mini").exists()


def test_overwrite_replaces_the_version(tmp_path):
    make_tiny_dataset(tmp_path)
    w = NuScenesWriter(tmp_path, "v1.0-mini", overwrite=True, token_seed="other")
    w.add_calibrated_sensor("RADAR_FRONT", (0, 0, 0), np.eye(3))
    s = w.add_sample(w.add_scene(w.add_log("boston-seaport"), "only"), 5)
    sd = w.add_sample_data(s, "RADAR_FRONT", 5, ego_pose=np.eye(4), data=np.ones((2, 18)))
    w.close()
    ds = open_dataset(tmp_path, "v1.0-mini")
    assert [sc["name"] for sc in ds.scenes()] == ["only"]
    assert read_radar_pcd(ds.path(sd), filtered=False).shape == (2, 18)


def test_bad_writer_arguments(tmp_path):
    w = NuScenesWriter(tmp_path, "v1.0-mini")
    with pytest.raises(ValueError, match="camera_intrinsic"):
        w.add_calibrated_sensor("CAM_FRONT", (0, 0, 0), (1, 0, 0, 0))
    with pytest.raises(ValueError, match="unknown scene"):
        w.add_sample("nope", 1)
    s = w.add_sample(w.add_scene(w.add_log("boston-seaport"), "x"), 1)
    with pytest.raises(ValueError, match="no calibrated_sensor"):
        w.add_sample_data(s, "RADAR_FRONT", 1, ego_pose=np.eye(4))
    with pytest.raises(ValueError, match="modality"):
        w.add_sensor("SONAR_1")
