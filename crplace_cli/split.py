"""The Boston split of AutoPlace, which the CRPlace paper follows (DESIGN §5).

`boston_split(frames)` is a pure function on arrays; `collect_frames(ds, ...)` builds those arrays
from nuScenes datasets. The rules, with their edges decided once for the whole project:

1. frames of every scene in the chosen location, without the first and last `trim` (2) samples of
   each scene, ordered by timestamp (ties broken by token, so the result is deterministic);
2. t = (timestamp - min timestamp) in days; `t < 105` is early (database + training queries),
   `t >= 105` is late (validation + test queries) -- exactly 105 days is late;
3. database: early frames in time order, a frame joins when its nearest database frame is
   *more than* 1 m away (`d > 1`; at exactly 1 m it becomes a training query);
4. a query (training or late) is kept only when some database frame lies *within* 9 m, which
   everywhere in the project (training positives, Recall@N) means `d <= 9`;
5. validation = the late queries, in time order, at the indices
   `RandomState(12345).choice(n, int(0.2 * n), replace=False)`; test = the rest. Both lists are
   returned in time order.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .errors import CRPlaceError

US_PER_DAY = 86400 * 1_000_000
SETS = ("database", "train", "val", "test")


@dataclass(frozen=True)
class SplitParams:
    location: str = "boston-seaport"
    trim: int = 2                 # samples dropped at each end of a scene
    split_days: float = 105.0     # t < split_days -> early
    db_spacing: float = 1.0       # m; a frame joins the database when nearest db frame is > this
    pos_radius: float = 9.0       # m; a query needs a database frame within (<=) this
    val_fraction: float = 0.2
    seed: int = 12345

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Frames:
    """One row per frame: sample token, timestamp (µs), global x, y (m), scene name."""

    tokens: np.ndarray      # [N] str
    timestamps: np.ndarray  # [N] int64
    x: np.ndarray           # [N] float64
    y: np.ndarray           # [N] float64
    scenes: np.ndarray      # [N] str

    def __post_init__(self):
        self.tokens = np.asarray(self.tokens, dtype=str)
        self.timestamps = np.asarray(self.timestamps, dtype=np.int64)
        self.x = np.asarray(self.x, dtype=np.float64)
        self.y = np.asarray(self.y, dtype=np.float64)
        self.scenes = np.asarray(self.scenes, dtype=str)
        n = len(self.tokens)
        if not all(len(a) == n for a in (self.timestamps, self.x, self.y, self.scenes)):
            raise CRPlaceError("split: frame arrays differ in length")
        if len(set(self.tokens.tolist())) != n:
            raise CRPlaceError("split: duplicate sample tokens among the frames")


def trim_scenes(frames: Frames, trim: int = 2) -> Frames:
    """Drop the first and last `trim` samples (by timestamp) of each scene."""
    keep = np.zeros(len(frames.tokens), dtype=bool)
    for scene in np.unique(frames.scenes):
        idx = np.flatnonzero(frames.scenes == scene)
        idx = idx[np.lexsort((frames.tokens[idx], frames.timestamps[idx]))]
        if len(idx) > 2 * trim:
            keep[idx[trim:len(idx) - trim]] = True
    return _take(frames, np.flatnonzero(keep))


def _take(frames: Frames, idx: np.ndarray) -> Frames:
    return Frames(frames.tokens[idx], frames.timestamps[idx], frames.x[idx], frames.y[idx], frames.scenes[idx])


def greedy_database(xy: np.ndarray, spacing: float = 1.0) -> np.ndarray:
    """Boolean mask: frame i (in the given order) joins when its nearest earlier member is > spacing away.

    Uses a hash grid of `spacing`-sized cells, so only the 3x3 neighbourhood is searched.
    """
    xy = np.asarray(xy, dtype=np.float64)
    mask = np.zeros(len(xy), dtype=bool)
    cells: dict[tuple[int, int], list[int]] = {}
    s2 = spacing * spacing
    keys = np.floor(xy / spacing).astype(np.int64)
    for i in range(len(xy)):
        cx, cy = int(keys[i, 0]), int(keys[i, 1])
        near = False
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for j in cells.get((cx + dx, cy + dy), ()):
                    d = xy[i] - xy[j]
                    if d[0] * d[0] + d[1] * d[1] <= s2:
                        near = True
                        break
                if near:
                    break
            if near:
                break
        if not near:
            mask[i] = True
            cells.setdefault((cx, cy), []).append(i)
    return mask


def has_neighbour(query_xy: np.ndarray, db_xy: np.ndarray, radius: float, chunk: int = 2048) -> np.ndarray:
    """Boolean mask: query has a database point at distance <= radius."""
    query_xy = np.asarray(query_xy, dtype=np.float64).reshape(-1, 2)
    db_xy = np.asarray(db_xy, dtype=np.float64).reshape(-1, 2)
    out = np.zeros(len(query_xy), dtype=bool)
    if len(db_xy) == 0:
        return out
    r2 = radius * radius
    for s in range(0, len(query_xy), chunk):
        q = query_xy[s:s + chunk]
        d2 = ((q[:, None, :] - db_xy[None, :, :]) ** 2).sum(-1)
        out[s:s + chunk] = (d2 <= r2).any(1)
    return out


def boston_split(frames: Frames, params: SplitParams = SplitParams(), trim: bool = True) -> dict:
    """The four sets (lists of sample tokens, each in time order) and the counts of every step.

    `frames` are all frames of the location; with `trim=False` the scene-end trimming is assumed
    done already.
    """
    n_all = len(frames.tokens)
    if trim:
        frames = trim_scenes(frames, params.trim)
    if len(frames.tokens) == 0:
        raise CRPlaceError(f"split: no frames left in location {params.location!r} after dropping {params.trim} samples at each scene end")
    order = np.lexsort((frames.tokens, frames.timestamps))
    f = _take(frames, order)
    xy = np.stack([f.x, f.y], 1)
    t_days = (f.timestamps - f.timestamps.min()) / US_PER_DAY
    early = t_days < params.split_days
    early_idx, late_idx = np.flatnonzero(early), np.flatnonzero(~early)

    in_db = greedy_database(xy[early_idx], params.db_spacing)
    db_idx = early_idx[in_db]
    train_idx = early_idx[~in_db]
    db_xy = xy[db_idx]
    train_keep = has_neighbour(xy[train_idx], db_xy, params.pos_radius)
    late_keep = has_neighbour(xy[late_idx], db_xy, params.pos_radius)
    train_idx, late_q = train_idx[train_keep], late_idx[late_keep]

    n = len(late_q)
    pick = np.random.RandomState(params.seed).choice(n, int(params.val_fraction * n), replace=False)
    is_val = np.zeros(n, dtype=bool)
    is_val[pick] = True
    sets = {
        "database": f.tokens[db_idx].tolist(),
        "train": f.tokens[train_idx].tolist(),
        "val": f.tokens[late_q[is_val]].tolist(),
        "test": f.tokens[late_q[~is_val]].tolist(),
    }
    counts = {
        "frames": n_all,
        "after_trim": int(len(frames.tokens)),
        "early": int(len(early_idx)),
        "late": int(len(late_idx)),
        "train_dropped": int((~train_keep).sum()),
        "late_dropped": int((~late_keep).sum()),
        **{k: len(v) for k, v in sets.items()},
    }
    return {"sets": sets, "counts": counts, "params": params.to_dict()}


# ---------------------------------------------------------------------------- from datasets

SPLIT_CHANNEL = "RADAR_FRONT"


def collect_frames(datasets, location: str = "boston-seaport", trim: int = 2):
    """Frames of every scene in `location` over `datasets` (trainval first, then test).

    Position and timestamp are those of the RADAR_FRONT key frame (its ego pose). Returns
    (Frames after trimming, {token: version}, number of frames before trimming).
    """
    tokens, ts, xs, ys, scenes, version_of = [], [], [], [], [], {}
    n_before = 0
    locations = set()
    for ds in datasets:
        for scene in ds.scenes():
            loc = ds.location(scene)
            locations.add(loc)
            if loc != location:
                continue
            samples = list(ds.scene_samples(scene["token"]))
            n_before += len(samples)
            samples = samples[trim:len(samples) - trim] if len(samples) > 2 * trim else []
            for s in samples:
                sd = ds.sample_data(s, SPLIT_CHANNEL)
                pose = ds.get("ego_pose", sd["ego_pose_token"])
                tokens.append(s["token"])
                ts.append(int(sd["timestamp"]))
                xs.append(float(pose["translation"][0]))
                ys.append(float(pose["translation"][1]))
                scenes.append(scene["name"])
                version_of[s["token"]] = getattr(ds, "version", None)
    if n_before == 0:
        have = ", ".join(sorted(locations)) or "none"
        raise CRPlaceError(f"no scene in location {location!r} (locations present: {have})")
    return Frames(tokens, ts, xs, ys, scenes), version_of, n_before


def split_datasets(datasets, params: SplitParams = SplitParams()) -> tuple[dict, dict]:
    """`boston_split` over the frames of `datasets`; returns (split dict, {token: version})."""
    frames, version_of, n_before = collect_frames(datasets, params.location, params.trim)
    out = boston_split(frames, params, trim=False)
    out["counts"]["frames"] = n_before
    return out, version_of
