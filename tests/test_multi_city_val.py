"""benchmarks/multi_city_val.py: val R@1 pooled over several caches."""
import json
import math
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import multi_city_val  # noqa: E402


def test_join_is_unit_length_and_weights_the_second_part():
    import numpy as np

    a, b = np.eye(2, 3), np.eye(2, 4)
    j = multi_city_val.join(a, b, 2.0)
    assert j.shape == (2, 7) and np.allclose(np.linalg.norm(j, axis=1), 1.0)
    assert np.allclose(j[:, 3:] / j[:, :3].max(), 2.0 * b)


def test_pooled_counts_every_query_once():
    p = multi_city_val.pooled([(30, 71), (10, 60)])
    assert p["queries"] == 131 and p["r1"] == pytest.approx(40 / 131)
    assert p["stderr"] == pytest.approx(math.sqrt(40 / 131 * 91 / 131 / 131))


def test_a_checkpoint_scores_as_training_validates_and_the_thumbnail_finds_the_database_itself(tmp_path, capsys):
    import models
    from conftest_split import make_dataset
    from crplace_cli.cache import SampleCache
    from crplace_cli.preprocess import PreprocessConfig, preprocess
    from crplace_cli.train import TrainConfig, validate

    fx = make_dataset(tmp_path / "nus")
    cache = tmp_path / "cache"
    preprocess(fx.root, ["v1.0-mini"], cache, PreprocessConfig(sweeps=1, image_size=(32, 96)))
    torch.manual_seed(0)
    net = models.build_model("crplace", preset="tiny", image_size=(32, 96), image_fit="full").eval()
    models.save_checkpoint(tmp_path / "m.pt", net)
    two = ["--cache", str(cache), "--cache", str(cache)]
    assert multi_city_val.main([str(tmp_path / "m.pt"), *two, "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    with SampleCache(cache) as c:
        n_val = len(c.tokens("val"))
        want = validate(models.load_checkpoint(tmp_path / "m.pt", map_location="cpu"), c, torch.device("cpu"), TrainConfig())
    assert n_val > 0 and [p["queries"] for p in row["per_cache"]] == [n_val, n_val] and row["queries"] == 2 * n_val
    assert [p["hits"] for p in row["per_cache"]] == [round(want["val_r1"] * n_val)] * 2
    assert row["r1"] == pytest.approx(want["val_r1"])
    torch.manual_seed(1)
    models.save_checkpoint(tmp_path / "r.pt", models.build_model("bevfusion-r", preset="tiny"))
    assert multi_city_val.main([str(tmp_path / "m.pt"), *two, "--join", str(tmp_path / "r.pt"), "--join-weight", "0",
                                "--join-weight", "1e6", "--json"]) == 0
    w0, wbig = json.loads(capsys.readouterr().out)
    assert w0["per_cache"] == row["per_cache"] and "+ 0 x" in w0["name"]          # weight 0: the first model alone
    with SampleCache(cache) as c:
        radar = validate(models.load_checkpoint(tmp_path / "r.pt", map_location="cpu"), c, torch.device("cpu"), TrainConfig())
    assert wbig["r1"] == pytest.approx(radar["val_r1"])                          # a huge weight: the second alone
    with pytest.raises(SystemExit):
        multi_city_val.main([str(tmp_path / "m.pt"), *two, "--join-weight", "1"])
    assert multi_city_val.main([*two, "--queries", "database", "--thumbnail", "--json"]) == 0
    (thumb,) = json.loads(capsys.readouterr().out)
    assert thumb["name"] == "thumbnail" and thumb["r1"] == 1.0 and thumb["stderr"] == 0.0   # the database against itself
    assert multi_city_val.main([*two, "--queries", "database", "--thumbnail", "--random-cnn", "--json"]) == 0
    assert [(r["name"], r["r1"]) for r in json.loads(capsys.readouterr().out)] == [("thumbnail", 1.0), ("random-cnn", 1.0)]


def test_whitening_decorrelates_its_fit_data_and_keeps_unit_length():
    from models.descriptor import apply_whitening, fit_whitening

    g = torch.Generator().manual_seed(0)
    x = torch.randn(400, 6, generator=g, dtype=torch.float64) * torch.tensor([10.0, 3, 1, 0.5, 0.1, 0.01], dtype=torch.float64) + 5
    mean, proj = fit_whitening(x, 4, shrink=0.0)
    assert proj.shape == (6, 4)
    y = (x.float() - mean) @ proj
    assert torch.allclose(torch.cov(y.T.double(), correction=0), torch.eye(4, dtype=torch.float64), atol=1e-3)
    # shrink: the first direction keeps more weight than the fourth, as the spectrum had it
    _, p1 = fit_whitening(x, 4, shrink=1.0)
    s = ((x.float() - mean) @ p1).var(0)
    assert s[0] > s[3] * 2 and s[0] < 100 * s[3]
    assert torch.allclose(apply_whitening(x, mean, proj).norm(dim=1), torch.ones(400), atol=1e-5)
    assert fit_whitening(x[:3], 64)[1].shape == (6, 2)          # at most N - 1 directions
    with pytest.raises(ValueError, match="at least 2"):
        fit_whitening(x[:1], 4)


def test_whiten_scores_each_checkpoint_raw_then_whitened_on_its_caches_database(tmp_path, capsys):
    import numpy as np

    import models
    from conftest_split import make_dataset
    from crplace_cli.cache import SampleCache
    from crplace_cli.preprocess import PreprocessConfig, preprocess
    from crplace_cli.train import encode_tokens, ranked_hits

    fx = make_dataset(tmp_path / "nus")
    cache = tmp_path / "cache"
    preprocess(fx.root, ["v1.0-mini"], cache, PreprocessConfig(sweeps=1, image_size=(32, 96)))
    torch.manual_seed(0)
    models.save_checkpoint(tmp_path / "m.pt", models.build_model("crplace", preset="tiny", image_size=(32, 96), image_fit="full").eval())
    assert multi_city_val.main([str(tmp_path / "m.pt"), "--cache", str(cache), "--queries", "train", "--whiten", "3", "--whiten-shrink", "0.5", "--json"]) == 0
    raw, white = json.loads(capsys.readouterr().out)
    assert "whitened to 3 (shrink 0.5)" in white["name"] and "whitened" not in raw["name"]
    # the same figure from an independent whitening: numpy's SVD of the database descriptors
    m = models.load_checkpoint(tmp_path / "m.pt", map_location="cpu")
    with SampleCache(cache) as c:
        dt, qt = c.tokens("database"), c.tokens("train")
        assert len(qt) >= 3
        db, q = (encode_tokens(m, c, t, torch.device("cpu"), 16, False).astype(np.float64) for t in (dt, qt))
        mu = db.mean(0)
        _, s, vt = np.linalg.svd(db - mu, full_matrices=False)
        k = min(3, len(db) - 1)                  # at most N - 1 directions carry variance
        var = s[:k] ** 2 / len(db)
        proj = vt[:k].T / np.sqrt(var + 0.5 * var.mean())
        unit = lambda a: a / np.linalg.norm(a, axis=1, keepdims=True)  # noqa: E731
        hits = ranked_hits(unit((q - mu) @ proj), unit((db - mu) @ proj), c.meta(qt)["xy"], c.meta(dt)["xy"], 9.0, k=1)[:, 0]
    assert white["per_cache"][0]["hits"] == int(hits.sum())
    dw, qw = multi_city_val.whitened(db, q, 3, 0.5)
    assert np.allclose(dw, unit((db - mu) @ proj), atol=1e-4) and np.allclose(qw, unit((q - mu) @ proj), atol=1e-4)
    # and on more data than this tiny map: 40 descriptors of 16 values, 5 directions kept
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(40, 16)) * np.linspace(3, 0.1, 16), rng.normal(size=(7, 16))
    mu = a.mean(0)
    _, s, vt = np.linalg.svd(a - mu, full_matrices=False)
    var = s[:5] ** 2 / 40
    proj = vt[:5].T / np.sqrt(var + 0.5 * var.mean())
    aw, bw = multi_city_val.whitened(a, b, 5, 0.5)
    assert np.allclose(np.abs(aw), np.abs(unit((a - mu) @ proj)), atol=1e-4)   # up to each direction's sign
    assert np.allclose(np.abs(bw), np.abs(unit((b - mu) @ proj)), atol=1e-4)
    for bad in (["--whiten", "0"], ["--whiten", "4", "--whiten-shrink", "-1"]):
        with pytest.raises(SystemExit):
            multi_city_val.main([str(tmp_path / "m.pt"), "--cache", str(cache), *bad])
