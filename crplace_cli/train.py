"""Training: the paper's recipe (§IV-B, DESIGN §7) and a cheaper in-batch mode for CPU budgets.

Paper recipe (`mining="cached"`): triplet margin loss on Euclidean distance, margin 0.1; per
training query the best (closest in descriptor space) database positive within 9 m and the
k = 10 hardest database negatives beyond 18 m, mined from descriptors cached at the start of each
epoch (as NetVLAD/AutoPlace do, from a random pool of negatives per query); batch 4 tuples; SGD
lr 0.001, momentum 0.9, weight decay 0.001, lr x 0.5 every 5 epochs; BEVDepth depth loss
(weight 3) when the cache holds LiDAR depth. After each epoch: validation Recall@1/5/10 (val
queries against the database); `best.pt` keeps the best epoch.

In-batch mode (`mining="inbatch"`): each step takes B queries and one random positive each; a
query's negatives are the other tuples' samples beyond 18 m, the k hardest of them in the batch.
No per-epoch database encoding, so it is much cheaper; the paper did not use it. Random batches
rarely hold look-alike places, so their negatives are easy; `mining="grouped"` fills each batch
with anchors whose positives looked alike at the last validation (its database descriptors, kept
in last.pt) but lie beyond 18 m of each other, so the in-batch negatives are hard, at the same step
cost (the first epoch, before any validation, is random).

Small datasets (the synthetic demo): the AutoPlace split's training queries lie within 1 m of a
database frame, often of the same drive, so their positives are near-duplicates and a model
memorises them without learning to match across runs. `anchors="train+database"` also uses the
database frames as anchors and `cross_scene_positives` keeps only positives from other scenes;
both are off in the paper recipe.

Determinism: every epoch draws its own RNG from (seed, epoch), so `--resume` from the last
finished epoch gives the same weights as an uninterrupted run.
Distributed: under `torchrun` (WORLD_SIZE > 1) it trains with DistributedDataParallel; each rank
takes a disjoint slice of the epoch's queries.
"""
from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .augment import Augment, augment_batch
from .errors import CRPlaceError


@dataclass
class TrainConfig:
    model: str = "crplace"
    preset: str = "small"
    overrides: dict = field(default_factory=dict)
    epochs: int = 10
    batch_size: int = 4            # tuples per step (paper: 4)
    lr: float = 1e-3
    momentum: float = 0.9
    weight_decay: float = 1e-3
    lr_step: int = 5
    lr_gamma: float = 0.5
    margin: float = 0.1
    loss: str = "triplet"          # "triplet" (paper eq. 7) | "infonce" (softmax over the negatives; not the paper)
    temperature: float = 0.05      # InfoNCE temperature on the cosine of unit descriptors
    negatives: int = 10            # k
    pos_radius: float = 9.0
    neg_radius: float = 18.0
    mining: str = "cached"         # "cached" (paper) | "inbatch" | "grouped" (inbatch, hard batches)
    negative_pool: int = 1000      # random negatives scored per query in cached mining
    max_queries: int | None = None  # cap on training queries per epoch (None: all)
    anchors: str = "train"         # "train" (paper) | "train+database": database frames as extra anchors
    cross_scene_positives: bool = False  # positives only from other scenes (runs) than the anchor
    positive_heading: float | None = None  # positives only within this heading difference (degrees); None: any (paper)
    depth_loss: bool = True        # use LiDAR depth supervision when the cache has it
    stream_loss: float = 0.0       # weight of the same tuple loss on F_C's and F_R's own descriptors (0: the paper's; fusion models)
    seed: int = 0
    device: str = "auto"
    amp: bool = True               # bf16 mixed precision on CUDA and on CPUs with native bf16 (_autocast)
    eval_batch_size: int = 16
    optimizer: str = "sgd"         # "sgd" (paper) | "adamw"
    warmup_steps: int = 0          # linear lr warm-up over the first optimiser steps
    backbone_lr_scale: float = 1.0  # the image backbone's lr = lr x this (1: the paper's single lr)
    augment: dict = field(default_factory=dict)  # crplace_cli.augment.Augment fields; {} = none (paper)
    # loading, memory and validation cost (issue 10 / 14); the defaults are the paper's recipe
    loader_workers: int | None = None  # sample-decoding processes (None: loader.default_workers())
    in_memory: bool = False        # keep decoded samples in memory for reuse
    in_memory_gb: float = 2.0      # cap of what in_memory keeps, all caches together (GiB; beyond it: decode again)
    chunk: int | None = None       # GradCache chunk in samples (None: gradcache.default_chunk)
    checkpointing: str | None = None   # activation checkpointing: None | "backbone" | "all"
    val_every: int = 1             # validate every N epochs (and after the last); 0: never (best.pt = last epoch)
    val_initial: bool = False      # also validate the untrained model (epoch 0 of metrics.csv; never best.pt)
    save_every: int = 0            # also keep RUN/epochN.pt every N epochs (0: only last.pt / best.pt)
    val_database: int | None = None    # validate against a fixed subset of the database (None: all)
    extra_anchors: list = field(default_factory=list)  # other caches whose train + database samples are extra anchors
    main_share: float | None = None    # with extra_anchors: fraction of each epoch's anchors from the main cache (None: as drawn)
    # staged training (not in the paper, which trains end to end): start_from()
    init: dict = field(default_factory=dict)   # {module: checkpoint}: these parts start from another run's weights
    freeze: list = field(default_factory=list)  # modules that keep their weights and BatchNorm statistics


# --------------------------------------------------------------------------- geometry of tuples


def pairwise_within(a_xy: np.ndarray, b_xy: np.ndarray, radius: float, chunk: int = 2048) -> list[np.ndarray]:
    """For each row of `a_xy`, the indices of `b_xy` within `radius` metres (<=), ascending."""
    out = []
    r2 = radius * radius
    for s in range(0, len(a_xy), chunk):
        d2 = ((a_xy[s:s + chunk, None, :] - b_xy[None, :, :]) ** 2).sum(-1)
        out.extend(np.flatnonzero(row <= r2) for row in d2)
    return out


def pose_yaws(poses: np.ndarray) -> np.ndarray:
    """Headings (degrees) of [N, 7] poses (x, y, z, qw, qx, qy, qz)."""
    from .nuscenes.geometry import quat_yaw

    return np.degrees([quat_yaw(p[3:7]) for p in np.asarray(poses, np.float64)])


