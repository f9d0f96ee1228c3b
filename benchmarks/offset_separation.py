"""How does a descriptor's distance grow with the spatial offset between two frames, against far pairs?

    .venv/bin/python benchmarks/offset_separation.py map.h5 queries.h5 [--thumbnail DATAROOT --version V] [--json]

Every (query, database frame) pair from different scenes is put in a bin of its planar offset
(0-2, 2-4, 4-6, 6-9, 9-18, 18-50 m; "far" is > 100 m). Per bin: the median descriptor distance
and the share of far pairs closer than that median — 0 means a frame at that offset beats every
far place, 0.5 means it is as alike as a random far place. A place-recognition descriptor must
keep that share low up to the 9 m positive radius. `--thumbnail` adds the non-learned camera
thumbnail baseline (crplace_cli/baselines.py) of the same frames, read from the dataset.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from db.store import load  # noqa: E402

BINS = ((0, 2), (2, 4), (4, 6), (6, 9), (9, 18), (18, 50))
FAR = 100.0


def separation(q_desc, db_desc, q_xy, db_xy, q_scene, db_scene) -> list[dict]:
    """Per offset bin (pairs from different scenes): n, median distance, share of far pairs closer."""
    sq_q, sq_d = (q_desc ** 2).sum(1), (db_desc ** 2).sum(1)
    dist = np.sqrt(np.maximum(sq_q[:, None] + sq_d[None] - 2 * q_desc @ db_desc.T, 0))
    geo = np.linalg.norm(q_xy[:, None] - db_xy[None], axis=2)
    other = np.asarray(q_scene)[:, None] != np.asarray(db_scene)[None]
    far = np.sort(dist[(geo > FAR) & other])
    rows = []
    for lo, hi in BINS:
        m = (geo >= lo) & (geo < hi) & other
        if not m.any():
            continue
        med = float(np.median(dist[m]))
        rows.append({"bin_m": [lo, hi], "pairs": int(m.sum()), "median": med,
                     "far_closer": float(np.searchsorted(far, med) / max(len(far), 1))})
    rows.append({"bin_m": [FAR, None], "pairs": int(len(far)), "median": float(np.median(far)) if len(far) else float("nan"),
                 "far_closer": 0.5})
    return rows


def thumbnails(dataroot: str, version: str, tokens) -> np.ndarray:
    from crplace_cli.baselines import camera_descriptor
    from crplace_cli.nuscenes.tables import open_dataset

    ds = open_dataset(dataroot, version)
    d = np.stack([camera_descriptor(ds, ds.get("sample", t)) for t in tokens])
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("database")
    ap.add_argument("queries")
    ap.add_argument("--thumbnail", metavar="DATAROOT", help="also the camera thumbnail baseline of the same frames")
    ap.add_argument("--version", default="v1.0-mini")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    db, q = load(a.database, yaw=False), load(a.queries, yaw=False)
    args = (q.poses[:, :2], db.poses[:, :2], q.scene_names, db.scene_names)
    out = {"learned": separation(q.descriptors.astype(np.float64), db.descriptors.astype(np.float64), *args)}
    if a.thumbnail:
        out["thumbnail"] = separation(thumbnails(a.thumbnail, a.version, list(q.sample_tokens)),
                                      thumbnails(a.thumbnail, a.version, list(db.sample_tokens)), *args)
    if a.json:
        print(json.dumps(out))
        return
    print(f"{len(q)} queries x {len(db)} database frames, pairs from different scenes")
    for name, rows in out.items():
        print(f"{name}:  offset      pairs   median distance   far pairs closer")
        for r in rows:
            lo, hi = r["bin_m"]
            label = f"{lo:g}-{hi:g} m" if hi is not None else f"> {lo:g} m"
            print(f"  {label:>12s} {r['pairs']:8d}   {r['median']:.3f}             {r['far_closer']:.3f}")


if __name__ == "__main__":
    main()
