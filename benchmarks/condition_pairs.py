"""Which weather pairs can training learn from, and which does evaluation ask for?

    .venv/bin/python benchmarks/condition_pairs.py CACHE [--anchors train+database] [--same-scene-positives] [--json]

For the anchors `crplace train` builds (the demo's: training queries + database frames, positives
from other scenes only), counts the anchors of each condition (clear / rain / night) and the
conditions of their positives; then, for the val and test queries, the conditions of their
database positives (within 9 m) and the median distance to the nearest database frame (on the
demo city night queries lie ~2.5x farther from it than clear ones: harder for every sensor, radar
too). A condition pair that evaluation asks for (rain query, clear frame) but no training anchor
offers can only be learned from augmentation or from a sensor that the condition does not change.
No model is run.
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

NAMES = ("clear", "rain", "night")


def condition_name(flags: int) -> str:
    """The cache's condition bit flags as one word (night wins over rain)."""
    from crplace_cli.cache import COND_NIGHT, COND_RAIN

    return "night" if flags & COND_NIGHT else ("rain" if flags & COND_RAIN else "clear")


def condition_table(query_cond, positives, db_cond) -> dict:
    """{query condition: {"queries": n, "positives": {frame condition: count}}} over queries that
    have at least one positive (`positives[i]`: database indices of query i's positives)."""
    out = {n: {"queries": 0, "positives": Counter()} for n in NAMES}
    for qc, pos in zip(query_cond, positives):
        if len(pos) == 0:
            continue
        row = out[condition_name(int(qc))]
        row["queries"] += 1
        row["positives"].update(condition_name(int(c)) for c in db_cond[pos])
    return {k: {"queries": v["queries"], "positives": dict(v["positives"])} for k, v in out.items()}


def median_nearest(query_cond, query_xy, db_xy) -> dict:
    """{query condition: median metres from each query to its nearest database frame} (None where
    the condition has no query)."""
    import numpy as np

    from crplace_cli.baselines import nearest

    q, d = np.asarray(query_xy, float), np.asarray(db_xy, float)
    near = np.linalg.norm(q - d[nearest(q, d)], axis=1) if len(q) and len(d) else np.zeros(len(q))
    names = np.array([condition_name(int(c)) for c in query_cond])
    return {n: (float(np.median(near[names == n])) if (names == n).any() else None) for n in NAMES}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cache")
    ap.add_argument("--anchors", default="train+database", choices=["train", "train+database"])
    ap.add_argument("--same-scene-positives", action="store_true",
                    help="keep positives from the anchor's own scene (the demo drops them)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()

    from crplace_cli.cache import SampleCache
    from crplace_cli.train import TrainConfig, TupleIndex, pairwise_within

    cache = SampleCache(a.cache)
    cfg = TrainConfig(anchors=a.anchors, cross_scene_positives=not a.same_scene_positives)
    idx = TupleIndex.build(cache, cfg)
    db = cache.meta(idx.database)
    tables = {"training anchors": condition_table(cache.meta(idx.queries)["conditions"], idx.positives, db["conditions"])}
    for name in ("val", "test"):
        m = cache.meta(cache.tokens(name))
        tables[f"{name} queries"] = condition_table(m["conditions"], pairwise_within(m["xy"], db["xy"], cfg.pos_radius),
                                                    db["conditions"])
        for cond, metres in median_nearest(m["conditions"], m["xy"], db["xy"]).items():
            tables[f"{name} queries"][cond]["nearest_m"] = metres
    if a.json:
        print(json.dumps(tables))
        return
    print(f"{'set':18s} {'query':6s} {'n':>5s}  {'nearest db':>10s}  positives by condition")
    for name, t in tables.items():
        for cond in NAMES:
            row = t[cond]
            pos = ", ".join(f"{k} {v}" for k, v in sorted(row["positives"].items())) or "-"
            near = "-" if row.get("nearest_m") is None else f"{row['nearest_m']:.1f} m"
            print(f"{name:18s} {cond:6s} {row['queries']:5d}  {near:>10s}  {pos}")


if __name__ == "__main__":
    main()