def heading_difference(a, b) -> np.ndarray:
    """|a - b| in degrees, wrapped to [0, 180]."""
    return np.abs((np.asarray(a) - np.asarray(b) + 180.0) % 360.0 - 180.0)


@dataclass
class TupleIndex:
    """Training queries with their database positives (<= pos_radius) and non-negatives
    (<= neg_radius: everything else is a negative)."""

    queries: list[str]
    database: list[str]
    positives: list[np.ndarray]
    near: list[np.ndarray]
    query_xy: np.ndarray
    database_xy: np.ndarray

    @classmethod
    def build(cls, cache, cfg: TrainConfig) -> "TupleIndex":
        """Anchors are the training queries (paper) or, with `anchors="train+database"`, the
        database frames too (a database anchor is never its own positive); with extra caches
        (`cache.CacheUnion`) their training queries (and database frames) as well. With
        `cross_scene_positives`, positives from the anchor's own scene are dropped (anchors left
        without positives are dropped): the model must then match across runs. With
        `positive_heading`, positives that face more than that many degrees away from the anchor
        are dropped too: a place seen from the other direction shows other facades to each camera,
        which a descriptor that knows its cameras' order cannot match."""
        db_tok = cache.tokens("database") + list(cache.split.get("extra_database", []))
        q_tok = list(cache.tokens("train")) + list(cache.split.get("extra_train", []))
        if cfg.anchors == "train+database":
            q_tok += db_tok
        elif cfg.anchors != "train":
            raise CRPlaceError(f"unknown anchors {cfg.anchors!r}; choose train or train+database")
        q_meta, db_meta = cache.meta(q_tok), cache.meta(db_tok)
        q_xy, db_xy = q_meta["xy"], db_meta["xy"]
        pos = pairwise_within(q_xy, db_xy, cfg.pos_radius)
        near = pairwise_within(q_xy, db_xy, cfg.neg_radius)
        db_index = {t: i for i, t in enumerate(db_tok)}
        db_scene = np.asarray(db_meta["scene_names"])
        if cfg.positive_heading is not None:
            q_yaw, db_yaw = pose_yaws(q_meta["poses"]), pose_yaws(db_meta["poses"])
        for i, t in enumerate(q_tok):
            p = pos[i]
            if t in db_index:
                p = p[p != db_index[t]]
            if cfg.cross_scene_positives:
                p = p[db_scene[p] != q_meta["scene_names"][i]]
            if cfg.positive_heading is not None:
                p = p[heading_difference(q_yaw[i], db_yaw[p]) <= cfg.positive_heading]
            pos[i] = p
        keep = [i for i, p in enumerate(pos) if len(p) and len(near[i]) < len(db_tok)]
        if not keep:
            raise CRPlaceError(f"{cache.path}: no training query has a database positive within {cfg.pos_radius} m and a negative beyond {cfg.neg_radius} m")
        return cls([q_tok[i] for i in keep], db_tok, [pos[i] for i in keep], [near[i] for i in keep], q_xy[keep], db_xy)


def condition_coverage(cache, idx: "TupleIndex") -> tuple[str, list[str]]:
    """(one line: anchors and their positives by condition, warnings): a warning for each
    condition (rain, night) that val queries have but no anchor-positive pair touches, since then
    nothing but augmentation can teach the model to match across it. On the demo city the only
    rain training drives pass where no other drive does, so `cross_scene_positives` drops them all."""
    from .cache import COND_NIGHT, COND_RAIN

    a = cache.meta(idx.queries)["conditions"]
    db = cache.meta(idx.database)["conditions"]
    pos = np.concatenate(idx.positives) if idx.positives else np.zeros(0, np.int64)
    val = cache.meta(cache.tokens("val"))["conditions"] if cache.split.get("val") else np.zeros(0, np.uint8)

    def n(flags, bit):
        return int((flags & bit > 0).sum()) if bit else int((flags == 0).sum())

    names = (("clear", 0), ("rain", COND_RAIN), ("night", COND_NIGHT))
    line = ("anchors by condition: " + ", ".join(f"{k} {n(a, b)}" for k, b in names) +
            "; their positives: " + ", ".join(f"{k} {n(db[pos], b)}" for k, b in names))
    warnings = [f"no training anchor or positive is {k}, though {n(val, b)} val queries are: only augmentation can teach the model to match {k} frames"
                for k, b in names[1:] if n(val, b) and not (n(a, b) or n(db[pos], b))]
    return line, warnings


def group_batches(desc: np.ndarray, xy: np.ndarray, batch_size: int, min_dist: float, rng) -> np.ndarray:
    """An order of the rows in which each run of `batch_size` rows is a group of look-alike places:
    a random seed row, then, nearest to it in descriptor space first, rows farther than `min_dist`
    metres from every row already in the group (rows of NaN descriptors last, in random order).
    In-batch mining then finds hard negatives without encoding anything more."""
    known = ~np.isnan(desc).any(1)
    left = [int(i) for i in rng.permutation(np.flatnonzero(known))]
    out: list[int] = []
    while left:
        seed, rest = left[0], np.asarray(left[1:], np.int64)
        group = [seed]
        if len(rest):
            for c in rest[np.argsort(((desc[rest] - desc[seed]) ** 2).sum(1), kind="stable")]:
                if len(group) == batch_size:
                    break
                if (((xy[group] - xy[c]) ** 2).sum(1) > min_dist * min_dist).all():
                    group.append(int(c))
        taken = set(group)
        out += group
        left = [i for i in left if i not in taken]
    out += [int(i) for i in rng.permutation(np.flatnonzero(~known))]
    return np.asarray(out, np.int64)


