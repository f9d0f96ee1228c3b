"""db.metrics against a plain, loop-by-loop reference of DESIGN §8 on crafted and random cases."""
import math

import numpy as np
import pytest

from db import DBError
from db.metrics import ap_standard, average_precision, evaluate, has_positive, max_f1, pr_curve, recall_at


# --- references derived by hand from DESIGN §8 (not the code's formulas) -----------------------
#
# Group the top-1 matches by distance, g = 1..G in increasing order. With the strict rule d < tau
# and tau the g-th distinct distance, the queries "below" are those of groups 1..g-1, so the curve
# has one point per g = 2..G (P, R of groups < g). Summing P_g (R_{g+1} - R_g) then gives, per
# correct query i of a group 2 <= g(i) <= G-1, the precision of everything strictly closer:
#     ap = (1 / #correct) * sum over those i of precision(groups < g(i)).
# The standard AP sums over every correct query the precision of everything at its distance or
# closer (inclusive), as in scikit-learn's average_precision_score(correct, -distance).

def _groups(dist):
    return sorted(set(float(d) for d in dist))


def _precision(dist, correct, keep):
    sel = [c for d, c in zip(dist, correct) if keep(d)]
    return sum(sel) / len(sel)


def ref_ap(dist, correct):
    """AutoPlace's AP, one correct query at a time (None where the curve is empty)."""
    g, pos = _groups(dist), sum(correct)
    if pos == 0 or len(g) < 2:
        return None
    total = 0.0
    for d, c in zip(dist, correct):
        if c and g[0] < d < g[-1]:
            total += _precision(dist, correct, lambda x: x < d)
    return total / pos


def ref_ap_standard(dist, correct):
    """Standard AP, one correct query at a time: precision of all matches no farther than it."""
    pos = sum(correct)
    if pos == 0:
        return None
    return sum(_precision(dist, correct, lambda x: x <= d) for d, c in zip(dist, correct) if c) / pos


def ref_max_f1(dist, correct):
    """max over 'the k closest groups are accepted' (k = 1..G-1) of 2 TP / (2 TP + FP + FN)."""
    g, pos = _groups(dist), sum(correct)
    if pos == 0 or len(g) < 2:
        return None
    best = 0.0
    for k in range(1, len(g)):
        tp = sum(1 for d, c in zip(dist, correct) if c and d <= g[k - 1])
        fp = sum(1 for d, c in zip(dist, correct) if not c and d <= g[k - 1])
        best = max(best, 2 * tp / (2 * tp + fp + (pos - tp)))
    return best


def _check_curve(dist, correct):
    taus, p, r = pr_curve(np.array(dist), np.array(correct))
    want = (ref_max_f1(dist, correct), ref_ap(dist, correct), ref_ap_standard(dist, correct))
    got = (max_f1(p, r), average_precision(p, r), ap_standard(np.array(dist), np.array(correct)))
    for w, x in zip(want, got):
        assert (x is None) if w is None else x == pytest.approx(w)
    if sum(correct):
        assert len(taus) == len(_groups(dist)) - 1 and (np.diff(r) >= 0).all()  # one point per g >= 2
    return taus, p, r


def ref_recall(qxy, mxy, ranked, n, radius):
    hits = 0
    for i in range(len(qxy)):
        for j in ranked[i][:n]:
            if math.dist(qxy[i], mxy[j]) <= radius:
                hits += 1
                break
    return hits / len(qxy)


def ref_no_positive(qxy, mxy, radius):
    return sum(1 for q in qxy if not any(math.dist(q, m) <= radius for m in mxy))


# --- crafted cases ----------------------------------------------------------------------------

