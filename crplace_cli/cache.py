"""The sample cache that `crplace preprocess` writes, and its reader `SampleCache`.

A cache is a directory:

- `split.json` -- `{"sets": {"database"|"train"|"val"|"test": [token, ...]}, "params": {...},
  "counts": {...}, "skipped": [{"token", "error"}]}`; written last, so its presence (with
  `samples.h5`) means the cache is complete.
- `samples.h5` -- attributes `kind="sample_cache"`, `format_version`, `image_height`,
  `image_width`, `image_fit` (crop | full; absent in older caches = crop), `sweeps`, `cameras`, `radar_fields` (JSON lists), `dataroot`, `versions`,
  `params`, `tool_version`, `created`. While preprocessing runs it is `samples.h5.partial`.
  - `samples/<token>/` one group per sample (attribute `complete` set last):
    - `images` [6] variable-length uint8: JPEG bytes at model resolution (H x W), camera order
      `models.batch.CAMERAS`;
    - `intrinsics` [6,3,3] float32, the source image's camera matrix (calibrated_sensor);
    - `cam2lidar` [6,4,4] float32, camera -> LIDAR_TOP frame of the key frame (through the
      global frame with each sensor's own ego pose, as BEVFusion does);
    - `img_aug` [6,3,3] float32, source pixel -> model pixel (resize + crop);
    - `radar` [P, 11] float32, columns `radar_fields` = x, y, z, vx_comp, vy_comp, rcs, dyn_prop,
      invalid_state, time_lag, dynamic (0/1), channel (index into models.batch.RADARS), in the
      LIDAR_TOP frame (DESIGN §4);
    - `depth` [M, 3] uint16 (u, v, depth in cm) sparse LIDAR_TOP depth at model resolution,
      integer pixel u (column), v (row), nearest point per pixel; camera i owns rows
      `depth_offsets[i]:depth_offsets[i+1]` (`depth_offsets` [7] int64);
    - `pose` [7] float64 (tx, ty, tz, qw, qx, qy, qz): the global ego pose of the RADAR_FRONT key
      frame -- the very pose the split uses, so the split, training positives and the metrics
      agree on every distance;
    - `lidar_pose` [7] float64: the global pose of the LIDAR_TOP sensor at the key frame (the frame
      all geometry above is in);
    - attributes `token`, `timestamp` (sample timestamp, µs), `scene_name`, `conditions`
      (uint8 bit flags: 1 rain, 2 night), `version`.
  - `index/` `tokens`, `scene_names`, `poses`, `lidar_poses`, `timestamps`, `conditions`: one
    row per sample of the split, so metadata reads are vectorised.
"""
from __future__ import annotations

import io
import json
import os

import numpy as np

from typing import NamedTuple

from .errors import CRPlaceError

COND_RAIN, COND_NIGHT = 1, 2  # condition bit flags of the cache (and of descriptor files)


class Needs(NamedTuple):
    """What to read of a sample: the first `cameras` cameras' JPEGs and geometry (0: none), the
    radar points, the LiDAR depth maps. A model's own needs: `Needs.of(model)`."""

    cameras: int = 6
    radar: bool = True
    depth: bool = False

    @classmethod
    def of(cls, model, depth: bool = False) -> "Needs":
        """The inputs `model.forward` reads (`models.network.CRPlaceNet.needs`), plus depth maps
        when the loss wants them."""
        return cls(**model.needs, depth=depth)


def decoded_nbytes(sample: dict) -> int:
    """Bytes held by the arrays of one decoded sample (what a DecodedStore counts)."""
    return sum(a.nbytes for a in sample.values() if isinstance(a, np.ndarray))


