"""`crplace preprocess` / `crplace info` end to end on a tiny writer-made dataset."""
from __future__ import annotations

import json
import math
import os
import shutil

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from conftest_split import CAMERAS, K, LIDAR_ROT, LIDAR_T, SRC_HW, make_dataset
from crplace_cli.cache import SampleCache
from crplace_cli.cli import cli
from crplace_cli.errors import CRPlaceError
from crplace_cli.nuscenes import img_aug_matrix, open_dataset, transform_matrix
from crplace_cli.preprocess import RADAR_FIELDS, PreprocessConfig, preprocess
from crplace_cli.radar import accumulate_radar
from crplace_cli.split import SplitParams

HW = (64, 192)
SWEEPS = 3
CFG = PreprocessConfig(sweeps=SWEEPS, image_size=HW)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("nus")
    return make_dataset(root)


@pytest.fixture(scope="module")
def cache(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("cache") / "c"
    res = preprocess(dataset.root, ["v1.0-mini"], out, CFG)
    return out, res


def test_split_matches_boston_split_of_the_radar_front_poses(dataset, cache):
    out, res = cache
    ds = open_dataset(dataset.root, "v1.0-mini")
    tok, ts, xs, ys, sc = [], [], [], [], []
    for scene in ds.scenes():
        if ds.location(scene) != "boston-seaport":
            continue
        for s in ds.scene_samples(scene):
            sd = ds.sample_data(s, "RADAR_FRONT")
            p = ds.get("ego_pose", sd["ego_pose_token"])
            tok.append(s["token"]); ts.append(sd["timestamp"]); xs.append(p["translation"][0]); ys.append(p["translation"][1]); sc.append(scene["name"])
    doc = json.loads((out / "split.json").read_text())
    # the AutoPlace rules by a plain loop: drop 2 samples at each scene end, time order, early
    # (< 105 days) frames join the database when every database frame is > 1 m away, queries
    # need a database frame within 9 m, and the late queries are split 80/20 into test/val
    kept = []
    for name in dict.fromkeys(sc):
        mine = sorted((ts[i], tok[i], xs[i], ys[i]) for i in range(len(tok)) if sc[i] == name)
        kept += mine[2:-2]
    kept.sort()
    t0 = min(f[0] for f in kept)
    db, train_q, late_q = [], [], []
    for t, token, x, y in kept:
        if (t - t0) / 86400e6 < 105:
            if all(math.hypot(x - dx, y - dy) > 1.0 for _, dx, dy in db):
                db.append((token, x, y))
            else:
                train_q.append((token, x, y))
        else:
            late_q.append((token, x, y))
    near = lambda qs: [t for t, x, y in qs if any(math.hypot(x - dx, y - dy) <= 9.0 for _, dx, dy in db)]
    assert doc["sets"]["database"] == [d[0] for d in db]
    assert doc["sets"]["train"] == near(train_q)
    late = near(late_q)
    assert sorted(doc["sets"]["val"] + doc["sets"]["test"]) == sorted(late) and len(doc["sets"]["val"]) == int(0.2 * len(late))
    assert doc["sets"]["val"] + doc["sets"]["test"] != [] and [t for t in late if t in doc["sets"]["val"]] == doc["sets"]["val"]
    # the singapore scene and the far scene-0005 contribute nothing; each scene lost 4 samples
    singapore = set(dataset.sample_tokens["scene-0003"])
    used = {t for v in doc["sets"].values() for t in v}
    assert not used & singapore
    assert not used & set(dataset.sample_tokens["scene-0005"])
    for name, toks in dataset.sample_tokens.items():
        assert not used & {toks[0], toks[1], toks[-2], toks[-1]}
    assert doc["counts"]["frames"] == 35 and doc["counts"]["after_trim"] == 15
    assert all(doc["counts"][s] == len(doc["sets"][s]) for s in ("database", "train", "val", "test"))
    assert doc["params"]["sweeps"] == SWEEPS and doc["params"]["split"]["location"] == "boston-seaport"
    assert res["processed"] == len(used) and res["reused"] == 0


def test_cache_sample_contents(dataset, cache):
    out, _ = cache
    ds = open_dataset(dataset.root, "v1.0-mini")
    c = SampleCache(out)
    assert c.image_size == HW
    token = c.tokens("train")[0]
    sample = ds.get("sample", token)
    raw = c.sample(token, with_depth=True)
    assert raw["images"].shape == (6, *HW, 3)
    np.testing.assert_allclose(raw["intrinsics"], np.tile(K, (6, 1, 1)), rtol=1e-6)
    aug = img_aug_matrix(SRC_HW, HW)
    np.testing.assert_allclose(raw["img_aug"], np.tile(aug, (6, 1, 1)), rtol=1e-6, atol=1e-5)
    # cam2lidar by hand: lidar <- ego(lidar t) <- global <- ego(cam t) <- cam
    lsd = ds.sample_data(sample, "LIDAR_TOP")
    lp = ds.get("ego_pose", lsd["ego_pose_token"])
    lidar2ego = np.eye(4); lidar2ego[:3, :3] = LIDAR_ROT; lidar2ego[:3, 3] = LIDAR_T
    lidar2global = transform_matrix(lp["translation"], lp["rotation"]) @ lidar2ego
    for i, cam in enumerate(CAMERAS):
        sd = ds.sample_data(sample, cam)
        ep = ds.get("ego_pose", sd["ego_pose_token"])
        cs = ds.get("calibrated_sensor", sd["calibrated_sensor_token"])
        want = np.linalg.inv(lidar2global) @ transform_matrix(ep["translation"], ep["rotation"]) @ transform_matrix(cs["translation"], cs["rotation"])
        np.testing.assert_allclose(raw["cam2lidar"][i], want, atol=1e-5)
    # the LiDAR point placed on CAM_FRONT's optical axis: depth 9.9 m at the principal point
    u, v = (aug @ np.array([K[0, 2], K[1, 2], 1.0]))[:2]
    assert raw["depth"][0, int(np.floor(v)), int(np.floor(u))] == pytest.approx(9.9, abs=0.005)
    assert (raw["depth"] > 0).sum() > 10
    # depth pixels back-project onto LiDAR points (pixel-centre accuracy at model resolution)
    pts = dataset.lidar_points[token][:, :3].astype(np.float64)
    vv, uu = np.nonzero(raw["depth"][3])
    z = raw["depth"][3, vv, uu]
    src = np.linalg.inv(aug) @ np.stack([uu + 0.5, vv + 0.5, np.ones_like(uu)])
    cam_pts = (np.linalg.inv(K) @ src) * z
    lid = (raw["cam2lidar"][3][:3, :3] @ cam_pts).T + raw["cam2lidar"][3][:3, 3]
    dist = np.sqrt(((lid[:, None] - pts[None]) ** 2).sum(-1)).min(1)
    assert dist.max() < 0.06 * z.max()  # within a pixel's footprint
    # radar = accumulate_radar with the same sweeps, stacked in RADAR_FIELDS order
    r = accumulate_radar(ds, token, nsweeps=SWEEPS)
    np.testing.assert_allclose(raw["radar"], np.stack([r[k] for k in RADAR_FIELDS], 1).astype(np.float32))
    assert len(raw["radar"]) > 0
    # poses: RADAR_FRONT ego pose (the split's), LIDAR_TOP global pose
    m = c.meta([token])
    fp = ds.get("ego_pose", ds.sample_data(sample, "RADAR_FRONT")["ego_pose_token"])
    np.testing.assert_allclose(m["poses"][0], list(fp["translation"]) + list(fp["rotation"]), atol=1e-9)
    np.testing.assert_allclose(m["lidar_poses"][0, :3], lidar2global[:3, 3], atol=1e-9)
    assert m["timestamps"][0] == sample["timestamp"]


def test_conditions_and_scene_names(dataset, cache):
    out, _ = cache
    c = SampleCache(out)
    toks = c.tokens("database") + c.tokens("train") + c.tokens("val") + c.tokens("test")
    m = c.meta(toks)
    want = {"scene-0001": 0, "scene-0002": 1, "scene-0004": 2, "scene-0006": 0}
    for name, cond in zip(m["scene_names"], m["conditions"]):
        assert cond == want[name], name
    b = c.batch(toks[:2], with_depth=True)
    assert b.images.shape == (2, 6, 3, *HW) and b.depth.shape == (2, 6, *HW)
    assert len(b.radar_points) + len(b.dynamic_points) > 0


def test_bad_file_stops_then_resume(dataset, tmp_path):
    root = tmp_path / "nus"
    shutil.copytree(dataset.root, root)
    ds = open_dataset(root, "v1.0-mini")
    # break a camera JPEG of a sample that the split uses (the last test query)
    out = tmp_path / "c"
    victim = dataset.sample_tokens["scene-0006"][3]
    bad = ds.path(ds.sample_data(victim, "CAM_BACK"))
    good_bytes = bad.read_bytes()
    bad.write_bytes(b"not a jpeg")
    with pytest.raises(CRPlaceError, match="CAM_BACK"):
        preprocess(root, ["v1.0-mini"], out, CFG)
    assert not (out / "split.json").exists() and not (out / "samples.h5").exists()
    assert (out / "samples.h5.partial").exists()
    with pytest.raises(CRPlaceError, match="incomplete"):
        SampleCache(out)
    with h5py.File(out / "samples.h5.partial", "a") as f:
        done_before = len(f["samples"])
        # a group cut off before its end (no `complete` mark) must be redone
        first = next(iter(f["samples"]))
        del f["samples"][first].attrs["complete"]
    assert done_before > 1
    # fixed: the rerun reuses what was finished
    bad.write_bytes(good_bytes)
    res = preprocess(root, ["v1.0-mini"], out, CFG)
    assert res["reused"] == done_before - 1 and res["processed"] == 12 - done_before + 1
    c = SampleCache(out)
    assert victim in c.tokens("test") + c.tokens("val")
    # a rerun of a complete cache does no work and keeps it complete
    res2 = preprocess(root, ["v1.0-mini"], out, CFG)
    assert res2["processed"] == 0 and res2["reused"] == 12
    assert SampleCache(out).split == c.split
    # another image size into the same cache is refused
    with pytest.raises(CRPlaceError, match="image_height"):
        preprocess(root, ["v1.0-mini"], out, PreprocessConfig(sweeps=SWEEPS, image_size=(32, 96)))


def test_unreadable_or_locked_cache_file_is_a_one_line_error_and_kept(dataset, cache, tmp_path):
    src, _ = cache
    raw = (src / "samples.h5").read_bytes()
    for name in ("samples.h5.partial", "samples.h5"):  # cut by a crash / a full disk
        out = tmp_path / name.replace(".", "_")
        out.mkdir()
        (out / name).write_bytes(raw[:5000])
        r = CliRunner().invoke(cli, ["preprocess", str(dataset.root), "--version", "v1.0-mini", "-o", str(out),
                                     "--image-size", "64x192", "--sweeps", str(SWEEPS)])
        assert r.exit_code == 1, r.output
        assert r.stderr.strip().splitlines() == [r.stderr.strip()]
        assert f"{out / name}: cannot open the cache file" in r.stderr and "delete it" in r.stderr
        assert (out / name).read_bytes() == raw[:5000]  # left alone
        assert not (out / "split.json").exists()
    # another process writing the partial (HDF5 file lock): refused, not clobbered
    out = tmp_path / "locked"
    out.mkdir()
    import subprocess
    import sys

    holder = subprocess.Popen([sys.executable, "-c", "import h5py, sys; f = h5py.File(sys.argv[1], 'w'); "
                               "print('open', flush=True); sys.stdin.read()", str(out / "samples.h5.partial")],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "open"
        with pytest.raises(CRPlaceError, match="in use by another process"):
            preprocess(dataset.root, ["v1.0-mini"], out, CFG)
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)


def test_skip_bad_lists_and_drops_the_sample(dataset, tmp_path):
    root = tmp_path / "nus"
    shutil.copytree(dataset.root, root)
    ds = open_dataset(root, "v1.0-mini")
    victim = dataset.sample_tokens["scene-0001"][3]  # a database frame
    p = ds.path(ds.sample_data(victim, "LIDAR_TOP"))
    p.write_bytes(p.read_bytes()[:-3])  # truncated
    out = tmp_path / "c"
    r = CliRunner().invoke(cli, ["preprocess", str(root), "--version", "v1.0-mini", "-o", str(out), "--sweeps", "3",
                                 "--image-size", "64x192", "--skip-bad", "--json"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["counts"]["skipped"] == 1 and doc["skipped"][0]["token"] == victim
    assert str(p) in doc["skipped"][0]["error"]
    split = json.loads((out / "split.json").read_text())
    assert victim not in {t for v in split["sets"].values() for t in v}
    assert split["skipped"][0]["token"] == victim
    SampleCache(out)  # loads: every listed token is in the cache
    # without --skip-bad (here in a worker pool): one line naming the file, exit 1
    out2 = tmp_path / "c2"
    r = CliRunner().invoke(cli, ["preprocess", str(root), "--version", "v1.0-mini", "-o", str(out2), "--sweeps", "3",
                                 "--image-size", "64x192", "--workers", "2"])
    assert r.exit_code == 1
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and str(p) in err[0]


def test_workers_give_the_same_cache(dataset, cache, tmp_path):
    out, _ = cache
    out2 = tmp_path / "w"
    res = preprocess(dataset.root, ["v1.0-mini"], out2, CFG, workers=2)
    assert res["processed"] == 12
    a, b = SampleCache(out), SampleCache(out2)
    assert a.split == b.split
    for t in a.tokens("database") + a.tokens("test")[:2]:
        sa, sb = a.sample(t, True), b.sample(t, True)
        for k in sa:
            np.testing.assert_array_equal(sa[k], sb[k])


def test_two_versions_and_location(dataset, tmp_path):
    from conftest_split import SceneSpec

    root = tmp_path / "nus"
    make_dataset(root, "v1.0-trainval", scenes=(SceneSpec("scene-0101", "boston-seaport", 0.0),
                                                 SceneSpec("scene-0102", "singapore-onenorth", 1.0),
                                                 SceneSpec("scene-0103", "singapore-onenorth", 200.0, y=1.0)))
    make_dataset(root, "v1.0-test", scenes=(SceneSpec("scene-0201", "boston-seaport", 200.0, y=0.5),))
    out = tmp_path / "c"
    res = preprocess(root, ["v1.0-trainval", "v1.0-test"], out, CFG)
    c = SampleCache(out)
    assert c.counts["frames"] == 14
    assert len(c.split["database"]) == 3 and c.split["val"] == [] and len(c.split["test"]) == 3  # int(0.2 * 3) = 0
    with h5py.File(out / "samples.h5", "r") as f:
        assert f["samples"][c.split["database"][0]].attrs["version"] == "v1.0-trainval"
        assert f["samples"][c.split["test"][0]].attrs["version"] == "v1.0-test"
    assert json.loads(f"{c.attrs['versions']}") == ["v1.0-trainval", "v1.0-test"]
    sg = preprocess(root, ["v1.0-trainval", "v1.0-test"], tmp_path / "sg", PreprocessConfig(sweeps=2, image_size=HW, split=SplitParams(location="singapore-onenorth")))
    assert sg["counts"]["database"] == 3 and sg["counts"]["val"] + sg["counts"]["test"] == 3
    with pytest.raises(CRPlaceError, match="no scene in location 'nowhere'"):
        preprocess(root, ["v1.0-trainval"], tmp_path / "x", PreprocessConfig(split=SplitParams(location="nowhere")))
    assert res["processed"] == 6


def test_a_failed_preprocess_leaves_no_empty_cache_folder(dataset, tmp_path):
    out = tmp_path / "new" / "c"
    r = CliRunner().invoke(cli, ["preprocess", str(dataset.root), "-o", str(out), "--location", "nowhere"])
    assert r.exit_code == 1 and "nowhere" in r.output, r.output
    assert not out.exists()
    (tmp_path / "kept").mkdir()                  # a folder the user made stays
    r = CliRunner().invoke(cli, ["preprocess", str(dataset.root), "-o", str(tmp_path / "kept"), "--location", "nowhere"])
    assert r.exit_code == 1 and (tmp_path / "kept").is_dir()


def test_version_defaults_to_the_only_version_folder(dataset, cache, tmp_path):
    src, _ = cache
    out = tmp_path / "c"
    r = CliRunner().invoke(cli, ["preprocess", str(dataset.root), "-o", str(out), "--sweeps", str(SWEEPS),
                                 "--image-size", "x".join(map(str, HW))])
    assert r.exit_code == 0, r.output
    assert SampleCache(out).split == SampleCache(src).split
    # two version folders: which goes first is the user's call, so a one-line error names both
    root = tmp_path / "two"
    shutil.copytree(dataset.root, root)
    shutil.copytree(root / "v1.0-mini", root / "v1.0-trainval")
    r = CliRunner().invoke(cli, ["preprocess", str(root), "-o", str(tmp_path / "c2")])
    assert r.exit_code == 1
    assert r.stderr.strip() == f"crplace: error: {root}: 2 version folders (v1.0-mini, v1.0-trainval); " \
                               "name them with --version, trainval first"
    assert not (tmp_path / "c2").exists()


def test_info_command(cache, tmp_path):
    out, _ = cache
    r = CliRunner().invoke(cli, ["info", str(out), "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["kind"] == "sample_cache" and d["image_size"] == list(HW)
    doc = json.loads((out / "split.json").read_text())
    assert d["sets"] == {k: len(v) for k, v in doc["sets"].items()} and d["samples"] == sum(d["sets"].values())
    r = CliRunner().invoke(cli, ["info", str(out)])
    assert r.exit_code == 0 and "database" in r.stdout and "64x192" in r.stdout
    r = CliRunner().invoke(cli, ["info", str(tmp_path / "nothing")])
    assert r.exit_code == 1 and "nothing" in r.stderr
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"xx")
    r = CliRunner().invoke(cli, ["info", str(junk)])
    assert r.exit_code == 1 and "not an HDF5 file" in r.stderr


def test_info_on_a_descriptor_file(tmp_path):
    from db import store

    path = tmp_path / "d.h5"
    w = store.DescriptorWriter(path, dim=4)
    w.append(np.eye(4, dtype=np.float32)[:2], ["a", "b"], poses=np.zeros((2, 7)))
    w.finish()
    r = CliRunner().invoke(cli, ["info", str(path), "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    # against what was written and what h5py reads from the file, not against store.describe
    with h5py.File(path, "r") as f:
        assert d["samples"] == 2 == f["descriptors"].shape[0] and d["dim"] == 4 == f["descriptors"].shape[1]
        n_rain = int(((f["conditions"][:] & 1) > 0).sum())
    assert d["complete"] is True and d["file_bytes"] == path.stat().st_size and d["poses_known"] == 2
    assert d["conditions"] == {"rain": n_rain, "night": 0, "clear_day": 2} and n_rain == 0
    raw = path.read_bytes()
    (tmp_path / "cut.h5").write_bytes(raw[: len(raw) // 2])
    r = CliRunner().invoke(cli, ["info", str(tmp_path / "cut.h5")])
    assert r.exit_code == 1 and "cut.h5: truncated or corrupted HDF5 file" in r.stderr
    os.replace(path, tmp_path / "e.h5.partial")  # an interrupted build of e.h5
    r = CliRunner().invoke(cli, ["info", str(tmp_path / "e.h5")])
    assert r.exit_code == 1 and "e.h5.partial holds an interrupted build" in r.stderr
    assert r.stderr.strip().splitlines() == [r.stderr.strip()]


def test_a_cache_of_other_data_is_refused_and_left_complete(dataset, cache, tmp_path):
    """Preprocessing another dataset into an existing cache would mix two datasets into one file
    (or, on a bad file, demote a good cache to partial): refused before anything changes. The same
    data at another path (a moved or copied dataroot) is still recognised and reused."""
    src, _ = cache
    out = tmp_path / "c"
    shutil.copytree(src, out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    other = make_dataset(tmp_path / "other", version="v1.0-trainval")  # other tokens
    with pytest.raises(CRPlaceError, match="shares no sample"):
        preprocess(other.root, ["v1.0-trainval"], out, CFG)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before   # still complete, unchanged
    moved = tmp_path / "moved"
    shutil.copytree(dataset.root, moved)
    res = preprocess(moved, ["v1.0-mini"], out, CFG)
    assert res["processed"] == 0 and res["reused"] == 12