def epoch_order(main: np.ndarray, n: int, main_share: float | None, rng) -> np.ndarray:
    """The anchors (indices into TupleIndex.queries) of one epoch, n of them. Without `main_share`
    a random draw without replacement. With it, round(main_share * n) anchors from the main cache
    (`main` marks them) and the rest from the extra caches, each drawn without replacement, cycling
    through reshuffled passes where a cache has fewer anchors than its share; then shuffled
    together. With a few extra cities the main city's anchors are otherwise a small share of every
    epoch: its places, the ones validated and tested, are seen rarely."""
    if main_share is None:
        return rng.permutation(len(main))[:n]

    def draw(pool: np.ndarray, k: int) -> np.ndarray:
        if k == 0 or len(pool) == 0:
            return pool[:0]
        reps = -(-k // len(pool))
        return np.concatenate([rng.permutation(pool) for _ in range(reps)])[:k]

    mine, other = np.flatnonzero(main), np.flatnonzero(~main)
    k_main = round(main_share * n) if len(other) else n
    return rng.permutation(np.concatenate([draw(mine, k_main), draw(other, n - k_main)]))


def negative_mask(near: np.ndarray, n: int) -> np.ndarray:
    m = np.ones(n, bool)
    m[near] = False
    return m


def mine_cached(q_desc, db_desc, positives, near, k: int, pool: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """Best positive and k hardest negatives per query from cached descriptors.

    Returns (positive db index [Q], negative db indices [Q, k]); negatives are drawn with
    replacement when fewer than k exist."""
    n_db = len(db_desc)
    best_pos = np.empty(len(q_desc), np.int64)
    negs = np.empty((len(q_desc), k), np.int64)
    for i, q in enumerate(q_desc):
        p = positives[i]
        best_pos[i] = p[np.argmin(((db_desc[p] - q) ** 2).sum(1))]
        cand = np.flatnonzero(negative_mask(near[i], n_db))
        if len(cand) > pool:
            cand = rng.choice(cand, pool, replace=False)
        d = ((db_desc[cand] - q) ** 2).sum(1)
        order = cand[np.argsort(d, kind="stable")]
        negs[i] = order[:k] if len(order) >= k else rng.choice(order, k, replace=True)
    return best_pos, negs


# --------------------------------------------------------------------------- losses


def triplet_loss(q, p, n, margin: float):
    """Paper eq. (7): sum over the k negatives of max(|q-p| - |q-n_k| + m, 0), mean over queries.

    q, p: [B, D]; n: [B, k, D]."""
    import torch

    dp = torch.linalg.vector_norm(q - p, dim=-1)                    # [B]
    dn = torch.linalg.vector_norm(q[:, None, :] - n, dim=-1)        # [B, k]
    return torch.clamp(dp[:, None] - dn + margin, min=0).sum(1).mean()


def inbatch_triplet_loss(q, p, q_xy, p_xy, k: int, margin: float, neg_radius: float):
    """In-batch variant: for query i the negatives are all other samples of the batch (queries and
    positives) farther than `neg_radius` from it; the k hardest are used (fewer if fewer exist)."""
    import torch

    allv = torch.cat([q, p], 0)                                    # [2B, D]
    all_xy = torch.cat([q_xy, p_xy], 0)
    geo = torch.cdist(q_xy, all_xy)                                # [B, 2B]
    desc = torch.cdist(q, allv)                                    # [B, 2B]
    dp = torch.linalg.vector_norm(q - p, dim=-1)
    valid = geo > neg_radius
    desc_masked = desc.masked_fill(~valid, float("inf"))
    kk = min(k, allv.shape[0])
    dn, _ = torch.topk(desc_masked, kk, dim=1, largest=False)
    ok = torch.isfinite(dn)
    terms = torch.clamp(dp[:, None] - dn.masked_fill(~ok, 0) + margin, min=0) * ok
    return terms.sum(1).mean()


def infonce_loss(q, p, n, temperature: float, valid=None, neg=None):
    """InfoNCE (van den Oord et al., 2018) on unit descriptors, not the paper's loss: per query
    -log(e^{q.p / t} / (e^{q.p / t} + sum_k e^{q.n_k / t})), mean over queries. Every negative
    contributes, weighted by how close it is, where the triplet loss sees only those within the
    margin. q, p: [B, D]; n: [B, k, D]; valid: [B, k] bool (False: not a negative), or None;
    `neg` [B, k]: the cosines q . n_k when already at hand (n is then unused)."""
    import torch

    pos = (q * p).sum(-1, keepdim=True)                                 # [B, 1]
    if neg is None:
        neg = torch.einsum("bd,bkd->bk", q, n)
    if valid is not None:
        neg = neg.masked_fill(~valid, float("-inf"))
    logits = torch.cat([pos, neg], 1) / temperature
    return (torch.logsumexp(logits, 1) - logits[:, 0]).mean()


def inbatch_infonce_loss(q, p, q_xy, p_xy, temperature: float, neg_radius: float):
    """In-batch InfoNCE: for query i the negatives are all other samples of the batch (queries and
    positives) farther than `neg_radius` from it, all of them (no k)."""
    import torch

    allv = torch.cat([q, p], 0)                                    # [2B, D]
    valid = torch.cdist(q_xy, torch.cat([q_xy, p_xy], 0)) > neg_radius
    return infonce_loss(q, p, None, temperature, valid, neg=q @ allv.T)


# --------------------------------------------------------------------------- encoding and validation


def encode_tokens(model, cache, tokens, device, batch_size: int = 16, amp: bool = False, workers: int = 0,
                  transform=None) -> np.ndarray:
    """Descriptors [N, D] float32 of `tokens`, model in eval mode, no gradients; the batches come
    from the loader (`workers` decoding processes), reading only what the model uses.
    `transform`, if given, maps each loaded batch to the one encoded (e.g. a modality removed)."""
    from .cache import Needs
    from .encode import encode_batch
    from .loader import iter_batches
    from .sequence import add_history

    was_training = model.training
    model.eval()
    out = []
    groups = [tokens[s:s + batch_size] for s in range(0, len(tokens), batch_size)]
    with _autocast(device, amp):
        for toks, b in zip(groups, iter_batches(cache, groups, Needs.of(model), workers=workers, device=device)):
            b = add_history(cache, b, toks, model.config)
            out.append(encode_batch(model, b if transform is None else transform(b), device)[0])
    model.train(was_training)
    return np.concatenate(out, 0) if out else np.zeros((0, 0), np.float32)


def validation_database(cache, cfg: TrainConfig) -> list:
    """The database samples validation ranks against: all (paper), or with `val_database = N` a
    fixed subset of N: every database positive (within pos_radius) of a validation query, then
    database samples drawn with a fixed seed up to N. Recall on a subset is higher than on the
    whole database (fewer distractors); it is a cheap proxy for picking best.pt."""
    db_tok = cache.tokens("database")
    if not cfg.val_database or cfg.val_database >= len(db_tok):
        return db_tok
    db_xy, val_xy = cache.meta(db_tok)["xy"], cache.meta(cache.tokens("val"))["xy"]
    keep = np.zeros(len(db_tok), bool)
    for p in pairwise_within(val_xy, db_xy, cfg.pos_radius):
        keep[p] = True
    rest = np.flatnonzero(~keep)
    extra = max(0, cfg.val_database - int(keep.sum()))
    keep[np.random.default_rng([cfg.seed, 7]).permutation(rest)[:extra]] = True
    return [t for t, k in zip(db_tok, keep) if k]


def ranked_hits(query_desc, db_desc, query_xy, db_xy, radius: float, k: int = 10) -> np.ndarray:
    """Bool [Q, k]: does the query's n-th nearest database descriptor (exact L2) lie within
    `radius` metres?"""
    from db.metrics import planar_distances

    d2 = ((query_desc[:, None, :] - db_desc[None, :, :]) ** 2).sum(-1)
    ranked = np.argsort(d2, axis=1, kind="stable")[:, :k]
    return planar_distances(query_xy, db_xy, ranked) <= radius


def recall_of(query_desc, db_desc, query_xy, db_xy, radius: float) -> dict:
    """Recall@1/5/10 of exact L2 nearest neighbours: a query counts at N when one of its N
    nearest database descriptors lies within `radius` metres (DESIGN §8)."""
    from db.metrics import recall_at

    hits = ranked_hits(query_desc, db_desc, query_xy, db_xy, radius)
    return {f"r{n}": v for n, v in recall_at(hits, (1, 5, 10)).items()}


def validate(model, cache, device, cfg: TrainConfig, workers: int = 0, keep: dict | None = None,
             transform=None) -> dict:
    """Recall@1/5/10 (within `pos_radius`) of the validation queries against the database (or
    the fixed subset `validation_database` picks). `keep`, a dict, receives the database
    descriptors by token (grouped mining reuses them); `transform` goes to encode_tokens."""
    db_tok, val_tok = validation_database(cache, cfg), cache.tokens("val")
    db_desc = encode_tokens(model, cache, db_tok, device, cfg.eval_batch_size, cfg.amp, workers, transform)
    val_desc = encode_tokens(model, cache, val_tok, device, cfg.eval_batch_size, cfg.amp, workers, transform)
    if keep is not None:
        keep.clear()
        keep.update(zip(db_tok, db_desc))
    r = recall_of(val_desc, db_desc, cache.meta(val_tok)["xy"], cache.meta(db_tok)["xy"], cfg.pos_radius)
    return {f"val_{k}": v for k, v in r.items()}


IMAGE_BACKBONES = ("camera.backbone.", "front.backbone.")  # parameter names of the image backbones


def make_optimizer(model, cfg: TrainConfig):
    """SGD (paper: lr 0.001, momentum 0.9, weight decay 0.001) or AdamW (CPU budgets), with the
    parameters that must not be decayed (BAMG's radius r) in a group of their own, and with
    `backbone_lr_scale` != 1 the image backbone in a group at lr x that scale (group 0, whose lr
    the metrics log, stays the rest of the network)."""
    import torch

    import models

    no_decay = set(models.no_decay_parameters(model))
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]  # not the frozen modules
    image = {n for n, _ in named if n.startswith(IMAGE_BACKBONES)} if cfg.backbone_lr_scale != 1.0 else set()
    groups = [{"params": [p for n, p in named if n not in no_decay and n not in image]},
              {"params": [p for n, p in named if n in image], "lr": cfg.lr * cfg.backbone_lr_scale},
              {"params": [p for n, p in named if n in no_decay], "weight_decay": 0.0}]
    groups = [g for g in groups if g["params"]]
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(groups, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)
    if cfg.optimizer == "adamw":
        return torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)
    raise CRPlaceError(f"unknown optimizer {cfg.optimizer!r}; choose sgd or adamw")