class DecodedStore:
    """Decoded samples kept in memory for reuse, up to `max_bytes` in all (None: no cap).

    A sample is stored after its first decode and reused after. Once the next sample would pass
    the cap, nothing more is stored: the samples beyond it are decoded on every use. (Dropping the
    least recently used instead would miss on every sample of a cyclic pass larger than the cap,
    such as validation's database scan, and evict the training samples with it; a full store still
    serves cap / total of the requests.) One store can serve several caches (`crplace train` gives
    the main cache and every --extra-anchors cache the same one), so the cap holds for the process.
    Decoding is deterministic: what is not stored changes speed, never a result."""

    def __init__(self, max_bytes: int | None = None):
        if max_bytes is not None and max_bytes < 0:
            raise CRPlaceError(f"in-memory cap must be >= 0 bytes, not {max_bytes}")
        self.max_bytes = max_bytes
        self.nbytes = 0
        self.refused = 0                      # samples not stored because the store was full
        self._items: dict = {}                # (h5 path, token, needs) -> decoded arrays

    def __len__(self) -> int:
        return len(self._items)

    def get(self, key):
        """The stored sample or None."""
        return self._items.get(key)

    def put(self, key, sample: dict) -> None:
        if key in self._items:
            return
        size = decoded_nbytes(sample)
        if self.max_bytes is not None and self.nbytes + size > self.max_bytes:
            self.refused += 1
            return
        self._items[key] = sample
        self.nbytes += size


