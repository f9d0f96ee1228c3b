"""bev-align re-ranking (db/rerank.py) against plain loops on crafted maps; the optional bev_maps
dataset of the descriptor file; build-db --bev-maps from a model; --rerank bev-align through
`crplace query` and `crplace eval`, and its one-line errors."""
import json

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from crplace_cli.cli import cli
from db import DBError
from db.index import index_for_build
from db.rerank import aligned_cosine, rerank_bev
from db.store import DescriptorWriter, describe, load


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def _cos(a, b):
    a, b = a.ravel().astype(np.float64), b.ravel().astype(np.float64)
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


def _aligned_loop(q, m, s):
    """The score written out: every turn and shift, the cropped windows compared one by one."""
    g = q.shape[-1]
    best = -np.inf
    for t in (q, np.rot90(q, 2, axes=(1, 2))):
        for dy in range(-s, s + 1):
            for dx in range(-s, s + 1):
                best = max(best, _cos(t[:, s + dy:g - s + dy, s + dx:g - s + dx], m[:, s:g - s, s:g - s]))
    return best


def test_aligned_cosine_matches_a_loop():
    rng = np.random.default_rng(0)
    q, m = rng.normal(size=(3, 10, 10)), rng.normal(size=(4, 3, 10, 10))
    for s in (0, 1, 3):
        np.testing.assert_allclose(aligned_cosine(q, m, s), [_aligned_loop(q, c, s) for c in m], rtol=1e-5)
    # shift 0 without the turn's help is the plain cosine of the whole maps
    assert aligned_cosine(q, m[:1], 0)[0] >= _cos(q, m[0]) - 1e-6


def test_aligned_cosine_finds_a_shifted_and_a_turned_copy():
    rng = np.random.default_rng(1)
    base = rng.normal(size=(2, 16, 16))
    moved = np.roll(base, (1, -2), axis=(1, 2))       # the query sees the place 1 and 2 cells off
    turned = np.rot90(base, 2, axes=(1, 2)).copy()   # ... or driving the other way
    assert aligned_cosine(moved, base[None], 2)[0] == pytest.approx(1.0, abs=1e-5)
    assert aligned_cosine(moved, base[None], 1)[0] < 0.9          # 2 cells is beyond a 1-cell tolerance
    assert aligned_cosine(turned, base[None], 0)[0] == pytest.approx(1.0, abs=1e-5)
    assert _cos(turned, base) < 0.5 and _cos(moved, base) < 0.5   # and plain matching misses both
    with pytest.raises(DBError, match="--rerank-shift"):
        aligned_cosine(base, base[None], 8)
    with pytest.raises(DBError, match="cannot be compared"):
        aligned_cosine(base, base[None, :1], 1)


def _rerank_loop(qm, mm, dist, idx, k, s):
    out_d, out_i = [], []
    for r in range(len(idx)):
        cand = [(1.0 - _aligned_loop(qm[r], mm[idx[r, j]], s), j) for j in range(k)]
        cand.sort(key=lambda c: c[0])
        out_d.append([c for c, _ in cand] + list(dist[r, k:]))
        out_i.append([idx[r, j] for _, j in cand] + list(idx[r, k:]))
    return np.array(out_d), np.array(out_i)