@contextlib.contextmanager
def _warmup(opt, step: int, warmup_steps: int):
    """Scale every group's lr by min(1, (step + 1) / warmup_steps) for one optimiser step, then
    restore it, so the per-epoch StepLR schedule never sees the scaled value."""
    base = [g["lr"] for g in opt.param_groups]
    scale = min(1.0, (step + 1) / warmup_steps) if warmup_steps > 0 else 1.0
    for g, lr in zip(opt.param_groups, base):
        g["lr"] = lr * scale
    try:
        yield
    finally:
        for g, lr in zip(opt.param_groups, base):
            g["lr"] = lr


# oneDNN instruction sets without bf16 dot products: a cap of ONEDNN_MAX_CPU_ISA at one of them
# (e.g. AVX512_CORE_VNNI, a Cascade Lake Xeon) makes oneDNN emulate bf16 even where the CPU has it
ISAS_WITHOUT_BF16 = ("SSE41", "AVX", "AVX2", "AVX2_VNNI", "AVX2_VNNI_2", "AVX512_CORE", "AVX512_CORE_VNNI")


def cpu_has_native_bf16() -> bool:
    """Whether this CPU computes bf16 matrix products in hardware (AMX tiles or AVX512-BF16:
    Intel Xeon since Cooper Lake / Sapphire Rapids, AMD Zen 4), where oneDNN runs bf16
    convolutions faster than fp32; elsewhere bf16 is emulated and slower. oneDNN's ISA cap
    (ONEDNN_MAX_CPU_ISA, or the older DNNL_MAX_CPU_ISA) at an ISA without bf16 dot products counts as no: with
    it, `benchmarks/time_demo.sh --isa AVX512_CORE_VNNI` runs the demo as a CPU without bf16 would."""
    import torch

    cap = (os.environ.get("ONEDNN_MAX_CPU_ISA") or os.environ.get("DNNL_MAX_CPU_ISA") or "").upper()  # (oneDNN does not strip)
    if cap in ISAS_WITHOUT_BF16:
        return False
    probes = ("_is_amx_tile_supported", "_is_avx512_bf16_supported")
    return any(bool(getattr(torch.cpu, p, lambda: False)()) for p in probes)


