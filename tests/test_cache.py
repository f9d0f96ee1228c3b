"""The sample cache format and its reader, on hand-made records (no dataset needed)."""
from __future__ import annotations

import json
import os

import h5py
import numpy as np
import pytest
import torch

from crplace_cli import preprocess as pp
from crplace_cli.cache import SampleCache, check_training_cache, rasterise_depth
from crplace_cli.errors import CRPlaceError
from models.batch import RADAR_FEATURES, Batch

H, W = 32, 64


def make_record(i: int, rng) -> dict:
    imgs = [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) // 64 * 64 for _ in range(6)]  # JPEG-friendly blocks
    imgs = [np.repeat(np.repeat(im[::8, ::8], 8, 0), 8, 1) for im in imgs]
    n_pts = 5 + i
    radar = rng.normal(size=(n_pts, len(pp.RADAR_FIELDS))).astype(np.float32)
    radar[:, pp.RADAR_FIELDS.index("dynamic")] = (np.arange(n_pts) % 3 == 0)
    depth, offsets = [], [0]
    for c in range(6):
        m = c + 1
        d = np.stack([rng.integers(0, W, m), rng.integers(0, H, m), rng.uniform(1, 50, m)], 1).astype(np.float32)
        # unique pixels per camera, as preprocess stores them
        _, first = np.unique(d[:, 1] * W + d[:, 0], return_index=True)
        d = d[np.sort(first)]
        depth.append(d)
        offsets.append(offsets[-1] + len(d))
    return {
        "token": f"tok{i:03d}",
        "images": [pp.encode_jpeg(im, 95) for im in imgs],
        "_raw": imgs,
        "intrinsics": np.tile(np.eye(3, dtype=np.float32), (6, 1, 1)) * (i + 1),
        "cam2lidar": np.tile(np.eye(4, dtype=np.float32), (6, 1, 1)),
        "img_aug": np.tile(np.eye(3, dtype=np.float32), (6, 1, 1)),
        "radar": radar,
        "depth": np.concatenate(depth),
        "depth_offsets": np.asarray(offsets, np.int64),
        "pose": np.array([i, 2.0 * i, 0.0, 1, 0, 0, 0], np.float64),
        "lidar_pose": np.array([i + 1.0, 2.0 * i, 1.8, 1, 0, 0, 0], np.float64),
        "timestamp": 1_000_000 * i,
        "scene_name": f"scene-{i // 2}",
        "conditions": i % 4,
    }


def write_cache(out_dir, records, sets, complete=True):
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, "samples.h5" + ("" if complete else ".partial"))
    with h5py.File(path, "w") as h5:
        h5.attrs.update({"kind": "sample_cache", "format_version": pp.FORMAT_VERSION, "image_height": H,
                         "image_width": W, "sweeps": 6, "cameras": json.dumps(pp.CAMERAS),
                         "radar_fields": json.dumps(pp.RADAR_FIELDS), "depth": True, "versions": json.dumps(["v"])})
        for r in records:
            pp._write_sample(h5, r, "v")
        pp._write_index(h5, [t for s in sets.values() for t in s])
    if complete:
        pp._atomic_json(os.path.join(out_dir, "split.json"), {"sets": sets, "params": {"p": 1}, "counts": {}})
    return out_dir


@pytest.fixture
def cache_dir(tmp_path):
    rng = np.random.default_rng(0)
    recs = [make_record(i, rng) for i in range(6)]
    sets = {"database": ["tok000", "tok001", "tok002"], "train": ["tok003"], "val": ["tok004"], "test": ["tok005"]}
    return write_cache(tmp_path / "cache", recs, sets), recs


