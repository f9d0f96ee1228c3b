"""Samples to look at: one token's cameras and radar points from a sample cache or a nuScenes
dataroot (the sources of `crplace show` and of the eval report's gallery).

A dataroot sample is read exactly as `crplace preprocess` would store it (`dataroot.DatarootSamples`,
the reader `build-db` / `query` stream new scans with), so a picture from a dataroot and one from
its cache agree, and its `batch` is the same `models.batch.Batch` as `SampleCache.batch`.
"""
from __future__ import annotations

import os

import numpy as np

from .cache import SampleCache, check_images_match
from .dataroot import DatarootSamples, versions_of
from .errors import CRPlaceError
from .preprocess import PreprocessConfig


def describe(src, token: str) -> dict:
    """{token, scene, x, y, conditions} of a sample of a cache or a dataroot."""
    if isinstance(src, DatarootSamples) and token not in src.version_of:
        raise CRPlaceError(f"{src.where}: no sample {token!r}")
    m = src.meta([token])
    return {"token": token, "scene": m["scene_names"][0], "x": float(m["poses"][0, 0]), "y": float(m["poses"][0, 1]),
            "conditions": int(m["conditions"][0])}


def check_source(path) -> None:
    """Raise (one line) unless PATH is a sample cache or a nuScenes dataroot (a version folder
    with scene.json, all 13 table files present); cheap: no table is read."""
    from .encode import is_cache

    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(2, "no such sample cache or dataroot", path)
    cache = is_cache(path)
    is_root = os.path.isdir(path) and any(os.path.isfile(os.path.join(path, v, "scene.json")) for v in os.listdir(path))
    if not (cache or is_root):
        raise CRPlaceError(f"{path}: not a sample cache (split.json + samples.h5) or nuScenes dataroot "
                           "(a version folder with scene.json)")
    if is_root and not cache:
        from .nuscenes.tables import check_tables

        for v in sorted(os.listdir(path)):
            if os.path.isfile(os.path.join(path, v, "scene.json")):
                check_tables(os.path.join(path, v))


def open_samples(path, image_size=None, image_fit: str = "crop"):
    """A `SampleCache` or a `DatarootSamples` for PATH. `image_size` (H, W) and `image_fit`: what a
    model needs (a cache must match them; a dataroot is resized so; default the preprocess size)."""
    from .encode import is_cache

    check_source(path)
    if not is_cache(path):
        return DatarootSamples(path, versions_of(path, None), image_size or PreprocessConfig().image_size, image_fit)
    src = SampleCache(path)
    if image_size is not None:
        try:
            check_images_match(src, image_size, image_fit)
        except CRPlaceError:
            src.close()
            raise
    return src


def radar_xy(src, sample: dict) -> tuple[np.ndarray, np.ndarray]:
    """(static x, y [P, 2], dynamic x, y [Q, 2]) of a sample's radar points (LIDAR_TOP frame)."""
    f = list(src.radar_fields)
    r = sample["radar"]
    xy = r[:, [f.index("x"), f.index("y")]].astype(np.float64)
    dyn = r[:, f.index("dynamic")] > 0.5
    return xy[~dyn], xy[dyn]
