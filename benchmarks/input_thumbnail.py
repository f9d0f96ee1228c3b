"""Does the model's input hold what the camera baseline uses? The thumbnail NN on the frames and on the cache.

    python benchmarks/input_thumbnail.py CACHE [CACHE ...] --dataroot CITY [--set val] [--json]

The non-learned camera baseline (crplace_cli/baselines.py: 32x18 grayscale thumbnails of the six
cameras, each standardised, L2 nearest neighbour) reads the dataset's full frames. A model reads a
preprocess cache: at the small preset 64x192 images, either BEVFusion's bottom crop (which keeps
the bottom 55 % of a frame) or the whole frame (`--image-fit full`). This script scores the same
baseline on the query set of each CACHE's split (val by default: the test set steers nothing)
from the dataset's frames and from each cache's images, side by side: where the cache's figure is
far below the frames', the model cannot reach the baseline by appearance alone, whatever it learns.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from crplace_cli.baselines import cache_camera_descriptor, camera_descriptor, top1_hits  # noqa: E402
from crplace_cli.cache import SampleCache  # noqa: E402
from crplace_cli.nuscenes.tables import open_dataset  # noqa: E402


def r1(describe, db_tok, q_tok, db_xy, q_xy) -> tuple[float, int]:
    """(R@1, hits) of the descriptor function `describe(token)` on these queries."""
    db = np.stack([describe(t) for t in db_tok])
    q = np.stack([describe(t) for t in q_tok])
    hit = top1_hits(q, q_xy, db, db_xy)
    return float(hit.mean()), int(hit.sum())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("caches", nargs="+", help="preprocess caches of the same dataset (e.g. crop and full fit)")
    ap.add_argument("--dataroot", required=True, help="the dataset the caches were made from")
    ap.add_argument("--version", help="dataset version (default: the first CACHE's first)")
    ap.add_argument("--set", dest="query_set", default="val")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)

    rows = []
    first = None
    for path in a.caches:
        with SampleCache(path) as cache:
            db_tok, q_tok = cache.tokens("database"), cache.tokens(a.query_set)
            db_xy, q_xy = cache.meta(db_tok)["xy"], cache.meta(q_tok)["xy"]
            if first is None:
                first = (db_tok, q_tok)
                ds = open_dataset(a.dataroot, a.version or json.loads(cache.attrs["versions"])[0])
                val, hits = r1(lambda t: camera_descriptor(ds, ds.get("sample", t)), db_tok, q_tok, db_xy, q_xy)
                rows.append({"input": f"dataset frames ({a.dataroot})", "fit": "-", "r1": val, "hits": hits})
            elif (db_tok, q_tok) != first:
                sys.exit(f"{path}: another split than {a.caches[0]}'s; the caches must come from the same dataset")
            val, hits = r1(lambda t: cache_camera_descriptor(cache, t), db_tok, q_tok, db_xy, q_xy)
            rows.append({"input": f"cache images ({path}, {cache.image_size[0]}x{cache.image_size[1]})",
                         "fit": cache.image_fit, "r1": val, "hits": hits})
    n = len(first[1])
    if a.json:
        print(json.dumps({"set": a.query_set, "queries": n, "rows": rows}, indent=1))
        return 0
    print(f"thumbnail NN, {a.query_set} queries ({n}, one query = {100 / n:.1f} points), R@1:")
    for r in rows:
        print(f"  {100 * r['r1']:5.1f}  ({r['hits']}/{n})  {r['input']}  fit {r['fit']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
