"""Retrieval: top-k database entries per query, with positions, metric distances and heading.

`retrieve(map_set, index, query_descriptors, k)` -> `Matches` (arrays). `relative_heading`
turns two yaw signatures into the heading between the two scans, in numpy (db/ has no torch):
the twin of `models.estimate_yaw` (phase correlation over the sector axis); `yaw_fn` may be
passed in instead (e.g. the model's own estimator).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import DBError
from .index import search
from .metrics import planar_distances


@dataclass
class Matches:
    """Top-k results for Q queries (row r = query r)."""

    indices: np.ndarray          # [Q, k] database rows (-1 = none)
    distances: np.ndarray        # [Q, k] descriptor L2 distances
    metric: np.ndarray           # [Q, k] metres to the query (NaN when the query pose is unknown)
    heading: np.ndarray | None   # [Q, k] relative heading in degrees, or None without signatures


def is_approximate(factory: str) -> bool:
    """True when the index reports compressed-code distances (PQ, SQ, LSH, ...), not exact L2."""
    f = (factory or "").upper()
    return any(tag in f for tag in ("PQ", "SQ", "LSH", "RQ", "LSQ"))


def gather_rows(src, idx: np.ndarray):
    """(block, pos, valid) for the retrieved rows `idx` [Q, k] (-1 = none) of `src`, an array or an
    h5py dataset of which only those rows are read: `block[pos[i, j]]` is row `idx[i, j]`.
    None when nothing was retrieved."""
    valid = idx >= 0
    rows = np.unique(idx[valid])
    if len(rows) == 0:
        return None
    block = src[rows] if isinstance(src, np.ndarray) else read_rows(src, rows)
    return np.asarray(block), np.searchsorted(rows, np.where(valid, idx, rows[0])), valid


def read_rows(ds, rows: np.ndarray) -> np.ndarray:
    """Rows `rows` (sorted, unique) of an h5py dataset, one slice per run of consecutive rows: h5py's
    list indexing is 7-12x slower for scattered rows (benchmarks/bench_rerank.py)."""
    runs = np.split(rows, np.flatnonzero(np.diff(rows) != 1) + 1)
    return np.concatenate([ds[int(r[0]):int(r[-1]) + 1] for r in runs])


def rerank_exact(map_descriptors, query_descriptors: np.ndarray, dist: np.ndarray, idx: np.ndarray):
    """Exact L2 for the retrieved rows, re-sorted within each query's top-k.

    `map_descriptors`: an array or an h5py dataset (only the retrieved rows are read).
    """
    q = np.asarray(query_descriptors, np.float32)
    got = gather_rows(map_descriptors, idx)
    if got is None:
        return dist, idx
    block, pos, valid = got
    diff = block.astype(np.float32)[pos] - q[:, None, :]
    exact = np.sqrt((diff.astype(np.float64) ** 2).sum(-1)).astype(np.float32)
    exact[~valid] = np.inf
    order = np.argsort(exact, axis=1, kind="stable")
    return np.take_along_axis(exact, order, 1), np.take_along_axis(idx, order, 1)


HEADING_BLOCK = 32  # queries per relative_heading call in retrieve (bounds its memory)


def relative_heading(sig_q: np.ndarray, sig_m: np.ndarray) -> np.ndarray:
    """Heading of the query relative to the matched sample (degrees, in [-180, 180)).

    The numpy twin of `models.estimate_yaw` (same convention, checked by a test): signatures are
    [..., rings, S] polar maps with S sectors over 360 deg (broadcastable). Phase correlation
    over the sector axis: cross-power spectrum summed over rings, phase only with frequencies
    weaker than 1e-3 of the strongest damped, argmax with parabolic sub-sector refinement gives
    the shift s such that the query's map is the match's rolled by s sectors (its BEV content
    turned by +s * 360 / S, counter-clockwise, i.e. the ego turned clockwise), so the heading is
    -s * 360 / S.
    """
    a = np.asarray(sig_q, np.float64)
    b = np.asarray(sig_m, np.float64)
    if a.ndim < 2 or b.ndim < 2 or a.shape[-1] != b.shape[-1] or a.shape[-2] != b.shape[-2]:
        raise DBError(f"yaw signatures of shapes {a.shape} and {b.shape} are not [..., rings, sectors] alike")
    s = a.shape[-1]
    cross = (np.fft.fft(a, axis=-1) * np.conj(np.fft.fft(b, axis=-1))).sum(axis=-2)
    mag = np.abs(cross)
    floor = 1e-3 * mag.max(axis=-1, keepdims=True)
    cross = cross / np.maximum(np.maximum(mag, floor), 1e-30)
    corr = np.real(np.fft.ifft(cross, axis=-1))
    k = corr.argmax(axis=-1)[..., None]
    c0 = np.take_along_axis(corr, k, -1)
    cm = np.take_along_axis(corr, (k - 1) % s, -1)
    cp = np.take_along_axis(corr, (k + 1) % s, -1)
    denom = cm - 2.0 * c0 + cp
    safe = np.where(np.abs(denom) > 1e-12, denom, 1.0)
    delta = np.clip(np.where(np.abs(denom) > 1e-12, 0.5 * (cm - cp) / safe, 0.0), -0.5, 0.5)
    shift = (k + delta)[..., 0]
    psi = -shift * (360.0 / s)
    return (psi + 180.0) % 360.0 - 180.0


def retrieve(index, map_xy: np.ndarray, query_descriptors: np.ndarray, k: int, query_xy: np.ndarray | None = None,
             map_yaw: np.ndarray | None = None, query_yaw: np.ndarray | None = None, yaw_fn=None,
             params: dict | None = None, exact_rows=None, rerank=None, heading_ranks: int | None = None) -> Matches:
    """Search `index` and attach metric distances (query poses known) and headings (signatures).

    `heading_ranks`: headings of the first this many ranks only (the rest NaN); None: all k. A
    heading is a phase correlation over the whole signature, so a report that shows only the top-1
    heading of a k = 25 retrieval saves 24 of 25 of that work.

    `exact_rows`: the map's descriptors (array or h5py dataset) to replace approximate index
    distances with exact L2 (see `rerank_exact`). `rerank(dist, idx) -> (dist, idx)`: a query-time
    re-ranking applied last (e.g. RCSHR, db/rerank.py).
    """
    dist, idx = search(index, query_descriptors, k, params)
    if exact_rows is not None:
        dist, idx = rerank_exact(exact_rows, query_descriptors, dist, idx)
    if rerank is not None:
        dist, idx = rerank(dist, idx)
    q = len(idx)
    metric = np.full(idx.shape, np.nan)
    if query_xy is not None:
        qxy = np.asarray(query_xy, np.float64)
        if q:
            known = np.isfinite(qxy).all(axis=1)
            d = planar_distances(np.where(known[:, None], qxy, 0.0), map_xy, idx)
            metric = np.where(known[:, None] & (idx >= 0), d, np.nan)
    heading = None
    if map_yaw is not None and query_yaw is not None and q:
        # only the matched rows are read (map_yaw may be an h5py dataset of a large map)
        got = gather_rows(map_yaw, idx)
        if got is not None:
            block, pos, valid = got
            fn = yaw_fn or relative_heading
            qy = np.asarray(query_yaw)
            heading = np.full(idx.shape, np.nan)
            for j in range(idx.shape[1] if heading_ranks is None else min(heading_ranks, idx.shape[1])):
                rows = np.flatnonzero(valid[:, j])
                # in blocks of queries: a block's spectra are complex128 [rows, C x rings, S]
                # (285 demo queries of 768 x 60 would be ~0.2 GB per array, ~1 GB at the peak)
                for r in np.array_split(rows, -(-len(rows) // HEADING_BLOCK)) if len(rows) else ():
                    heading[r, j] = np.asarray(fn(qy[r], block[pos[r, j]]), np.float64)
    return Matches(indices=idx, distances=dist, metric=metric, heading=heading)


def matches_to_records(matches: Matches, query_tokens, map_tokens, map_xy, query_xy=None) -> list[dict]:
    """One JSON-ready dict per query: {query, query_x, query_y, matches: [{rank, token, ...}]}."""
    out = []
    map_xy = np.asarray(map_xy, np.float64)
    for r in range(len(matches.indices)):
        rec = {"query": str(query_tokens[r])}
        if query_xy is not None:
            x, y = (float(v) for v in np.asarray(query_xy)[r, :2])
            rec["query_x"] = x if np.isfinite(x) else None
            rec["query_y"] = y if np.isfinite(y) else None
        ms = []
        for j, i in enumerate(matches.indices[r]):
            if i < 0:
                continue
            md = matches.metric[r, j]
            hd = None if matches.heading is None else matches.heading[r, j]
            mx, my = map_xy[i, 0], map_xy[i, 1]
            ms.append({"rank": j + 1, "token": str(map_tokens[i]), "distance": float(matches.distances[r, j]),
                       "x": float(mx) if np.isfinite(mx) else None, "y": float(my) if np.isfinite(my) else None,
                       "metric_distance": float(md) if np.isfinite(md) else None,
                       "heading_deg": float(hd) if hd is not None and np.isfinite(hd) else None})
        rec["matches"] = ms
        out.append(rec)
    return out
