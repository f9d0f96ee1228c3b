"""FAISS index: results equal brute-force numpy; stored in the file; rebuilt when stale."""
import h5py
import numpy as np
import pytest

from db import DBError
from db.index import build_index, index_for_build, load_index, resolve_factory, search, set_threads
from db.retrieval import relative_heading, retrieve
from db.store import DescriptorWriter, descriptors_sha256


def _data(n=500, dim=32, q=40, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, dim)).astype(np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    qs = x[rng.choice(n, q, replace=False)] + 0.1 * rng.normal(size=(q, dim)).astype(np.float32)
    return x, qs.astype(np.float32)


def _brute(x, q, k):
    d = np.sqrt(np.maximum(((q[:, None, :].astype(np.float64) - x[None].astype(np.float64)) ** 2).sum(-1), 0))
    idx = np.argsort(d, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(d, idx, 1), idx


def _file(path, x, kind="flat"):
    with DescriptorWriter(path, x.shape[1], {"model": "m"}) as w:
        w.append(x, [f"t{i}" for i in range(len(x))], poses=np.c_[np.arange(len(x)), np.zeros(len(x))])
        return w.finish(before_rename=index_for_build(kind))


def test_flat_equals_bruteforce():
    x, q = _data()
    set_threads(1)
    d, i = search(build_index(x, "Flat"), q, 7)
    bd, bi = _brute(x, q, 7)
    np.testing.assert_array_equal(i, bi)
    np.testing.assert_allclose(d, bd, atol=1e-5)


@pytest.mark.parametrize("kind", ["hnsw", "IVF8,Flat"])
def test_ann_kinds_agree_with_bruteforce_on_easy_data(kind):
    x, q = _data()
    fac, params = resolve_factory(kind, len(x), x.shape[1])
    params = {**params, "nprobe": 8}
    d, i = search(build_index(x, fac), q, 5, params)
    bd, bi = _brute(x, q, 5)
    assert (i[:, 0] == bi[:, 0]).mean() >= 0.95
    np.testing.assert_allclose(d[i == bi], bd[i == bi], atol=1e-5)  # distances are exact L2 (not squared)


def test_ivfpq_builds_on_small_sets():
    x, q = _data(n=300)
    fac, params = resolve_factory("ivfpq", len(x), x.shape[1])
    assert fac.startswith("IVF") and "PQ" in fac
    d, i = search(build_index(x, fac), q, 3, params)
    assert i.shape == (40, 3) and (i[:, 0] >= 0).all() and np.isfinite(d[:, 0]).all()


def test_bad_factory_is_one_line_error():
    with pytest.raises(DBError, match="invalid FAISS index factory"):
        build_index(np.zeros((3, 4), np.float32), "NoSuchIndex99")
    for fac in ("IDMap,Flat", "IDMap2,HNSW8"):          # add() would fail inside FAISS (it needs add_with_ids)
        with pytest.raises(DBError, match="IDMap is not supported"):
            build_index(np.zeros((3, 4), np.float32), fac)


def test_index_stored_in_file_and_rebuilt_when_stale(tmp_path):
    x, q = _data(n=400)
    path = _file(tmp_path / "m.h5", x, "hnsw")
    with h5py.File(path, "r") as f:
        assert f["index"].attrs["factory"] == "HNSW32" and f["index"]["bytes"].shape[0] > 0
        assert f["index"].attrs["descriptors_sha256"] == f.attrs["descriptors_sha256"]
    index, info = load_index(path)
    assert not info["rebuilt"] and info["factory"] == "HNSW32"
    bd, bi = _brute(x, q, 1)
    d, i = search(index, q, 1, info["search"])
    assert (i[:, 0] == bi[:, 0]).mean() >= 0.95
    # rewrite the descriptors (and their hash, as a legitimate rewrite would): index is stale
    y = np.roll(x, 1, axis=0)
    with h5py.File(path, "r+") as f:
        f["descriptors"][:] = y
        f.attrs["descriptors_sha256"] = descriptors_sha256(f["descriptors"])
    index2, info2 = load_index(path)
    assert info2["rebuilt"] and info2["reason"] == "stale" and info2["saved"]
    d2, i2 = search(index2, q, 1, info2["search"])
    bd2, bi2 = _brute(y, q, 1)
    assert (i2[:, 0] == bi2[:, 0]).mean() >= 0.95
    _, info3 = load_index(path)
    assert not info3["rebuilt"]  # the rebuilt index was stored
    # a missing index is rebuilt too; a flat map stores only the record
    with h5py.File(path, "r+") as f:
        del f["index"]
    _, info4 = load_index(path)
    assert info4["factory"] == "Flat"
    flat = _file(tmp_path / "f.h5", x)
    with h5py.File(flat, "r") as f:
        assert f["index"].attrs["factory"] == "Flat" and "bytes" not in f["index"]


def test_retrieve_metric_distance_and_heading(monkeypatch):
    x, q = _data(n=50, q=5)
    mxy = np.c_[np.arange(50.0), np.zeros(50)]
    qxy = np.array([[0.0, 3.0], [1.0, 0.0], [np.nan, np.nan], [4.0, 4.0], [5.0, 0.0]])
    rng = np.random.default_rng(1)
    myaw = rng.normal(size=(50, 4, 24))
    res = retrieve(build_index(x), mxy, q, 3, query_xy=qxy, map_yaw=myaw, query_yaw=np.roll(myaw[:5], 3, axis=-1))
    np.testing.assert_allclose(res.heading[:, 0][res.indices[:, 0] == np.arange(5)], -45.0, atol=1.0)
    bd, bi = _brute(x, q, 3)
    np.testing.assert_array_equal(res.indices, bi)
    want = np.linalg.norm(mxy[bi] - qxy[:, None, :], axis=-1)
    np.testing.assert_allclose(res.metric[[0, 1, 3, 4]], want[[0, 1, 3, 4]])
    assert np.isnan(res.metric[2]).all()
    assert res.heading.shape == (5, 3)
    import db.retrieval as R

    monkeypatch.setattr(R, "HEADING_BLOCK", 2)  # blocks of 2, 2 and 1 queries: the same headings
    blocks = retrieve(build_index(x), mxy, q, 3, query_xy=qxy, map_yaw=myaw, query_yaw=np.roll(myaw[:5], 3, axis=-1))
    np.testing.assert_array_equal(blocks.heading, res.heading)
    top1 = retrieve(build_index(x), mxy, q, 3, map_yaw=myaw, query_yaw=np.roll(myaw[:5], 3, axis=-1), heading_ranks=1)
    np.testing.assert_array_equal(top1.heading[:, 0], res.heading[:, 0])
    assert np.isnan(top1.heading[:, 1:]).all()


@pytest.mark.parametrize("shift", [0, 1, 5, 12, 17, 23])
def test_relative_heading_recovers_circular_shift(shift):
    rng = np.random.default_rng(shift)
    m = rng.normal(size=(3, 6, 24))
    q = np.roll(m, shift, axis=-1) + 0.01 * rng.normal(size=m.shape)
    want = (-shift * 15.0 + 180.0) % 360.0 - 180.0  # query content turned +s sectors: heading -s * 15 deg
    assert (_angdiff(relative_heading(q, m), want) < 1.0).all()
    assert (_angdiff(relative_heading(m, q), -want) < 1.0).all()


def _angdiff(a, b):
    return np.abs((np.asarray(a) - b + 180.0) % 360.0 - 180.0)


def test_relative_heading_agrees_with_the_model_estimator():
    import models

    rng = np.random.default_rng(7)
    m = rng.normal(size=(8, 5, 30))
    # sub-sector shifts: resample each ring at shifted angles (band-limited interpolation)
    shifts = rng.uniform(-15, 15, 8)
    f = np.fft.fft(m, axis=-1)
    freq = np.fft.fftfreq(30) * 30
    q = np.real(np.fft.ifft(f * np.exp(-2j * np.pi * freq * shifts[:, None, None] / 30), axis=-1))
    q += 0.05 * rng.normal(size=q.shape)
    ours = relative_heading(q, m)
    theirs = models.estimate_yaw(q, m).numpy()
    np.testing.assert_allclose(ours, theirs, atol=1e-6)
    assert (_angdiff(ours, -shifts * 12.0) < 3.0).all()


def test_rerank_gives_exact_distances_for_pq(tmp_path):
    from db.retrieval import is_approximate, rerank_exact

    x, q = _data(n=400)
    fac, params = resolve_factory("ivfpq", len(x), x.shape[1])
    assert is_approximate(fac) and not is_approximate("HNSW32") and not is_approximate("IVF64,Flat")
    d, i = search(build_index(x, fac), q, 5, params)
    path = _file(tmp_path / "m.h5", x)
    with h5py.File(path, "r") as f:
        d2, i2 = rerank_exact(f["descriptors"], q, d, i)
    want = np.linalg.norm(x[i2] - q[:, None, :], axis=-1)
    np.testing.assert_allclose(d2, want, atol=1e-5)
    assert (np.diff(d2, axis=1) >= 0).all() and (np.sort(i, axis=1) == np.sort(i2, axis=1)).all()