def test_meta_matches_records(cache_dir):
    path, recs = cache_dir
    c = SampleCache(path)
    assert c.image_size == (H, W)
    assert c.tokens("database") == ["tok000", "tok001", "tok002"]
    m = c.meta(["tok004", "tok001"])
    np.testing.assert_array_equal(m["poses"], np.stack([recs[4]["pose"], recs[1]["pose"]]))
    np.testing.assert_array_equal(m["lidar_poses"][0], recs[4]["lidar_pose"])
    np.testing.assert_array_equal(m["xy"], [[4, 8], [1, 2]])
    assert m["timestamps"].dtype == np.int64 and m["timestamps"].tolist() == [4_000_000, 1_000_000]
    assert m["scene_names"] == ["scene-2", "scene-0"]
    assert m["conditions"].dtype == np.uint8 and m["conditions"].tolist() == [0, 1]
    s = c.summary()
    assert s["sets"] == {"database": 3, "train": 1, "val": 1, "test": 1}
    assert s["conditions"] == {"rain": 3, "night": 2, "clear_day": 2}  # flags 0,1,2,3,0,1


def test_batch_contents(cache_dir):
    path, recs = cache_dir
    c = SampleCache(path)
    toks = ["tok002", "tok005"]
    b = c.batch(toks, with_depth=True)
    assert isinstance(b, Batch)
    assert b.images.shape == (2, 6, 3, H, W) and b.images.dtype == torch.float32
    assert 0.0 <= float(b.images.min()) and float(b.images.max()) <= 1.0
    # JPEG is lossy; blocky images survive within a few grey levels
    raw = torch.from_numpy(np.stack(recs[5]["_raw"])).permute(0, 3, 1, 2).float() / 255
    assert float((b.images[1] - raw).abs().mean()) < 0.03
    np.testing.assert_allclose(b.intrinsics[1].numpy(), recs[5]["intrinsics"])
    # static / dynamic split by the flag, features in RADAR_FEATURES order
    dyn_col = pp.RADAR_FIELDS.index("dynamic")
    for bi, t in enumerate(toks):
        r = recs[int(t[3:])]["radar"]
        dyn = r[:, dyn_col] > 0.5
        got = b.radar_points[b.radar_batch == bi].numpy()
        want = r[~dyn][:, [pp.RADAR_FIELDS.index(f) for f in RADAR_FEATURES]]
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(b.dynamic_points[b.dynamic_batch == bi].numpy(), r[dyn][:, :2])
    assert b.radar_points.shape[1] == len(RADAR_FEATURES)
    # depth rasterised at the stored pixels
    assert b.depth.shape == (2, 6, H, W)
    rec = recs[2]
    for cam in range(6):
        d = rec["depth"][rec["depth_offsets"][cam]:rec["depth_offsets"][cam + 1]]
        img = b.depth[0, cam].numpy()
        assert (img > 0).sum() == len(d)
        np.testing.assert_allclose(img[d[:, 1].astype(int), d[:, 0].astype(int)], d[:, 2], atol=0.005 + 1e-6)  # cm steps
    assert c.batch(toks).depth is None


def test_repeated_calls_reuse_the_open_file(cache_dir):
    path, _ = cache_dir
    c = SampleCache(path)
    f1 = c._file()
    c.batch(["tok000"])
    c.batch(["tok001"])
    assert c._file() is f1
    c.close()


def test_errors(cache_dir, tmp_path):
    path, recs = cache_dir
    c = SampleCache(path)
    with pytest.raises(CRPlaceError, match="no set"):
        c.tokens("nope")
    with pytest.raises(CRPlaceError, match="no sample"):
        c.meta(["missing"])
    with pytest.raises(CRPlaceError, match="no sample"):
        c.batch(["missing"])
    with pytest.raises(CRPlaceError, match="no such cache"):
        SampleCache(tmp_path / "absent")
    # partial cache (preprocess interrupted)
    part = write_cache(tmp_path / "part", recs[:2], {"database": ["tok000"], "train": ["tok001"], "val": [], "test": []}, complete=False)
    with pytest.raises(CRPlaceError, match="incomplete"):
        SampleCache(part)
    # something else entirely
    other = tmp_path / "other"
    other.mkdir()
    with pytest.raises(CRPlaceError, match="not a sample cache"):
        SampleCache(other)
    # a split file without its sets
    bad = write_cache(tmp_path / "bad", recs[:2], {"database": ["tok000"], "train": ["tok001"], "val": [], "test": []})
    (bad / "split.json").write_text(json.dumps({"params": {}}))
    with pytest.raises(CRPlaceError, match=r"split.json: malformed split file \(no 'sets' entry; run crplace preprocess again\)"):
        SampleCache(bad)
    # a wrong kind
    (other / "split.json").write_text(json.dumps({"sets": {}}))
    with h5py.File(other / "samples.h5", "w") as f:
        f.attrs["kind"] = "descriptors"
    with pytest.raises(CRPlaceError, match="not a sample cache"):
        SampleCache(other)


