"""Encoding: samples -> network -> descriptor file (the step behind `build-db` and `query`).

`encode_cache(cache, set, checkpoint, out)` runs the checkpoint's model over one split set of a
sample cache in batches and appends every batch to a `db.store.DescriptorWriter`, so memory stays
flat in N and an interrupted run resumes (tokens already in `<out>.partial` are not encoded
again). `--shard K/N` encodes the K-th of N contiguous parts. `encode_dataroot` first
preprocesses a nuScenes dataroot into a temporary cache with the model's image size.
"""
from __future__ import annotations

import hashlib
import itertools
import os
import tempfile

import numpy as np

from .common import debug, info, progress, warn
from .errors import CRPlaceError


def resolve_device(name: str = "auto"):
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise CRPlaceError("--device cuda: no CUDA device is available")
    return torch.device(name)


def file_sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_model(checkpoint: str, device):
    """(model in eval mode on `device`, checkpoint sha256)."""
    import models

    if not os.path.exists(checkpoint):
        raise FileNotFoundError(2, "no such checkpoint", checkpoint)
    model = models.load_checkpoint(checkpoint, map_location="cpu")
    model = model.to(device).eval()
    return model, file_sha256(checkpoint)


def model_attrs(model, checkpoint: str, sha: str, dataset: str) -> dict:
    cfg = model.config
    return {"model": cfg.variant, "config": cfg.to_json(), "checkpoint_sha256": sha,
            "checkpoint": os.path.abspath(checkpoint), "dataset": dataset}


def encode_batch(model, batch, device):
    """(descriptors [B, D] float32, yaw signatures [B, ...] float32 or None) of one Batch."""
    import torch

    with torch.inference_mode():
        out = model(batch.to(device))
    d = out["descriptor"].float().cpu().numpy()
    y = out.get("yaw_signature")
    return d, (None if y is None else y.float().cpu().numpy())


def _partial_layout(out: str, sha: str):
    """(dim, yaw shape) of an existing `<out>.partial` of the same checkpoint, or None."""
    from db.store import partial_path

    p = partial_path(out)
    if not os.path.exists(p):
        return None
    try:
        import h5py

        with h5py.File(p, "r") as f:
            if str(f.attrs.get("checkpoint_sha256", "")) != sha:
                return None
            return int(f.attrs["dim"]), (tuple(f["yaw_signatures"].shape[1:]) if "yaw_signatures" in f else None)
    except Exception:
        return None


def encode_tokens_to_file(model, sha: str, checkpoint: str, cache, tokens: list, out: str, *, dataset: str,
                          device, batch_size: int = 8, shard=None, index: str = "flat", threads=None,
                          loader_workers: int = 0) -> str:
    """Encode `tokens` of `cache` into the descriptor file `out` (resuming `<out>.partial`).
    The batches come from `loader.iter_batches` (`loader_workers` decoding processes, overlapped
    with the model), reading only what the model uses."""
    from db.index import check_factory, index_for_build
    from db.store import DescriptorWriter

    from .cache import Needs
    from .loader import iter_batches

    if not tokens:
        raise CRPlaceError(f"{cache.path}: no samples to encode (empty set)")
    if tuple(cache.image_size) != tuple(model.config.image_size):
        raise CRPlaceError(f"{cache.path}: cache images are {cache.image_size[0]}x{cache.image_size[1]} but the model "
                           f"{checkpoint} expects {model.config.image_size[0]}x{model.config.image_size[1]}; "
                           "preprocess again with --image-size to match")
    attrs = model_attrs(model, checkpoint, sha, dataset)
    if shard:
        attrs["shard"] = f"{shard[0]}/{shard[1]}"
    meta = cache.meta(tokens)
    row = {t: i for i, t in enumerate(tokens)}

    def encoded(todo):
        groups = [todo[s:s + batch_size] for s in range(0, len(todo), batch_size)]
        batches = iter_batches(cache, groups, Needs.of(model), workers=loader_workers, device=device)
        for toks, b in zip(groups, batches):
            yield (toks, *encode_batch(model, b, device))

    layout = _partial_layout(out, sha)
    stream = None
    if layout is None:  # a fresh file: the first batch tells the descriptor dim and yaw-signature shape
        stream = encoded(tokens)
        first = next(stream)
        layout = (first[1].shape[1], None if first[2] is None else tuple(first[2].shape[1:]))
        stream = itertools.chain([first], stream)
    check_factory(index, len(tokens), layout[0])
    with DescriptorWriter(out, layout[0], attrs, yaw_shape=layout[1]) as w:
        if w.resumed:
            info(f"resuming {w.partial}: {w.resumed} of {len(tokens)} samples already encoded")
        todo = [t for t in tokens if t not in w.written]
        if stream is None or w.resumed:
            stream = encoded(todo)
        with progress(len(todo), f"encode {os.path.basename(out)}") as bar:
            for toks, d, y in stream:
                r = np.array([row[t] for t in toks])
                if d.shape[1] != w.dim:
                    raise CRPlaceError(f"{checkpoint}: model gives {d.shape[1]}-d descriptors, {w.partial} holds {w.dim}-d")
                w.append(d, toks, meta["poses"][r], meta["timestamps"][r], [meta["scene_names"][i] for i in r],
                         meta["conditions"][r], y if "yaw_signatures" in w._f else None)
                bar.advance(len(toks))
        return w.finish(before_rename=index_for_build(index, threads))


