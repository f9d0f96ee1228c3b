"""Val R@1 of checkpoints on several cities at once: more queries than one city's val set holds.

    python benchmarks/multi_city_val.py CKPT [CKPT ...] --cache MAIN --cache EXTRA1 [--cache ...]
                                        [--queries val] [--thumbnail] [--threads 1] [--json]

One city's val set holds ~71 queries (the demo city), so two runs' val R@1 differ by 8 points
within the binomial noise (issue 9, finding 113: the same checkpoints ranked differently on the
main city and over 4 cities). Each checkpoint is validated as `crplace train` validates (exact L2,
a hit within 9 m, against the whole database) on each cache's `--queries` set, and the hits are
pooled: R@1 over all queries of all caches, with its binomial standard error. The extra
cities of `reproduce_tables.py --extra-cities` (their train and database samples are training
anchors, their val queries never are) are the caches to pass. `--thumbnail` adds the non-learned
camera thumbnail read from each cache's own frames (`baselines.cache_camera_descriptor`; the
tables' thumbnail reads the dataset's full-size JPEGs, so the two differ a little).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def pooled(per_cache: list[tuple[int, int]]) -> dict:
    """(hits, queries) per cache -> pooled R@1 over all queries and its binomial standard error."""
    hits, n = sum(h for h, _ in per_cache), sum(q for _, q in per_cache)
    r = hits / n if n else float("nan")
    return {"r1": r, "queries": n, "stderr": math.sqrt(r * (1 - r) / n) if n else float("nan")}


def checkpoint_hits(model, cache, queries: str, radius: float = 9.0) -> tuple[int, int]:
    """(top-1 hits, queries) of `model` on one cache, as training's validation ranks."""
    import torch

    from crplace_cli.train import TrainConfig, encode_tokens, ranked_hits

    cfg = TrainConfig()
    db_tok, q_tok = cache.tokens("database"), cache.tokens(queries)
    dev = torch.device("cpu")
    db = encode_tokens(model, cache, db_tok, dev, cfg.eval_batch_size, cfg.amp)
    q = encode_tokens(model, cache, q_tok, dev, cfg.eval_batch_size, cfg.amp)
    return int(ranked_hits(q, db, cache.meta(q_tok)["xy"], cache.meta(db_tok)["xy"], radius, k=1)[:, 0].sum()), len(q_tok)


def thumbnail_hits(cache, queries: str, radius: float = 9.0) -> tuple[int, int]:
    from crplace_cli.baselines import cache_camera_descriptor, top1_hits

    db_tok, q_tok = cache.tokens("database"), cache.tokens(queries)
    db = np.stack([cache_camera_descriptor(cache, t) for t in db_tok])
    q = np.stack([cache_camera_descriptor(cache, t) for t in q_tok])
    return int(top1_hits(q, cache.meta(q_tok)["xy"], db, cache.meta(db_tok)["xy"], radius).sum()), len(q_tok)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", nargs="*", help="RUN/best.pt files (none with --thumbnail: the baseline only)")
    ap.add_argument("--cache", action="append", required=True, help="a preprocess cache (repeat for each city)")
    ap.add_argument("--queries", default="val", choices=["val", "train", "database"])
    ap.add_argument("--thumbnail", action="store_true", help="also the non-learned camera thumbnail")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    import torch

    import models
    from crplace_cli.cache import SampleCache

    torch.set_num_threads(a.threads)
    caches = [SampleCache(c) for c in a.cache]
    rows = []
    runs = [("thumbnail", None)] if a.thumbnail else []
    runs += [(ck, ck) for ck in a.checkpoints]
    for name, ck in runs:
        if ck is None:
            per = [thumbnail_hits(c, a.queries) for c in caches]
        else:
            model = models.load_checkpoint(ck, map_location="cpu").eval()
            per = [checkpoint_hits(model, c, a.queries) for c in caches]
        rows.append({"name": name, "per_cache": [{"cache": p, "hits": h, "queries": n} for p, (h, n) in zip(a.cache, per)],
                     **pooled(per)})
        if not a.json:
            cells = "  ".join(f"{h / n:.3f}" for h, n in per)
            r = rows[-1]
            print(f"{name}: {cells}  pooled {r['r1']:.3f} +- {r['stderr']:.3f} ({r['queries']} queries)", flush=True)
    if a.json:
        print(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
