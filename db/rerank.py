"""RCSHR: re-ranking by radar cross-section histograms (AutoPlace, Cai et al., ICRA 2022).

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
"""
from __future__ import annotations

import numpy as np

from . import DBError

RCS_BINS = 20
EPS = 1e-5
RERANKERS = ("none", "rcshr")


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
    score[~valid] = np.inf
    order = np.argsort(score, axis=1, kind="stable")
    dist[:, :k] = np.take_along_axis(score, order, 1)
    idx[:, :k] = np.take_along_axis(idx[:, :k], order, 1)
    return dist, idx
