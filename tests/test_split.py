"""The Boston split (DESIGN §5) on crafted timelines: each rule and its edge."""
from __future__ import annotations

import numpy as np
import pytest

from crplace_cli.errors import CRPlaceError
from crplace_cli.split import US_PER_DAY, Frames, SplitParams, boston_split, greedy_database, has_neighbour, trim_scenes

DAY = US_PER_DAY


def frames_from(rows, pad=True):
    """rows: (token, t_us, x, y). Each row becomes its own scene padded with 2 far-away samples at
    each end (so trimming leaves exactly the row) unless pad=False."""
    tok, ts, xs, ys, sc = [], [], [], [], []
    for i, (t, time, x, y) in enumerate(rows):
        scene = f"scene-{i}"
        if pad:
            for k, dt in enumerate((-2, -1, 1, 2)):
                tok.append(f"{t}-pad{k}")
                ts.append(time + dt)
                xs.append(1e6 + i)
                ys.append(1e6)
                sc.append(scene)
        tok.append(t)
        ts.append(time)
        xs.append(x)
        ys.append(y)
        sc.append(scene)
    return Frames(tok, ts, xs, ys, sc)


def test_trim_drops_two_at_each_scene_end():
    # scene a: 5 samples given out of order -> only the middle (by time) survives; scene b: 4 -> none
    f = Frames(["a3", "a0", "a4", "a1", "a2", "b0", "b1", "b2", "b3"],
               [3, 0, 4, 1, 2, 10, 11, 12, 13], np.zeros(9), np.zeros(9), ["a"] * 5 + ["b"] * 4)
    out = trim_scenes(f, 2)
    assert out.tokens.tolist() == ["a2"]
    assert sorted(trim_scenes(f, 1).tokens.tolist()) == ["a1", "a2", "a3", "b1", "b2"]


def test_105_day_edge_is_late():
    rows = [
        ("db", 0, 0.0, 0.0),
        ("early", 105 * DAY - 1, 0.5, 0.0),    # 1 µs before the cut: training query
        ("late", 105 * DAY, 0.5, 0.0),          # exactly 105 days: late
        ("later", 200 * DAY, 0.2, 0.0),
    ]
    out = boston_split(frames_from(rows))
    s = out["sets"]
    assert s["database"] == ["db"]
    assert s["train"] == ["early"]
    assert sorted(s["val"] + s["test"]) == ["late", "later"]
    assert out["counts"]["early"] == 2 and out["counts"]["late"] == 2


def test_database_joins_only_beyond_1m():
    rows = [
        ("a", 0, 0.0, 0.0),        # first frame: db
        ("b", 1, 1.0, 0.0),        # exactly 1 m from a: not > 1 -> train
        ("c", 2, 2.0, 0.0),        # nearest db (a) 2 m: db (b is not in the db)
        ("d", 3, 3.0 + 1e-9, 0.0), # 1 m + 1e-9 from c: db
        ("e", 4, 0.6, 0.8),        # exactly 1 m from a on the diagonal (0.6^2 + 0.8^2 == 1.0): train
        ("f", 5, 10.0, 10.0),      # far: db
    ]
    out = boston_split(frames_from(rows))
    assert out["sets"]["database"] == ["a", "c", "d", "f"]
    assert out["sets"]["train"] == ["b", "e"]


def test_database_is_greedy_in_time_order_not_input_order():
    rows = [("late_in_list", 5, 0.0, 0.0), ("first", 1, 0.5, 0.0), ("second", 2, 1.2, 0.0)]
    # time order: first (db), late_in_list at 0.5 m from first (train), second at 0.7 m from first (train)
    out = boston_split(frames_from(rows))
    assert out["sets"]["database"] == ["first"]
    assert out["sets"]["train"] == ["second", "late_in_list"]  # time order


def test_queries_need_a_database_frame_within_9m_inclusive():
    rows = [
        ("db", 0, 0.0, 0.0),
        ("q9", 200 * DAY, 9.0, 0.0),              # exactly 9 m: kept
        ("q9b", 201 * DAY, 5.4, 7.2),             # 3-4-5 triangle: exactly 9 m, kept
        ("q9plus", 202 * DAY, 9.0 + 1e-6, 0.0),   # just beyond: dropped
        ("qfar", 203 * DAY, 100.0, 0.0),
    ]
    out = boston_split(frames_from(rows))
    kept = sorted(out["sets"]["val"] + out["sets"]["test"])
    assert kept == ["q9", "q9b"]
    assert out["counts"]["late_dropped"] == 2


