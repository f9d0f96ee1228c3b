"""Query-time re-rankers of a query's top-K candidates: RCSHR and bev-align.

RCSHR: re-ranking by radar cross-section histograms (AutoPlace, Cai et al., ICRA 2022).

Every descriptor file that `build-db` writes from samples holds, per row, the histogram of that
sample's static radar points' RCS, min-max normalised to [0, 1] within the sample, in `RCS_BINS`
equal bins over [0, 1] (dataset `rcs_histograms`, raw counts; db/store.py). It is independent
of the model, so RCSHR applies to any variant's files.

For each query and each of its top-K candidates: both histograms get `EPS` added to every bin
and are normalised to probabilities p (query) and q (candidate); the score is
    alpha * KL(p || q) + (1 - alpha) * descriptor distance,      KL(p || q) = sum p log(p / q),
and the top-K are re-sorted by it (ascending, ties keep the index order); ranks beyond K keep
their order and their descriptor distances. The returned distances of the first K ranks are the
scores. AutoPlace's code gives the formula (and EPS = 1e-5); there it applied only to its own
network's files.

bev-align (ours, not in the paper): re-ranking by the radar BEV F_R, matched with a tolerance for
translation and for the 180-degree turn. The global descriptor of a whole-frame BEV does not
tolerate the few metres by which a query and its database frame differ, while the radar BEV, once
aligned, holds more place information (issue 9, findings 64 and 71). Files that `build-db
--bev-maps` writes hold, per row, F_R average-pooled to `BEV_ALIGN_CELL` cells (dataset
`bev_maps`, float16 [N, C, g, g], g = 32 over the paper's +-51.2 m). For a query map Q and a
candidate map M, with s = `max_shift` cells:
    score = max over t in {0, 180 deg}, |dx|, |dy| <= s of cos(Q_t shifted by (dx, dy), M),
both maps cropped to the central (g - 2s) x (g - 2s) window that every shift keeps inside Q,
so each cosine compares equal areas. The top-K are re-sorted by it (descending, ties keep the
index order) and their distances become 1 - score; ranks beyond K are unchanged. K and s were
chosen on validation queries, by the mean R@1 of four trained crplace runs (benchmarks/
tune_rerank.py; issue 9, finding 79): `BEV_ALIGN_K`, `BEV_ALIGN_SHIFT`.
"""
from __future__ import annotations

import numpy as np

from . import DBError

RCS_BINS = 20
EPS = 1e-5
RERANKERS = ("none", "rcshr", "bev-align")
BEV_ALIGN_CELL = 3.2   # metres per cell of the stored radar BEV maps
BEV_ALIGN_K = 20       # candidates re-sorted (chosen on val, benchmarks/tune_rerank.py)
BEV_ALIGN_SHIFT = 1    # cells of translation tolerated (3.2 m)


def rcs_histogram(rcs, bins: int = RCS_BINS) -> np.ndarray:
    """[bins] float32 counts of the RCS values of one sample after min-max normalisation to [0, 1]
    (all values equal, or a single point: all in bin 0; no points: all zero)."""
    r = np.asarray(rcs, np.float64).reshape(-1)
    if len(r) == 0:
        return np.zeros(bins, np.float32)
    span = r.max() - r.min()
    x = (r - r.min()) / span if span > 0 else np.zeros_like(r)
    return np.histogram(x, bins=bins, range=(0.0, 1.0))[0].astype(np.float32)


def kl_divergence(p_counts: np.ndarray, q_counts: np.ndarray) -> np.ndarray:
    """KL(p || q) over the last axis of count histograms (broadcasting), after adding EPS and normalising."""
    p = np.asarray(p_counts, np.float64) + EPS
    q = np.asarray(q_counts, np.float64) + EPS
    p = p / p.sum(-1, keepdims=True)
    q = q / q.sum(-1, keepdims=True)
    return (p * np.log(p / q)).sum(-1)


