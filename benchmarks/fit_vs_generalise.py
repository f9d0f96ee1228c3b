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

Two more splits of the val queries say where retrieval fails: "same-way" queries have a database
frame within 9 m driven in the same direction (|heading difference| < 45 degrees), "other-way"
ones only opposite or crossing passes; "passes>=2" / "passes=1" count the database scenes with a
frame within 9 m. `--misses` adds, per net, how far the top-1 of the missed queries lies
(<= 60 m: a near miss, > 60 m: another place). `--dataroot CITY` adds the non-learned thumbnail
baseline (crplace_cli/baselines.py, the tables' code) with the same splits, so a checkpoint's
weak and strong places can be read against it. Pass RUN/epochN.pt files (`crplace train
--save-every N`) to follow the splits across epochs.

    .venv/bin/python benchmarks/fit_vs_generalise.py CACHE RUN/epoch4.pt RUN/epoch8.pt crplace --dataroot CITY --misses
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


def heading(poses):
    """Yaw (radians) of each [x, y, z, qw, qx, qy, qz] pose."""
    import numpy as np

    from crplace_cli.nuscenes.geometry import quat_yaw

    return np.array([quat_yaw(p[3:7]) for p in poses])


def val_masks(meta, db_meta, anchor_xy, radius: float) -> dict:
    """The val queries' splits: conditions (as the tables count them: a rain + night query is in
    both), seen / unseen places, same-way / other-way database passes, database passes >= 2 / 1."""
    import numpy as np

    from crplace_cli.cache import COND_NIGHT, COND_RAIN
    from crplace_cli.train import pairwise_within

    c = meta["conditions"]
    rain, night = (c & COND_RAIN) > 0, (c & COND_NIGHT) > 0
    seen = seen_places(meta["xy"], anchor_xy, radius)
    near = pairwise_within(meta["xy"], db_meta["xy"], radius)
    q_yaw, db_yaw = heading(meta["poses"]), heading(db_meta["poses"])
    diff = [np.abs(np.angle(np.exp(1j * (db_yaw[j] - q_yaw[i])))) for i, j in enumerate(near)]
    same_way = np.array([bool((d < np.pi / 4).any()) for d in diff])
    scenes = np.asarray(db_meta["scene_names"], object)
    passes = np.array([len(set(scenes[j])) for j in near])
    return {"clear": ~rain & ~night, "rain": rain, "night": night, "seen": seen, "unseen": ~seen,
            "same-way": same_way, "other-way": ~same_way & (passes > 0), "passes>=2": passes >= 2, "passes=1": passes == 1}


def breakdown(hit, masks: dict) -> dict:
    """R@1 with its count on every non-empty split of the val queries."""
    out = {"val": {"n": len(hit), "r1": float(hit.mean())}}
    for part, m in masks.items():
        if m.any():
            out[f"val {part}"] = {"n": int(m.sum()), "r1": float(hit[m].mean())}
    return out


def miss_distances(top1_xy, q_xy, hit) -> dict:
    """How far the top-1 of the missed queries lies: near misses (<= 60 m) and other places."""
    import numpy as np

    d = np.linalg.norm(top1_xy - q_xy, axis=1)[~hit]
    return {"misses": int(len(d)), "<=60m": int((d <= 60).sum()), ">60m": int((d > 60).sum())}


def scores(model, cache, cfg, masks, db_tok, misses: bool = False) -> dict:
    """R@1 of the training queries and of the val queries, all and per split (`val_masks`), and
    with `misses` the val misses' distances."""
    import numpy as np
    import torch

    from crplace_cli.baselines import nearest
    from crplace_cli.train import encode_tokens, ranked_hits

    cpu = torch.device("cpu")
    db = encode_tokens(model, cache, db_tok, cpu, cfg.eval_batch_size)
    db_xy = cache.meta(db_tok)["xy"]
    out = {}
    for name in ("train", "val"):
        tok = cache.tokens(name)
        q_xy = cache.meta(tok)["xy"]
        q = encode_tokens(model, cache, tok, cpu, cfg.eval_batch_size)
        hit = ranked_hits(q, db, q_xy, db_xy, cfg.pos_radius, k=1)[:, 0]
        if name == "train":
            out["train"] = {"n": len(tok), "r1": float(hit.mean())}
            continue
        out.update(breakdown(hit, masks))
        if misses:
            top = nearest(np.asarray(q, np.float64), np.asarray(db, np.float64))
            out["_misses"] = miss_distances(db_xy[top], q_xy, hit)
    return out


def thumbnail_scores(dataroot, cache, db_tok, masks, radius: float) -> dict:
    """The thumbnail baseline (baselines.camera_descriptor, scored as baselines.top1_hits) on the
    same val split, each sample read from the dataset version its cache entry names."""
    import numpy as np

    from crplace_cli.baselines import camera_descriptor, nearest
    from crplace_cli.nuscenes.tables import open_dataset

    val = cache.tokens("val")
    datasets = {}

    def descriptor(t):
        v = str(cache._group(t).attrs.get("version", "")) or "v1.0-mini"
        if v not in datasets:
            datasets[v] = open_dataset(dataroot, v)
        return camera_descriptor(datasets[v], datasets[v].get("sample", t))

    db = np.stack([descriptor(t) for t in db_tok])
    q = np.stack([descriptor(t) for t in val])
    q_xy, db_xy = cache.meta(val)["xy"], cache.meta(db_tok)["xy"]
    top1_xy = db_xy[nearest(q, db)]  # once, for the hits (as top1_hits) and the misses
    hit = np.linalg.norm(q_xy - top1_xy, axis=1) <= radius
    return {**breakdown(hit, masks), "_misses": miss_distances(top1_xy, q_xy, hit)}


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
    ap.add_argument("nets", nargs="*", help="checkpoints or model names (untrained)")
    ap.add_argument("--preset", default="small", help="preset of the untrained networks")
    ap.add_argument("--dataroot", help="the city the cache was made from: adds the thumbnail baseline")
    ap.add_argument("--misses", action="store_true", help="also print how far the missed queries' top-1 lie")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    if not a.nets and not a.dataroot:
        ap.error("name a checkpoint or model, or --dataroot for the thumbnail baseline")
    import torch

    from crplace_cli.cache import SampleCache
    from crplace_cli.train import TrainConfig, TupleIndex, validation_database

    torch.set_num_threads(a.threads)
    cache = SampleCache(a.cache, keep_decoded=True)
    cfg = TrainConfig(preset=a.preset, anchors="train+database", cross_scene_positives=True)
    anchor_xy = TupleIndex.build(cache, cfg).query_xy  # the same for every net: geometry only
    db_tok = validation_database(cache, cfg)
    masks = val_masks(cache.meta(cache.tokens("val")), cache.meta(db_tok), anchor_xy, cfg.pos_radius)
    rows = []

    def show(r):
        if a.json:
            return
        cols = "  ".join(f"{k} {v['r1']:.3f} (n={v['n']})" for k, v in r.items() if not k.startswith("_") and k != "net")
        print(f"{r['net']}: R@1 {cols}", flush=True)
        if a.misses:
            m = r["_misses"]
            print(f"{r['net']}: val misses {m['misses']}: top-1 within 60 m {m['<=60m']}, farther {m['>60m']}", flush=True)

    if a.dataroot:
        rows.append({"net": "thumbnail (non-learned)", **thumbnail_scores(a.dataroot, cache, db_tok, masks, cfg.pos_radius)})
        show(rows[-1])
    for spec in a.nets:
        label, model = build(spec, a.preset)
        with torch.no_grad():
            rows.append({"net": label, **scores(model, cache, cfg, masks, db_tok, a.misses)})
        show(rows[-1])
    if a.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
