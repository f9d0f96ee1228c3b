"""RCSHR re-ranking against a plain reference on crafted histograms; the optional dataset in the
descriptor file; --rerank through `crplace query` and `crplace eval`."""
import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from crplace_cli.cli import cli
from db.index import index_for_build
from db.rerank import EPS, RCS_BINS, kl_divergence, rcs_histogram, rerank_rcshr
from db.store import DescriptorWriter, load


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def test_rcs_histogram_by_hand():
    h = rcs_histogram([-10.0, 0.0, 10.0, 10.0], bins=4)        # -> 0, 0.5, 1, 1
    np.testing.assert_array_equal(h, [1, 0, 1, 2])
    np.testing.assert_array_equal(rcs_histogram([3.0, 3.0], bins=4), [2, 0, 0, 0])
    np.testing.assert_array_equal(rcs_histogram([], bins=4), [0, 0, 0, 0])
    assert rcs_histogram(np.random.default_rng(0).normal(size=50)).shape == (RCS_BINS,)


def _kl_loop(p, q):
    """KL(p || q) written out bin by bin."""
    p = [float(v) + EPS for v in p]
    q = [float(v) + EPS for v in q]
    sp, sq = sum(p), sum(q)
    return sum((a / sp) * math.log((a / sp) / (b / sq)) for a, b in zip(p, q))


def test_kl_matches_a_loop_and_is_zero_on_itself():
    rng = np.random.default_rng(1)
    p, q = rng.integers(0, 9, size=(2, 12)).astype(np.float32)
    assert kl_divergence(p, q) == pytest.approx(_kl_loop(p, q), rel=1e-9)
    assert kl_divergence(p, p) == pytest.approx(0.0, abs=1e-12)
    assert kl_divergence(p, q) > 0


def _reference(qh, mh, dist, idx, k, alpha):
    """Plain per-query loop: score the first k candidates, sort them, keep the rest."""
    out_d, out_i = [], []
    for r in range(len(idx)):
        cand = [(alpha * _kl_loop(qh[r], mh[idx[r, j]]) + (1 - alpha) * dist[r, j], j) for j in range(k)]
        cand.sort()
        out_d.append([s for s, _ in cand] + list(dist[r, k:]))
        out_i.append([idx[r, j] for _, j in cand] + list(idx[r, k:]))
    return np.array(out_d), np.array(out_i)


def test_rerank_matches_the_reference_on_crafted_histograms():
    # map row 2 has the query's RCS histogram but a slightly worse descriptor distance than row 0
    mh = np.array([[10, 0, 0, 0], [0, 10, 0, 0], [1, 2, 3, 4], [0, 0, 0, 10], [5, 5, 0, 0]], np.float32)
    qh = np.array([[1, 2, 3, 4], [5, 5, 0, 0]], np.float32)
    idx = np.array([[0, 2, 1, 3], [4, 3, 0, 1]])
    dist = np.array([[0.30, 0.32, 0.50, 0.90], [0.10, 0.20, 0.30, 0.40]])
    for k, alpha in ((3, 0.5), (4, 0.1), (2, 0.9), (10, 0.3)):
        got_d, got_i = rerank_rcshr(qh, mh, dist, idx, k, alpha)
        ref_d, ref_i = _reference(qh, mh, dist, idx, min(k, 4), alpha)
        np.testing.assert_array_equal(got_i, ref_i)
        np.testing.assert_allclose(got_d, ref_d, rtol=1e-9)
    got_d, got_i = rerank_rcshr(qh, mh, dist, idx, 3, 0.5)
    assert got_i[0, 0] == 2 and got_i[1, 0] == 4        # the matching histogram wins
    # alpha 0: the descriptor order; alpha 1: the KL order
    np.testing.assert_array_equal(rerank_rcshr(qh, mh, dist, idx, 4, 0.0)[1], idx)
    kl_order = np.argsort([[_kl_loop(qh[r], mh[i]) for i in idx[r]] for r in range(2)], axis=1)
    np.testing.assert_array_equal(rerank_rcshr(qh, mh, dist, idx, 4, 1.0)[1], np.take_along_axis(idx, kl_order, 1))
    # missing candidates (-1) stay last
    idx_m = np.array([[0, 2, -1, -1], [4, 3, 0, 1]])
    _, got = rerank_rcshr(qh, mh, dist, idx_m, 4, 0.5)
    assert got[0].tolist()[2:] == [-1, -1]