def test_rerank_bev_matches_the_loop_and_keeps_the_tail():
    rng = np.random.default_rng(2)
    mm = rng.normal(size=(7, 2, 8, 8)).astype(np.float32)
    qm = np.stack([np.roll(mm[3], 1, axis=2), mm[5]])           # query 0 is place 3 moved, query 1 is place 5
    idx = np.array([[0, 1, 3, 2, 4], [6, 5, 0, 1, 2]])
    dist = np.tile(np.linspace(0.1, 0.5, 5), (2, 1))
    for k in (2, 3, 5):
        got_d, got_i = rerank_bev(qm, mm, dist, idx, k, 1)
        ref_d, ref_i = _rerank_loop(qm, mm, dist, idx, k, 1)
        np.testing.assert_array_equal(got_i, ref_i)
        np.testing.assert_allclose(got_d, ref_d, atol=1e-5)
    got_d, got_i = rerank_bev(qm, mm, dist, idx, 5, 1)
    assert got_i[:, 0].tolist() == [3, 5] and np.allclose(got_d[:, 0], 0.0, atol=1e-5)
    assert rerank_bev(qm, mm, dist, idx, 2, 1)[1][0].tolist()[2:] == [3, 2, 4]  # only the first 2 move
    import db.rerank as rr

    one = rr.RERANK_BLOCK
    try:                                                        # query blocks of one: the same result
        rr.RERANK_BLOCK = 1
        np.testing.assert_array_equal(rerank_bev(qm, mm, dist, idx, 5, 1)[1], got_i)
    finally:
        rr.RERANK_BLOCK = one
    idx_m = np.array([[3, -1, -1, -1, -1], [6, 5, 0, 1, 2]])
    assert rerank_bev(qm, mm, dist, idx_m, 5, 1)[1][0].tolist() == [3, -1, -1, -1, -1]
    with pytest.raises(DBError, match="cannot be compared"):
        rerank_bev(qm[:, :1], mm, dist, idx, 3, 1)


def _write(path, desc, xy, tokens, maps):
    with DescriptorWriter(path, desc.shape[1], {"model": "m", "checkpoint_sha256": "s"},
                          bev_shape=None if maps is None else maps.shape[1:]) as w:
        w.append(desc, tokens, xy, bev_maps=maps)
        return w.finish(before_rename=index_for_build("flat", None))


@pytest.fixture()
def files(tmp_path):
    """A map of 6 places 50 m apart; query i sits at place i, its descriptor is closest to place
    i + 1 (a wrong match) and its BEV map is place i's moved by one cell (and, for odd i, turned)."""
    rng = np.random.default_rng(0)
    n = 6
    md = np.eye(n, 8, dtype=np.float32)
    xy = np.c_[np.arange(n) * 50.0, np.zeros(n)]
    mm = rng.normal(size=(n, 3, 12, 12)).astype(np.float16)
    qm = np.stack([np.rot90(np.roll(mm[i], 1, axis=1), 2 * (i % 2), axes=(1, 2)) for i in range(5)])
    qd = 0.55 * np.roll(md, -1, axis=0) + 0.45 * md
    qd /= np.linalg.norm(qd, axis=1, keepdims=True)
    _write(tmp_path / "map.h5", md, xy, [f"m{i}" for i in range(n)], mm)
    _write(tmp_path / "q.h5", qd[:5], xy[:5], [f"q{i}" for i in range(5)], qm)
    _write(tmp_path / "plain.h5", qd[:5], xy[:5], [f"p{i}" for i in range(5)], None)
    return tmp_path, mm


def test_maps_round_trip_merge_and_damage(files, tmp_path):
    d, mm = files
    m = load(d / "map.h5", bev=True)
    assert m.bev_maps.dtype == np.float16 and np.array_equal(m.bev_maps, mm)
    assert load(d / "map.h5").bev_maps is None                      # not read unless asked
    assert describe(d / "map.h5")["bev_maps"] == [3, 12, 12] and describe(d / "plain.h5")["bev_maps"] is None
    assert run("merge-db", d / "map.h5", d / "q.h5", "-o", tmp_path / "all.h5").exit_code == 0
    assert np.array_equal(load(tmp_path / "all.h5", bev=True).bev_maps[:6], mm)
    r = run("merge-db", d / "map.h5", d / "plain.h5", "-o", tmp_path / "mixed.h5")
    assert r.exit_code == 1 and "BEV map shape" in r.stderr
    with h5py.File(d / "map.h5", "r+") as f:                        # an edited map is caught
        f["bev_maps"][2, 0, 0, 0] += 1
    with pytest.raises(DBError, match="bev_maps does not match"):
        load(d / "map.h5", bev=True)


