"""benchmarks/heading_split.py: queries grouped by the heading of their positives."""
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import heading_split  # noqa: E402


def test_groups_by_the_heading_of_the_positives():
    db_xy = np.array([[0.0, 0.0], [0.0, 0.0], [100.0, 0.0]])
    db_yaw = np.array([10.0, -170.0, 90.0])
    q_xy = np.array([[1.0, 0.0], [101.0, 0.0], [100.0, 5.0], [300.0, 0.0]])
    q_yaw = np.array([-20.0, -90.0, 170.0, 0.0])   # same + opposite, opposite (wrapped), side, no positive
    g = heading_split.heading_groups(q_xy, q_yaw, db_xy, db_yaw)
    assert g["positive"].tolist() == [True, True, True, False]
    assert g["same"].tolist() == [True, False, False, False]
    assert g["opposite"].tolist() == [True, True, False, False]


def test_json_counts_and_thumbnail_on_a_cache(tmp_path, capsys):
    from conftest_split import make_dataset
    from crplace_cli.preprocess import PreprocessConfig, preprocess

    fx = make_dataset(tmp_path / "nus")
    preprocess(fx.root, ["v1.0-mini"], tmp_path / "cache", PreprocessConfig(sweeps=1, image_size=(64, 192)))
    assert heading_split.main([str(tmp_path / "cache"), "--queries", "database", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    c = out["counts"]
    assert c["queries"] == c["positive"] > 0 and c["same"] == c["queries"] and c["no_same_heading"] == 0
    assert out["r1"]["thumbnail"]["all"] == 1.0       # the database against itself
