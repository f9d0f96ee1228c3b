"""benchmarks/multi_city_val.py: val R@1 pooled over several caches."""
import json
import math
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import multi_city_val  # noqa: E402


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
    assert multi_city_val.main([*two, "--queries", "database", "--thumbnail", "--json"]) == 0
    (thumb,) = json.loads(capsys.readouterr().out)
    assert thumb["name"] == "thumbnail" and thumb["r1"] == 1.0 and thumb["stderr"] == 0.0   # the database against itself