def precision(device, amp: bool) -> str:
    """"bf16" (mixed precision: with amp, on CUDA and on CPUs with native bf16) or "fp32"."""
    return "bf16" if amp and (device.type == "cuda" or (device.type == "cpu" and cpu_has_native_bf16())) else "fp32"


def _autocast(device, amp: bool):
    """bf16 mixed precision where `precision` says so (a training step of the demo with its image
    backbone trained was ~2x faster on a 2-core Xeon with AMX, benchmarks/bench_amp.py; with it
    frozen 1.07x on an AVX512-BF16 EPYC); fp32 elsewhere."""
    import contextlib

    import torch

    if precision(device, amp) == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


# --------------------------------------------------------------------------- the loop


def _dist_info():
    ws = int(os.environ.get("WORLD_SIZE", "1"))
    return ws, int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))


def _init_distributed(device_name: str):
    import torch
    import torch.distributed as dist

    ws, rank, local = _dist_info()
    if ws == 1:
        from .encode import resolve_device

        return 1, 0, resolve_device(device_name)
    use_cuda = device_name in ("auto", "cuda") and torch.cuda.is_available()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    if use_cuda:
        torch.cuda.set_device(local)
        return ws, rank, torch.device("cuda", local)
    return ws, rank, torch.device("cpu")


def _gather_rows(arr: np.ndarray, ws: int) -> np.ndarray:
    """Concatenate per-rank row blocks in rank order (identity when not distributed)."""
    if ws == 1:
        return arr
    import torch.distributed as dist

    parts = [None] * ws
    dist.all_gather_object(parts, arr)
    return np.concatenate(parts, 0)


def _encode_sharded(model, cache, tokens, device, cfg, ws, rank, workers: int = 0):
    n = len(tokens)
    lo, hi = rank * n // ws, (rank + 1) * n // ws
    return _gather_rows(encode_tokens(model, cache, tokens[lo:hi], device, cfg.eval_batch_size, cfg.amp, workers), ws)


RUN_FILES = ("last.pt", "best.pt", "metrics.csv")   # a folder holding any of them holds a run
# what a --resume may change: how long, how often to validate or save, how samples are loaded,
# where it runs; every other field shapes the optimisation and must be the run's own
RESUME_MAY_CHANGE = ("epochs", "val_every", "val_initial", "val_database", "save_every", "eval_batch_size", "device", "amp",
                     "loader_workers", "in_memory", "in_memory_gb", "chunk", "checkpointing")


def config_differences(saved: dict, wanted: dict, may_change=()) -> list[str]:
    """The fields of `wanted` (a TrainConfig as a dict) whose value is not `saved`'s, except those
    in `may_change`; compared as JSON (a tuple equals a list, a path its string, dict order aside)."""
    as_json = lambda v: json.dumps(v, sort_keys=True, default=str)  # noqa: E731
    return [k for k in wanted if k not in may_change and as_json(saved.get(k)) != as_json(wanted[k])]


def check_resume_config(saved: TrainConfig, cfg: TrainConfig, last) -> None:
    """Refuse a resume whose options differ from the run's own (they would be ignored by the saved
    optimiser or scheduler, or would change the recipe halfway, while config.json recorded them)."""
    a, b = dataclasses.asdict(saved), dataclasses.asdict(cfg)
    diff = config_differences(a, b, RESUME_MAY_CHANGE)
    if diff:
        shown = ", ".join(f"{k}={a[k]!r} (not {b[k]!r})" for k in diff)
        raise CRPlaceError(f"{last}: run was trained with {shown}; pass the same options to resume it (only "
                           "--epochs, validation, saving and loading options may change)")


def network_parts(model) -> dict:
    """The network's top-level parts by name (camera, radar, bamg, bsf, bev_encoder, head, ...):
    what `init` and `freeze` name."""
    return dict(model.named_children())


def start_from(model, init: dict, freeze: list, log=print) -> None:
    """Staged training (not in the paper; BEVFusion trains its streams first, then the fusion):
    each part named in `init` ({part: checkpoint}) takes its weights from that checkpoint's part of
    the same name (e.g. the camera stream of a trained bevfusion-c run, the radar stream of a
    bevfusion-r run), and each part in `freeze` keeps its weights and BatchNorm statistics (no
    gradient; `keep_frozen` puts it back in eval mode after every `train()`). Model options that
    differ between the two runs are logged: same shapes with another meaning load silently."""
    import models

    parts = network_parts(model)
    for name in [*init, *freeze]:
        if name not in parts:
            raise CRPlaceError(f"{model.config.variant} has no part {name!r}; its parts: {', '.join(parts)}")
    for name, path in init.items():
        src = models.load_checkpoint(path, map_location="cpu")
        part = network_parts(src).get(name)
        if part is None:
            raise CRPlaceError(f"{path}: its {src.config.variant} model has no part {name!r} to start {name} from")
        try:
            parts[name].load_state_dict(part.state_dict())
        except RuntimeError as e:  # other shapes or other parameters: another preset or other options
            first = str(e).split("\n\t")[1] if "\n\t" in str(e) else str(e).splitlines()[0]
            raise CRPlaceError(f"{path}: its {name} does not fit this model's ({first.strip()})") from None
        mine, theirs = model.config.to_dict(), src.config.to_dict()
        differ = [k for k in mine if k != "variant" and mine[k] != theirs.get(k)]
        log(f"{name} starts from {path} ({src.config.variant})"
            + (f"; warning: that run's model differs in {', '.join(f'{k}={theirs.get(k)!r} (here {mine[k]!r})' for k in differ)}"
               f" (only the options {name} uses matter)" if differ else ""))
    for name in freeze:
        parts[name].requires_grad_(False)
    if not any(p.requires_grad for p in model.parameters()):
        raise CRPlaceError(f"--freeze {' '.join(freeze)} leaves nothing of {model.config.variant} to train")
    keep_frozen(model, freeze)


def keep_frozen(model, freeze: list) -> None:
    """Frozen parts in eval mode (their BatchNorm statistics stay as loaded)."""
    parts = network_parts(model)
    for name in freeze:
        parts[name].eval()


