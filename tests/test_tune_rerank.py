"""benchmarks/tune_rerank.py: the sweep on crafted files, the pick's tie-breaking, no tuning on test."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import tune_rerank as tr  # noqa: E402
from db.index import index_for_build  # noqa: E402
from db.store import DescriptorWriter  # noqa: E402


def _write(path, desc, xy, tokens, maps):
    with DescriptorWriter(path, desc.shape[1], {"model": "m", "checkpoint_sha256": "s"}, bev_shape=maps.shape[1:]) as w:
        w.append(desc, tokens, xy, bev_maps=maps)
        return w.finish(before_rename=index_for_build("flat", None))


def test_sweep_scores_every_setting(tmp_path):
    """Query i is place i seen one cell off, its descriptor nearest place i + 1: only a shift of
    at least 1 cell with K >= 2 recovers it."""
    rng = np.random.default_rng(0)
    n = 6
    md = np.eye(n, 8, dtype=np.float32)
    xy = np.c_[np.arange(n) * 50.0, np.zeros(n)]
    mm = rng.normal(size=(n, 2, 10, 10)).astype(np.float16)
    qd = 0.55 * np.roll(md, -1, axis=0) + 0.45 * md
    qd /= np.linalg.norm(qd, axis=1, keepdims=True)
    _write(tmp_path / "map.h5", md, xy, [f"m{i}" for i in range(n)], mm)
    _write(tmp_path / "q.h5", qd[:5], xy[:5], [f"q{i}" for i in range(5)], np.roll(mm[:5], 1, axis=3))
    res = tr.sweep(str(tmp_path / "map.h5"), str(tmp_path / "q.h5"), [1, 3], [0, 1, 2])
    assert res["none"]["1"] == 0.0
    assert res[(1, 1)]["1"] == 0.0 and res[(3, 0)]["1"] < 1.0
    assert res[(3, 1)]["1"] == 1.0 and res[(3, 2)]["1"] == 1.0
    assert tr.pick([res]) == (3, 1)                # the smaller shift of the two ties


def test_pick_takes_the_best_mean_and_breaks_ties_to_smaller_k_then_shift():
    r = {"none": {"1": 0.5}, (10, 1): {"1": 0.6}, (5, 2): {"1": 0.6}, (5, 3): {"1": 0.6}, (20, 0): {"1": 0.55}}
    assert tr.pick([r]) == (5, 2)
    r[(20, 0)] = {"1": 0.7}
    assert tr.pick([r]) == (20, 0)
    # over two runs the mean decides: (5, 2) best in the first, (10, 1) best on average
    r2 = {"none": {"1": 0.3}, (10, 1): {"1": 0.5}, (5, 2): {"1": 0.2}, (5, 3): {"1": 0.2}, (20, 0): {"1": 0.1}}
    r[(20, 0)] = {"1": 0.55}
    r[(5, 2)] = {"1": 0.65}
    assert tr.pick([r]) == (5, 2) and tr.pick([r, r2]) == (10, 1)


def test_the_test_set_and_odd_arguments_are_refused(capsys):
    with pytest.raises(SystemExit):
        tr.main(["ckpt.pt", "cache", "--set", "test"])
    assert "never steers" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        tr.main(["ckpt.pt", "cache", "other.pt"])
    assert "pairs" in capsys.readouterr().err
    for bad in (["--k", "0"], ["--shift", "-1"], ["--k", "five"]):
        with pytest.raises(SystemExit):
            tr.main(["ckpt.pt", "cache", *bad])
        assert "--k" in capsys.readouterr().err
