"""db.metrics against a plain, loop-by-loop reference of DESIGN §8 on crafted and random cases."""
import math

import numpy as np
import pytest

from db import DBError
from db.metrics import average_precision, evaluate, has_positive, max_f1, pr_curve, recall_at


# --- the plain reference ----------------------------------------------------------------------

def ref_points(dist, correct):
    """[(tau, P, R)] by the rule, one threshold at a time."""
    pts = []
    for tau in sorted(set(float(d) for d in dist)):
        tp = fp = fn = tn = 0
        for d, c in zip(dist, correct):
            if d < tau:
                if c:
                    tp += 1
                else:
                    fp += 1
            else:
                if c:
                    fn += 1
                else:
                    tn += 1
        if tp + fp == 0 or tp + fn == 0:
            continue
        pts.append((tau, tp / (tp + fp), tp / (tp + fn)))
    return pts


def ref_max_f1(pts):
    if not pts:
        return None
    return max((2 * p * r / (p + r)) if p + r > 0 else 0.0 for _, p, r in pts)


def ref_ap(pts):
    if not pts:
        return None
    s = sorted(pts, key=lambda t: t[2])  # Python's sort is stable
    return sum(s[j][1] * (s[j + 1][2] - s[j][2]) for j in range(len(s) - 1))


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


def _check_curve(dist, correct):
    taus, p, r = pr_curve(np.array(dist), np.array(correct))
    ref = ref_points(dist, correct)
    assert len(taus) == len(ref)
    for (t0, p0, r0), t, pp, rr in zip(ref, taus, p, r):
        assert t == pytest.approx(t0) and pp == pytest.approx(p0) and rr == pytest.approx(r0)
    mf, ap = max_f1(p, r), average_precision(p, r)
    if ref:
        assert mf == pytest.approx(ref_max_f1(ref)) and ap == pytest.approx(ref_ap(ref))
    else:
        assert mf is None and ap is None
    return ref


# --- crafted cases ----------------------------------------------------------------------------

def test_hand_computed_case_with_ties():
    # taus 0.1, 0.2, 0.4: 0.1 has nothing below (skipped); 0.2 -> TP 1 FP 0 FN 2; 0.4 -> TP 2 FP 1 FN 1
    dist, correct = [0.1, 0.2, 0.2, 0.4], [True, False, True, True]
    ref = _check_curve(dist, correct)
    assert [(p, r) for _, p, r in ref] == [(1.0, 1 / 3), (2 / 3, 2 / 3)]
    taus, p, r = pr_curve(np.array(dist), np.array(correct))
    assert max_f1(p, r) == pytest.approx(2 / 3)
    assert average_precision(p, r) == pytest.approx(1 / 3)


def test_all_ties_gives_empty_curve():
    # one unique distance: nothing is strictly below it -> every threshold skipped
    _check_curve([0.5, 0.5, 0.5], [True, False, True])
    taus, p, r = pr_curve(np.array([0.5, 0.5, 0.5]), np.array([True, False, True]))
    assert len(taus) == 0


def test_all_correct_and_all_wrong():
    d = [0.3, 0.1, 0.2, 0.4, 0.25]
    ref = _check_curve(d, [True] * 5)
    assert all(p == 1.0 for _, p, _ in ref)
    assert ref[-1][2] == pytest.approx(4 / 5)  # the largest distance is never below a threshold
    _check_curve(d, [False] * 5)  # R's denominator is 0 everywhere: empty curve, None metrics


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
    ref = ref_points(dist[:, 0].tolist(), correct)
    assert res["max_f1"] == pytest.approx(ref_max_f1(ref)) and res["ap"] == pytest.approx(ref_ap(ref))
    for name, bit in (("rain", 1), ("night", 2)):
        sel = np.flatnonzero(cond & bit)
        sub = res["conditions"][name]
        assert sub["queries"] == len(sel)
        assert sub["recall"]["1"] == pytest.approx(ref_recall(qxy[sel], mxy, ranked[sel], 1, 9.0))
        refc = ref_points(dist[sel, 0].tolist(), [correct[i] for i in sel])
        assert sub["max_f1"] == (pytest.approx(ref_max_f1(refc)) if refc else None)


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