@pytest.mark.parametrize("name", ["images", "intrinsics", "cam2lidar", "img_aug", "radar"])
def test_a_sample_missing_a_dataset_is_a_one_line_cache_error(cache_dir, name):
    path, _ = cache_dir
    with h5py.File(os.path.join(path, "samples.h5"), "a") as f:
        del f["samples"]["tok001"][name]
    c = SampleCache(path)
    with pytest.raises(CRPlaceError, match=f"sample tok001 lacks its '{name}' dataset .*preprocess again"):
        c.batch(["tok000", "tok001"])
    assert c.batch(["tok000"]).batch_size == 1          # the other samples still read


def test_a_sample_with_radar_of_the_wrong_width_is_a_one_line_cache_error(cache_dir):
    path, _ = cache_dir
    with h5py.File(os.path.join(path, "samples.h5"), "a") as f:
        g = f["samples"]["tok001"]
        r = g["radar"][()]
        del g["radar"]
        g.create_dataset("radar", data=r.reshape(-1)[: 5 * (r.size // 5)].reshape(-1, 5))
    c = SampleCache(path)
    with pytest.raises(CRPlaceError, match=r"samples.h5: sample tok001: radar is \[\d+, 5\], not points x \d+ fields"):
        c.batch(["tok000", "tok001"])
    assert c.batch(["tok000"]).batch_size == 1


def test_empty_set_and_training_check(tmp_path):
    rng = np.random.default_rng(1)
    recs = [make_record(i, rng) for i in range(2)]
    path = write_cache(tmp_path / "c", recs, {"database": ["tok000"], "train": ["tok001"], "val": [], "test": []})
    c = SampleCache(path)
    with pytest.raises(CRPlaceError, match="empty"):
        c.tokens("val")
    with pytest.raises(CRPlaceError, match="'val' is empty"):
        check_training_cache(c)
    check_training_cache(c, sets=("database", "train"))


def test_rasterise_depth_bounds():
    d = pp.pack_depth(np.array([[0, 0, 5.0], [3, 1, 7.254], [9, 9, 1.0]]))  # last one out of a 2x4 image
    assert d.dtype == np.uint16 and d[1].tolist() == [3, 1, 725]
    out = rasterise_depth(d, np.array([0, 2, 3]), (2, 4))
    assert out.shape == (2, 2, 4) and out.dtype == np.float32
    assert out[0, 0, 0] == 5.0 and out[0, 1, 3] == pytest.approx(7.25) and (out[0] > 0).sum() == 2
    assert out[1].sum() == 0


def test_project_depth_min_pools_and_applies_aug():
    # camera at the LiDAR origin looking along +x of LiDAR (camera z = lidar x)
    c2l = np.eye(4)
    c2l[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    K = np.array([[10.0, 0, 8], [0, 10.0, 4], [0, 0, 1]])
    aug = np.array([[0.5, 0, 0], [0, 0.5, 0], [0, 0, 1]])  # halve the image
    pts = np.array([[10.0, 0, 0], [20.0, 0, 0], [-5.0, 0, 0], [10.0, 100.0, 0]])
    d = pp.project_depth(pts, c2l, K, aug, (4, 8))
    # the two on-axis points hit pixel (4, 2); the nearer (10 m) wins; behind / outside dropped
    assert d.tolist() == [[4.0, 2.0, 10.0]]