def test_training_queries_are_filtered_too():
    # A train query is always within 1 m of a db frame, so the 9 m rule cannot drop it with the
    # default radius; with a radius below 1 m it must.
    rows = [("db", 0, 0.0, 0.0), ("tq", 1, 0.8, 0.0)]
    assert boston_split(frames_from(rows))["sets"]["train"] == ["tq"]
    out = boston_split(frames_from(rows), SplitParams(pos_radius=0.5))
    assert out["sets"]["train"] == [] and out["counts"]["train_dropped"] == 1


def test_validation_is_seeded_20_percent_of_late_queries_in_time_order():
    rng = np.random.default_rng(0)
    n_late = 37
    rows = [("db", 0, 0.0, 0.0)]
    times = rng.permutation(n_late) * 1000 + 150 * DAY
    for i, t in enumerate(times):
        rows.append((f"q{i:02d}", int(t), float(rng.uniform(-3, 3)), 0.0))
    rng.shuffle(rows)
    out = boston_split(frames_from(rows))
    late_in_time = [r[0] for r in sorted(rows[:], key=lambda r: r[1]) if r[0] != "db"]
    val, test = out["sets"]["val"], out["sets"]["test"]
    # properties of the draw, not a copy of it: int(0.2 n) of the late queries, the rest is test,
    # both kept in time order, and the same draw whatever order the frames come in
    assert len(val) == 7 and len(test) == n_late - 7 and not set(val) & set(test)
    assert sorted(val + test) == sorted(late_in_time)
    order = {t: i for i, t in enumerate(late_in_time)}
    assert [order[t] for t in val] == sorted(order[t] for t in val)
    assert [order[t] for t in test] == sorted(order[t] for t in test)
    rng.shuffle(rows)
    assert boston_split(frames_from(rows))["sets"] == out["sets"]
    # a different seed gives a different validation set
    other = boston_split(frames_from(rows), SplitParams(seed=1))
    assert other["sets"]["val"] != out["sets"]["val"]
    assert sorted(other["sets"]["val"] + other["sets"]["test"]) == sorted(late_in_time)


def test_time_origin_is_min_timestamp_and_input_order_irrelevant():
    base = 1_500_000_000 * 1_000_000
    rows = [("a", base, 0.0, 0.0), ("b", base + 104 * DAY, 3.0, 0.0), ("c", base + 106 * DAY, 0.1, 0.0)]
    out1 = boston_split(frames_from(rows))
    out2 = boston_split(frames_from(rows[::-1]))
    assert out1["sets"] == out2["sets"]
    assert out1["sets"]["database"] == ["a", "b"]
    assert out1["sets"]["val"] + out1["sets"]["test"] == ["c"]


def test_sets_are_disjoint_and_cover_kept_frames():
    rng = np.random.default_rng(3)
    n = 300
    rows = [(f"s{i}", int(rng.integers(0, 300 * DAY)), float(rng.uniform(0, 40)), float(rng.uniform(0, 5))) for i in range(n)]
    out = boston_split(frames_from(rows))
    s = out["sets"]
    all_tokens = s["database"] + s["train"] + s["val"] + s["test"]
    assert len(all_tokens) == len(set(all_tokens))
    c = out["counts"]
    assert c["database"] + c["train"] + c["train_dropped"] == c["early"]
    assert c["val"] + c["test"] + c["late_dropped"] == c["late"]
    # database members are pairwise > 1 m apart
    pos = {r[0]: (r[2], r[3]) for r in rows}
    db = np.array([pos[t] for t in s["database"]])
    d = np.sqrt(((db[:, None] - db[None]) ** 2).sum(-1)) + np.eye(len(db)) * 1e9
    assert d.min() > 1.0


def test_greedy_database_matches_brute_force():
    rng = np.random.default_rng(1)
    xy = np.round(rng.uniform(0, 6, size=(400, 2)), 1)  # many exact-1 m ties on a 0.1 m lattice
    mask = greedy_database(xy, 1.0)
    chosen = []
    for i, p in enumerate(xy):
        if not chosen or np.sqrt(((xy[chosen] - p) ** 2).sum(1)).min() > 1.0:
            chosen.append(i)
    assert np.flatnonzero(mask).tolist() == chosen


def test_has_neighbour_edge_and_empty_db():
    q = np.array([[0.0, 9.0], [0.0, 9.5]])
    assert has_neighbour(q, np.zeros((1, 2)), 9.0).tolist() == [True, False]
    assert has_neighbour(q, np.zeros((0, 2)), 9.0).tolist() == [False, False]


def test_bad_frames():
    with pytest.raises(CRPlaceError):
        Frames(["a", "a"], [0, 1], [0, 0], [0, 0], ["s", "s"])
    with pytest.raises(CRPlaceError):
        boston_split(Frames(["a"], [0], [0], [0], ["s"]))  # nothing survives trimming
