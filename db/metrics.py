"""Place-recognition metrics (DESIGN §8, after AutoPlace).

- Recall@N: share of *all* queries with at least one of the top N database entries within
  `radius` (d <= radius, the project's "within 9 m").
- PR curve from the top-1 match only. For each threshold tau in the sorted unique top-1
  descriptor distances: distance < tau and top-1 within radius -> TP, < tau and not -> FP,
  >= tau and within -> FN, >= tau and not -> TN. P = TP/(TP+FP), R = TP/(TP+FN); a threshold
  where either denominator is 0 gives no point.
- max F1 = max over the points of 2PR/(P+R) (0 where P+R = 0).
- AP = sum_j P_j (R_{j+1} - R_j) over the points sorted by recall (stable: points of equal recall
  keep threshold order).
  This is AutoPlace's definition, kept as `ap` to compare with published tables: it ignores the
  recall from 0 to the first point and, with its strict `d < tau`, recall never reaches 1, so a
  perfect ranking scores below 1.
- ap_standard: the usual average precision, the area under the step PR curve from recall 0 with a
  threshold at every distinct top-1 distance, inclusive (d <= tau): sum_k (R_k - R_{k-1}) P_k.
  A perfect ranking scores 1.0; it equals scikit-learn's average_precision_score(correct, -distance).
- no_positive: queries without any database entry within radius (they count in every
  denominator; they can never be hits).

Everything is numpy on arrays; `evaluate` returns the dict that `crplace eval --json` prints.
"""
from __future__ import annotations

import numpy as np

from . import DBError

CONDITIONS = {"rain": 1, "night": 2}


