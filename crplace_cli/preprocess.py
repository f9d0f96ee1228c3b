"""`crplace preprocess`: nuScenes samples -> the Boston split + a compact sample cache.

Steps (each a plain function):
1. `split_datasets` (split.py) chooses the samples: database/train/val/test tokens;
2. `process_sample(ds, token, cfg)` reads one sample's files and returns arrays: six images at
   model resolution as JPEG bytes, intrinsics/cam2lidar/img_aug, accumulated radar points with
   the dynamic flag, sparse LiDAR depth per camera, poses, timestamp, scene, conditions;
3. `preprocess(...)` runs step 2 over every needed sample (optionally in a process pool) and
   writes them into `CACHE/samples.h5.partial` from the main process; a sample group is marked
   complete only after all its datasets are written. When every sample is in, an index is
   written, the file is renamed to `samples.h5`, and `split.json` is written last (atomically).
   A rerun reuses the finished groups of a partial (or complete) file.

The cache layout is documented in `cache.py`.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from .errors import CRPlaceError
from .nuscenes.images import encode_jpeg
from .cache import COND_NIGHT, COND_RAIN
from .split import SETS, SplitParams, split_datasets

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
RADAR_FIELDS = ("x", "y", "z", "vx_comp", "vy_comp", "rcs", "dyn_prop", "invalid_state", "time_lag", "dynamic", "channel")
FORMAT_VERSION = 1
JPEG_QUALITY = 90
MIN_DEPTH = 0.1  # m; LiDAR points closer to (or behind) the camera plane are not depth targets
MAX_DEPTH = 655.0  # m; the cache stores depth as uint16 centimetres


@dataclass
class PreprocessConfig:
    sweeps: int = 6
    image_size: tuple = (256, 704)   # model input H, W
    image_fit: str = "crop"          # crop (BEVFusion's bottom crop) | full (whole frame; nuscenes/images.py)
    jpeg_quality: int = JPEG_QUALITY
    split: SplitParams = field(default_factory=SplitParams)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["image_size"] = list(self.image_size)
        return d


# ------------------------------------------------------------------------------- one sample

def conditions_flags(cond) -> int:
    """Bit flags from `ds.conditions(scene)`: 1 rain, 2 night (accepts a dict of bools or a set)."""
    if isinstance(cond, dict):
        rain, night = bool(cond.get("rain")), bool(cond.get("night"))
    else:
        cond = set(cond or ())
        rain, night = "rain" in cond, "night" in cond
    return (COND_RAIN if rain else 0) | (COND_NIGHT if night else 0)


def pose7(T: np.ndarray) -> np.ndarray:
    """(tx, ty, tz, qw, qx, qy, qz) of a 4x4 rigid transform."""
    from .nuscenes.geometry import rot_to_quat

    return np.concatenate([T[:3, 3], rot_to_quat(T[:3, :3])]).astype(np.float64)


def project_depth(points_lidar: np.ndarray, cam2lidar: np.ndarray, K: np.ndarray, img_aug: np.ndarray, hw) -> np.ndarray:
    """Sparse depth of LiDAR points in one camera at model resolution: [M, 3] float32 (u, v, depth).

    u, v are integer pixel columns/rows of the model-input image; where several points fall in one
    pixel the nearest is kept (min-pooling), as depth supervision wants.
    """
    H, W = hw
    lidar2cam = np.linalg.inv(cam2lidar)
    p = points_lidar @ lidar2cam[:3, :3].T + lidar2cam[:3, 3]
    z = p[:, 2]
    p, z = p[z > MIN_DEPTH], z[z > MIN_DEPTH]
    uv = p @ K.T
    uv = uv[:, :2] / uv[:, 2:3]
    uv = uv @ img_aug[:2, :2].T + img_aug[:2, 2]
    u, v = np.floor(uv[:, 0]), np.floor(uv[:, 1])
    ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    ok &= z < MAX_DEPTH
    u, v, z = u[ok].astype(np.int64), v[ok].astype(np.int64), z[ok]
    pix = v * W + u
    order = np.lexsort((z, pix))          # by pixel, nearest first
    pix, z = pix[order], z[order]
    first = np.ones(len(pix), dtype=bool)
    first[1:] = pix[1:] != pix[:-1]
    pix, z = pix[first], z[first]
    return np.stack([pix % W, pix // W, z], 1).astype(np.float32)


def pack_depth(d: np.ndarray) -> np.ndarray:
    """(u, v, depth m) float rows -> uint16 (u, v, depth cm): 6 bytes a point, 1 cm resolution."""
    d = np.asarray(d, dtype=np.float64).reshape(-1, 3)
    return np.stack([d[:, 0], d[:, 1], np.clip(np.round(d[:, 2] * 100.0), 0, 65535)], 1).astype(np.uint16)


def sample_facts(ds, sample) -> dict:
    """What a descriptor file records of a sample, from the tables alone (no sensor file is read):
    pose (RADAR_FRONT ego pose, the split's), timestamp, scene_name, conditions."""
    sample = ds.get("sample", sample) if isinstance(sample, str) else sample
    scene = ds.get("scene", sample["scene_token"])
    return {
        "pose": pose7(ds.ego_to_global(ds.sample_data(sample, "RADAR_FRONT"))),
        "timestamp": int(sample["timestamp"]),
        "scene_name": str(scene["name"]),
        "conditions": conditions_flags(ds.conditions(scene)),
    }


def process_sample(ds, token: str, cfg: PreprocessConfig, depth: bool = True) -> dict:
    """Everything the cache stores for one sample (arrays and bytes; no file is written).

    `depth=False` (encoding only: the network needs no LiDAR at inference) leaves out `depth` and
    `depth_offsets` and so does not read the LiDAR file."""
    from .nuscenes import read_lidar_bin
    from .nuscenes.images import load_camera_image
    from .radar import accumulate_radar

    H, W = cfg.image_size
    sample = ds.get("sample", token)
    lidar_sd = ds.sample_data(sample, "LIDAR_TOP")
    lidar2global = ds.ego_to_global(lidar_sd) @ ds.sensor_to_ego(lidar_sd)
    global2lidar = np.linalg.inv(lidar2global)
    points = np.asarray(read_lidar_bin(ds.path(lidar_sd)))[:, :3].astype(np.float64) if depth else None

    jpegs, Ks, c2l, augs, depths, offsets = [], [], [], [], [], [0]
    for cam in CAMERAS:
        sd = ds.sample_data(sample, cam)
        K = np.asarray(ds.camera_intrinsic(sd), dtype=np.float64).reshape(3, 3)
        cam2lidar = global2lidar @ ds.ego_to_global(sd) @ ds.sensor_to_ego(sd)
        img, aug = load_camera_image(ds.path(sd), (H, W), cfg.image_fit)
        aug = np.asarray(aug, dtype=np.float64)
        jpegs.append(encode_jpeg(np.ascontiguousarray(img), cfg.jpeg_quality))
        Ks.append(K)
        c2l.append(cam2lidar)
        augs.append(aug)
        if depth:
            depths.append(project_depth(points, cam2lidar, K, aug, (H, W)))
            offsets.append(offsets[-1] + len(depths[-1]))

    radar = accumulate_radar(ds, token, nsweeps=cfg.sweeps)
    missing = [k for k in RADAR_FIELDS if k not in radar]
    if missing:
        raise CRPlaceError(f"accumulate_radar for sample {token} lacks fields {missing}")
    radar_arr = np.stack([np.asarray(radar[k], dtype=np.float32) for k in RADAR_FIELDS], 1) if len(radar["x"]) else np.zeros((0, len(RADAR_FIELDS)), np.float32)

    rec = {
        "token": token,
        "images": jpegs,
        "intrinsics": np.stack(Ks).astype(np.float32),
        "cam2lidar": np.stack(c2l).astype(np.float32),
        "img_aug": np.stack(augs).astype(np.float32),
        "radar": radar_arr,
        "lidar_pose": pose7(lidar2global),
        **sample_facts(ds, sample),
    }
    if depth:
        rec["depth"] = np.concatenate(depths).astype(np.float32)
        rec["depth_offsets"] = np.asarray(offsets, dtype=np.int64)
    return rec


def record_arrays(rec: dict, image_size, with_depth: bool = False) -> dict:
    """A `process_sample` record as the arrays `SampleCache.sample` gives for it once cached (the
    JPEGs decoded, depth through its uint16 centimetres): a sample preprocessed in memory and
    the same sample read from a cache encode to the same descriptor."""
    from .cache import decode_images, rasterise_depth

    out = {"images": decode_images(rec["images"], image_size, f"sample {rec['token']}"),
           **{k: rec[k] for k in ("intrinsics", "cam2lidar", "img_aug", "radar")}}
    if with_depth:
        out["depth"] = rasterise_depth(pack_depth(rec["depth"]), rec["depth_offsets"], image_size)
    return out


# ------------------------------------------------------------------------------- bad files

BAD_FILE_ERRORS = (CRPlaceError, OSError, ValueError, EOFError)


def describe_error(e: BaseException) -> str:
    """One line naming the file (when known) and the problem."""
    msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    if isinstance(e, OSError) and e.filename and str(e.filename) not in msg:
        msg = f"{e.filename}: {e.strerror or msg}"
    return msg


_WORKER = {}


def _worker_init(dataroot, versions, cfg):
    if "datasets" not in _WORKER:  # spawn: reopen; fork: inherited
        from .nuscenes import open_dataset

        _WORKER["datasets"] = {v: open_dataset(dataroot, v) for v in versions}
    _WORKER["cfg"] = cfg


def _worker_run(token_version):
    token, version = token_version
    try:
        return token, process_sample(_WORKER["datasets"][version], token, _WORKER["cfg"]), None
    except BAD_FILE_ERRORS as e:
        return token, None, describe_error(e)


# ------------------------------------------------------------------------------- the cache file

def _write_sample(h5, rec: dict, version: str) -> None:
    import h5py

    grp_name = f"samples/{rec['token']}"
    if grp_name in h5:
        del h5[grp_name]
    g = h5.create_group(grp_name)
    imgs = g.create_dataset("images", (len(rec["images"]),), dtype=h5py.vlen_dtype(np.uint8))
    for i, b in enumerate(rec["images"]):
        imgs[i] = np.frombuffer(b, dtype=np.uint8)
    for k in ("intrinsics", "cam2lidar", "img_aug", "radar", "depth_offsets", "pose", "lidar_pose"):
        g.create_dataset(k, data=rec[k])
    g.create_dataset("depth", data=pack_depth(rec["depth"]))
    g.attrs["token"] = rec["token"]
    g.attrs["timestamp"] = np.int64(rec["timestamp"])
    g.attrs["scene_name"] = rec["scene_name"]
    g.attrs["conditions"] = np.uint8(rec["conditions"])
    g.attrs["version"] = version or ""
    g.attrs["complete"] = True   # last: a group without it is redone on resume


def _complete_tokens(h5) -> set:
    if "samples" not in h5:
        return set()
    return {k for k, g in h5["samples"].items() if g.attrs.get("complete", False)}


def _write_index(h5, tokens: list) -> None:
    """Per-set-independent table of every complete sample, so `SampleCache.meta` is vectorised."""
    import h5py

    if "index" in h5:
        del h5["index"]
    idx = h5.create_group("index")
    s = h5.require_group("samples")
    n = len(tokens)
    poses, lposes = np.zeros((n, 7)), np.zeros((n, 7))
    ts, cond = np.zeros(n, np.int64), np.zeros(n, np.uint8)
    scenes = []
    for i, t in enumerate(tokens):
        g = s[t]
        poses[i], lposes[i] = g["pose"][()], g["lidar_pose"][()]
        ts[i], cond[i] = g.attrs["timestamp"], g.attrs["conditions"]
        scenes.append(str(g.attrs["scene_name"]))
    st = h5py.string_dtype()
    idx.create_dataset("tokens", data=np.array(tokens, dtype=object), dtype=st)
    idx.create_dataset("scene_names", data=np.array(scenes, dtype=object), dtype=st)
    idx.create_dataset("poses", data=poses)
    idx.create_dataset("lidar_poses", data=lposes)
    idx.create_dataset("timestamps", data=ts)
    idx.create_dataset("conditions", data=cond)


def _check_compatible(h5, path: str, cfg: PreprocessConfig, dataroot: str, needed=()) -> None:
    """Refuse to add to a cache made otherwise (another kind of file, image size, sweeps, format)
    or from other data: another dataroot with no sample in common with this run's `needed` (a
    dataroot that moved, or more versions of the same data, share samples and are resumed)."""
    a = h5.attrs
    if a.get("kind") != "sample_cache":
        raise CRPlaceError(f"{path}: not a crplace sample cache (kind={a.get('kind')!r}); choose another -o")
    want = {"image_height": cfg.image_size[0], "image_width": cfg.image_size[1], "sweeps": cfg.sweeps, "format_version": FORMAT_VERSION}
    for k, v in want.items():
        if int(a.get(k, -1)) != int(v):
            raise CRPlaceError(f"{path}: made with {k}={a.get(k)} but this run asks for {v}; use another -o or delete it")
    if a.get("image_fit", "crop") != cfg.image_fit:
        raise CRPlaceError(f"{path}: made with image_fit={a.get('image_fit', 'crop')} but this run asks for {cfg.image_fit}; use another -o or delete it")
    made_from = a.get("dataroot")
    made_from = made_from.decode() if isinstance(made_from, bytes) else made_from
    if made_from and made_from != os.path.abspath(dataroot) and "samples" in h5:
        have = set(h5["samples"].keys())
        if have and not have.intersection(needed):
            raise CRPlaceError(f"{path}: a cache of {made_from}, which shares no sample with {dataroot}; "
                               "use another -o or delete it")


def _open_h5(path: str, mode: str, **kw):
    """h5py.File, with a one-line CRPlaceError naming the file when it is locked or unreadable
    (the file is left alone: it may hold hours of finished samples or another run's work)."""
    import h5py

    try:
        return h5py.File(path, mode, **kw)
    except BlockingIOError:
        raise CRPlaceError(f"{path}: in use by another process (is another crplace preprocess writing this cache?)") from None
    except OSError as e:
        why = " ".join(str(e).split())
        raise CRPlaceError(f"{path}: cannot open the cache file ({why}); delete it to start over") from None


def _atomic_json(path: str, obj) -> None:
    tmp = path + ".partial"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
        f.write("\n")
    os.replace(tmp, path)


# ------------------------------------------------------------------------------- the step

def preprocess(dataroot: str, versions: list, out_dir: str, cfg: PreprocessConfig = PreprocessConfig(),
               workers: int = 0, skip_bad: bool = False, progress=None) -> dict:
    """Split + cache. Returns a summary: counts, skipped samples [(token, message)], timing.

    `progress(total, desc)` is a context-manager factory like `common.progress` (optional).
    """
    import contextlib

    from .nuscenes import open_dataset

    if not versions:
        raise CRPlaceError("give at least one --version")
    datasets = {v: open_dataset(dataroot, v) for v in versions}
    for v, ds in datasets.items():
        if getattr(ds, "version", None) is None:
            try:
                ds.version = v
            except AttributeError:
                pass
    split, version_of = split_datasets([datasets[v] for v in versions], cfg.split)
    version_of = {t: (version_of.get(t) or _find_version(datasets, t)) for t in version_of}
    needed = [t for s in SETS for t in split["sets"][s]]

    os.makedirs(out_dir, exist_ok=True)
    final = os.path.join(out_dir, "samples.h5")
    partial = final + ".partial"
    split_path = os.path.join(out_dir, "split.json")

    # Nothing may look complete while we work: split.json goes first, a complete file becomes partial.
    if os.path.exists(final):
        with _open_h5(final, "r") as h5:
            _check_compatible(h5, final, cfg, dataroot, needed)
            indexed = set(_index_tokens(h5))
        if all(t in indexed for t in needed):  # complete already: nothing to read, only the split to (re)write
            return _finish(split_path, split, {}, cfg, versions, dataroot, out_dir, [], 0, len(needed), 0.0)
        if os.path.exists(split_path):
            os.remove(split_path)
        os.replace(final, partial)
    elif os.path.exists(split_path):
        os.remove(split_path)

    t0 = time.perf_counter()
    skipped: list = []
    done_now = 0
    h5 = _open_h5(partial, "a", libver="latest")
    pool = None
    try:
        if "kind" in h5.attrs:
            _check_compatible(h5, partial, cfg, dataroot, needed)
        else:
            from . import __version__

            h5.attrs.update({
                "kind": "sample_cache", "format_version": FORMAT_VERSION,
                "image_height": int(cfg.image_size[0]), "image_width": int(cfg.image_size[1]),
                "image_fit": cfg.image_fit, "sweeps": int(cfg.sweeps), "cameras": json.dumps(CAMERAS), "radar_fields": json.dumps(RADAR_FIELDS),
                "depth": True, "tool_version": __version__,
                "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            })
        h5.attrs["dataroot"] = os.path.abspath(dataroot)
        h5.attrs["versions"] = json.dumps(list(versions))
        h5.attrs["params"] = json.dumps(cfg.to_dict())
        have = _complete_tokens(h5)
        todo = [t for t in needed if t not in have]
        pool = _open_pool(datasets, dataroot, versions, cfg, workers, len(todo))
        bar = progress(len(needed), "preprocess") if progress else contextlib.nullcontext()
        with bar as pb:
            if pb is not None and len(needed) - len(todo):
                pb.advance(len(needed) - len(todo))
            for token, rec, err in _run(pool, datasets, version_of, todo, cfg):
                if err is not None:
                    if not skip_bad:
                        raise CRPlaceError(f"{err} (sample {token}; --skip-bad skips such samples)")
                    skipped.append((token, err))
                else:
                    _write_sample(h5, rec, version_of.get(token))
                    done_now += 1
                    if done_now % 50 == 0:
                        h5.flush()
                if pb is not None:
                    pb.advance(1)
        bad = {t for t, _ in skipped}
        sets = {s: [t for t in split["sets"][s] if t not in bad] for s in SETS}
        kept = [t for s in SETS for t in sets[s]]
        _write_index(h5, kept)
    finally:
        if pool is not None:  # also on errors / Ctrl-C: stop the workers, keep what was written
            pool.terminate()
            pool.join()
        _WORKER.pop("datasets", None)
        h5.close()
    elapsed = time.perf_counter() - t0
    os.replace(partial, final)
    return _finish(split_path, split, sets, cfg, versions, dataroot, out_dir, skipped, done_now,
                   len(needed) - len(todo), elapsed)


def _finish(split_path, split, sets, cfg, versions, dataroot, out_dir, skipped, processed, reused, elapsed) -> dict:
    """Write split.json (last, atomically) and build the summary `preprocess` returns."""
    sets = sets or split["sets"]
    counts = dict(split["counts"])
    counts.update({s: len(sets[s]) for s in SETS})
    counts["skipped"] = len(skipped)
    doc = {
        "sets": sets,
        "params": {**cfg.to_dict(), "versions": list(versions), "dataroot": os.path.abspath(dataroot)},
        "counts": counts,
        "skipped": [{"token": t, "error": e} for t, e in skipped],
    }
    _atomic_json(split_path, doc)
    return {"counts": counts, "skipped": skipped, "processed": processed, "reused": reused,
            "seconds": elapsed, "samples_per_s": (processed / elapsed) if processed and elapsed > 0 else None,
            "cache": os.path.abspath(out_dir)}


def _index_tokens(h5) -> list:
    if "index" not in h5:
        return []
    return [t.decode() if isinstance(t, bytes) else str(t) for t in h5["index"]["tokens"][()]]


def _find_version(datasets: dict, token: str):
    for v, ds in datasets.items():
        try:
            ds.get("sample", token)
            return v
        except Exception:  # noqa: BLE001 - not in this version
            continue
    return None


def _open_pool(datasets, dataroot, versions, cfg, workers: int, n_todo: int):
    """A process pool for `process_sample` (None: work in this process). Forked before any
    progress-bar thread starts; forked workers inherit the loaded datasets."""
    if workers <= 1 or n_todo < 2:
        return None
    import multiprocessing as mp

    try:
        ctx = mp.get_context("fork")
        _WORKER["datasets"] = datasets
    except ValueError:  # pragma: no cover - no fork on this platform: workers reopen the datasets
        ctx = mp.get_context("spawn")
    return ctx.Pool(min(workers, n_todo), initializer=_worker_init, initargs=(dataroot, list(versions), cfg))


def _run(pool, datasets, version_of, todo, cfg):
    """Yield (token, record | None, error | None) for each token, in order."""
    if pool is None:
        for t in todo:
            try:
                yield t, process_sample(datasets[version_of[t]], t, cfg), None
            except BAD_FILE_ERRORS as e:
                yield t, None, describe_error(e)
        return
    yield from pool.imap(_worker_run, [(t, version_of[t]) for t in todo], chunksize=1)