class SampleCache:
    """Read access to a cache directory. Keeps the HDF5 file open (reopened after a fork).

    `keep_decoded`: False or None (decode on every request), True (keep every decoded sample: a
    DecodedStore without a cap), or a DecodedStore (capped, or shared with other caches)."""

    def __init__(self, path, keep_decoded: "bool | DecodedStore | None" = False):
        import h5py

        self.path = os.fspath(path)
        if isinstance(keep_decoded, DecodedStore):
            self._decoded = keep_decoded
        else:
            self._decoded = DecodedStore() if keep_decoded else None
        if os.path.isfile(self.path) and self.path.endswith(".h5"):
            self.path = os.path.dirname(os.path.abspath(self.path))
        if not os.path.isdir(self.path):
            raise CRPlaceError(f"{self.path}: no such cache directory (make one with crplace preprocess)")
        self.h5_path = os.path.join(self.path, "samples.h5")
        split_path = os.path.join(self.path, "split.json")
        if not os.path.exists(self.h5_path) or not os.path.exists(split_path):
            if os.path.exists(self.h5_path + ".partial") or os.path.exists(self.h5_path):
                raise CRPlaceError(f"{self.path}: cache is incomplete (preprocess did not finish); rerun crplace preprocess with the same -o to resume")
            raise CRPlaceError(f"{self.path}: not a sample cache (no samples.h5 / split.json; make one with crplace preprocess)")
        try:
            with open(split_path) as f:
                doc = json.load(f)
            self.split = {s: list(doc["sets"][s]) for s in doc["sets"]}
        except KeyError as e:
            raise CRPlaceError(f"{split_path}: malformed split file (no {e} entry; run crplace preprocess again)") from None
        except (ValueError, TypeError) as e:
            raise CRPlaceError(f"{split_path}: malformed split file ({e})") from None
        self.params = doc.get("params", {})
        self.counts = doc.get("counts", {})
        self.skipped = doc.get("skipped", [])
        try:
            h5 = h5py.File(self.h5_path, "r")
        except OSError as e:
            raise CRPlaceError(f"{self.h5_path}: cannot open as HDF5 ({e})") from None
        self._h5, self._pid = h5, os.getpid()
        a = h5.attrs
        if a.get("kind") != "sample_cache":
            h5.close()
            raise CRPlaceError(f"{self.h5_path}: not a sample cache (kind={a.get('kind')!r})")
        self.attrs = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in a.items()}
        self.image_size = (int(a["image_height"]), int(a["image_width"]))
        self.image_fit = str(a.get("image_fit", "crop"))   # caches before the attribute were cropped
        self.radar_fields = tuple(json.loads(a["radar_fields"]))
        self.cameras = tuple(json.loads(a["cameras"]))
        self.has_depth = bool(a.get("depth", False))
        if "index" not in h5:
            raise CRPlaceError(f"{self.h5_path}: sample cache has no index (incomplete file)")
        idx = h5["index"]
        self._tokens = [t.decode() if isinstance(t, bytes) else str(t) for t in idx["tokens"][()]]
        self._row = {t: i for i, t in enumerate(self._tokens)}
        self._poses = idx["poses"][()]
        self._lidar_poses = idx["lidar_poses"][()]
        self._timestamps = idx["timestamps"][()].astype(np.int64)
        self._conditions = idx["conditions"][()].astype(np.uint8)
        self._scenes = [s.decode() if isinstance(s, bytes) else str(s) for s in idx["scene_names"][()]]
        for s, toks in self.split.items():
            missing = [t for t in toks if t not in self._row]
            if missing:
                raise CRPlaceError(f"{self.h5_path}: set {s!r} lists {len(missing)} samples not in the cache (e.g. {missing[0]})")

    # ---------------------------------------------------------------- files
    def _file(self):
        if self._pid != os.getpid():  # forked (DataLoader worker): an HDF5 handle must not be shared
            import h5py

            self._h5 = h5py.File(self.h5_path, "r")
            self._pid = os.getpid()
        return self._h5

    def close(self) -> None:
        if self._h5 is not None and self._pid == os.getpid():
            self._h5.close()
        self._h5 = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __getstate__(self):  # picklable for spawn-based workers: reopen there
        st = dict(self.__dict__)
        st["_h5"], st["_pid"] = None, -1
        return st

    def __setstate__(self, st):
        self.__dict__.update(st)

    # ---------------------------------------------------------------- metadata
    def tokens(self, set_name: str) -> list:
        if set_name not in self.split:
            raise CRPlaceError(f"{self.path}: no set {set_name!r} (sets: {', '.join(self.split)})")
        if not self.split[set_name]:
            raise CRPlaceError(f"{self.path}: set {set_name!r} is empty")
        return list(self.split[set_name])

    def _rows(self, tokens) -> np.ndarray:
        try:
            return np.array([self._row[t] for t in tokens], dtype=np.int64)
        except KeyError as e:
            raise CRPlaceError(f"{self.h5_path}: no sample {e.args[0]!r} in the cache") from None

    def meta(self, tokens) -> dict:
        """poses [N,7] (RADAR_FRONT ego pose, global), lidar_poses [N,7], timestamps, scene_names,
        conditions uint8 [N], xy [N,2] (= poses[:, :2], the split's positions)."""
        rows = self._rows(tokens)
        poses = self._poses[rows].astype(np.float64).reshape(-1, 7)
        return {
            "tokens": list(tokens),
            "poses": poses,
            "lidar_poses": self._lidar_poses[rows].astype(np.float64).reshape(-1, 7),
            "timestamps": self._timestamps[rows],
            "scene_names": [self._scenes[i] for i in rows],
            "conditions": self._conditions[rows],
            "xy": poses[:, :2].copy(),
        }

    # ---------------------------------------------------------------- samples
    def _group(self, token):
        h5 = self._file()
        try:
            return h5["samples"][token]
        except KeyError:
            raise CRPlaceError(f"{self.h5_path}: no sample {token!r} in the cache") from None

    def sample(self, token: str, with_depth: bool = False, cameras: int | None = None, with_radar: bool = True) -> dict:
        """Raw arrays of one sample: images uint8 [N,H,W,3] (the first `cameras` cameras, default
        all), intrinsics, cam2lidar, img_aug (the same N), radar [P, F] (columns `radar_fields`)
        unless `with_radar` is false, and depth [N,H,W] float32 when asked."""
        grp = self._group(token)

        def g(name):            # a dataset of the sample; a missing one is a damaged cache, not a bug
            try:
                return grp[name]
            except KeyError:
                raise CRPlaceError(f"{self.h5_path}: sample {token} lacks its {name!r} dataset (the cache is damaged; "
                                   "run crplace preprocess again)") from None

        H, W = self.image_size
        n = len(self.cameras) if cameras is None else cameras
        out = {
            "images": decode_images(g("images")[:n] if n else (), (H, W), f"{self.h5_path}: sample {token}"),
            "intrinsics": g("intrinsics")[:n],
            "cam2lidar": g("cam2lidar")[:n],
            "img_aug": g("img_aug")[:n],
        }
        if with_radar:
            radar, nf = g("radar")[()], len(self.radar_fields)
            if radar.ndim > 2 or radar.size % nf or (radar.ndim == 2 and radar.size and radar.shape[1] != nf):
                raise CRPlaceError(f"{self.h5_path}: sample {token}: radar is {list(radar.shape)}, not points x {nf} "
                                   "fields (the cache is damaged; run crplace preprocess again)")
            out["radar"] = radar.reshape(-1, nf)
        if with_depth:
            if "depth" not in grp:
                raise CRPlaceError(f"{self.h5_path}: sample {token} has no LiDAR depth")
            out["depth"] = rasterise_depth(g("depth")[()], g("depth_offsets")[()][: n + 1], (H, W))
        return out

    def decode(self, token: str, needs: Needs = Needs()) -> dict:
        """One sample as `collate` takes it, reading only what `needs` asks for: images uint8
        [N,H,W,3] and the camera geometry of the first `needs.cameras` cameras, static radar
        [P, RADAR_FEATURES] and dynamic x, y [Q, 2] split by the dynamic flag (empty without
        `needs.radar`), depth [N,H,W] with `needs.depth`. With `keep_decoded` the result is kept
        and reused (the arrays are never modified: collate copies)."""
        store = self._decoded  # None for dataroot.DatarootSamples, which borrows this method
        if store is not None:
            key = (self.h5_path, token, needs)  # with the file: one store may serve several caches
            hit = store.get(key)
            if hit is not None:
                return hit
        from models.batch import RADAR_FEATURES

        s = self.sample(token, needs.depth, needs.cameras, needs.radar)
        if needs.radar:
            r = s.pop("radar")
            dyn = r[:, self.radar_fields.index("dynamic")] > 0.5
            cols = [self.radar_fields.index(c) for c in RADAR_FEATURES]
            xy = [self.radar_fields.index("x"), self.radar_fields.index("y")]
            s["static"] = np.ascontiguousarray(r[~dyn][:, cols], np.float32)
            s["dynamic"] = np.ascontiguousarray(r[dyn][:, xy], np.float32)
        else:
            s["static"] = np.zeros((0, len(RADAR_FEATURES)), np.float32)
            s["dynamic"] = np.zeros((0, 2), np.float32)
        if store is not None:
            store.put(key, s)
        return s

    def batch(self, tokens, with_depth: bool = False, needs: Needs | None = None):
        """A `models.batch.Batch` of these samples (see `collate`); `needs` defaults to
        everything, depth as `with_depth` says."""
        tokens = list(tokens)
        if not tokens:
            raise CRPlaceError("batch: no tokens given")
        needs = needs or Needs(cameras=len(self.cameras), depth=with_depth)
        return collate([self.decode(t, needs) for t in tokens])

    # ---------------------------------------------------------------- summary
    def summary(self) -> dict:
        """What `crplace info` prints."""
        cond = {"rain": 0, "night": 0, "clear_day": 0}
        for c in self._conditions:
            cond["rain"] += int(c & COND_RAIN > 0)
            cond["night"] += int(c & COND_NIGHT > 0)
            cond["clear_day"] += int(c == 0)
        return {
            "kind": "sample_cache",
            "path": os.path.abspath(self.path),
            "format_version": self.attrs.get("format_version"),
            "image_size": list(self.image_size),
            "sweeps": self.attrs.get("sweeps"),
            "depth": self.has_depth,
            "dataroot": self.attrs.get("dataroot"),
            "versions": json.loads(self.attrs.get("versions", "[]")),
            "sets": {s: len(v) for s, v in self.split.items()},
            "samples": len(self._tokens),
            "scenes": len(set(self._scenes)),
            "conditions": cond,
            "skipped": len(self.skipped),
            "counts": self.counts,
            "params": self.params,
            "size_mb": round(os.path.getsize(self.h5_path) / 2**20, 2),
        }


