"""`crplace preprocess` (nuScenes -> split + sample cache) and `crplace info` (summarise a file)."""
from __future__ import annotations

import json
import os

import click

from .common import check_writable, command, emit_json, info, progress, warn
from .errors import CRPlaceError
from .guards import CACHE_FILES, DATA_FOLDERS, check_output_folder, check_outputs

PREPROCESS_EPILOG = """\b
Examples:
  crplace preprocess /data/nuscenes --version v1.0-trainval --version v1.0-test -o cache
  crplace preprocess city -o cache --workers 2 --skip-bad --json   # city's only version folder
  crplace preprocess /data/nuscenes --version v1.0-trainval -o cache-sg --location singapore-onenorth

\b
Rerunning the same command resumes: finished samples are kept. CACHE/split.json is written
last, so a cache without it is unfinished.
"""

INFO_EPILOG = """\b
Examples:
  crplace info cache             # a sample cache made by preprocess
  crplace info map.h5 --json     # a descriptor file made by build-db
"""


def default_version(dataroot: str) -> tuple[str]:
    """The dataroot's one version folder (with scene.json), for a preprocess without --version."""
    from .dataroot import versions_of

    if not os.path.isdir(dataroot):
        raise CRPlaceError(f"{dataroot}: dataset folder not found")
    found = versions_of(dataroot, None)
    if len(found) > 1:
        raise CRPlaceError(f"{dataroot}: {len(found)} version folders ({', '.join(found)}); "
                           f"name them with --version, trainval first")
    return tuple(found)


def _image_size(ctx, param, value):
    try:
        h, w = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"{value!r} is not HxW (e.g. 256x704)") from None
    if h <= 0 or w <= 0 or h % 32 or w % 32:
        raise click.BadParameter(f"{value!r}: H and W must be positive multiples of 32")
    return (h, w)


def register(group) -> None:
    """Add this module's subcommands to the `crplace` group."""

    @command(group, "preprocess", help="Make the Boston split and the sample cache from a nuScenes-format dataset.",
             epilog=PREPROCESS_EPILOG)
    @click.argument("dataroot", type=click.Path(file_okay=False))
    @click.option("--version", "versions", multiple=True, metavar="V",
                  help="Dataset version folder (repeatable: trainval first, then test). Default: the "
                       "dataroot's only version folder (an error names them when there are several).")
    @click.option("-o", "--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Cache directory to write.")
    @click.option("--sweeps", default=6, show_default=True, type=click.IntRange(1, 50), help="Radar sweeps per radar.")
    @click.option("--image-size", default="256x704", show_default=True, callback=_image_size, help="Model input HxW.")
    @click.option("--image-fit", default="crop", show_default=True, type=click.Choice(["crop", "full"]),
                  help="crop: BEVFusion's resize then bottom/centre crop (the paper's; the paper and tiny presets'); "
                       "full: the whole frame resized to HxW, x and y scaled apart (the small preset's and the "
                       "demo's: at 64x192 the crop keeps only the bottom 55 % of a frame). A model trained on "
                       "one fit refuses a cache of the other.")
    @click.option("--workers", default=0, show_default=True, type=click.IntRange(0, 256),
                  help="Processes reading/encoding samples (0 or 1: in this process).")
    @click.option("--location", default="boston-seaport", show_default=True, help="Log location to split.")
    @click.option("--skip-bad", is_flag=True, help="Skip samples with unreadable files and list them at the end.")
    @click.option("--json", "as_json", is_flag=True, help="Print the counts as JSON on stdout.")
    def preprocess_cmd(dataroot, versions, out_dir, sweeps, image_size, image_fit, workers, location, skip_bad, as_json):
        from .preprocess import PreprocessConfig, preprocess
        from .split import SplitParams

        versions = versions or default_version(dataroot)
        inputs = [os.path.join(dataroot, d) for d in (*versions, *DATA_FOLDERS)]
        check_output_folder(out_dir, [dataroot, *inputs], "cache")
        check_outputs([os.path.join(out_dir, n) for n in CACHE_FILES], inputs)
        made = not os.path.exists(out_dir)
        check_writable(os.path.join(out_dir, "samples.h5"), "cache")
        cfg = PreprocessConfig(sweeps=sweeps, image_size=image_size, image_fit=image_fit, split=SplitParams(location=location))
        try:
            res = preprocess(dataroot, list(versions), out_dir, cfg, workers=workers, skip_bad=skip_bad, progress=progress)
        except BaseException:
            if made and os.path.isdir(out_dir) and not os.listdir(out_dir):
                os.rmdir(out_dir)       # a failed run leaves no empty cache folder behind
            raise
        for token, err in res["skipped"]:
            warn(f"skipped sample {token}: {err}")
        c = res["counts"]
        rate = f", {res['samples_per_s']:.2f} samples/s" if res["samples_per_s"] else ""
        info(f"{out_dir}: database {c['database']}, train {c['train']}, val {c['val']}, test {c['test']} "
             f"({res['processed']} processed, {res['reused']} reused, {c['skipped']} skipped{rate})")
        if as_json:
            emit_json({"cache": res["cache"], "counts": c, "processed": res["processed"], "reused": res["reused"],
                       "skipped": [{"token": t, "error": e} for t, e in res["skipped"]],
                       "seconds": round(res["seconds"], 3), "samples_per_s": res["samples_per_s"]})

    @command(group, "info", help="Summarise a sample cache directory or a descriptor file.", epilog=INFO_EPILOG)
    @click.argument("path", type=click.Path())
    @click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON on stdout.")
    def info_cmd(path, as_json):
        summary = describe_path(path)
        if as_json:
            emit_json(summary)
        else:
            click.echo(format_table(summary))