def check_numbers(cfg: TrainConfig) -> None:
    """One-line errors for option values that would train on NaN or fail deep inside torch
    (click's FloatRange lets nan and inf through)."""
    def finite(name, v, low, strict=True):
        if v is None:
            return
        if not (math.isfinite(v) and (v > low if strict else v >= low)):
            raise CRPlaceError(f"--{name.replace('_', '-')} must be a finite number {'>' if strict else '>='} {low:g}, got {v}")

    for name in ("temperature", "margin", "lr", "lr_gamma", "pos_radius", "neg_radius"):
        finite(name, getattr(cfg, name), 0)
    for name in ("backbone_lr_scale", "momentum", "weight_decay", "stream_loss"):
        finite(name, getattr(cfg, name), 0, strict=False)
    ph = cfg.positive_heading
    if ph is not None and not (math.isfinite(ph) and 0 <= ph <= 180):
        raise CRPlaceError(f"--positive-heading must lie in [0, 180] degrees, got {ph}")


def train(cache_path, run_dir, cfg: TrainConfig, resume: bool = False, progress=None, log=print) -> dict:
    """Train a model on a preprocess cache; returns a summary dict (best epoch, metrics, paths).

    `run_dir` receives config.json, last.pt, best.pt, metrics.csv, curves.png and, with
    `save_every`, epochN.pt. `progress(total, desc)` is
    an optional context-manager factory (the CLI passes its progress bar)."""
    import torch

    import models
    from models.checkpoint import read_checkpoint
    from models.depth import depth_loss, depth_targets

    from .cache import CacheUnion, DecodedStore, SampleCache, check_images_match, check_training_cache
    from .sequence import add_history

    from .cache import Needs
    from .gradcache import default_chunk, enable_checkpointing, grad_cache_step
    from .loader import default_workers, iter_batches

    if cfg.in_memory and not cfg.in_memory_gb > 0:
        raise CRPlaceError(f"in_memory_gb must be > 0, not {cfg.in_memory_gb}")
    if cfg.main_share is not None and not 0 <= cfg.main_share <= 1:
        raise CRPlaceError(f"main_share must lie in [0, 1], not {cfg.main_share}")
    store = DecodedStore(int(cfg.in_memory_gb * 2**30)) if cfg.in_memory else None  # one cap for every cache
    trim_heap = freed_memory_trimmer()  # after each step: freed activations go back to the OS (issue 14)
    cache = SampleCache(cache_path, keep_decoded=store)
    # the val set only where this run validates (a --val-every 0 run keeps its last epoch)
    check_training_cache(cache, ("database", "train", "val") if cfg.val_every > 0 or cfg.val_initial else ("database", "train"))
    if cfg.extra_anchors:  # more places to train on; validation stays on cache_path
        cache = CacheUnion(cache, [SampleCache(p, keep_decoded=store) for p in cfg.extra_anchors])
    if cfg.mining not in ("cached", "inbatch", "grouped"):
        raise CRPlaceError(f"unknown mining mode {cfg.mining!r}; choose cached, inbatch or grouped")
    if cfg.loss not in ("triplet", "infonce"):
        raise CRPlaceError(f"unknown loss {cfg.loss!r}; choose triplet or infonce")
    check_numbers(cfg)
    run = Path(run_dir)
    ws, rank, device = _init_distributed(cfg.device)
    workers = default_workers(device) if cfg.loader_workers is None else cfg.loader_workers
    is_main = rank == 0

    overrides = dict(cfg.overrides)
    if overrides.get("whiten_dims"):
        raise CRPlaceError("model option whiten_dims is fitted after training by `crplace whiten`, not trained; leave it out")
    overrides.setdefault("image_size", tuple(cache.image_size))
    overrides.setdefault("image_fit", cache.image_fit)
    if cfg.stream_loss > 0:  # the per-stream descriptors the loss reads (models/network.py)
        from models.network import USES_CAMERA, USES_RADAR

        if cfg.model not in USES_CAMERA & USES_RADAR:
            raise CRPlaceError(f"--stream-loss needs a model with a camera and a radar BEV stream "
                               f"({', '.join(sorted(USES_CAMERA & USES_RADAR))}), not {cfg.model}")
        overrides.setdefault("stream_heads", "shared")
    last = run / "last.pt"
    start_epoch, best, history = 0, {"epoch": -1, "val_r1": -1.0}, []
    if resume and last.exists():
        model = models.load_checkpoint(last, map_location="cpu")
        extra = read_checkpoint(last)["extra"]
        saved_cfg = TrainConfig(**extra["train_config"])
        if saved_cfg.model != cfg.model or saved_cfg.preset != cfg.preset:
            raise CRPlaceError(f"{last}: run was trained as {saved_cfg.model}/{saved_cfg.preset}, not {cfg.model}/{cfg.preset}")
        check_resume_config(saved_cfg, cfg, last)
        start_epoch, best, history = extra["epoch"] + 1, extra["best"], extra["history"]
    elif resume:
        raise CRPlaceError(f"{last}: nothing to resume (no last.pt in {run})")
    elif any((run / n).exists() for n in RUN_FILES):
        held = ", ".join(n for n in RUN_FILES if (run / n).exists())
        raise CRPlaceError(f"{run}: already holds a run ({held}); pass --resume to continue it (needs last.pt), "
                           "or choose another -o")
    else:
        torch.manual_seed(cfg.seed)
        model = models.build_model(cfg.model, preset=cfg.preset, **overrides)
    if cfg.init or cfg.freeze:  # on --resume the weights are last.pt's: only the freezing again
        start_from(model, {} if start_epoch else cfg.init, cfg.freeze, log=log if is_main else (lambda m: None))
    mcfg = model.config
    check_images_match(cache, mcfg.image_size, mcfg.image_fit)
    model.to(device)
    enable_checkpointing(model, cfg.checkpointing)
    net = model
    if ws > 1:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=True)
    opt = make_optimizer(model, cfg)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.lr_step, gamma=cfg.lr_gamma)
    if start_epoch:
        opt.load_state_dict(extra["optimizer"])
        sched.load_state_dict(extra["scheduler"])

    idx = TupleIndex.build(cache, cfg)
    extra_tokens = set(cache.split.get("extra_train", [])) | set(cache.split.get("extra_database", []))
    is_main_anchor = np.array([t not in extra_tokens for t in idx.queries], bool)
    seen_db: dict = {}  # database descriptors of the last validation (grouped mining), kept in last.pt
    if start_epoch and "grouping" in extra:
        seen_db = dict(zip(extra["grouping"]["tokens"], np.asarray(extra["grouping"]["desc"])))
    aug = Augment.parse(cfg.augment)
    # augmentation: images of every model that reads them (the LSS stream, vDiSCO's BEVFormer,
    # NetVLAD's front camera); radar of the fusion and radar models
    has_cam, has_radar = model.needs["cameras"] > 0, getattr(model, "radar", None) is not None
    n_epoch = min(len(idx.queries), cfg.max_queries or len(idx.queries))  # anchors per epoch
    step_count = start_epoch * math.ceil(n_epoch / cfg.batch_size / ws)
    use_depth = cfg.depth_loss and cache.has_depth and getattr(model, "has_camera", True) and "camera" not in cfg.freeze
    train_needs = Needs.of(model, depth=use_depth)
    step_samples = cfg.batch_size * (2 + (cfg.negatives if cfg.mining == "cached" else 0))
    chunk = cfg.chunk or default_chunk(cfg.preset, device, step_samples)

    def depth_term(out, sub):  # (mean depth loss of these samples, their pixels with depth)
        return depth_loss(out["depth"].float(), sub.depth, mcfg), int((depth_targets(sub.depth, mcfg).amax(-1) > 0).sum())
    if is_main:
        run.mkdir(parents=True, exist_ok=True)
        (run / "config.json").write_text(json.dumps({"train": dataclasses.asdict(cfg), "model": mcfg.to_dict(), "cache": str(cache_path)}, indent=2, default=str))
        log(f"training {cfg.model}/{cfg.preset} on {len(idx.queries)} queries, {len(idx.database)} database samples, {cfg.mining} mining, device {device} ({precision(device, cfg.amp)}), world size {ws}")
        coverage, uncovered = condition_coverage(cache, idx)
        log(coverage)
        for w in uncovered:
            log(f"warning: {w}")

    def validate_and_share(seen_db):
        """(validation recall, database descriptors for grouped mining): computed on the main rank,
        then sent to every rank, so that all ranks group the same batches."""
        val = validate(model, cache, device, cfg, workers, keep=seen_db if cfg.mining == "grouped" else None) if is_main else None
        if ws > 1:
            import torch.distributed as dist

            box = [val, seen_db]
            dist.broadcast_object_list(box, src=0)
            val, seen_db = box
        return val, seen_db

    if cfg.val_initial and start_epoch == 0:
        # the untrained network's recall: whether training improved on its random features
        t_val = time.time()
        val0, seen_db = validate_and_share(seen_db)
        history.append({"epoch": 0, "loss": None, "lr": opt.param_groups[0]["lr"], **val0,
                        "seconds": 0.0, "val_seconds": round(time.time() - t_val, 2), **_memory_row(store)})
        if is_main:
            _write_metrics(run / "metrics.csv", history)
            log(f"epoch 0 (untrained): val R@1 {val0['val_r1']:.3f}  R@5 {val0['val_r5']:.3f}  R@10 {val0['val_r10']:.3f}"
                f"  (validation {history[-1]['val_seconds']} s)")

    for epoch in range(start_epoch, cfg.epochs):
        t0 = time.time()
        rng = np.random.default_rng([cfg.seed, epoch])
        torch.manual_seed(cfg.seed * 100003 + epoch)
        gen = torch.Generator().manual_seed(cfg.seed * 100003 + epoch)  # augmentation draws
        order = epoch_order(is_main_anchor, n_epoch, cfg.main_share, rng)
        if cfg.mining == "cached":
            db_desc = _encode_sharded(model, cache, idx.database, device, cfg, ws, rank, workers)
            q_desc = _encode_sharded(model, cache, [idx.queries[i] for i in order], device, cfg, ws, rank, workers)
            pos_i, neg_i = mine_cached(q_desc, db_desc, [idx.positives[i] for i in order], [idx.near[i] for i in order], cfg.negatives, cfg.negative_pool, rng)
        else:
            pos_i = np.array([rng.choice(idx.positives[i]) for i in order], np.int64)
            neg_i = None
            if cfg.mining == "grouped" and seen_db:  # batches of look-alike places (last validation's descriptors)
                dim = len(next(iter(seen_db.values())))
                proxy = np.stack([seen_db.get(idx.database[j], np.full(dim, np.nan, np.float32)) for j in pos_i])
                g = group_batches(proxy, idx.query_xy[order], cfg.batch_size, cfg.neg_radius, rng)
                order, pos_i = order[g], pos_i[g]
        steps = math.ceil(len(order) / cfg.batch_size)
        # each rank takes every ws-th step; all ranks run the same count so DDP's collectives line up
        n_my = math.ceil(steps / ws)
        my_steps = list(range(rank, steps, ws)) or [0]
        my_steps += my_steps[-1:] * (n_my - len(my_steps))
        net.train()
        keep_frozen(model, cfg.freeze)
        losses = []
        ctx = progress(n_my, f"epoch {epoch + 1}/{cfg.epochs}") if (progress and is_main) else contextlib.nullcontext()

        def step_tokens(s):
            sl = slice(s * cfg.batch_size, (s + 1) * cfg.batch_size)
            toks = [idx.queries[i] for i in order[sl]] + [idx.database[i] for i in pos_i[sl]]
            return toks + ([idx.database[i] for i in neg_i[sl].reshape(-1)] if neg_i is not None else [])

        with ctx as bar:
            for s, batch in zip(my_steps, iter_batches(cache, [step_tokens(s) for s in my_steps], train_needs,
                                                       workers=workers)):
                sl = slice(s * cfg.batch_size, (s + 1) * cfg.batch_size)
                qs, ps = order[sl], pos_i[sl]
                if aug.active:  # on the CPU batch, then to the device
                    batch = augment_batch(batch, aug, gen, has_camera=has_cam, has_radar=has_radar)
                batch = add_history(cache, batch, step_tokens(s), mcfg).to(device)
                b = len(qs)

                def tuple_loss(d):
                    q, p = d[:b], d[b:2 * b]
                    if neg_i is not None:
                        n = d[2 * b:].reshape(b, cfg.negatives, -1)
                        if cfg.loss == "infonce":
                            return infonce_loss(q, p, n, cfg.temperature)
                        return triplet_loss(q, p, n, cfg.margin)
                    qxy = torch.as_tensor(idx.query_xy[qs], dtype=torch.float32, device=device)
                    pxy = torch.as_tensor(idx.database_xy[ps], dtype=torch.float32, device=device)
                    if cfg.loss == "infonce":
                        return inbatch_infonce_loss(q, p, qxy, pxy, cfg.temperature, cfg.neg_radius)
                    return inbatch_triplet_loss(q, p, qxy, pxy, cfg.negatives, cfg.margin, cfg.neg_radius)

                opt.zero_grad(set_to_none=True)
                loss = grad_cache_step(net, batch, tuple_loss, chunk, device, depth_term if use_depth else None,
                                       autocast=lambda: _autocast(device, cfg.amp), no_sync=getattr(net, "no_sync", None),
                                       stream_weight=cfg.stream_loss)
                with _warmup(opt, step_count, cfg.warmup_steps):
                    opt.step()
                models.constrain_parameters(model)
                trim_heap()
                step_count += 1
                losses.append(loss)
                if bar is not None:
                    bar.advance(1)
                    bar.update(description=f"epoch {epoch + 1}/{cfg.epochs} loss {np.mean(losses):.4f}")
        sched.step()
        loss_mean = float(np.mean(_gather_rows(np.array(losses, np.float64), ws))) if losses else float("nan")
        if losses and not math.isfinite(loss_mean):   # nothing of this epoch is saved: the files keep the last good one
            raise CRPlaceError(f"{run}: the training loss became {loss_mean} in epoch {epoch + 1} (non-finite weights, "
                               "learning rate or inputs); last.pt and best.pt keep the epochs before it")
        val, t_val = None, time.time()
        validating = cfg.val_every > 0 and ((epoch + 1) % cfg.val_every == 0 or epoch + 1 == cfg.epochs)
        if validating:
            val, seen_db = validate_and_share(seen_db)
        t_val = time.time() - t_val
        row = {"epoch": epoch + 1, "loss": loss_mean, "lr": opt.param_groups[0]["lr"], **(val or {}),
               "seconds": round(time.time() - t0, 2), "val_seconds": round(t_val, 2), **_memory_row(store)}
        history.append(row)
        if cfg.val_every == 0:  # nothing to choose by: the latest epoch is the one kept
            improved, best = True, {"epoch": epoch + 1}
        else:
            improved = val is not None and val["val_r1"] > best.get("val_r1", -1.0)  # a resumed --val-every 0 run has none
            if improved:
                best = {"epoch": epoch + 1, **val}
        if is_main:
            extra = {"train_config": dataclasses.asdict(cfg), "epoch": epoch, "best": best, "history": history, "optimizer": opt.state_dict(), "scheduler": sched.state_dict()}
            if cfg.mining == "grouped" and seen_db:
                extra["grouping"] = {"tokens": list(seen_db), "desc": np.stack(list(seen_db.values()))}
            # epochN.pt and best.pt before last.pt: a run killed in between redoes this epoch on --resume
            if cfg.save_every and (epoch + 1) % cfg.save_every == 0:
                models.save_checkpoint(run / f"epoch{epoch + 1}.pt", model, epoch=epoch, val=val, train_config=dataclasses.asdict(cfg))
            if improved:
                models.save_checkpoint(run / "best.pt", model, epoch=epoch, val=val, train_config=dataclasses.asdict(cfg))
            models.save_checkpoint(last, model, **extra)
            _write_metrics(run / "metrics.csv", history)
            from .viz import plot_training_curves

            plot_training_curves(history, run / "curves.png")
            shown = f"val R@1 {val['val_r1']:.3f}  R@5 {val['val_r5']:.3f}  R@10 {val['val_r10']:.3f}" if val else "no validation"
            log(f"epoch {epoch + 1}: loss {loss_mean:.4f}  {shown}  ({row['seconds']} s, validation {row['val_seconds']} s)")
    if ws > 1:
        import torch.distributed as dist

        dist.barrier()
    return {"run": str(run), "best": best, "history": history, "best_checkpoint": str(run / "best.pt"), "last_checkpoint": str(last)}


