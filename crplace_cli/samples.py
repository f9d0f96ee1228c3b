"""Samples to look at: one token's cameras and radar points from a sample cache or a nuScenes
dataroot (the sources of `crplace show` and of the eval report's gallery).

A dataroot sample is read exactly as `crplace preprocess` would store it (`process_sample`), so
a picture from a dataroot and one from its cache agree; `DatarootSamples.batch` builds the same
`models.batch.Batch` as `SampleCache.batch`, for a forward pass with a checkpoint.
"""
from __future__ import annotations

import io
import os

import numpy as np

from .cache import SampleCache
from .errors import CRPlaceError
from .preprocess import CAMERAS, RADAR_FIELDS, PreprocessConfig


class DatarootSamples:
    """Samples of a nuScenes dataroot (every version folder, or `version`), read on demand."""

    radar_fields = RADAR_FIELDS
    cameras = CAMERAS
    _decoded = None                # never kept in memory
    decode = SampleCache.decode    # the same per-sample split and Batch assembly as a cache,
    batch = SampleCache.batch      # from this class's `sample`

    def __init__(self, dataroot, image_size=PreprocessConfig().image_size, version: str | None = None):
        from .encode import _versions_of
        from .nuscenes import open_dataset

        self.path = os.fspath(dataroot)
        self.image_size = tuple(image_size)
        self.datasets = {v: open_dataset(self.path, v) for v in _versions_of(self.path, version)}
        self._records: dict = {}

    def record(self, token: str) -> dict:
        """What the cache would hold for `token` (see `preprocess.process_sample`)."""
        from .preprocess import _find_version, process_sample

        if token not in self._records:
            v = _find_version(self.datasets, token)
            if v is None:
                raise CRPlaceError(f"{self.path}: no sample {token!r} (versions {', '.join(self.datasets)})")
            self._records[token] = process_sample(self.datasets[v], token, PreprocessConfig(image_size=self.image_size))
        return self._records[token]

    def sample(self, token: str, with_depth: bool = False, cameras: int | None = None, with_radar: bool = True) -> dict:
        """As `SampleCache.sample` (the first `cameras` cameras, radar unless `with_radar` is false)."""
        from PIL import Image

        if with_depth:
            raise CRPlaceError(f"{self.path}: depth is read from a cache only")
        r = self.record(token)
        n = len(self.cameras) if cameras is None else cameras
        h, w = self.image_size
        images = [np.asarray(Image.open(io.BytesIO(b)).convert("RGB")) for b in r["images"][:n]]
        out = {"images": np.stack(images) if images else np.zeros((0, h, w, 3), np.uint8),
               "intrinsics": r["intrinsics"][:n], "cam2lidar": r["cam2lidar"][:n], "img_aug": r["img_aug"][:n]}
        if with_radar:
            out["radar"] = r["radar"]
        return out

    def describe(self, token: str) -> dict:
        r = self.record(token)
        return {"token": token, "scene": r["scene_name"], "x": float(r["pose"][0]), "y": float(r["pose"][1]),
                "conditions": int(r["conditions"])}

    def close(self) -> None:
        self._records.clear()


def describe(src, token: str) -> dict:
    """{token, scene, x, y, conditions} of a sample of a cache or a dataroot."""
    if isinstance(src, DatarootSamples):
        return src.describe(token)
    m = src.meta([token])
    return {"token": token, "scene": m["scene_names"][0], "x": float(m["xy"][0, 0]), "y": float(m["xy"][0, 1]),
            "conditions": int(m["conditions"][0])}


def check_source(path) -> None:
    """Raise (one line) unless PATH is a sample cache or a nuScenes dataroot (a version folder
    with scene.json); cheap: no table is read."""
    from .encode import is_cache

    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(2, "no such sample cache or dataroot", path)
    is_root = os.path.isdir(path) and any(os.path.isfile(os.path.join(path, v, "scene.json")) for v in os.listdir(path))
    if not (is_cache(path) or is_root):
        raise CRPlaceError(f"{path}: not a sample cache (split.json + samples.h5) or nuScenes dataroot "
                           "(a version folder with scene.json)")


def open_samples(path, image_size=None):
    """A `SampleCache` or a `DatarootSamples` for PATH. `image_size` (H, W): the size a model
    needs (a cache must match it; a dataroot is resized to it; default the preprocess size)."""
    from .encode import is_cache

    check_source(path)
    if not is_cache(path):
        return DatarootSamples(path, image_size or PreprocessConfig().image_size)
    src = SampleCache(path)
    if image_size is not None and tuple(src.image_size) != tuple(image_size):
        src.close()
        raise CRPlaceError(f"{path}: cache images are {src.image_size[0]}x{src.image_size[1]} but the model expects "
                           f"{image_size[0]}x{image_size[1]}")
    return src


def radar_xy(src, sample: dict) -> tuple[np.ndarray, np.ndarray]:
    """(static x, y [P, 2], dynamic x, y [Q, 2]) of a sample's radar points (LIDAR_TOP frame)."""
    f = list(src.radar_fields)
    r = sample["radar"]
    xy = r[:, [f.index("x"), f.index("y")]].astype(np.float64)
    dyn = r[:, f.index("dynamic")] > 0.5
    return xy[~dyn], xy[dyn]
