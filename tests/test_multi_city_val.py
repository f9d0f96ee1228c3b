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
