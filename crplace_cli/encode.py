"""Encoding: samples -> network -> descriptor file (the step behind `build-db` and `query`).

`encode_cache(cache, set, checkpoint, out)` runs the checkpoint's model over one split set of a
sample cache in batches and appends every batch to a `db.store.DescriptorWriter`, so memory stays
flat in N and an interrupted run resumes (tokens already in `<out>.partial` are not encoded
again). `--shard K/N` encodes the K-th of N contiguous parts. `encode_dataroot` reads the samples
of a nuScenes dataroot and preprocesses them in memory, batch by batch, with the model's image
size (`dataroot.DatarootSamples`): only those asked for with --scene/--sample, else one split set.
"""
from __future__ import annotations

import hashlib
import itertools
import os

import numpy as np

from .common import debug, info, progress, warn
from .errors import CRPlaceError
from .dbfiles import report_resume
from .guards import inputs_identity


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


def encode_batch(model, batch, device, bev_maps: bool = False):
    """(descriptors [B, D] float32, yaw signatures [B, ...] float32 or None, BEV maps [B, C, g, g]
    float16 or None) of one Batch; the BEV maps (`align_maps`) only with `bev_maps`."""
    import torch

    with torch.inference_mode():
        out = model(batch.to(device))
    d = out["descriptor"].float().cpu().numpy()
    y = out.get("yaw_signature")
    maps = align_maps(out.get("radar_bev"), model.config.grid.cell) if bev_maps else None
    return d, (None if y is None else y.float().cpu().numpy()), maps


def align_maps(radar_bev, cell: float) -> np.ndarray:
    """The radar BEV F_R [B, C, G, G] average-pooled to cells of about `BEV_ALIGN_CELL` metres
    (db/rerank.py's bev-align re-ranking): [B, C, g, g] float16."""
    import torch.nn.functional as F
    from db.rerank import BEV_ALIGN_CELL

    if radar_bev is None:
        raise CRPlaceError("this model has no radar BEV to store (--bev-maps needs a model that reads radar)")
    f = max(1, round(BEV_ALIGN_CELL / cell))
    if radar_bev.shape[-1] % f:
        raise CRPlaceError(f"a {radar_bev.shape[-1]}-cell BEV grid cannot be pooled by {f} to {BEV_ALIGN_CELL} m cells")
    x = radar_bev.float()
    with np.errstate(over="ignore"):  # an overflow becomes inf, which the writer refuses in one line
        return (F.avg_pool2d(x, f) if f > 1 else x).cpu().numpy().astype(np.float16)


def rcs_histograms(batch) -> np.ndarray:
    """[B, RCS_BINS] histogram of each sample's static-point RCS (db/rerank.py), for RCSHR re-ranking."""
    from db.rerank import rcs_histogram
    from models.autoplace import RCS_COLUMN

    rcs, owner = batch.radar_points[:, RCS_COLUMN].numpy(), batch.radar_batch.numpy()
    return np.stack([rcs_histogram(rcs[owner == b]) for b in range(batch.batch_size)])


def _partial_layout(out: str, sha: str):
    """(dim, yaw shape, BEV map shape) of an existing `<out>.partial` of the same checkpoint, or None."""
    from db.store import partial_path

    p = partial_path(out)
    if not os.path.exists(p):
        return None
    try:
        import h5py

        with h5py.File(p, "r") as f:
            if str(f.attrs.get("checkpoint_sha256", "")) != sha:
                return None
            return (int(f.attrs["dim"]), tuple(f["yaw_signatures"].shape[1:]) if "yaw_signatures" in f else None,
                    tuple(f["bev_maps"].shape[1:]) if "bev_maps" in f else None)
    except Exception:
        return None