def test_hand_computed_case_with_ties():
    # taus 0.1, 0.2, 0.4: 0.1 has nothing below (skipped); 0.2 -> TP 1 FP 0 FN 2; 0.4 -> TP 2 FP 1 FN 1
    dist, correct = [0.1, 0.2, 0.2, 0.4], [True, False, True, True]
    taus, p, r = _check_curve(dist, correct)
    assert taus.tolist() == [0.2, 0.4] and p.tolist() == [1.0, 2 / 3] and r.tolist() == [1 / 3, 2 / 3]
    assert max_f1(p, r) == pytest.approx(2 / 3)       # 2 (2/3)(2/3) / (4/3)
    assert average_precision(p, r) == pytest.approx(1 / 3)  # 1.0 x (2/3 - 1/3)
    # standard: thresholds 0.1 (P 1, R 1/3), 0.2 (P 2/3, R 2/3), 0.4 (P 3/4, R 1)
    assert ap_standard(np.array(dist), np.array(correct)) == pytest.approx(1 / 3 + 2 / 9 + 1 / 4)


def test_perfect_ranking_standard_ap_is_one():
    # two right matches, then one wrong: AutoPlace's AP is 0.5 (its recall starts at 1/2), standard 1
    dist, correct = np.array([0.1, 0.2, 0.3]), np.array([True, True, False])
    taus, p, r = _check_curve(dist.tolist(), correct.tolist())
    assert average_precision(p, r) == pytest.approx(0.5)
    assert ap_standard(dist, correct) == 1.0
    # any perfect ranking (distinct distances, every right match closer than every wrong one):
    # AutoPlace's AP is 1 - 1/#right, the standard one 1
    rng = np.random.default_rng(0)
    for _ in range(5):
        n_right, n_wrong = int(rng.integers(2, 30)), int(rng.integers(1, 30))
        d = np.sort(rng.permutation(1000)[:n_right + n_wrong] / 100.0)
        c = np.arange(len(d)) < n_right
        _, p, r = pr_curve(d, c)
        assert average_precision(p, r) == pytest.approx(1 - 1 / n_right)
        assert ap_standard(d, c) == pytest.approx(1.0)


def test_all_ties_gives_empty_curve():
    # one unique distance: nothing is strictly below it -> every threshold skipped
    taus, p, r = _check_curve([0.5, 0.5, 0.5], [True, False, True])
    assert len(taus) == 0 and average_precision(p, r) is None
    assert ap_standard(np.array([0.5] * 3), np.array([True, False, True])) == pytest.approx(2 / 3)  # one threshold


def test_all_correct_and_all_wrong():
    d = [0.3, 0.1, 0.2, 0.4, 0.25]
    taus, p, r = _check_curve(d, [True] * 5)
    assert (p == 1.0).all() and r[-1] == pytest.approx(4 / 5)  # the largest distance is never below a threshold
    taus, p, r = _check_curve(d, [False] * 5)  # R's denominator is 0 everywhere: empty curve, None metrics
    assert len(taus) == 0 and ap_standard(np.array(d), np.zeros(5, bool)) is None


@pytest.mark.parametrize("seed", range(6))
def test_random_cases_match_reference(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(5, 60))
    dist = np.round(rng.uniform(0, 1, n), 1 + seed % 3)  # rounding creates ties
    correct = rng.uniform(size=n) < rng.uniform(0.2, 0.9)
    _check_curve(dist.tolist(), correct.tolist())


def test_recall_counts_all_queries_and_radius_is_inclusive():
    mxy = np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0], [0.0, 9.0]])
    qxy = np.array([[0.0, 0.0], [100.0, 9.0], [500.0, 500.0], [0.0, 18.0]])
    ranked = np.array([[0, 1, 2], [2, 1, 0], [0, 1, 2], [1, 2, 3]])
    hits = np.array([[math.dist(qxy[i], mxy[j]) <= 9 for j in ranked[i]] for i in range(4)])
    rec = recall_at(hits, [1, 2, 3])
    for n in (1, 2, 3):
        assert rec[n] == pytest.approx(ref_recall(qxy, mxy, ranked, n, 9.0))
    assert rec[1] == 0.25 and rec[2] == 0.5 and rec[3] == 0.75  # query 2 has no positive at all
    assert has_positive(qxy, mxy, 9.0).tolist() == [True, True, False, True]


