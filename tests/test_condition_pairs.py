"""benchmarks/condition_pairs.py and fit_vs_generalise.py: the condition and place bookkeeping they report."""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from condition_pairs import condition_name, condition_table  # noqa: E402
from fit_vs_generalise import seen_places  # noqa: E402

from crplace_cli.cache import COND_NIGHT, COND_RAIN  # noqa: E402


def test_condition_table_counts_the_positives_of_each_query_condition_and_skips_queries_without_any():
    db_cond = np.array([0, COND_RAIN, COND_NIGHT, COND_RAIN | COND_NIGHT], np.uint8)
    q_cond = np.array([0, COND_RAIN, COND_RAIN, COND_NIGHT], np.uint8)
    positives = [np.array([0, 1]), np.array([1]), np.array([], int), np.array([0, 2, 3])]
    t = condition_table(q_cond, positives, db_cond)
    assert t["clear"] == {"queries": 1, "positives": {"clear": 1, "rain": 1}}
    assert t["rain"] == {"queries": 1, "positives": {"rain": 1}}          # the query without positives is left out
    assert t["night"] == {"queries": 1, "positives": {"clear": 1, "night": 2}}  # rain + night counts as night
    assert condition_name(COND_RAIN | COND_NIGHT) == "night"


def test_seen_places_marks_queries_within_the_radius_of_an_anchor():
    anchors = np.array([[0.0, 0.0], [100.0, 0.0]])
    q = np.array([[5.0, 0.0], [9.0, 0.0], [9.5, 0.0], [50.0, 0.0], [100.0, 8.0]])
    assert seen_places(q, anchors, 9.0).tolist() == [True, True, False, False, True]