def encode_tokens_to_file(model, sha: str, checkpoint: str, cache, tokens: list, out: str, *, dataset: str,
                          device, batch_size: int = 8, shard=None, index: str = "flat", threads=None,
                          inputs: str | None = None, loader_workers: int = 0, bev_maps: bool = False) -> str:
    """Encode `tokens` of `cache` (a SampleCache or a dataroot.DatarootSamples) into the descriptor
    file `out` (resuming `<out>.partial`); with `bev_maps`, also each sample's pooled radar BEV.
    The batches come from `loader.iter_batches` (`loader_workers` decoding processes, overlapped
    with the model), reading only what the model uses."""
    from db.index import check_factory, index_for_build
    from db.store import DescriptorWriter

    from .cache import Needs, check_images_match
    from .loader import iter_batches
    from .sequence import add_history
    from .dataroot import locations_of

    if not tokens:
        raise CRPlaceError(f"{cache.path}: no samples to encode (empty set)")
    check_images_match(cache, model.config.image_size, model.config.image_fit, f"the model {checkpoint}")
    attrs = model_attrs(model, checkpoint, sha, dataset)
    attrs["inputs"] = inputs if inputs is not None else inputs_identity([cache.path])
    attrs["locations"] = ",".join(locations_of(cache, tokens))
    if shard:
        attrs["shard"] = f"{shard[0]}/{shard[1]}"
    meta = cache.meta(tokens)
    row = {t: i for i, t in enumerate(tokens)}

    # only what the model reads; files of models that read radar get RCS histograms (RCSHR re-ranking)
    needs = Needs.of(model)
    if bev_maps and getattr(model, "radar", None) is None:
        raise CRPlaceError(f"{checkpoint}: --bev-maps needs a model with a radar BEV stream; "
                           f"{model.config.variant} has none")

    def encoded(todo):
        groups = [todo[s:s + batch_size] for s in range(0, len(todo), batch_size)]
        for toks, b in zip(groups, iter_batches(cache, groups, needs, workers=loader_workers)):
            b = add_history(cache, b, toks, model.config)
            yield (toks, *encode_batch(model, b, device, bev_maps), rcs_histograms(b) if needs.radar else None)

    layout = _partial_layout(out, sha)
    if layout is not None and (layout[2] is not None) != bev_maps:
        layout = None  # the partial file was made with(out) BEV maps: start again (the writer says so)
    stream = None
    if layout is None:  # a fresh file: the first batch tells the descriptor dim and yaw-signature shape
        stream = encoded(tokens)
        first = next(stream)
        layout = tuple(None if a is None else tuple(a.shape[1:]) for a in first[2:4])
        layout = (first[1].shape[1], *layout)
        stream = itertools.chain([first], stream)
    check_factory(index, len(tokens), layout[0])
    from db.rerank import RCS_BINS

    with DescriptorWriter(out, layout[0], attrs, yaw_shape=layout[1], rcs_bins=RCS_BINS if needs.radar else None,
                          bev_shape=layout[2] if bev_maps else None) as w:
        report_resume(w, f"of {len(tokens)} samples already encoded")
        todo = [t for t in tokens if t not in w.written]
        if stream is None or w.resumed:
            stream = encoded(todo)
        with progress(len(todo), f"encode {os.path.basename(out)}") as bar:
            for toks, d, y, maps, rcs in stream:
                r = np.array([row[t] for t in toks])
                if d.shape[1] != w.dim:
                    raise CRPlaceError(f"{checkpoint}: model gives {d.shape[1]}-d descriptors, {w.partial} holds {w.dim}-d")
                w.append(d, toks, meta["poses"][r], meta["timestamps"][r], [meta["scene_names"][i] for i in r],
                         meta["conditions"][r], y if "yaw_signatures" in w._f else None, rcs, maps)
                bar.advance(len(toks))
        return w.finish(before_rename=index_for_build(index, threads))


def _set_threads(threads):
    if threads:
        import torch

        torch.set_num_threads(int(threads))
        from db.index import set_threads

        set_threads(threads)


def _model_for(checkpoint: str, device, threads):
    """(model, checkpoint sha256, device) for encoding, with --threads applied."""
    _set_threads(threads)
    dev = resolve_device(device)
    model, sha = load_model(checkpoint, dev)
    debug(f"encoding on {dev} with {model.config.variant} from {checkpoint}")
    return model, sha, dev


def encode_cache(cache_path: str, out: str, checkpoint: str, set_name: str = "database", *, device="auto",
                 batch_size: int = 8, shard=None, threads=None, index: str = "flat", scenes=(), samples=(),
                 dataset: str | None = None, inputs: str | None = None, loader_workers: int | None = None,
                 bev_maps: bool = False) -> str:
    """Encode one split set (or, with `scenes` / `samples`, those samples of every set) of a cache."""
    from .cache import SampleCache
    from .dbfiles import shard_rows
    from .loader import default_workers

    with SampleCache(cache_path) as cache:
        if scenes or samples:
            from .dataroot import select_tokens, selection_label

            all_tokens = list(dict.fromkeys(t for s in cache.split for t in cache.split[s]))
            order = list(zip(all_tokens, cache.meta(all_tokens)["scene_names"]))
            tokens = select_tokens(order, scenes, samples, cache_path)
            label = f"{os.path.abspath(cache_path)} {selection_label(scenes, samples)}"
        else:
            tokens = cache.tokens(set_name)
            label = f"{os.path.abspath(cache_path)} set={set_name}"
        tokens = tokens[shard_rows(len(tokens), shard)]
        model, sha, dev = _model_for(checkpoint, device, threads)  # after the names are checked
        return encode_tokens_to_file(model, sha, checkpoint, cache, tokens, out, dataset=dataset or label, device=dev,
                                     batch_size=batch_size, shard=shard, index=index, threads=threads, inputs=inputs,
                                     loader_workers=default_workers(dev) if loader_workers is None else loader_workers,
                                     bev_maps=bev_maps)


