"""The loader (crplace_cli/loader.py): worker batches equal in-process ones, only what a model
uses is read, the in-memory mode decodes once."""
from __future__ import annotations

import dataclasses

import h5py
import numpy as np
import PIL.Image
import pytest
import torch

import models
from crplace_cli import cache as cache_mod
from crplace_cli.cache import Needs, SampleCache
from crplace_cli.errors import CRPlaceError
from crplace_cli.loader import SampleDataset, iter_batches
from test_cache import make_record, write_cache

TOKENS = [f"tok{i:03d}" for i in range(6)]


@pytest.fixture
def cache_dir(tmp_path):
    rng = np.random.default_rng(1)
    recs = [make_record(i, rng) for i in range(6)]
    sets = {"database": TOKENS[:3], "train": TOKENS[3:4], "val": TOKENS[4:5], "test": TOKENS[5:]}
    return write_cache(tmp_path / "cache", recs, sets)


def assert_batches_equal(a, b):
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if x is None or y is None:
            assert x is None and y is None, f.name
        elif not isinstance(x, torch.Tensor):
            assert x == y, f.name
        else:
            assert x.dtype == y.dtype and x.shape == y.shape and torch.equal(x, y), f.name


@pytest.mark.parametrize("workers", [0, 2])
def test_loader_batches_equal_cache_batch(cache_dir, workers):
    groups = [TOKENS[:2], TOKENS[2:5], TOKENS[5:]]
    needs = Needs(depth=True)
    with SampleCache(cache_dir) as c:
        got = list(iter_batches(c, groups, needs, workers=workers, device="cpu"))
        assert len(got) == len(groups)
        for toks, b in zip(groups, got):
            assert_batches_equal(b, c.batch(toks, with_depth=True))
            assert b.batch_size == len(toks)


def test_collate_matches_hand_split_radar(cache_dir):
    """The refactored batch (decode + collate) against the records: static points of sample b
    carry index b, dynamic x, y are the rows flagged dynamic."""
    rng = np.random.default_rng(1)
    recs = [make_record(i, rng) for i in range(6)]
    from crplace_cli import preprocess as pp

    F = list(pp.RADAR_FIELDS)
    with SampleCache(cache_dir) as c:
        b = c.batch(TOKENS[1:4])
    for j, r in enumerate(recs[1:4]):
        dyn = r["radar"][:, F.index("dynamic")] > 0.5
        want = r["radar"][~dyn][:, [F.index(k) for k in models.RADAR_FEATURES]]
        np.testing.assert_array_equal(b.radar_points[b.radar_batch == j].numpy(), want)
        np.testing.assert_array_equal(b.dynamic_points[b.dynamic_batch == j].numpy(), r["radar"][dyn][:, :2])


def test_needs_follow_the_model():
    def needs(v):
        return Needs.of(models.build_model(v, preset="tiny"))

    assert needs("crplace") == Needs(6, True, False)
    assert needs("bevfusion-r") == Needs(0, True, False)
    assert needs("bevfusion-c") == Needs(6, False, False)
    assert needs("netvlad-front") == Needs(1, False, False)
    assert Needs.of(models.build_model("crplace", preset="tiny"), depth=True).depth


def _count_jpeg_and_depth_decodes(monkeypatch):
    counts = {"jpeg": 0, "depth": 0}
    real_open, real_raster = PIL.Image.open, cache_mod.rasterise_depth

    def counting_open(*a, **k):
        counts["jpeg"] += 1
        return real_open(*a, **k)

    def counting_raster(*a, **k):
        counts["depth"] += 1
        return real_raster(*a, **k)

    monkeypatch.setattr(PIL.Image, "open", counting_open)
    monkeypatch.setattr(cache_mod, "rasterise_depth", counting_raster)
    return counts


def test_radar_only_model_decodes_no_jpeg_nor_depth(cache_dir, monkeypatch):
    counts = _count_jpeg_and_depth_decodes(monkeypatch)
    net = models.build_model("bevfusion-r", preset="tiny").eval()
    with SampleCache(cache_dir) as c:
        b = next(iter_batches(c, [TOKENS[:3]], Needs.of(net)))
        assert counts == {"jpeg": 0, "depth": 0}
        assert b.images.shape[:2] == (3, 0) and b.depth is None
        full = c.batch(TOKENS[:3])
        assert counts["jpeg"] == 18
    assert_batches_equal(b.__class__(**{**vars(b), "images": full.images, "intrinsics": full.intrinsics,
                                          "cam2lidar": full.cam2lidar, "img_aug": full.img_aug}), full)
    with torch.no_grad():  # the radar-only model runs on what was read, and gives what the full batch gives
        torch.testing.assert_close(net(b)["descriptor"], net(full)["descriptor"], rtol=0, atol=0)