def freed_memory_trimmer():
    """A function that hands the heap's free pages back to the OS (glibc's malloc_trim), called
    after every training step; a no-op off Linux/glibc. glibc raises its mmap threshold (up to
    32 MiB) each time a large block is freed, so a step's activations come from the heap from then
    on, and the holes its freed tensors leave between live blocks stay resident: an `--in-memory`
    run with three extra cities grew ~0.4 GB per epoch of 20 steps, to 6.6 GB after 12 (issue 14).
    Measured on that recipe (2 epochs): peak RSS after epochs 1 / 2 2452 / 2904 MB by default,
    2247 / 2487 MB with this (a step 1.03-1.07x slower, benchmarks/bench_malloc.py), 1742 / 1933 MB with
    MALLOC_MMAP_THRESHOLD_=131072 in the environment (every block of 128 KiB or more its own
    mapping; a step 1.20x slower): the choice for runs short of memory."""
    import sys

    if not sys.platform.startswith("linux"):
        return lambda: None
    import ctypes

    try:
        trim = ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError):  # another libc
        return lambda: None
    return lambda: trim(0)


def max_rss_mb(children: bool = False) -> int:
    """Peak resident memory so far (MiB) of this process, or of its largest finished child
    process. ru_maxrss is in KiB on Linux, bytes on macOS."""
    import resource
    import sys

    who = resource.RUSAGE_CHILDREN if children else resource.RUSAGE_SELF
    return round(resource.getrusage(who).ru_maxrss / (2**20 if sys.platform == "darwin" else 2**10))


def _memory_row(store) -> dict:
    """Peak resident memory of this process so far and what --in-memory holds now (MiB; empty
    without it): where a run's memory goes, per epoch."""
    row = {"peak_rss_mb": max_rss_mb()}
    if store is not None:
        row["in_memory_mb"] = round(store.nbytes / 2**20, 1)
    return row


def _write_metrics(path: Path, history: list[dict]) -> None:
    cols = ["epoch", "loss", "lr", "val_r1", "val_r5", "val_r10", "seconds", "val_seconds", "peak_rss_mb", "in_memory_mb"]
    tmp = path.with_suffix(".csv.partial")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in history:
            w.writerow({c: r.get(c) for c in cols})
    os.replace(tmp, path)