def rerank_rcshr(query_hist: np.ndarray, map_hist, dist: np.ndarray, idx: np.ndarray, k: int, alpha: float):
    """(distances, indices) [Q, n] with the first `k` ranks of each query re-sorted by the RCSHR score.

    `map_hist`: the map's `rcs_histograms` (array or h5py dataset; only the retrieved rows are read).
    """
    from .retrieval import gather_rows

    if k < 1:
        raise DBError(f"--rerank-k must be >= 1, got {k}")
    if not 0.0 <= alpha <= 1.0:
        raise DBError(f"--rerank-alpha must be in [0, 1], got {alpha}")
    k = min(k, idx.shape[1])
    dist, idx = np.array(dist, np.float64), np.array(idx)
    got = gather_rows(map_hist, idx[:, :k])
    if got is None:
        return dist, idx
    block, pos, valid = got
    qh = np.asarray(query_hist)
    if qh.shape[-1] != block.shape[-1]:
        raise DBError(f"RCS histograms of {qh.shape[-1]} and {block.shape[-1]} bins cannot be compared")
    score = alpha * kl_divergence(qh[:, None, :], block[pos]) + (1.0 - alpha) * dist[:, :k]
    _resort(dist, idx, slice(None), score, valid)
    return dist, idx


def _resort(dist: np.ndarray, idx: np.ndarray, rows: slice, score: np.ndarray, valid: np.ndarray) -> None:
    """In place: the first K = score.shape[1] ranks of queries `rows` re-sorted by `score`
    (ascending, ties in index order, missing candidates last), their distances become the scores."""
    k = score.shape[1]
    score[~valid] = np.inf
    order = np.argsort(score, axis=1, kind="stable")
    dist[rows, :k] = np.take_along_axis(score, order, 1)
    idx[rows, :k] = np.take_along_axis(idx[rows, :k], order, 1)


def _unit(x: np.ndarray) -> np.ndarray:
    """Rows of x [n, ...] flattened and scaled to unit L2 norm (zero rows stay zero)."""
    f = x.reshape(len(x), -1).astype(np.float32)
    return f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)


def aligned_cosine(query_map: np.ndarray, cand_maps: np.ndarray, max_shift: int) -> np.ndarray:
    """[K] best cosine of the query map [C, g, g] with each candidate [K, C, g, g] over query shifts
    of up to `max_shift` cells in x and y and the 180-degree turn (see the module doc)."""
    q = np.asarray(query_map, np.float32)
    m = np.asarray(cand_maps, np.float32)
    s, g = int(max_shift), q.shape[-1]
    if q.ndim != 3 or m.ndim != 4 or m.shape[1:] != q.shape or q.shape[-2] != g:
        raise DBError(f"BEV maps of shapes {q.shape} and {m.shape[1:]} cannot be compared")
    if s < 0 or 2 * s >= g:
        raise DBError(f"--rerank-shift must be in [0, {(g - 1) // 2}] for {g}x{g} BEV maps, got {s}")
    w = g - 2 * s
    ref = _unit(m[:, :, s:s + w, s:s + w])
    views = [t[:, s + dy:s + dy + w, s + dx:s + dx + w] for t in (q, q[:, ::-1, ::-1])
             for dy in range(-s, s + 1) for dx in range(-s, s + 1)]
    return (ref @ _unit(np.stack(views)).T).max(axis=1)


RERANK_BLOCK = 64  # queries whose candidates' maps are read at once (bounds memory: <= 64 x K maps)


def rerank_bev(query_maps: np.ndarray, map_maps, dist: np.ndarray, idx: np.ndarray, k: int, max_shift: int):
    """(distances, indices) [Q, n] with the first `k` ranks of each query re-sorted by bev-align.

    `map_maps`: the map's `bev_maps` (array or h5py dataset; only the retrieved rows are read,
    `RERANK_BLOCK` queries at a time)."""
    from .retrieval import gather_rows

    if k < 1:
        raise DBError(f"--rerank-k must be >= 1, got {k}")
    k = min(k, idx.shape[1])
    dist, idx = np.array(dist, np.float64), np.array(idx)
    qm = np.asarray(query_maps)
    if qm.shape[1:] != tuple(map_maps.shape[1:]):
        raise DBError(f"BEV maps of shape {tuple(qm.shape[1:])} and {tuple(map_maps.shape[1:])} cannot be compared")
    for lo in range(0, len(idx), RERANK_BLOCK):
        rows = slice(lo, lo + RERANK_BLOCK)
        got = gather_rows(map_maps, idx[rows, :k])
        if got is None:
            continue
        block, pos, valid = got
        score = 1.0 - np.stack([aligned_cosine(qm[lo + i], block[pos[i]], max_shift)
                                for i in range(len(pos))]).astype(np.float64)
        _resort(dist, idx, rows, score, valid)
    return dist, idx