def looks_like_cache(path: str) -> bool:
    """A cache directory, complete or not (its SampleCache says what is missing, e.g. split.json)."""
    return os.path.isdir(path) and any(os.path.exists(os.path.join(path, n)) for n in ("samples.h5", "samples.h5.partial"))


def is_cache(path: str) -> bool:
    return os.path.isdir(path) and os.path.exists(os.path.join(path, "split.json")) and (
        os.path.exists(os.path.join(path, "samples.h5")) or os.path.exists(os.path.join(path, "samples.h5.partial")))


def encode_dataroot(dataroot: str, out: str, checkpoint: str, version: str | None = None, scenes=(),
                    set_name: str = "database", *, samples=(), shard=None, device="auto", threads=None,
                    skip_bad: bool = False, loader_workers: int | None = None, **kw) -> str:
    """Encode samples of a nuScenes dataroot, read and preprocessed in memory batch by batch (model
    image size): those of `scenes` / `samples` (no split, any location), else one split set.
    With `skip_bad`, unreadable samples are left out (each is preprocessed once, up front)."""
    from models.checkpoint import read_checkpoint

    from .dataroot import DatarootSamples, selection_label, versions_of
    from .dbfiles import shard_rows
    from .preprocess import PreprocessConfig

    versions = versions_of(dataroot, version)
    mcfg = read_checkpoint(checkpoint)["config"]
    src = DatarootSamples(dataroot, versions, mcfg.get("image_size", PreprocessConfig().image_size),
                          mcfg.get("image_fit", "crop"))
    if scenes or samples:
        tokens = src.select(scenes, samples)  # unknown names fail here, before the model is loaded
        label = selection_label(scenes, samples)
    else:
        tokens = _split_set(src, set_name)
        label = f"set={set_name}"
    model, sha, dev = _model_for(checkpoint, device, threads)
    tokens = tokens[shard_rows(len(tokens), shard)]
    if skip_bad:
        tokens, bad = src.drop_bad(tokens)
        for token, err in bad:
            warn(f"skipped sample {token}: {err}")
    # a resume is keyed to the dataroot's tables (and the selection, in `dataset`)
    tables = sorted(os.path.join(dataroot, v, n) for v in versions if os.path.isdir(os.path.join(dataroot, v))
                    for n in os.listdir(os.path.join(dataroot, v)) if n.endswith(".json"))
    # in this process unless asked (--loader-workers): a handful of new scans, read once each
    workers = 0 if loader_workers is None else loader_workers
    return encode_tokens_to_file(model, sha, checkpoint, src, tokens, out, device=dev, shard=shard, threads=threads,
                                 dataset=f"{os.path.abspath(dataroot)} {','.join(versions)} {label}",
                                 inputs=inputs_identity(tables), loader_workers=workers, **kw)


def _split_set(src, set_name: str) -> list:
    """Tokens of one set of the dataroot's Boston split (whole-dataroot runs)."""
    from .split import SETS, split_datasets

    if set_name not in SETS:
        raise CRPlaceError(f"--set {set_name!r}: expected one of {', '.join(SETS)}")
    split, _ = split_datasets([src.datasets[v] for v in src.versions], src.cfg.split)
    tokens = list(split["sets"][set_name])
    if not tokens:
        raise CRPlaceError(f"{src.where}: set {set_name!r} of the split is empty (--scene/--sample take any samples)")
    return tokens


def encode_input(input_path: str, out: str, checkpoint: str, *, set_name: str | None = None, version=None,
                 scenes=(), samples=(), device="auto", batch_size: int = 8, shard=None, threads=None,
                 index: str = "flat", skip_bad: bool = False, loader_workers: int | None = None,
                 bev_maps: bool = False) -> str:
    """A cache directory or a nuScenes dataroot -> descriptor file `out` (`bev_maps`: also the
    pooled radar BEV of each sample, for bev-align re-ranking)."""
    if not os.path.exists(input_path):
        raise FileNotFoundError(2, "no such file or directory", input_path)
    if not os.path.isdir(input_path):
        raise CRPlaceError(f"{input_path}: not a descriptor file, sample cache or nuScenes dataroot")
    kw = dict(device=device, batch_size=batch_size, shard=shard, threads=threads, index=index, loader_workers=loader_workers,
              bev_maps=bev_maps)
    if is_cache(input_path) or looks_like_cache(input_path):
        if version:
            warn("--version is ignored for a sample cache")
        return encode_cache(input_path, out, checkpoint, set_name or "database", scenes=scenes, samples=samples, **kw)
    return encode_dataroot(input_path, out, checkpoint, version, scenes, set_name or "database", samples=samples,
                           skip_bad=skip_bad, **kw)