def describe_path(path) -> dict:
    """A dict summary of a cache dir (or its samples.h5 / split.json) or a descriptor file."""
    if not os.path.exists(path):
        if os.path.exists(path + ".partial"):
            raise CRPlaceError(f"{path}: not complete; {path}.partial holds an interrupted build (rerun the same "
                               f"build-db command to resume it; `crplace info {path}.partial` describes it)")
        raise CRPlaceError(f"{path}: no such file or directory")
    if os.path.isdir(path) or os.path.basename(path) in ("samples.h5", "split.json", "samples.h5.partial"):
        return _cache_summary(path if os.path.isdir(path) else os.path.dirname(os.path.abspath(path)))
    kind = _h5_kind(path)
    if kind == "descriptors":
        try:
            from db.store import describe
        except ImportError as e:
            raise CRPlaceError(f"{path}: descriptor files cannot be described by this build (db.store: {e})") from None
        return describe(path)
    if kind == "sample_cache":
        return _cache_summary(os.path.dirname(os.path.abspath(path)))
    raise CRPlaceError(f"{path}: not a file crplace knows (kind={kind!r}); expected a cache directory or a descriptor file")


def _cache_summary(cache_dir: str) -> dict:
    from .cache import SampleCache

    with SampleCache(cache_dir) as cache:
        return cache.summary()


def _h5_kind(path):
    import h5py

    try:
        with h5py.File(path, "r") as f:
            k = f.attrs.get("kind")
    except OSError as e:
        why = " ".join(str(e).split())
        what = "truncated or corrupted HDF5 file" if "signature" not in why else "not an HDF5 file"
        raise CRPlaceError(f"{path}: {what} ({why})") from None
    return k.decode() if isinstance(k, bytes) else k


def format_table(d: dict, indent: int = 0) -> str:
    """Two-column text table of a (nested) dict: nested dicts indent, lists are shown inline."""
    lines = []
    width = max((len(str(k)) for k in d), default=0)
    for k, v in d.items():
        pad = " " * indent
        if isinstance(v, dict):
            lines.append(f"{pad}{k}:")
            lines.append(format_table(v, indent + 2) if v else f"{pad}  (none)")
        else:
            if isinstance(v, (list, tuple)):
                v = "x".join(map(str, v)) if k == "image_size" else json.dumps(v)
            lines.append(f"{pad}{str(k).ljust(width)}  {v}")
    return "\n".join(lines)
