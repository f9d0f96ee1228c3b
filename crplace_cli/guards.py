"""Guards that keep a command from destroying its inputs or mixing stale data into a resume.

- `check_outputs(outputs, inputs)`: refuse an output that is one of the inputs (same resolved
  path or same file: hard links and symlinks count), or that would replace a file inside an
  input directory, or that is named twice.
- `refuse_existing(out, overwrite)`: a complete output is replaced only with `--overwrite`.
- `inputs_identity(paths)`: what a `.partial` records of its inputs (content hash for small
  files; size, mtime and the hash of the first and last MB for large ones), so that a resume
  only continues from the very same inputs.
"""
from __future__ import annotations

import hashlib
import json
import os

from .errors import CRPlaceError

CACHE_FILES = ("samples.h5", "samples.h5.partial", "split.json")
DATA_FOLDERS = ("samples", "sweeps", "maps")  # a nuScenes dataroot's data, beside its version folders
FULL_HASH_BYTES = 64 << 20   # inputs up to this size are hashed whole
EDGE_BYTES = 1 << 20         # larger ones: size, mtime and the first and last MB


def input_files(path) -> list[str]:
    """The files and folders an input stands for: a cache directory its cache files, a nuScenes
    dataroot its version, samples, sweeps and maps folders, any other path itself."""
    if path is None:
        return []
    p = os.fspath(path) if isinstance(path, (str, os.PathLike)) else str(path)
    if not os.path.isdir(p):
        return [p]
    has = lambda n: os.path.exists(os.path.join(p, n))  # noqa: E731
    if has("samples.h5") or has("samples.h5.partial") or (has("split.json") and not has("scene.json")):
        return [os.path.join(p, n) for n in CACHE_FILES]
    subs = [os.path.join(p, d) for d in sorted(os.listdir(p))]
    return [d for d in subs if os.path.isdir(d) and (os.path.basename(d) in DATA_FOLDERS
                                                     or os.path.exists(os.path.join(d, "scene.json")))] or [p]


def _same_file(a: str, b: str) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist (yet)
        return False


def _inside(path: str, folder: str) -> bool:
    path, folder = os.path.realpath(path), os.path.realpath(folder)
    return path != folder and os.path.commonpath([path, folder]) == folder


def check_outputs(outputs, inputs) -> None:
    """Raise CRPlaceError when an output (file path) is one of the inputs, or is given twice.

    Inputs are expanded by `input_files`; an input directory (e.g. a nuScenes dataroot) counts as
    all its files: an output that exists inside it would replace one of them.
    """
    outs = [os.fspath(o) for o in outputs if o is not None]
    ins = [f for p in inputs for f in input_files(p)]
    for i, o in enumerate(outs):
        for prev in outs[:i]:
            if os.path.realpath(o) == os.path.realpath(prev) or _same_file(o, prev):
                raise CRPlaceError(f"{o}: named for two outputs ({prev} too); give each output its own file")
        for src in ins:
            if os.path.realpath(o) == os.path.realpath(src) or _same_file(o, src):
                raise CRPlaceError(f"{o}: the output is also an input ({src}); writing it would destroy the input")
            if os.path.isdir(src) and os.path.exists(o) and _inside(o, src):
                raise CRPlaceError(f"{o}: the output would replace a file of the input {src}; write it elsewhere")


def check_output_folder(out_dir, input_dirs, what: str) -> None:
    """Raise CRPlaceError when the output folder `out_dir` is one of the input folders: its files
    would be mixed into the input (a cache written into its dataroot, a run into its cache)."""
    for src in input_dirs:
        if src is not None and os.path.isdir(src) and os.path.realpath(out_dir) == os.path.realpath(src):
            raise CRPlaceError(f"{os.fspath(out_dir)}: is also the input folder {os.fspath(src)}; write the {what} to a folder of its own")


def refuse_existing(out, overwrite: bool) -> None:
    """A complete output is only replaced when `--overwrite` is given."""
    if not overwrite and os.path.exists(os.fspath(out)):
        raise CRPlaceError(f"{os.fspath(out)}: already exists; pass --overwrite to replace it")


def file_identity(path) -> dict:
    """{"size", "sha256"} for small files, {"size", "mtime_ns", "edges_sha256"} for large ones."""
    p = os.fspath(path)
    st = os.stat(p)
    h = hashlib.sha256()
    with open(p, "rb") as fh:
        if st.st_size <= FULL_HASH_BYTES:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
            return {"size": st.st_size, "sha256": h.hexdigest()}
        h.update(fh.read(EDGE_BYTES))
        fh.seek(st.st_size - EDGE_BYTES)
        h.update(fh.read(EDGE_BYTES))
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "edges_sha256": h.hexdigest()}


def inputs_identity(paths) -> str:
    """JSON identity of every existing input file (caches expand to their files), in order."""
    files = [f for p in paths for f in input_files(p) if os.path.isfile(f)]
    return json.dumps([[os.path.basename(f), file_identity(f)] for f in files], sort_keys=True)


def map_checkpoint(map_path) -> str | None:
    """The checkpoint a descriptor file records (query/eval encode with it by default), or None."""
    try:
        import h5py

        with h5py.File(os.fspath(map_path), "r") as f:
            v = f.attrs.get("checkpoint", "")
        v = v.decode() if isinstance(v, bytes) else str(v)
        return v or None
    except Exception:  # not readable here: the command itself reports it
        return None
