"""The sample cache that `crplace preprocess` writes, and its reader `SampleCache`.

A cache is a directory:

- `split.json` -- `{"sets": {"database"|"train"|"val"|"test": [token, ...]}, "params": {...},
  "counts": {...}, "skipped": [{"token", "error"}]}`; written last, so its presence (with
  `samples.h5`) means the cache is complete.
- `samples.h5` -- attributes `kind="sample_cache"`, `format_version`, `image_height`,
  `image_width`, `sweeps`, `cameras`, `radar_fields` (JSON lists), `dataroot`, `versions`,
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

from .errors import CRPlaceError

COND_RAIN, COND_NIGHT = 1, 2  # condition bit flags of the cache (and of descriptor files)


class SampleCache:
    """Read access to a cache directory. Keeps the HDF5 file open (reopened after a fork)."""

    def __init__(self, path):
        import h5py

        self.path = os.fspath(path)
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
        except (ValueError, KeyError, TypeError) as e:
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

    def sample(self, token: str, with_depth: bool = False) -> dict:
        """Raw arrays of one sample: images uint8 [6,H,W,3], intrinsics, cam2lidar, img_aug,
        radar [P, F] (columns `radar_fields`), and depth [6,H,W] float32 when asked."""
        g = self._group(token)
        H, W = self.image_size
        out = {
            "images": decode_images(g["images"][()], (H, W), f"{self.h5_path}: sample {token}"),
            "intrinsics": g["intrinsics"][()],
            "cam2lidar": g["cam2lidar"][()],
            "img_aug": g["img_aug"][()],
            "radar": g["radar"][()].reshape(-1, len(self.radar_fields)),
        }
        if with_depth:
            if "depth" not in g:
                raise CRPlaceError(f"{self.h5_path}: sample {token} has no LiDAR depth")
            out["depth"] = rasterise_depth(g["depth"][()], g["depth_offsets"][()], (H, W))
        return out

    def batch(self, tokens, with_depth: bool = False):
        """A `models.batch.Batch` of these samples (see `collate`)."""
        tokens = list(tokens)
        if not tokens:
            raise CRPlaceError("batch: no tokens given")
        return collate([self.sample(t, with_depth) for t in tokens], self.radar_fields, with_depth)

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
    return np.stack(imgs)


def collate(samples: list, radar_fields, with_depth: bool = False):
    """A `models.batch.Batch` of `SampleCache.sample` dicts: images in [0, 1]; radar split into static
    points (columns RADAR_FEATURES) and dynamic x, y by the dynamic flag; depth [B,6,H,W] when asked.
    The one batching step of cached and of streamed (dataroot) samples, so both encode alike."""
    import torch

    from models.batch import RADAR_FEATURES, Batch

    radar_fields = tuple(radar_fields)
    cols = [radar_fields.index(c) for c in RADAR_FEATURES]
    xy_cols = [radar_fields.index("x"), radar_fields.index("y")]
    dyn_col = radar_fields.index("dynamic")
    rp, rb, dp, db = [], [], [], []
    for b, s in enumerate(samples):
        r = s["radar"]
        dyn = r[:, dyn_col] > 0.5
        rp.append(r[~dyn][:, cols])
        rb.append(np.full(int((~dyn).sum()), b, np.int64))
        dp.append(r[dyn][:, xy_cols])
        db.append(np.full(int(dyn.sum()), b, np.int64))
    images = torch.from_numpy(np.stack([s["images"] for s in samples])).permute(0, 1, 4, 2, 3).float().div_(255.0)
    return Batch(
        images=images,
        intrinsics=torch.from_numpy(np.stack([s["intrinsics"] for s in samples])).float(),
        cam2lidar=torch.from_numpy(np.stack([s["cam2lidar"] for s in samples])).float(),
        img_aug=torch.from_numpy(np.stack([s["img_aug"] for s in samples])).float(),
        radar_points=torch.from_numpy(np.concatenate(rp).astype(np.float32)).reshape(-1, len(RADAR_FEATURES)),
        radar_batch=torch.from_numpy(np.concatenate(rb)),
        dynamic_points=torch.from_numpy(np.concatenate(dp).astype(np.float32)).reshape(-1, 2),
        dynamic_batch=torch.from_numpy(np.concatenate(db)),
        depth=torch.from_numpy(np.stack([s["depth"] for s in samples])) if with_depth else None,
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
