"""benchmarks/condition_pairs.py and fit_vs_generalise.py: the condition and place bookkeeping they report."""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from condition_pairs import condition_name, condition_table, median_nearest  # noqa: E402
from fit_vs_generalise import breakdown, miss_distances, seen_places, val_masks  # noqa: E402

from crplace_cli.nuscenes.geometry import yaw_to_quat  # noqa: E402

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


def test_median_nearest_is_per_query_condition_and_none_without_queries():
    db_xy = np.array([[0.0, 0.0], [10.0, 0.0]])
    q_xy = np.array([[1.0, 0.0], [0.0, 3.0], [10.0, 4.0], [6.0, 0.0]])
    q_cond = np.array([0, 0, COND_NIGHT, 0], np.uint8)
    m = median_nearest(q_cond, q_xy, db_xy)
    assert m["clear"] == 3.0           # nearest 1, 3, 4 -> median 3
    assert m["night"] == 4.0 and m["rain"] is None


def test_seen_places_marks_queries_within_the_radius_of_an_anchor():
    anchors = np.array([[0.0, 0.0], [100.0, 0.0]])
    q = np.array([[5.0, 0.0], [9.0, 0.0], [9.5, 0.0], [50.0, 0.0], [100.0, 8.0]])
    assert seen_places(q, anchors, 9.0).tolist() == [True, True, False, False, True]


def _poses(xy, yaw_deg):
    return np.array([[x, y, 0.0, *yaw_to_quat(np.radians(a))] for (x, y), a in zip(xy, yaw_deg)])


def test_val_masks_split_by_heading_and_passes():
    """Query 0: a same-way frame (40 deg off) of scene A and an opposite one of B: same-way, 2
    passes. Query 1: only a frame driven the other way (170 deg off): other-way, 1 pass. Query 2:
    nothing within 9 m: in neither heading split, 0 passes. Query 3 at 175 deg and its frame at
    -175 deg are 10 deg apart across the +-180 wrap: same-way (350 deg unwrapped)."""
    db_xy = np.array([[0.0, 0.0], [3.0, 0.0], [100.0, 0.0], [300.0, 0.0]])
    db = {"xy": db_xy, "poses": _poses(db_xy, [40.0, 180.0, -175.0, -175.0]), "scene_names": ["A", "B", "B", "C"]}
    q_xy = np.array([[1.0, 0.0], [101.0, 0.0], [500.0, 0.0], [301.0, 0.0]])
    q = {"xy": q_xy, "poses": _poses(q_xy, [0.0, 15.0, 0.0, 175.0]),
         "conditions": np.array([0, COND_RAIN, COND_RAIN | COND_NIGHT, 0], np.uint8)}
    m = val_masks(q, db, anchor_xy=np.array([[0.0, 0.0]]), radius=9.0)
    assert m["same-way"].tolist() == [True, False, False, True]
    assert m["other-way"].tolist() == [False, True, False, False]
    assert m["passes>=2"].tolist() == [True, False, False, False] and m["passes=1"].tolist() == [False, True, False, True]
    assert m["seen"].tolist() == [True, False, False, False] and m["clear"].tolist() == [True, False, False, True]
    assert m["rain"].tolist() == [False, True, True, False] and m["night"].tolist() == [False, False, True, False]


def test_breakdown_and_miss_distances():
    hit = np.array([True, False, False, True])
    b = breakdown(hit, {"a": np.array([True, True, False, False]), "empty": np.zeros(4, bool)})
    assert b == {"val": {"n": 4, "r1": 0.5}, "val a": {"n": 2, "r1": 0.5}}
    q_xy = np.zeros((4, 2))
    top = np.array([[1.0, 0.0], [30.0, 40.0], [61.0, 0.0], [500.0, 0.0]])  # a hit's distance is not counted
    assert miss_distances(top, q_xy, hit) == {"misses": 2, "<=60m": 1, ">60m": 1}