def planar_distances(query_xy: np.ndarray, map_xy: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """[Q, k] metric distance between each query and its retrieved entries (inf for idx -1)."""
    q = np.asarray(query_xy, np.float64)
    m = np.asarray(map_xy, np.float64)
    idx = np.asarray(idx)
    safe = np.where(idx < 0, 0, idx)
    d = np.linalg.norm(m[safe] - q[:, None, :], axis=-1)
    d[idx < 0] = np.inf
    return d


def has_positive(query_xy: np.ndarray, map_xy: np.ndarray, radius: float) -> np.ndarray:
    """[Q] bool: some database entry lies within `radius` (<=) of the query.

    Candidates come from a float32 FAISS range search on centred coordinates with a small margin;
    each is then checked exactly in float64, so boundary cases (d == radius) are exact.
    """
    q = np.asarray(query_xy, np.float64)
    m = np.asarray(map_xy, np.float64)
    out = np.zeros(len(q), bool)
    if len(q) == 0 or len(m) == 0:
        return out
    if len(q) * len(m) <= 4_000_000:
        for i in range(0, len(q), max(1, 4_000_000 // len(m))):
            blk = q[i:i + max(1, 4_000_000 // len(m))]
            d2 = ((blk[:, None, :] - m[None, :, :]) ** 2).sum(-1)
            out[i:i + len(blk)] = (d2 <= radius * radius).any(axis=1)
        return out
    import faiss

    c = m.mean(axis=0)
    mf = np.ascontiguousarray(m - c, np.float32)
    qf = np.ascontiguousarray(q - c, np.float32)
    scale = float(np.abs(mf).max() + np.abs(qf).max() + radius)
    margin = 1e-5 * scale + 1e-6
    index = faiss.IndexFlatL2(2)
    index.add(mf)
    lims, _, ids = index.range_search(qf, float((radius + margin) ** 2))
    for i in range(len(q)):
        cand = ids[lims[i]:lims[i + 1]]
        if len(cand):
            out[i] = bool((((m[cand] - q[i]) ** 2).sum(-1) <= radius * radius).any())
    return out


def recall_at(hits: np.ndarray, ns) -> dict:
    """{N: share of queries with a hit among the first N columns of `hits` [Q, k]}."""
    hits = np.asarray(hits, bool)
    q = hits.shape[0]
    out = {}
    for n in ns:
        n = int(n)
        out[n] = float(hits[:, :n].any(axis=1).sum() / q) if q else None
    return out


def pr_curve(top1_dist: np.ndarray, top1_correct: np.ndarray):
    """(thresholds, precision, recall) over the sorted unique top-1 distances (DESIGN §8)."""
    d = np.asarray(top1_dist, np.float64)
    c = np.asarray(top1_correct, bool)
    if d.shape != c.shape:
        raise DBError(f"top-1 distances {d.shape} and correctness {c.shape} differ in shape")
    taus = np.unique(d[np.isfinite(d)])
    order = np.argsort(d, kind="stable")
    ds, cs = d[order], c[order]
    # below[i] = number of queries with distance < taus[i]
    below = np.searchsorted(ds, taus, side="left")
    ctp = np.concatenate([[0], np.cumsum(cs)])
    tp = ctp[below]
    fp = below - tp
    pos = int(c.sum())
    fn = pos - tp
    keep = ((tp + fp) > 0) & ((tp + fn) > 0)
    p = tp[keep] / (tp[keep] + fp[keep])
    r = tp[keep] / (tp[keep] + fn[keep])
    return taus[keep], p.astype(np.float64), r.astype(np.float64)


def f1_scores(p: np.ndarray, r: np.ndarray) -> np.ndarray:
    p, r = np.asarray(p, np.float64), np.asarray(r, np.float64)
    s = p + r
    return np.where(s > 0, 2 * p * r / np.where(s > 0, s, 1), 0.0)


def max_f1(p: np.ndarray, r: np.ndarray):
    """max over the curve of 2PR/(P+R); None for an empty curve."""
    if len(p) == 0:
        return None
    return float(f1_scores(p, r).max())


def average_precision(p: np.ndarray, r: np.ndarray):
    """sum_j P_j (R_{j+1} - R_j) over the points sorted by recall; None for an empty curve."""
    if len(p) == 0:
        return None
    order = np.argsort(np.asarray(r), kind="stable")
    ps, rs = np.asarray(p)[order], np.asarray(r)[order]
    return float(np.sum(ps[:-1] * np.diff(rs)))


def ap_standard(top1_dist: np.ndarray, top1_correct: np.ndarray):
    """Standard AP of the top-1 matches ranked by descriptor distance; None when none is correct.

    Queries of equal distance form one threshold (all of them in or out together).
    """
    d = np.asarray(top1_dist, np.float64)
    c = np.asarray(top1_correct, bool)
    if d.shape != c.shape:
        raise DBError(f"top-1 distances {d.shape} and correctness {c.shape} differ in shape")
    pos = int(c.sum())
    if pos == 0:
        return None
    order = np.argsort(d, kind="stable")
    ds, tp = d[order], np.cumsum(c[order])
    last = np.r_[ds[1:] != ds[:-1], True]  # the last query of each group of equal distance
    predicted = np.arange(1, len(d) + 1)[last]
    recall = tp[last] / pos
    return float(np.sum(np.diff(np.r_[0.0, recall]) * tp[last] / predicted))


def evaluate(query_xy, map_xy, top_idx, top_dist, radius: float = 9.0, recall_ns=(1, 5, 10),
             conditions=None, by_condition: bool = False, positives: np.ndarray | None = None) -> dict:
    """All metrics for one query set.

    top_idx / top_dist: [Q, k] retrieval results (database rows, descriptor distances) with
    k >= max(recall_ns) (or k = database size). Returns the `crplace eval --json` dict plus
    `curve` (thresholds, precision, recall, f1 lists) for plots.
    """
    query_xy = np.asarray(query_xy, np.float64)
    top_idx = np.asarray(top_idx)
    top_dist = np.asarray(top_dist, np.float64)
    q = len(query_xy)
    if q == 0:
        raise DBError("no queries to evaluate (empty set)")
    if top_idx.shape[0] != q or top_dist.shape != top_idx.shape:
        raise DBError(f"results of shape {top_idx.shape} / {top_dist.shape} do not match {q} queries")
    mdist = planar_distances(query_xy, map_xy, top_idx)
    hits = mdist <= radius
    if positives is None:
        positives = has_positive(query_xy, map_xy, radius)
    res = _summary(hits, top_dist[:, 0], positives, recall_ns)
    res["radius"] = float(radius)
    res["conditions"] = {}
    if by_condition:
        if conditions is None:
            raise DBError("by-condition evaluation needs condition flags")
        conds = np.asarray(conditions).astype(np.uint8)
        subsets = {name: (conds & bit) > 0 for name, bit in CONDITIONS.items()}
        subsets["clear"] = conds == 0  # neither rain nor night
        for name, sel in subsets.items():
            sub = _summary(hits[sel], top_dist[sel, 0], positives[sel], recall_ns)
            sub.pop("curve")
            res["conditions"][name] = sub
    return res


def _summary(hits, top1, positives, recall_ns) -> dict:
    q = int(hits.shape[0])
    if q == 0:
        return {"queries": 0, "no_positive": 0, "recall": {str(n): None for n in recall_ns},
                "max_f1": None, "ap": None, "ap_standard": None, "curve": _curve_dict(np.zeros(0), np.zeros(0), np.zeros(0))}
    rec = recall_at(hits, recall_ns)
    taus, p, r = pr_curve(top1, hits[:, 0])
    return {"queries": q, "no_positive": int((~np.asarray(positives, bool)).sum()),
            "recall": {str(n): v for n, v in rec.items()}, "max_f1": max_f1(p, r), "ap": average_precision(p, r),
            "ap_standard": ap_standard(top1, hits[:, 0]), "curve": _curve_dict(taus, p, r)}


def _curve_dict(taus, p, r) -> dict:
    return {"threshold": np.asarray(taus).tolist(), "precision": np.asarray(p).tolist(),
            "recall": np.asarray(r).tolist(), "f1": f1_scores(p, r).tolist()}
