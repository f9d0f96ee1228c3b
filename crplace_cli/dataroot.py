"""A nuScenes dataroot as a source of samples to encode, without a cache on disk.

`build-db DATAROOT` and `query MAP DATAROOT` read the samples they encode straight from the
dataroot: `--scene NAME` / `--sample TOKEN` name them (no split, no location filter: new scans are
in no split), a whole-dataroot run takes one split set. `DatarootSamples` has the reading side of
`SampleCache` (`path`, `image_size`, `meta`, `batch`), so `encode.encode_tokens_to_file` streams
it batch by batch: each batch is read and preprocessed in memory (`preprocess.process_sample`,
then `record_arrays`) and batched by `cache.collate`, the same steps a cached sample goes through.

Names and tokens are checked against the tables before any sensor file is read.
"""
from __future__ import annotations

import difflib
import hashlib
import os
import sys

import numpy as np

from .common import warn
from .cache import SampleCache
from .errors import CRPlaceError
from .preprocess import CAMERAS, RADAR_FIELDS


def versions_of(dataroot: str, version: str | None) -> list[str]:
    """The version folders to read: `--version` (comma-separated), else every one in the dataroot."""
    if version:
        return [v for v in version.split(",") if v]
    found = sorted(p for p in os.listdir(dataroot) if os.path.isfile(os.path.join(dataroot, p, "scene.json")))
    if not found:
        if os.path.exists(os.path.join(dataroot, "split.json")):   # a cache that lost its samples.h5
            raise CRPlaceError(f"{dataroot}: a sample cache without samples.h5 (incomplete or damaged; run crplace "
                               "preprocess again), and no nuScenes version folder either")
        raise CRPlaceError(f"{dataroot}: no nuScenes version folder (with scene.json) found; pass --version")
    return found


def read_sample_args(values, stdin=None) -> list[str]:
    """`--sample` values with `-` replaced by the tokens on `stdin` (one a line, blank lines skipped)."""
    out = []
    for v in values:
        if v == "-":
            got = [line.strip() for line in (stdin or sys.stdin) if line.strip()]
            if not got:
                raise CRPlaceError("--sample -: no sample tokens on stdin (one a line)")
            out.extend(got)
        else:
            out.append(v)
    return out


def selection_args(set_name, scenes, sample_values, default_set: str, stdin=None):
    """(set, scenes, sample tokens) of build-db / query: `--set` is for whole runs, so given together
    with `--scene`/`--sample` it is not used (a warning says so)."""
    samples = read_sample_args(sample_values, stdin)
    if set_name and (scenes or samples):
        warn(f"--set {set_name} is not used with --scene/--sample (those samples are encoded, whatever their set)")
    return set_name or default_set, tuple(scenes), tuple(samples)


def closest_names(name: str, names, n: int = 3) -> list[str]:
    return difflib.get_close_matches(name, list(names), n=n, cutoff=0.5)


def select_tokens(order, scenes=(), samples=(), where: str = "") -> list[str]:
    """Tokens of `scenes` (each scene's samples in `order`), then `samples`, each once.

    `order` is [(token, scene name)] of everything `where` holds. An unknown scene or token is a
    one-line error naming `where` and, for a scene, the closest existing names."""
    by_scene: dict = {}
    for t, s in order:
        by_scene.setdefault(s, []).append(t)
    missing = [s for s in dict.fromkeys(scenes) if s not in by_scene]
    if missing:
        near = closest_names(missing[0], by_scene)
        others = f" (and {len(missing) - 1} more unknown)" if len(missing) > 1 else ""
        hint = f"; closest: {', '.join(near)}" if near else f"; it has {len(by_scene)} scenes, e.g. {', '.join(list(by_scene)[:3])}"
        raise CRPlaceError(f"{where}: no scene {missing[0]!r}{others}{hint}")
    known = {t for t, _ in order}
    bad = [t for t in dict.fromkeys(samples) if t not in known]
    if bad:
        others = f" (and {len(bad) - 1} more unknown tokens)" if len(bad) > 1 else ""
        raise CRPlaceError(f"{where}: no sample {bad[0]!r}{others}")
    return list(dict.fromkeys([t for s in scenes for t in by_scene[s]] + list(samples)))


def selection_label(scenes=(), samples=()) -> str:
    """A short, stable description of a selection (recorded as the file's `dataset`; resume compares it)."""
    parts = [f"scenes={','.join(scenes)}"] if scenes else []
    if samples:
        parts.append(f"samples={len(samples)}:{hashlib.sha1(' '.join(samples).encode()).hexdigest()[:12]}")
    return " ".join(parts)