def test_writer_refuses_missing_or_bad_maps(tmp_path):
    with DescriptorWriter(tmp_path / "x.h5", 4, bev_shape=(2, 4, 4)) as w:
        with pytest.raises(DBError, match="BEV maps"):
            w.append(np.eye(2, 4), ["a", "b"])
        with pytest.raises(DBError, match="NaN or Inf"):
            w.append(np.eye(2, 4), ["a", "b"], bev_maps=np.full((2, 2, 4, 4), 1e6))  # overflows float16


def test_eval_and_query_with_bev_align(files):
    d, _ = files
    plain = json.loads(run("eval", d / "map.h5", d / "q.h5", "--json").stdout)
    assert plain["recall"]["1"] == 0.0
    r = run("eval", d / "map.h5", d / "q.h5", "--json", "--rerank", "bev-align", "--rerank-k", 3, "--rerank-shift", 1)
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["recall"]["1"] == 1.0
    r = run("eval", d / "map.h5", d / "q.h5", "--json", "--rerank", "bev-align", "--rerank-k", 3, "--rerank-shift", 0)
    assert json.loads(r.stdout)["recall"]["1"] < 1.0                 # the one-cell move needs the tolerance
    r = run("query", d / "map.h5", d / "q.h5", "--json", "--top-k", 1, "--rerank", "bev-align", "--rerank-shift", 1)
    assert r.exit_code == 0, r.output
    recs = [json.loads(x) for x in r.stdout.splitlines()]
    assert [x["matches"][0]["token"] for x in recs] == [f"m{i}" for i in range(5)]
    assert all(x["matches"][0]["distance"] == pytest.approx(0.0, abs=2e-3) for x in recs)