def _write(path, desc, xy, tokens, hist, model="m"):
    with DescriptorWriter(path, desc.shape[1], {"model": model, "checkpoint_sha256": "s"},
                          rcs_bins=None if hist is None else hist.shape[1]) as w:
        w.append(desc, tokens, xy, rcs_histograms=hist)
        return w.finish(before_rename=index_for_build("flat", None))


@pytest.fixture()
def files(tmp_path):
    """Map of 6 places 50 m apart; query i sits at place i but its descriptor is closest to place
    i + 1 (a wrong match), while its RCS histogram equals place i's."""
    rng = np.random.default_rng(0)
    n = 6
    md = np.eye(n, 8, dtype=np.float32)
    xy = np.c_[np.arange(n) * 50.0, np.zeros(n)]
    mh = rng.integers(0, 20, size=(n, RCS_BINS)).astype(np.float32)
    qd = 0.55 * np.roll(md, -1, axis=0) + 0.45 * md
    qd /= np.linalg.norm(qd, axis=1, keepdims=True)
    _write(tmp_path / "map.h5", md, xy, [f"m{i}" for i in range(n)], mh)
    _write(tmp_path / "q.h5", qd[:5], xy[:5], [f"q{i}" for i in range(5)], mh[:5])
    _write(tmp_path / "plain.h5", qd[:5], xy[:5], [f"p{i}" for i in range(5)], None)
    return tmp_path


def test_histograms_round_trip_and_merge(files, tmp_path):
    m = load(files / "map.h5")
    assert m.rcs_histograms.shape == (6, RCS_BINS) and load(files / "plain.h5").rcs_histograms is None
    assert run("merge-db", files / "map.h5", files / "q.h5", "-o", tmp_path / "all.h5").exit_code == 0
    np.testing.assert_array_equal(load(tmp_path / "all.h5").rcs_histograms[:6], m.rcs_histograms)


def test_eval_and_query_with_rcshr(files):
    plain = json.loads(run("eval", files / "map.h5", files / "q.h5", "--json").stdout)
    assert plain["recall"]["1"] == 0.0
    r = run("eval", files / "map.h5", files / "q.h5", "--json", "--rerank", "rcshr", "--rerank-k", 3, "--rerank-alpha", 0.5)
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["recall"]["1"] == 1.0
    r = run("query", files / "map.h5", files / "q.h5", "--json", "--top-k", 1, "--rerank", "rcshr", "--rerank-k", 3)
    assert r.exit_code == 0, r.output
    recs = [json.loads(x) for x in r.stdout.splitlines()]
    assert [x["matches"][0]["token"] for x in recs] == [f"m{i}" for i in range(5)]
    assert all(len(x["matches"]) == 1 for x in recs)


def test_rerank_errors_are_one_line(files):
    for args, msg in (((files / "map.h5", files / "plain.h5"), "no RCS histograms"),
                      ((files / "map.h5", files / "q.h5", "--rerank-k", 0), "--rerank-k"),
                      ((files / "map.h5", files / "q.h5", "--rerank-alpha", 2), "--rerank-alpha")):
        r = run("eval", *args, "--rerank", "rcshr", "--allow-mismatch", "--recall-at", "1")
        assert r.exit_code == 1 and msg in r.stderr and "Traceback" not in r.output, r.output
        assert len(r.stderr.strip().splitlines()) == 1
    # a camera-only model never has histograms: rebuilding is no advice
    _write(files / "cam.h5", np.eye(5, 8, dtype=np.float32), np.zeros((5, 2)), [f"c{i}" for i in range(5)], None, "bevfusion-c")
    r = run("eval", files / "map.h5", files / "cam.h5", "--rerank", "rcshr", "--allow-mismatch", "--recall-at", "1")
    assert r.exit_code == 1 and "needs a model that reads radar; bevfusion-c does not" in r.stderr, r.output
    assert "rebuild" not in r.stderr
    _write(files / "ap.h5", np.eye(5, 8, dtype=np.float32), np.zeros((5, 2)), [f"a{i}" for i in range(5)], None, "autoplace")
    r = run("eval", files / "map.h5", files / "ap.h5", "--rerank", "rcshr", "--allow-mismatch", "--recall-at", "1")
    assert r.exit_code == 1 and "rebuild it with build-db" in r.stderr, r.output      # autoplace does read radar