EXTRA_OFFSET_M = 100_000.0  # x shift of extra cache k's positions (k * 100 km): no pair crosses caches


class CacheUnion:
    """A training view of a main cache plus extra caches (`crplace train --extra-anchors`): their
    train and database samples become the sets `extra_train` and `extra_database`, anchors and
    positives only; validation and test stay the main cache's. Positions of extra cache k are shifted
    by k * EXTRA_OFFSET_M in x and its scene names prefixed `k:`, so a positive or an in-batch
    non-negative never pairs samples of two caches (caches of one map share its coordinates)."""

    def __init__(self, main: SampleCache, extras: list):
        self.main, self.caches = main, [main, *extras]
        for c in extras:
            check_training_cache(c, sets=("database", "train"))
            check_images_match(c, main.image_size, main.image_fit, who=f"the main cache {main.path}")
            if c.radar_fields != main.radar_fields or c.cameras != main.cameras:
                raise CRPlaceError(f"{c.path}: other cameras or radar fields than the main cache {main.path}")
        self.split = {s: list(v) for s, v in main.split.items()}
        self.split["extra_train"], self.split["extra_database"] = [], []
        self._owner = {t: 0 for s in main.split.values() for t in s}
        for k, c in enumerate(extras, 1):
            for s in ("train", "database"):
                for t in c.split[s]:
                    if t in self._owner:
                        raise CRPlaceError(f"{c.path}: sample {t} is also in {self.caches[self._owner[t]].path}; pass each cache once")
                    self._owner[t] = k
                    self.split["extra_" + s].append(t)
        for a in ("path", "h5_path", "image_size", "image_fit", "radar_fields", "cameras", "params", "counts", "attrs", "has_depth"):
            setattr(self, a, getattr(main, a))  # every extra has depth too: check_training_cache above

    @property
    def _decoded(self):  # in-memory mode is the main cache's (train gives every cache its store)
        return self.main._decoded

    def tokens(self, set_name: str) -> list:  # the main cache's sets (TupleIndex reads the extra ones from split)
        return self.main.tokens(set_name)

    def _cache_of(self, token):
        try:
            return self.caches[self._owner[token]]
        except KeyError:
            raise CRPlaceError(f"{self.main.h5_path}: no sample {token!r} in the cache or its extra caches") from None

    def meta(self, tokens) -> dict:
        tokens = list(tokens)
        if not tokens:
            return self.main.meta(tokens)
        k = np.array([self._owner.get(t, 0) for t in tokens], np.int64)
        parts = [(i, self.caches[i].meta([t for t, ki in zip(tokens, k) if ki == i])) for i in np.unique(k)]
        out = {"tokens": tokens}
        for key in ("poses", "lidar_poses", "timestamps", "conditions"):
            ref = parts[0][1][key]
            arr = np.empty((len(tokens), *ref.shape[1:]), ref.dtype)
            for i, m in parts:
                arr[k == i] = m[key]
            out[key] = arr
        names = np.empty(len(tokens), object)
        for i, m in parts:
            names[k == i] = [n if i == 0 else f"{i}:{n}" for n in m["scene_names"]]
        out["scene_names"] = list(names)
        for key in ("poses", "lidar_poses"):
            out[key][:, 0] += k * EXTRA_OFFSET_M
        out["xy"] = out["poses"][:, :2].copy()
        return out

    def decode(self, token: str, needs: Needs = Needs()) -> dict:
        return self._cache_of(token).decode(token, needs)

    batch = SampleCache.batch  # the same collation, over this decode()

    def close(self) -> None:
        for c in self.caches:
            c.close()