class DatarootSamples:
    """Samples of a nuScenes dataroot, preprocessed in memory on demand (no file is written)."""

    def __init__(self, dataroot: str, versions: list[str], image_size, image_fit: str = "crop"):
        from .nuscenes import open_dataset
        from .preprocess import PreprocessConfig

        self.path = dataroot
        self.versions = list(versions)
        self.image_size = tuple(int(v) for v in image_size)
        self.image_fit = image_fit
        self.cfg = PreprocessConfig(image_size=self.image_size, image_fit=image_fit)  # default sweeps, as `crplace preprocess`
        self.datasets = {v: open_dataset(dataroot, v) for v in self.versions}
        self.version_of: dict = {}
        self.order: list = []  # (token, scene name) of every sample, scene by scene
        self._kept: dict = {}  # token -> record preprocessed by drop_bad, until `sample` reads it
        for v, ds in self.datasets.items():
            for scene in ds.scenes():
                for s in ds.scene_samples(scene):
                    self.version_of.setdefault(s["token"], v)
                    self.order.append((s["token"], scene["name"]))

    @property
    def where(self) -> str:
        return f"{self.path} ({', '.join(self.versions)})"

    def select(self, scenes=(), samples=()) -> list[str]:
        return select_tokens(self.order, scenes, samples, self.where)

    def _ds(self, token):
        try:
            return self.datasets[self.version_of[token]]
        except KeyError:
            raise CRPlaceError(f"{self.where}: no sample {token!r}") from None

    def meta(self, tokens) -> dict:
        """poses [N,7], timestamps, scene_names, conditions of `tokens` (from the tables alone)."""
        from .preprocess import sample_facts

        facts = [sample_facts(self._ds(t), t) for t in tokens]
        return {"tokens": list(tokens),
                "poses": np.array([f["pose"] for f in facts], np.float64).reshape(-1, 7),
                "timestamps": np.array([f["timestamp"] for f in facts], np.int64),
                "scene_names": [f["scene_name"] for f in facts],
                "conditions": np.array([f["conditions"] for f in facts], np.uint8)}

    def locations(self, tokens) -> list[str]:
        """The log locations of `tokens`, sorted."""
        return sorted({self._ds(t).location(self._ds(t).get("sample", t)["scene_token"]) for t in tokens})

    def sample(self, token: str, with_depth: bool = False, cameras: int | None = None, with_radar: bool = True) -> dict:
        """The arrays `SampleCache.sample` would give for this sample once preprocessed (the first
        `cameras` cameras, radar unless `with_radar` is false)."""
        from .preprocess import record_arrays

        rec = self._kept.pop(token, None) if not with_depth else None
        if rec is None:
            rec = self._process(token, with_depth)
        n = len(self.cameras) if cameras is None else cameras
        rec = dict(rec, images=rec["images"][:n])
        out = record_arrays(rec, self.image_size, with_depth)
        for k in ("intrinsics", "cam2lidar", "img_aug"):
            out[k] = out[k][:n]
        if with_depth:
            out["depth"] = out["depth"][:n]
        if not with_radar:
            out.pop("radar")
        return out

    def close(self) -> None:  # as SampleCache.close (nothing stays open)
        self._kept = {}

    def _process(self, token: str, with_depth: bool = False) -> dict:
        from .preprocess import BAD_FILE_ERRORS, describe_error, process_sample

        try:
            return process_sample(self._ds(token), token, self.cfg, depth=with_depth)
        except BAD_FILE_ERRORS as e:
            raise CRPlaceError(f"{describe_error(e)} (sample {token} of {self.where})") from None

    def drop_bad(self, tokens) -> tuple[list, list]:
        """(readable tokens, [(token, error)]) for --skip-bad: every sample is preprocessed once
        here and its record kept until `sample` reads it (memory: one record per sample)."""
        good, bad = [], []
        self._kept = {}
        for t in tokens:
            try:
                self._kept[t] = self._process(t)
                good.append(t)
            except CRPlaceError as e:
                bad.append((t, str(e)))
        return good, bad

    # the same per-sample split (cache.SampleCache.decode) and Batch assembly (cache.collate) as a
    # cached sample, from this class's `sample`: a streamed sample encodes exactly as a cached one
    cameras = CAMERAS
    radar_fields = RADAR_FIELDS
    _decoded = None
    decode = SampleCache.decode
    batch = SampleCache.batch


def locations_of(source, tokens) -> list[str]:
    """Log locations of the samples `tokens` of a `DatarootSamples` or a `SampleCache` (a cache is of
    its split's one location); [] when unknown."""
    if hasattr(source, "locations"):
        return source.locations(tokens)
    loc = (getattr(source, "params", None) or {}).get("split", {}).get("location")
    return [loc] if loc else []


def other_location_warning(map_attrs: dict, q_attrs: dict, map_path: str, q_path: str) -> str | None:
    """A one-line warning when the queries hold a location the map does not (None otherwise, or when
    either file does not record its locations)."""
    m = [x for x in str(map_attrs.get("locations", "")).split(",") if x]
    q = [x for x in str(q_attrs.get("locations", "")).split(",") if x]
    extra = [x for x in q if x not in m]
    if not m or not extra:
        return None
    return (f"{q_path}: queries from {', '.join(extra)} but the map {map_path} is of {', '.join(m)}; "
            "their matches are not the same places")