def _set_threads(threads):
    if threads:
        import torch

        torch.set_num_threads(int(threads))
        from db.index import set_threads

        set_threads(threads)


def encode_cache(cache_path: str, out: str, checkpoint: str, set_name: str = "database", *, device="auto",
                 batch_size: int = 8, shard=None, threads=None, index: str = "flat", scenes=(),
                 dataset: str | None = None, loader_workers: int | None = None) -> str:
    """Encode one split set (or, with `scenes`, those scenes' samples of every set) of a cache."""
    from .cache import SampleCache
    from .dbfiles import shard_rows
    from .loader import default_workers

    _set_threads(threads)
    dev = resolve_device(device)
    if loader_workers is None:
        loader_workers = default_workers(dev)
    model, sha = load_model(checkpoint, dev)
    debug(f"encoding on {dev} with {model.config.variant} from {checkpoint}")
    with SampleCache(cache_path) as cache:
        if scenes:
            all_tokens = list(dict.fromkeys(t for s in cache.split for t in cache.split[s]))
            names = cache.meta(all_tokens)["scene_names"]
            want = set(scenes)
            tokens = [t for t, n in zip(all_tokens, names) if n in want]
            missing = want - set(names)
            if missing:
                raise CRPlaceError(f"{cache_path}: no samples of scene(s) {', '.join(sorted(missing))}")
            label = f"{os.path.abspath(cache_path)} scenes={','.join(sorted(want))}"
        else:
            tokens = cache.tokens(set_name)
            label = f"{os.path.abspath(cache_path)} set={set_name}"
        tokens = tokens[shard_rows(len(tokens), shard)]
        return encode_tokens_to_file(model, sha, checkpoint, cache, tokens, out, dataset=dataset or label, device=dev,
                                     batch_size=batch_size, shard=shard, index=index, threads=threads,
                                     loader_workers=loader_workers)


def _versions_of(dataroot: str, version: str | None) -> list[str]:
    if version:
        return [v for v in version.split(",") if v]
    found = sorted(p for p in os.listdir(dataroot) if os.path.isfile(os.path.join(dataroot, p, "scene.json")))
    if not found:
        raise CRPlaceError(f"{dataroot}: no nuScenes version folder (with scene.json) found; pass --version")
    return found


def is_cache(path: str) -> bool:
    return os.path.isdir(path) and os.path.exists(os.path.join(path, "split.json")) and (
        os.path.exists(os.path.join(path, "samples.h5")) or os.path.exists(os.path.join(path, "samples.h5.partial")))


def encode_dataroot(dataroot: str, out: str, checkpoint: str, version: str | None = None, scenes=(),
                    set_name: str = "database", **kw) -> str:
    """Preprocess a nuScenes dataroot into a temporary cache (model image size), then encode it."""
    from models.checkpoint import read_checkpoint

    from .preprocess import PreprocessConfig, preprocess

    versions = _versions_of(dataroot, version)
    image_size = tuple(read_checkpoint(checkpoint)["config"].get("image_size", PreprocessConfig().image_size))
    label = f"{os.path.abspath(dataroot)} {','.join(versions)}" + (
        f" scenes={','.join(scenes)}" if scenes else f" set={set_name}")
    with tempfile.TemporaryDirectory(prefix="crplace-encode-") as tmp:
        info(f"preprocessing {dataroot} ({', '.join(versions)}) on the fly at {image_size[0]}x{image_size[1]}")
        preprocess(dataroot, versions, tmp, PreprocessConfig(image_size=image_size), progress=progress)
        return encode_cache(tmp, out, checkpoint, set_name, scenes=scenes, dataset=label, **kw)


def encode_input(input_path: str, out: str, checkpoint: str, *, set_name: str | None = None, version=None,
                 scenes=(), device="auto", batch_size: int = 8, shard=None, threads=None, index: str = "flat",
                 loader_workers: int | None = None) -> str:
    """A cache directory or a nuScenes dataroot -> descriptor file `out`."""
    if not os.path.exists(input_path):
        raise FileNotFoundError(2, "no such file or directory", input_path)
    if not os.path.isdir(input_path):
        raise CRPlaceError(f"{input_path}: not a descriptor file, sample cache or nuScenes dataroot")
    kw = dict(device=device, batch_size=batch_size, shard=shard, threads=threads, index=index, loader_workers=loader_workers)
    if is_cache(input_path):
        if version:
            warn("--version is ignored for a sample cache")
        return encode_cache(input_path, out, checkpoint, set_name or "database", scenes=scenes, **kw)
    return encode_dataroot(input_path, out, checkpoint, version, scenes, set_name or "database", **kw)
