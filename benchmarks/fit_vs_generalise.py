"""Does training fit its own queries while it loses the val queries? R@1 on both, side by side.

    .venv/bin/python benchmarks/fit_vs_generalise.py CACHE CKPT_OR_MODEL... [--threads 1] [--json]

Each argument after the cache is a checkpoint (`RUN/best.pt`, `RUN/last.pt`) or a model name
(`crplace`, `vdisco`, ...: the untrained network, seed 0, preset small, as `crplace train`
builds it). For each, the training queries and the val queries are encoded, with the database,
and scored as `crplace train` validates (exact L2, a hit within the 9 m radius), the val queries
also by condition (as the tables count them: a rain + night query is in both) and by place: "seen" val queries lie within 9 m of a training anchor (the
demo's anchors: training queries + database frames with a positive in another scene), "unseen"
ones do not. Training rises while val falls: the network memorises its anchors (more data
or invariance is the lever); both fall: the loss or its positives teach the wrong thing.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def seen_places(query_xy, anchor_xy, radius: float):
    """Boolean [N]: query i lies within `radius` of some anchor (a place training saw)."""
    import numpy as np

    from crplace_cli.train import pairwise_within

    return np.array([len(p) > 0 for p in pairwise_within(query_xy, anchor_xy, radius)], bool)


def scores(model, cache, cfg, anchor_xy) -> dict:
    """R@1 of the training queries and of the val queries (all; clear / rain / night with the
    masks of db.metrics / baselines.by_condition, so a rain + night query is in both; at places
    within pos_radius of `anchor_xy` and elsewhere), with their counts."""
    import torch

    from crplace_cli.cache import COND_NIGHT, COND_RAIN
    from crplace_cli.train import encode_tokens, ranked_hits, validation_database

    cpu = torch.device("cpu")
    db_tok = validation_database(cache, cfg)
    db = encode_tokens(model, cache, db_tok, cpu, cfg.eval_batch_size)
    db_xy = cache.meta(db_tok)["xy"]
    out = {}
    for name in ("train", "val"):
        tok = cache.tokens(name)
        meta = cache.meta(tok)
        q = encode_tokens(model, cache, tok, cpu, cfg.eval_batch_size)
        hit = ranked_hits(q, db, meta["xy"], db_xy, cfg.pos_radius, k=1)[:, 0]
        out[name] = {"n": len(tok), "r1": float(hit.mean())}
        if name == "val":
            c = meta["conditions"]
            rain, night = (c & COND_RAIN) > 0, (c & COND_NIGHT) > 0
            seen = seen_places(meta["xy"], anchor_xy, cfg.pos_radius)
            masks = {"clear": ~rain & ~night, "rain": rain, "night": night, "seen": seen, "unseen": ~seen}
            for part, m in masks.items():
                if m.any():
                    out[f"val {part}"] = {"n": int(m.sum()), "r1": float(hit[m].mean())}
    return out


def build(spec: str, preset: str):
    """(label, model in eval mode) from a checkpoint path or a model name."""
    import torch

    import models

    if Path(spec).is_file():
        return spec, models.load_checkpoint(spec).eval()
    torch.manual_seed(0)
    return f"{spec} (untrained)", models.build_model(spec, preset).eval()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cache")
    ap.add_argument("nets", nargs="+", help="checkpoints or model names (untrained)")
    ap.add_argument("--preset", default="small", help="preset of the untrained networks")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    import torch

    from crplace_cli.cache import SampleCache
    from crplace_cli.train import TrainConfig, TupleIndex

    torch.set_num_threads(a.threads)
    cache = SampleCache(a.cache, keep_decoded=True)
    cfg = TrainConfig(preset=a.preset, anchors="train+database", cross_scene_positives=True)
    anchor_xy = TupleIndex.build(cache, cfg).query_xy  # the same for every net: geometry only
    rows = []
    for spec in a.nets:
        label, model = build(spec, a.preset)
        with torch.no_grad():
            rows.append({"net": label, **scores(model, cache, cfg, anchor_xy)})
        if not a.json:
            r = rows[-1]
            cols = "  ".join(f"{k} {v['r1']:.3f} (n={v['n']})" for k, v in r.items() if k != "net")
            print(f"{label}: R@1 {cols}", flush=True)
    if a.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