def decode_images(jpegs, hw, where: str) -> np.ndarray:
    """The cache's JPEG bytes (one per camera) -> uint8 [N_cam, H, W, 3]; `where` names the sample in errors."""
    from PIL import Image

    imgs = []
    for i, b in enumerate(jpegs):
        raw = b.tobytes() if hasattr(b, "tobytes") else bytes(b)
        try:
            im = np.asarray(Image.open(io.BytesIO(raw)).convert("RGB"))
        except OSError as e:
            raise CRPlaceError(f"{where} camera {i}: bad JPEG ({e})") from None
        if im.shape[:2] != tuple(hw):
            raise CRPlaceError(f"{where} camera {i}: image {im.shape[1]}x{im.shape[0]}, expected {hw[1]}x{hw[0]}")
        imgs.append(im)
    return np.stack(imgs) if imgs else np.zeros((0, *hw, 3), np.uint8)


def collate(samples: list) -> "Batch":
    """`SampleCache.decode` outputs -> a `models.batch.Batch`: images float32 in [0, 1]
    [B,N,3,H,W], static radar points with their sample index, dynamic x, y with theirs, depth
    [B,N,H,W] when the samples hold it. The one place samples become a batch (training,
    validation, build-db, the DataLoader of `loader.py`)."""
    import torch

    from models.batch import RADAR_FEATURES, Batch

    def stacked(key):
        return torch.from_numpy(np.stack([s[key] for s in samples]))

    def points(key, width):
        arr = np.concatenate([s[key] for s in samples]).astype(np.float32, copy=False)
        idx = np.concatenate([np.full(len(s[key]), b, np.int64) for b, s in enumerate(samples)])
        return torch.from_numpy(arr).reshape(-1, width), torch.from_numpy(idx)

    radar_points, radar_batch = points("static", len(RADAR_FEATURES))
    dynamic_points, dynamic_batch = points("dynamic", 2)
    return Batch(
        images=stacked("images").permute(0, 1, 4, 2, 3).float().div_(255.0),
        intrinsics=stacked("intrinsics").float(),
        cam2lidar=stacked("cam2lidar").float(),
        img_aug=stacked("img_aug").float(),
        radar_points=radar_points,
        radar_batch=radar_batch,
        dynamic_points=dynamic_points,
        dynamic_batch=dynamic_batch,
        depth=stacked("depth") if "depth" in samples[0] else None,
    )


