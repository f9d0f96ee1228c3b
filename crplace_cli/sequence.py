"""Sequences for models that see several frames (AutoPlace's LSTM): which frames, and the Batch.

The rule, the same for the database, every query set and training (so a database frame and a
query frame at one place see sequences built alike):
- a sample's sequence is the `steps` samples of its own scene that precede it by timestamp in
  the cache index (all split sets: a set boundary never cuts a drive), oldest first, then
  the sample itself; only past frames, as a car driving by would have them;
- a scene's first frames have fewer predecessors: the scene's earliest frame fills the missing
  older steps (the very first frame's sequence is that frame repeated);
- samples that preprocessing skipped are not in the cache, so the sequence steps over them.

`add_history(cache, batch, tokens, config)` is what training, validation and encoding apply to the
loader's batches (`model_batch` = the same on `cache.batch`): for a model without a sequence it
returns the batch unchanged; for one with a sequence it adds the previous frames' static radar
points (`Batch.history_*`, models/batch.py).
"""
from __future__ import annotations

import weakref

import numpy as np

from .cache import Needs

_ORDERS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def scene_positions(tokens, scene_names, timestamps) -> dict:
    """token -> (that scene's tokens ordered by timestamp, the token's position in them)."""
    by_scene: dict[str, list] = {}
    for t, s, ts in zip(tokens, scene_names, np.asarray(timestamps).tolist()):
        by_scene.setdefault(s, []).append((ts, t))
    out = {}
    for frames in by_scene.values():
        ordered = [t for _, t in sorted(frames)]
        for i, t in enumerate(ordered):
            out[t] = (ordered, i)
    return out


def previous_frames(positions: dict, tokens, steps: int) -> list[list[str]]:
    """For each token its `steps` predecessors in its scene, oldest first, padded with the scene's first frame."""
    out = []
    for t in tokens:
        ordered, i = positions[t]
        out.append([ordered[max(0, i - k)] for k in range(steps, 0, -1)])
    return out


def _positions(cache) -> dict:
    if cache not in _ORDERS:
        every = list(dict.fromkeys(t for s in cache.split for t in cache.split[s]))
        meta = cache.meta(every)
        _ORDERS[cache] = scene_positions(every, meta["scene_names"], meta["timestamps"])
    return _ORDERS[cache]


def add_history(cache, batch, tokens, config):
    """`batch` (of `tokens`, on the CPU) plus, when `config` asks for a sequence, the previous
    frames' radar points; unchanged otherwise. Applied to the loader's batches."""
    import torch

    from models.autoplace import history_steps

    h = history_steps(config)
    if h == 0:
        return batch
    prev = previous_frames(_positions(cache), list(tokens), h)
    unique = list(dict.fromkeys(t for p in prev for t in p))
    past = cache.batch(unique, needs=Needs(cameras=0, radar=True))
    row = {t: i for i, t in enumerate(unique)}
    own = [past.radar_points[past.radar_batch == i] for i in range(len(unique))]
    flat = [row[t] for p in prev for t in p]                 # position k = b * h + j
    batch.history_points = torch.cat([own[u] for u in flat]).reshape(-1, past.radar_points.shape[1])
    batch.history_index = torch.cat([torch.full((len(own[u]),), k, dtype=torch.long) for k, u in enumerate(flat)])
    batch.history_steps = h
    return batch


def model_batch(cache, tokens, config, with_depth: bool = False):
    """`cache.batch(tokens)` plus, when `config` asks for a sequence, the previous frames' radar points."""
    return add_history(cache, cache.batch(tokens, with_depth=with_depth), tokens, config)
