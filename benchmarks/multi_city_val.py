"""Val R@1 of checkpoints on several cities at once: more queries than one city's val set holds.

    python benchmarks/multi_city_val.py CKPT [CKPT ...] --cache MAIN --cache EXTRA1 [--cache ...]
                                        [--queries val] [--thumbnail] [--random-cnn] [--threads 1] [--json]
                                        [--join CKPT_B --join-weight W [--join-weight W2 ...]]
                                        [--whiten K [--whiten-shrink A]]

One city's val set holds ~71 queries (the demo city), so two runs' val R@1 differ by 8 points
within the binomial noise (issue 9, finding 113: the same checkpoints ranked differently on the
main city and over 4 cities). Each checkpoint is validated as `crplace train` validates (exact L2,
a hit within 9 m, against the whole database) on each cache's `--queries` set, and the hits are
pooled: R@1 over all queries of all caches, with its binomial standard error. The extra
cities of `reproduce_tables.py --extra-cities` (their train and database samples are training
anchors, their val queries never are) are the caches to pass. `--thumbnail` adds the non-learned
camera thumbnail read from each cache's own frames (`baselines.cache_camera_descriptor`; the
tables' thumbnail reads the dataset's full-size JPEGs, so the two differ a little).
`--join CKPT_B` scores each checkpoint's descriptor joined with CKPT_B's, [d_A, w d_B] /
sqrt(1 + w^2) for each `--join-weight` w (late fusion of two separately trained models, e.g. a
camera-only and a radar-only one; issue 9, finding 115); the model option `stream_join` is the
same join trained as one network. `--whiten K` also scores each descriptor after PCA-whitening to
K dimensions fitted on that cache's own database descriptors (map data only, as `build-db` could;
models.descriptor.fit_whitening, shrink A): trained descriptors hold most of their variance in a few
directions (issue 9, finding 123).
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


def join(a: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
    """[a, w b] / sqrt(1 + w^2): models.descriptor.join_descriptors on arrays."""
    import torch

    from models.descriptor import join_descriptors

    return join_descriptors(torch.from_numpy(a), torch.from_numpy(b), w).numpy()


def whitened(db: np.ndarray, q: np.ndarray, dims: int, shrink: float) -> tuple[np.ndarray, np.ndarray]:
    """(database, queries) after PCA-whitening fitted on the database alone."""
    import torch

    from models.descriptor import apply_whitening, fit_whitening

    mean, proj = fit_whitening(torch.from_numpy(db), dims, shrink)
    return tuple(apply_whitening(torch.from_numpy(x), mean, proj).numpy() for x in (db, q))


def checkpoint_hits(model, cache, queries: str, radius: float = 9.0, other=None, weights=(1.0,),
                    whiten: tuple | None = None) -> list[tuple[int, int]]:
    """[(top-1 hits, queries)] of `model` on one cache, as training's validation ranks; with
    `other` (a second model) one entry per weight w, of the joined descriptors; with `whiten`
    (dims, shrink) each entry followed by the same descriptors whitened (`whitened`)."""
    import torch

    from crplace_cli.train import TrainConfig, encode_tokens, ranked_hits

    cfg = TrainConfig()
    db_tok, q_tok = cache.tokens("database"), cache.tokens(queries)
    dev = torch.device("cpu")

    def encode(m):
        return (encode_tokens(m, cache, db_tok, dev, cfg.eval_batch_size, cfg.amp),
                encode_tokens(m, cache, q_tok, dev, cfg.eval_batch_size, cfg.amp))

    db, q = encode(model)
    pairs = [(db, q)]
    if other is not None:
        db_b, q_b = encode(other)
        pairs = [(join(db, db_b, w), join(q, q_b, w)) for w in weights]
    if whiten is not None:
        pairs = [p for dd, qq in pairs for p in ((dd, qq), whitened(dd, qq, *whiten))]
    xy_q, xy_db = cache.meta(q_tok)["xy"], cache.meta(db_tok)["xy"]
    return [(int(ranked_hits(qq, dd, xy_q, xy_db, radius, k=1)[:, 0].sum()), len(q_tok)) for dd, qq in pairs]


def baseline_hits(cache, queries: str, name: str = "thumbnail", radius: float = 9.0) -> tuple[int, int]:
    """(top-1 hits, queries) of a non-learned baseline on the cache's own frames: "thumbnail" or
    "random-cnn" (baselines.cache_camera_descriptor / cache_random_cnn_descriptor)."""
    from crplace_cli import baselines

    fn = {"thumbnail": baselines.cache_camera_descriptor, "random-cnn": baselines.cache_random_cnn_descriptor}[name]
    db_tok, q_tok = cache.tokens("database"), cache.tokens(queries)
    db = np.stack([fn(cache, t) for t in db_tok])
    q = np.stack([fn(cache, t) for t in q_tok])
    return int(baselines.top1_hits(q, cache.meta(q_tok)["xy"], db, cache.meta(db_tok)["xy"], radius).sum()), len(q_tok)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", nargs="*", help="RUN/best.pt files (none with --thumbnail / --random-cnn: the baselines only)")
    ap.add_argument("--cache", action="append", required=True, help="a preprocess cache (repeat for each city)")
    ap.add_argument("--queries", default="val", choices=["val", "train", "database"])
    ap.add_argument("--thumbnail", action="store_true", help="also the non-learned camera thumbnail")
    ap.add_argument("--random-cnn", action="store_true", help="also the non-learned random-cnn baseline (on the cache's frames)")
    ap.add_argument("--join", metavar="CKPT_B", help="join each checkpoint's descriptor with this model's")
    ap.add_argument("--join-weight", type=float, action="append", metavar="W",
                    help="weight of CKPT_B's part (repeat for several; default 1)")
    ap.add_argument("--whiten", type=int, metavar="K", help="also score each descriptor PCA-whitened to K dimensions on its cache's database")
    ap.add_argument("--whiten-shrink", type=float, default=1.0, metavar="A",
                    help="whitening divides by sqrt(variance + A x the mean variance) (0: full whitening; default 1)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.join_weight and not a.join:
        ap.error("--join-weight needs --join")
    if a.whiten is not None and a.whiten < 1:
        ap.error("--whiten needs K >= 1 dimensions")
    if a.whiten_shrink < 0 or not math.isfinite(a.whiten_shrink):
        ap.error("--whiten-shrink must be a finite number >= 0")
    whiten = (a.whiten, a.whiten_shrink) if a.whiten is not None else None
    import torch

    import models
    from crplace_cli.cache import SampleCache

    torch.set_num_threads(a.threads)
    caches = [SampleCache(c) for c in a.cache]
    rows = []
    runs = [(b, None) for b, on in (("thumbnail", a.thumbnail), ("random-cnn", a.random_cnn)) if on]
    runs += [(ck, ck) for ck in a.checkpoints]
    weights = a.join_weight or [1.0]
    other = models.load_checkpoint(a.join, map_location="cpu").eval() if a.join else None
    for name, ck in runs:
        if ck is None:
            results = [(name, [baseline_hits(c, a.queries, name) for c in caches])]
        else:
            model = models.load_checkpoint(ck, map_location="cpu").eval()
            per_cache = [checkpoint_hits(model, c, a.queries, other=other, weights=weights, whiten=whiten) for c in caches]
            names = [f"{name} + {w:g} x {a.join}" for w in weights] if other is not None else [name]
            if whiten is not None:
                names = [n for nm in names for n in (nm, f"{nm} whitened to {a.whiten} (shrink {a.whiten_shrink:g})")]
            results = [(nm, [pc[i] for pc in per_cache]) for i, nm in enumerate(names)]
        for nm, per in results:
            rows.append({"name": nm, "per_cache": [{"cache": p, "hits": h, "queries": n} for p, (h, n) in zip(a.cache, per)],
                         **pooled(per)})
            if not a.json:
                cells = "  ".join(f"{h / n:.3f}" for h, n in per)
                r = rows[-1]
                print(f"{nm}: {cells}  pooled {r['r1']:.3f} +- {r['stderr']:.3f} ({r['queries']} queries)", flush=True)
    if a.json:
        print(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
