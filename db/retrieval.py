"""Retrieval: top-k database entries per query, with positions, metric distances and heading.

`retrieve(map_set, index, query_descriptors, k)` -> `Matches` (arrays). `relative_heading`
turns two yaw signatures into the rotation between the two scans, in numpy (db/ has no torch),
by circular cross-correlation over the last axis (sectors spanning 360 deg); `yaw_fn` may be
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


def top_k(index, query_descriptors: np.ndarray, k: int, params: dict | None = None):
    return search(index, query_descriptors, k, params)


def relative_heading(sig_q: np.ndarray, sig_m: np.ndarray) -> np.ndarray:
    """Yaw (degrees, in (-180, 180]) of the query scan relative to the matched one.

    Signatures are [..., S] with the last axis sampled over 360 deg of azimuth (leading axes,
    e.g. rings or channels, are summed over). The answer is the circular shift s maximising
    sum_i q[..., i] m[..., i - s] (phase correlation, normalised cross-power spectrum), so a
    query equal to the match rolled by +s sectors gives +s * 360 / S.
    Broadcasts over a shared leading batch axis: sig_q [B, ...], sig_m [B, ...] -> [B].
    """
    a = np.asarray(sig_q)
    b = np.asarray(sig_m)
    if a.shape != b.shape:
        raise DBError(f"yaw signatures of shapes {a.shape} and {b.shape} differ")
    s = a.shape[-1]
    fa = np.fft.fft(a, axis=-1)
    fb = np.fft.fft(b, axis=-1)
    cross = fa * np.conj(fb)
    mag = np.abs(cross)
    cross = np.where(mag > 1e-12, cross / np.where(mag > 1e-12, mag, 1), 0)
    if a.ndim > 2:
        # sum the normalised spectra over every axis except the leading batch axis and sectors
        axes = tuple(range(1, a.ndim - 1))
        cross = cross.sum(axis=axes)
    corr = np.real(np.fft.ifft(cross, axis=-1))
    shift = np.argmax(corr, axis=-1)
    deg = shift * (360.0 / s)
    deg = np.where(deg > 180.0, deg - 360.0, deg)
    return deg


def retrieve(index, map_xy: np.ndarray, query_descriptors: np.ndarray, k: int, query_xy: np.ndarray | None = None,
             map_yaw: np.ndarray | None = None, query_yaw: np.ndarray | None = None, yaw_fn=None,
             params: dict | None = None) -> Matches:
    """Search `index` and attach metric distances (query poses known) and headings (signatures)."""
    dist, idx = top_k(index, query_descriptors, k, params)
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
        fn = yaw_fn or relative_heading
        heading = np.full(idx.shape, np.nan)
        for j in range(idx.shape[1]):
            ok = idx[:, j] >= 0
            if ok.any():
                rows = idx[ok, j]
                heading[ok, j] = np.asarray(fn(np.asarray(query_yaw)[ok], np.asarray(map_yaw)[rows]), np.float64)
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