def test_bev_align_errors_are_one_line(files):
    d, _ = files
    for args, msg in (((d / "map.h5", d / "plain.h5"), "no BEV maps"),
                      ((d / "plain.h5", d / "q.h5"), "no BEV maps"),
                      ((d / "map.h5", d / "q.h5", "--rerank-shift", -1), "--rerank-shift"),
                      ((d / "map.h5", d / "q.h5", "--rerank-shift", 6), "--rerank-shift must be in [0, 5]")):
        r = run("eval", *args, "--rerank", "bev-align", "--allow-mismatch", "--recall-at", "1")
        assert r.exit_code == 1 and msg in r.stderr and "Traceback" not in r.output, r.output
        assert len(r.stderr.strip().splitlines()) == 1
    with h5py.File(d / "map.h5", "r+") as f:                        # an edited map is refused at eval
        f["bev_maps"][1, 0, 0, 0] += 1
    r = run("eval", d / "map.h5", d / "q.h5", "--rerank", "bev-align")
    assert r.exit_code == 1 and "bev_maps does not match" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_build_db_stores_the_pooled_radar_bev(tmp_path_factory, tmp_path, monkeypatch):
    """build-db --bev-maps writes F_R average-pooled to ~3.2 m cells, as the model computes it; a
    query encoded on the fly from the cache gets maps too; a model without radar is refused."""
    import torch
    import torch.nn.functional as F

    import models
    from conftest_split import SceneSpec, make_dataset
    from crplace_cli.cache import SampleCache
    from crplace_cli.preprocess import PreprocessConfig, preprocess

    hw = (64, 160)
    root = tmp_path_factory.mktemp("nus")
    make_dataset(root, scenes=(SceneSpec("scene-0201", "boston-seaport", 0.0, speed=6.0, n_samples=9),
                               SceneSpec("scene-0202", "boston-seaport", 120.0, y=1.0, speed=6.0, n_samples=9)),
                 lidar_points=100)
    cache = tmp_path / "c"
    preprocess(root, ["v1.0-mini"], cache, PreprocessConfig(image_size=hw))
    net = models.build_model("crplace", preset="tiny", image_size=hw, half_range=25.6, camera_bev_cell=0.8).eval()
    cfg = net.config
    ckpt = tmp_path / "best.pt"
    models.save_checkpoint(ckpt, net)
    assert net.config.grid.size == 32 and net.config.grid.cell == pytest.approx(1.6)  # pooled by 2 to 3.2 m
    r = run("build-db", cache, "--set", "database", "--checkpoint", ckpt, "--bev-maps", "-o", tmp_path / "map.h5")
    assert r.exit_code == 0, r.output
    m = load(tmp_path / "map.h5", bev=True)
    with SampleCache(cache) as c, torch.inference_mode():
        fr = net(c.batch(m.sample_tokens.tolist()))["radar_bev"]
    want = F.avg_pool2d(fr, 2).numpy()
    assert m.bev_maps.shape == (len(m), cfg.bev_channels, 16, 16)
    np.testing.assert_allclose(m.bev_maps.astype(np.float32), want, rtol=2e-3, atol=2e-3)
    r = run("eval", tmp_path / "map.h5", cache, "--set", "database", "--rerank", "bev-align", "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["recall"]["1"] == 1.0                 # every database sample finds itself
    # a map without maps is refused before the queries are encoded from the cache
    from crplace_cli import encode

    assert run("build-db", cache, "--set", "database", "--checkpoint", ckpt, "-o", tmp_path / "plain.h5").exit_code == 0
    calls = []
    real = encode.encode_batch
    monkeypatch.setattr(encode, "encode_batch", lambda *a: calls.append(1) or real(*a))
    r = run("eval", tmp_path / "plain.h5", cache, "--set", "database", "--rerank", "bev-align")
    assert r.exit_code == 1 and "has no BEV maps" in r.stderr and calls == []
    # an interrupted build without --bev-maps is not resumed by one with it (and says so)
    def crashing(model, batch, device, *a):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(model, batch, device, *a)

    monkeypatch.setattr(encode, "encode_batch", crashing)
    r = run("build-db", cache, "--set", "database", "--checkpoint", ckpt, "-o", tmp_path / "re.h5", "--batch-size", 2)
    assert r.exit_code == 130 and (tmp_path / "re.h5.partial").exists()
    monkeypatch.setattr(encode, "encode_batch", real)
    r = run("build-db", cache, "--set", "database", "--checkpoint", ckpt, "-o", tmp_path / "re.h5", "--bev-maps")
    assert r.exit_code == 0 and "not resumed" in r.stderr and "--bev-maps" in r.stderr, r.output
    np.testing.assert_array_equal(load(tmp_path / "re.h5", bev=True).bev_maps, m.bev_maps)
    cam = models.build_model("bevfusion-c", preset="tiny", image_size=hw)
    models.save_checkpoint(tmp_path / "cam.pt", cam)
    r = run("build-db", cache, "--set", "database", "--checkpoint", tmp_path / "cam.pt", "--bev-maps", "-o", tmp_path / "c.h5")
    assert r.exit_code == 1 and "radar BEV" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "c.h5").exists()


def test_read_rows_equals_list_indexing(tmp_path):
    from db.retrieval import read_rows

    rng = np.random.default_rng(3)
    data = rng.normal(size=(50, 2, 3)).astype(np.float16)
    with h5py.File(tmp_path / "x.h5", "w") as f:
        f.create_dataset("a", data=data, chunks=(1, 2, 3))
    with h5py.File(tmp_path / "x.h5", "r") as f:
        for rows in ([0], [49], [3, 4, 5, 9, 10, 30], sorted(set(rng.integers(0, 50, 20).tolist()))):
            np.testing.assert_array_equal(read_rows(f["a"], np.array(rows)), data[rows])


def test_bench_rerank_runs_side_by_side(capsys):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import bench_rerank

    assert bench_rerank.main(["--map", "30", "--queries", "7", "--dim", "8", "--channels", "2", "--grid", "8",
                              "--k", "5", "--repeats", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert set(res["seconds"]) == {"plain", "rcshr", "bev-align"} and res["ratio_to_plain"]["plain"] == 1.0
    assert res["map_bytes"] > res["map_bytes_without_maps"]