def test_evaluate_no_positive_and_conditions():
    rng = np.random.default_rng(3)
    mxy = rng.uniform(0, 200, (40, 2))
    qxy = np.concatenate([mxy[:20] + rng.normal(0, 3, (20, 2)), rng.uniform(1000, 1100, (5, 2))])
    ranked = np.stack([rng.permutation(40)[:5] for _ in range(25)])
    ranked[:10, 0] = np.arange(10)  # some top-1 correct
    dist = np.sort(rng.uniform(0, 2, (25, 5)), axis=1)
    cond = rng.integers(0, 4, 25).astype(np.uint8)
    res = evaluate(qxy, mxy, ranked, dist, 9.0, (1, 5), cond, by_condition=True)
    assert res["queries"] == 25
    assert res["no_positive"] == ref_no_positive(qxy, mxy, 9.0) >= 5
    for n in (1, 5):
        assert res["recall"][str(n)] == pytest.approx(ref_recall(qxy, mxy, ranked, n, 9.0))
    correct = [math.dist(qxy[i], mxy[ranked[i][0]]) <= 9 for i in range(25)]
    d1 = dist[:, 0].tolist()
    assert res["max_f1"] == pytest.approx(ref_max_f1(d1, correct)) and res["ap"] == pytest.approx(ref_ap(d1, correct))
    assert res["ap_standard"] == pytest.approx(ref_ap_standard(d1, correct))
    for name, bit in (("rain", 1), ("night", 2)):
        sel = np.flatnonzero(cond & bit)
        sub = res["conditions"][name]
        assert sub["queries"] == len(sel)
        assert sub["recall"]["1"] == pytest.approx(ref_recall(qxy[sel], mxy, ranked[sel], 1, 9.0))
        want = ref_max_f1(dist[sel, 0].tolist(), [correct[i] for i in sel])
        assert sub["max_f1"] == (None if want is None else pytest.approx(want))
        want = ref_ap_standard(dist[sel, 0].tolist(), [correct[i] for i in sel])
        assert sub["ap_standard"] == (None if want is None else pytest.approx(want))


def test_has_positive_large_path_matches_bruteforce():
    # Q * N above the brute-force threshold exercises the FAISS range search + exact recheck,
    # with coordinates far from the origin and points exactly at the radius.
    rng = np.random.default_rng(5)
    mxy = rng.uniform(0, 3000, (2100, 2)) + [4.0e5, 4.6e6]
    qxy = rng.uniform(0, 3000, (2000, 2)) + [4.0e5, 4.6e6]
    qxy[:50] = mxy[:50] + [9.0, 0.0]       # exactly 9 m: positive
    qxy[50:60] = mxy[50:60] + [9.0001, 0]   # just outside (unless another entry is near)
    got = has_positive(qxy, mxy, 9.0)
    d = np.sqrt(((qxy[:, None, :] - mxy[None]) ** 2).sum(-1))
    want = (d <= 9.0).any(axis=1)
    assert got.tolist() == want.tolist()
    assert got[:50].all()


def test_evaluate_rejects_empty_and_bad_shapes():
    with pytest.raises(DBError):
        evaluate(np.zeros((0, 2)), np.zeros((3, 2)), np.zeros((0, 1), int), np.zeros((0, 1)))
    with pytest.raises(DBError):
        evaluate(np.zeros((2, 2)), np.zeros((3, 2)), np.zeros((3, 1), int), np.zeros((3, 1)))


def test_pr_csv_round_trip(tmp_path):
    from db.plots import read_pr_csv, write_pr_csv

    curve = {"threshold": [0.1, 0.25, 0.5], "precision": [1.0, 0.5, 2 / 3], "recall": [0.2, 0.2, 0.4],
             "f1": [1 / 3, 0.2857142857, 0.5052]}
    back = read_pr_csv(write_pr_csv(tmp_path / "pr.csv", curve))
    assert set(back) == set(curve)
    for k in curve:
        np.testing.assert_allclose(back[k], curve[k], rtol=1e-8)