def test_camera_only_model_never_reads_radar(cache_dir):
    """Delete the radar datasets: a camera-only load still works, a full load fails."""
    with h5py.File(cache_dir / "samples.h5", "a") as f:
        for t in TOKENS:
            del f["samples"][t]["radar"]
    with SampleCache(cache_dir) as c:
        b = c.batch(TOKENS[:2], needs=Needs.of(models.build_model("bevfusion-c", preset="tiny")))
        assert b.images.shape[:2] == (2, 6) and b.radar_points.shape == (0, len(models.RADAR_FEATURES))
        with pytest.raises(CRPlaceError, match="lacks its 'radar' dataset"):
            c.batch(TOKENS[:2])


def test_front_camera_model_decodes_one_camera(cache_dir, monkeypatch):
    counts = _count_jpeg_and_depth_decodes(monkeypatch)
    with SampleCache(cache_dir) as c:
        b = c.batch(TOKENS[:2], needs=Needs(cameras=1, radar=False))
        full = c.batch(TOKENS[:2])
    assert counts["jpeg"] == 2 + 12
    assert torch.equal(b.images[:, 0], full.images[:, 0]) and b.images.shape[1] == 1


def test_keep_decoded_decodes_each_sample_once(cache_dir, monkeypatch):
    counts = _count_jpeg_and_depth_decodes(monkeypatch)
    with SampleCache(cache_dir, keep_decoded=True) as c, SampleCache(cache_dir) as plain:
        first = list(iter_batches(c, [TOKENS[:3], TOKENS[3:]], Needs(), workers=2))
        assert counts["jpeg"] == 36
        again = list(iter_batches(c, [TOKENS[3:], TOKENS[:3]], Needs(), workers=2))
        assert counts["jpeg"] == 36
        ref = [plain.batch(TOKENS[:3]), plain.batch(TOKENS[3:])]
    for a, b in zip(first + again[::-1], ref + ref):
        assert_batches_equal(a, b)


def test_decoded_store_stops_storing_at_its_cap(cache_dir, monkeypatch):
    """A cap that holds the first two samples but not a third: the two are decoded once and
    reused, the third (and every later one) is decoded on every use and gives the same arrays,
    and the store never holds more than the cap. Without a cap (keep_decoded=True) all stay."""
    counts = _count_jpeg_and_depth_decodes(monkeypatch)
    with SampleCache(cache_dir) as plain:
        size = [cache_mod.decoded_nbytes(plain.decode(t)) for t in TOKENS[:3]]
    assert min(size) > 0
    counts["jpeg"] = 0
    store = cache_mod.DecodedStore(size[0] + size[1] + size[2] - 1)
    with SampleCache(cache_dir, keep_decoded=store) as c, SampleCache(cache_dir) as plain:
        c.decode(TOKENS[0]), c.decode(TOKENS[1])
        assert len(store) == 2 and store.nbytes == size[0] + size[1] and counts["jpeg"] == 12
        first = c.batch(TOKENS[:3])             # 0 and 1 hits, 2 decoded and refused
        assert counts["jpeg"] == 18 and len(store) == 2 and store.refused == 1
        again = c.batch(TOKENS[:3])             # 2 decoded again, 0 and 1 still stored
        assert counts["jpeg"] == 24 and store.refused == 2 and store.nbytes <= store.max_bytes
        assert [k[1] for k in store._items] == TOKENS[:2]
        ref = plain.batch(TOKENS[:3])
    assert_batches_equal(first, ref)
    assert_batches_equal(again, ref)
    with SampleCache(cache_dir, keep_decoded=True) as c:
        c.batch(TOKENS)
        assert len(c._decoded) == len(TOKENS) and c._decoded.max_bytes is None and c._decoded.refused == 0
    with pytest.raises(cache_mod.CRPlaceError, match="in-memory cap"):
        cache_mod.DecodedStore(-1)


def test_decoded_store_shared_by_two_caches_keys_by_file(cache_dir, tmp_path):
    """Two caches with the same tokens share one store (train's main + extra caches): each keeps
    its own samples under its own file, and the cap counts both."""
    import shutil

    other = shutil.copytree(cache_dir, tmp_path / "other")
    store = cache_mod.DecodedStore()
    with SampleCache(cache_dir, keep_decoded=store) as a, SampleCache(other, keep_decoded=store) as b:
        assert a._decoded is b._decoded
        a.decode(TOKENS[0]), b.decode(TOKENS[0])
        assert len(store) == 2 and store.nbytes == 2 * cache_mod.decoded_nbytes(a.decode(TOKENS[0]))
        assert a.decode(TOKENS[0]) is not b.decode(TOKENS[0])


def test_dataset_is_a_torch_dataset(cache_dir):
    with SampleCache(cache_dir) as c:
        ds = SampleDataset(c, TOKENS, Needs(cameras=0))
        assert isinstance(ds, torch.utils.data.Dataset) and len(ds) == 6
        assert ds[2]["images"].shape[0] == 0 and ds[2]["static"].shape[1] == len(models.RADAR_FEATURES)