def rasterise_depth(depth: np.ndarray, offsets: np.ndarray, hw) -> np.ndarray:
    """Sparse (u, v, depth cm) uint16 rows per camera -> dense [N_cam, H, W] float32 metres, 0 = none."""
    H, W = hw
    n = len(offsets) - 1
    out = np.zeros((n, H, W), np.float32)
    for i in range(n):
        d = depth[offsets[i]:offsets[i + 1]]
        if len(d):
            u, v = d[:, 0].astype(np.int64), d[:, 1].astype(np.int64)
            ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
            out[i, v[ok], u[ok]] = d[ok, 2].astype(np.float32) / 100.0
    return out


def check_training_cache(cache: SampleCache, sets=("database", "train", "val")) -> None:
    """Raise CRPlaceError unless the cache has what training needs: the sets non-empty, depth."""
    for s in sets:
        if not cache.split.get(s):
            raise CRPlaceError(f"{cache.path}: set {s!r} is empty; training needs {', '.join(sets)} (a larger dataset, or check --location)")
    if not cache.has_depth:
        raise CRPlaceError(f"{cache.path}: cache has no LiDAR depth; rerun crplace preprocess")


def check_images_match(cache, image_size, image_fit: str, who: str = "the model") -> None:
    """One-line error when a cache's images were made at another size or fit than `who` expects
    (a model trained on whole frames must not be fed bottom crops, and the other way round)."""
    (h, w), fit = tuple(cache.image_size), getattr(cache, "image_fit", "crop")
    if (h, w) != tuple(image_size) or fit != image_fit:
        raise CRPlaceError(f"{cache.path}: cache images are {h}x{w} ({fit}) but {who} expects "
                           f"{image_size[0]}x{image_size[1]} ({image_fit}); preprocess again with "
                           f"--image-size {image_size[0]}x{image_size[1]} --image-fit {image_fit}")
