"""How many queries can be matched facing the same way, and who finds the others?

    python benchmarks/heading_split.py CACHE [RUN/epochN.pt ...] [--queries val] [--json]

For every query of the set: does it have a database positive (within 9 m, as the metrics) that
faces the same way (heading within 45 degrees), one that faces the other way (more than 135), or
only positives seen from another direction? Then val R@1 of the thumbnail baseline (on the cache's
own images) and of each checkpoint, over all queries, those with a same-heading positive and the
rest. A descriptor that knows its cameras' order (the thumbnail) can only match the first kind;
the paper's polar DFT is built to match the others too.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

RADIUS, SAME, OPPOSITE = 9.0, 45.0, 135.0


def heading_groups(q_xy, q_yaw, db_xy, db_yaw, radius: float = RADIUS) -> dict:
    """Boolean [Q] arrays: `same` (a positive within `SAME` degrees), `opposite` (one beyond
    `OPPOSITE`), `positive` (any positive)."""
    from crplace_cli.train import heading_difference

    pos = np.linalg.norm(np.asarray(q_xy)[:, None] - np.asarray(db_xy)[None], axis=2) <= radius
    turn = heading_difference(np.asarray(q_yaw)[:, None], np.asarray(db_yaw)[None])
    return {"positive": pos.any(1), "same": (pos & (turn <= SAME)).any(1), "opposite": (pos & (turn > OPPOSITE)).any(1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cache")
    ap.add_argument("checkpoints", nargs="*")
    ap.add_argument("--queries", dest="query_set", default="val", help="query set of the split (default val: the test set steers nothing)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    import torch

    import models
    from crplace_cli.baselines import cache_camera_descriptor, top1_hits
    from crplace_cli.cache import Needs, SampleCache
    from crplace_cli.encode import encode_batch
    from crplace_cli.train import pose_yaws

    torch.set_num_threads(a.threads)
    cpu = torch.device("cpu")
    cache = SampleCache(a.cache)
    db_tok, q_tok = cache.tokens("database"), cache.tokens(a.query_set)
    dm, qm = cache.meta(db_tok), cache.meta(q_tok)
    g = heading_groups(qm["xy"], pose_yaws(qm["poses"]), dm["xy"], pose_yaws(dm["poses"]))
    counts = {"queries": len(q_tok), **{k: int(v.sum()) for k, v in g.items()}, "no_same_heading": int((g["positive"] & ~g["same"]).sum())}

    def split(hit):
        return {"all": float(hit.mean()), "same": float(hit[g["same"]].mean()) if g["same"].any() else None,
                "other": float(hit[~g["same"]].mean()) if (~g["same"]).any() else None}

    def thumbs(tokens):
        return np.stack([cache_camera_descriptor(cache, t) for t in tokens]).astype(np.float32)

    rows = {"thumbnail": split(top1_hits(thumbs(q_tok), qm["xy"], thumbs(db_tok), dm["xy"]))}
    for ck in a.checkpoints:
        net = models.load_checkpoint(ck, map_location="cpu").eval()
        needs = Needs.of(net)

        def describe(tokens):
            return np.concatenate([encode_batch(net, cache.batch(tokens[i:i + 16], needs=needs), cpu)[0]
                                   for i in range(0, len(tokens), 16)])

        rows[ck] = split(top1_hits(describe(q_tok), qm["xy"], describe(db_tok), dm["xy"]))
    if a.json:
        print(json.dumps({"cache": a.cache, "set": a.query_set, "counts": counts, "r1": rows}))
        return 0
    print(f"{a.query_set} queries of {a.cache}: {counts['queries']}; with a positive facing the same way (<= {SAME:g} deg): "
          f"{counts['same']}, the other way (> {OPPOSITE:g} deg): {counts['opposite']}, none facing the same way: {counts['no_same_heading']}")
    fmt = lambda v: "  -  " if v is None else f"{v:.3f}"
    print(f"  R@1   all   same  other")
    for k, r in rows.items():
        print(f"      {fmt(r['all'])} {fmt(r['same'])} {fmt(r['other'])}  {k}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
