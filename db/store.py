"""The descriptor file (DESIGN §9): one HDF5 file per encoded run, for maps and query sets alike.

Datasets (all with N rows, chunked and resizable so a build appends batch by batch and memory
stays flat in N):

    descriptors     float32 [N, D]   L2 distance is the metric
    poses           float64 [N, 7]   tx, ty, tz, qw, qx, qy, qz (global frame); NaN = unknown
    timestamps      int64   [N]      µs; -1 = unknown
    sample_tokens   str     [N]      unique
    scene_names     str     [N]
    conditions      uint8   [N]      bit flags: 1 rain, 2 night
    yaw_signatures  [N, ...]         optional, as the model gives them
    rcs_histograms  float32 [N, bins] optional, RCS histogram per sample for RCSHR (db/rerank.py)
    bev_maps        float16 [N, C, g, g] optional (build-db --bev-maps), pooled radar BEV per sample
                                     for bev-align re-ranking (db/rerank.py)

Attributes: kind="descriptors", format_version, dim, metric, model, config (JSON),
checkpoint_sha256, checkpoint, dataset, created, crplace_version, count, complete,
descriptors_sha256 (over the float32 rows, written when the file is completed).

Atomic writes: `DescriptorWriter` writes `<out>.partial`, commits the row count after every
batch, and renames the file to `<out>` only when `finish()` is called; rerunning the same build
reopens the partial file and skips tokens already written. Readers (`open_descriptors`,
`load`) reject partial, truncated, corrupted and NaN-holding files with one line naming the file.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import os
from dataclasses import dataclass

import h5py
import numpy as np

from . import DBError

KIND = "descriptors"
FORMAT_VERSION = 1
PARTIAL_SUFFIX = ".partial"
READ_BYTES = 8 << 20  # bytes per read when scanning descriptors (8192 rows at 256-d)
STR = h5py.string_dtype("utf-8")
# Attributes two files must share to be merged or compared (model identity).
IDENTITY_ATTRS = ("dim", "metric", "model", "config", "checkpoint_sha256")
# Datasets besides the descriptors whose corruption would change a result: hashed when a file is
# completed (attribute datasets_sha256, JSON) and checked when they are read for query/eval.
HASHED = ("poses", "timestamps", "sample_tokens", "scene_names", "conditions", "yaw_signatures", "rcs_histograms",
          "bev_maps")
# Attributes a partial file must share with a build to be resumed by it (-> the words a restart names).
RESUME_KEYS = {"model": "model", "config": "model config", "checkpoint_sha256": "checkpoint", "metric": "metric",
               "dataset": "dataset", "shard": "shard", "inputs": "input files"}


def _tool_version() -> str:
    try:
        from importlib.metadata import version

        return version("crplace")
    except Exception:  # pragma: no cover - not installed
        return "unknown"


def partial_path(path) -> str:
    return os.fspath(path) + PARTIAL_SUFFIX


@dataclass
class DescriptorSet:
    """A descriptor file read into memory (descriptors may be left on disk: `descriptors=None`)."""

    path: str
    attrs: dict
    sample_tokens: np.ndarray        # [N] str (object)
    poses: np.ndarray                # [N, 7] float64
    timestamps: np.ndarray           # [N] int64
    scene_names: np.ndarray          # [N] str (object)
    conditions: np.ndarray           # [N] uint8
    descriptors: np.ndarray | None = None   # [N, D] float32
    yaw_signatures: np.ndarray | None = None
    rcs_histograms: np.ndarray | None = None
    bev_maps: np.ndarray | None = None      # [N, C, g, g] float16, read only when asked (load(bev=True))

    def __len__(self) -> int:
        return len(self.sample_tokens)

    @property
    def xy(self) -> np.ndarray:
        return self.poses[:, :2]

    def has_poses(self) -> np.ndarray:
        """[N] bool: rows whose x, y are known."""
        return np.isfinite(self.poses[:, :2]).all(axis=1)


# ----------------------------------------------------------------------------------------------
# Writing


def _norm_attrs(attrs: dict) -> dict:
    out = {}
    for k, v in attrs.items():
        if v is None:
            v = ""
        if isinstance(v, dict):
            v = json.dumps(v, sort_keys=True)
        if isinstance(v, (np.integer,)):
            v = int(v)
        out[k] = v
    return out


def _attr_value(v):
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v


def read_attrs(f: h5py.File) -> dict:
    return {k: _attr_value(v) for k, v in f.attrs.items()}


def _token_hashes(tokens) -> np.ndarray:
    return np.array([int.from_bytes(hashlib.blake2b(t.encode(), digest_size=8).digest(), "little") for t in tokens],
                    dtype=np.uint64)


class TokenSet:
    """The tokens already in a file, in ~16 bytes each (a Python set would take ~110).

    Sorted 64-bit hashes with their rows; a hash hit is confirmed against the token stored in the
    file, so membership is exact. Keeps the writer's memory nearly flat in N.
    """

    def __init__(self, ds=None, n: int = 0):
        self._ds = ds
        self._h = np.zeros(0, np.uint64)
        self._rows = np.zeros(0, np.int64)
        self._recent: dict[str, int] = {}
        if n:
            toks = ds.asstr()[:n]
            self._add_sorted(_token_hashes(toks), np.arange(n, dtype=np.int64))

    def _add_sorted(self, h, rows):
        h = np.concatenate([self._h, h])
        rows = np.concatenate([self._rows, rows])
        order = np.argsort(h, kind="stable")
        self._h, self._rows = h[order], rows[order]

    def add(self, tokens, rows) -> None:
        for t, r in zip(tokens, rows):
            self._recent[t] = int(r)
        if len(self._recent) >= 8192:
            toks = list(self._recent)
            self._add_sorted(_token_hashes(toks), np.fromiter(self._recent.values(), np.int64, len(toks)))
            self._recent = {}

    def __contains__(self, t: str) -> bool:
        if t in self._recent:
            return True
        if not len(self._h):
            return False
        h = _token_hashes([t])[0]
        i = int(np.searchsorted(self._h, h))
        while i < len(self._h) and self._h[i] == h:
            stored = self._ds[int(self._rows[i])]
            if (stored.decode() if isinstance(stored, bytes) else str(stored)) == t:
                return True
            i += 1
        return False

    def __len__(self) -> int:
        return len(self._h) + len(self._recent)


class DescriptorWriter:
    """Append batches to `<path>.partial`; `finish()` renames it to `path`.

    `attrs` should hold model, config, checkpoint_sha256, checkpoint, dataset (strings or dicts).
    If a partial file of the same model and dim exists, it is resumed: `written` (a TokenSet) has its tokens
    and `append` silently drops rows whose token is already there.
    Use as a context manager: an exception leaves the partial file for a later resume.
    """

    def __init__(self, path, dim: int, attrs: dict | None = None, *, yaw_shape: tuple | None = None,
                 yaw_dtype="float32", chunk_rows: int | None = None, resume: bool = True, overwrite: bool = True,
                 rcs_bins: int | None = None, bev_shape: tuple | None = None):
        self.path = os.fspath(path)
        self.partial = partial_path(self.path)
        self.dim = int(dim)
        if self.dim <= 0:
            raise DBError(f"{self.path}: descriptor dimension must be positive, got {dim}")
        if os.path.exists(self.path) and not overwrite:
            raise DBError(f"{self.path}: already exists; pass --overwrite to replace it")
        os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
        attrs = _norm_attrs(dict(attrs or {}))
        attrs.setdefault("metric", "l2")
        self.chunk_rows = chunk_rows or max(64, min(4096, (1 << 20) // (4 * self.dim)))
        self.written = TokenSet()
        self.resumed = 0
        self.restarted = None  # why an existing partial file was not resumed (a line for the log)
        self._f = None
        self.rcs_bins = rcs_bins
        self.bev_shape = tuple(int(v) for v in bev_shape) if bev_shape is not None else None
        if resume and os.path.exists(self.partial):
            self._f = self._try_resume(attrs, yaw_shape)
        if self._f is None:
            self._f = self._create(attrs, yaw_shape, yaw_dtype)
        self.count = int(self._f.attrs["count"])
        self.written._ds = self._f["sample_tokens"]

    # -- setup
    def _create(self, attrs, yaw_shape, yaw_dtype) -> h5py.File:
        if os.path.exists(self.partial):
            os.remove(self.partial)
        f = h5py.File(self.partial, "w")
        c = self.chunk_rows
        f.create_dataset("descriptors", (0, self.dim), maxshape=(None, self.dim), dtype="float32", chunks=(c, self.dim))
        f.create_dataset("poses", (0, 7), maxshape=(None, 7), dtype="float64", chunks=(c, 7))
        f.create_dataset("timestamps", (0,), maxshape=(None,), dtype="int64", chunks=(c,))
        f.create_dataset("sample_tokens", (0,), maxshape=(None,), dtype=STR, chunks=(c,))
        f.create_dataset("scene_names", (0,), maxshape=(None,), dtype=STR, chunks=(c,))
        f.create_dataset("conditions", (0,), maxshape=(None,), dtype="uint8", chunks=(c,))
        if yaw_shape is not None:
            yaw_shape = tuple(int(s) for s in yaw_shape)
            rows = max(1, min(c, (1 << 20) // max(1, 4 * int(np.prod(yaw_shape)))))
            f.create_dataset("yaw_signatures", (0, *yaw_shape), maxshape=(None, *yaw_shape), dtype=yaw_dtype,
                             chunks=(rows, *yaw_shape))
        if self.rcs_bins:
            f.create_dataset("rcs_histograms", (0, self.rcs_bins), maxshape=(None, self.rcs_bins), dtype="float32",
                             chunks=(c, self.rcs_bins))
        if self.bev_shape:  # one row per chunk: re-ranking reads a few scattered rows
            f.create_dataset("bev_maps", (0, *self.bev_shape), maxshape=(None, *self.bev_shape), dtype="float16",
                             chunks=(1, *self.bev_shape))
        base = {
            "kind": KIND, "format_version": FORMAT_VERSION, "dim": self.dim, "metric": "l2", "model": "",
            "config": "{}", "checkpoint_sha256": "", "checkpoint": "", "dataset": "",
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "crplace_version": _tool_version(),
        }
        base.update(attrs)
        base["dim"] = self.dim
        for k, v in base.items():
            f.attrs[k] = v
        f.attrs["count"] = 0
        f.attrs["complete"] = False
        f.flush()
        return f

    def _try_resume(self, attrs, yaw_shape) -> h5py.File | None:
        try:
            f = h5py.File(self.partial, "r+")
        except BlockingIOError:  # HDF5 file lock: another process is writing it; starting over would wreck its work
            raise DBError(f"{self.partial}: in use by another process (is another build-db writing {self.path}?)") from None
        except OSError:  # unreadable partial: start over
            self.restarted = f"{self.partial}: unreadable (damaged); starting again"
            return None
        try:
            old = read_attrs(f)
            differ = [] if old.get("kind") == KIND else ["kind"]
            differ += [] if int(old.get("dim", -1)) == self.dim else ["dim"]
            differ += [RESUME_KEYS[k] for k in RESUME_KEYS
                       if str(old.get(k, "")) != str(attrs.get(k, {"metric": "l2", "config": "{}"}.get(k, "")))]
            has_yaw = "yaw_signatures" in f
            if has_yaw != (yaw_shape is not None) or (has_yaw and tuple(f["yaw_signatures"].shape[1:]) != tuple(yaw_shape)):
                differ.append("yaw signature shape")
            rcs = f["rcs_histograms"].shape[1] if "rcs_histograms" in f else None
            if rcs != (self.rcs_bins or None):
                differ.append("RCS histogram bins")
            bev = tuple(f["bev_maps"].shape[1:]) if "bev_maps" in f else None
            if bev != self.bev_shape:
                differ.append("BEV maps (--bev-maps)" if None in (bev, self.bev_shape) else "BEV map shape")
        except Exception:  # a damaged partial file: start over
            differ = ["unreadable"]
        if differ:
            f.close()
            self.restarted = (f"{self.partial}: not resumed, it was made from other inputs ({', '.join(differ)} "
                              "differ); starting again")
            return None
        n = int(old.get("count", 0))
        # Rows past the committed count may be half-written: drop them.
        for name in f:
            if isinstance(f[name], h5py.Dataset) and f[name].shape[0] != n:
                f[name].resize(n, axis=0)
        self.written = TokenSet(f["sample_tokens"], n)
        self.resumed = n
        return f

    # -- appending
    def append(self, descriptors, sample_tokens, poses=None, timestamps=None, scene_names=None, conditions=None,
               yaw_signatures=None, rcs_histograms=None, bev_maps=None) -> int:
        """Append one batch; returns the number of rows written (tokens already present are skipped)."""
        d = np.ascontiguousarray(descriptors, dtype=np.float32)
        if d.ndim != 2 or d.shape[1] != self.dim:
            raise DBError(f"{self.path}: descriptors of shape {tuple(d.shape)} do not match dimension {self.dim}")
        n = d.shape[0]
        tokens = np.asarray([_s(t) for t in sample_tokens], dtype=object)
        if len(tokens) != n:
            raise DBError(f"{self.path}: {len(tokens)} sample tokens for {n} descriptors")
        if not np.isfinite(d).all():
            bad = tokens[~np.isfinite(d).all(axis=1)][0]
            raise DBError(f"{self.path}: descriptor of sample {bad} holds NaN or Inf")
        poses = _poses7(poses, n, self.path)
        timestamps = np.full(n, -1, np.int64) if timestamps is None else np.asarray(timestamps, np.int64).reshape(n)
        scene_names = np.full(n, "", object) if scene_names is None else np.asarray([_s(s) for s in scene_names], object)
        conditions = np.zeros(n, np.uint8) if conditions is None else np.asarray(conditions).astype(np.uint8).reshape(n)
        has_yaw = "yaw_signatures" in self._f
        if has_yaw != (yaw_signatures is not None):
            raise DBError(f"{self.path}: yaw signatures given for some batches but not others")
        keep = np.array([t not in self.written for t in tokens], bool)
        if len(set(tokens[keep].tolist())) != int(keep.sum()):
            raise DBError(f"{self.path}: duplicate sample tokens within one batch")
        if not keep.any():
            return 0
        sel = np.flatnonzero(keep)
        m, k = self.count, len(sel)
        f = self._f
        rows = {"descriptors": d[sel], "poses": poses[sel], "timestamps": timestamps[sel],
                "sample_tokens": tokens[sel], "scene_names": scene_names[sel], "conditions": conditions[sel]}
        if has_yaw:
            y = np.asarray(yaw_signatures)
            if y.shape[0] != n or tuple(y.shape[1:]) != tuple(f["yaw_signatures"].shape[1:]):
                raise DBError(f"{self.path}: yaw signatures of shape {tuple(y.shape)} do not match "
                              f"{tuple(f['yaw_signatures'].shape[1:])}")
            rows["yaw_signatures"] = y[sel].astype(f["yaw_signatures"].dtype)
        if "rcs_histograms" in f:
            hist = np.asarray(rcs_histograms, np.float32) if rcs_histograms is not None else None
            if hist is None or hist.shape != (n, f["rcs_histograms"].shape[1]):
                raise DBError(f"{self.path}: RCS histograms of shape {None if hist is None else hist.shape} do not match "
                              f"{(n, f['rcs_histograms'].shape[1])}")
            rows["rcs_histograms"] = hist[sel]
        if "bev_maps" in f:
            want = (n, *f["bev_maps"].shape[1:])
            maps = np.asarray(bev_maps) if bev_maps is not None else None
            if maps is None or maps.shape != want:
                raise DBError(f"{self.path}: BEV maps of shape {None if maps is None else maps.shape} do not match {want}")
            with np.errstate(over="ignore"):  # an overflow becomes inf, refused just below
                maps = maps[sel].astype(np.float16)
            if not np.isfinite(maps).all():
                raise DBError(f"{self.path}: BEV map of sample {tokens[sel][~np.isfinite(maps).reshape(k, -1).all(1)][0]} "
                              "holds NaN or Inf (or overflows float16)")
            rows["bev_maps"] = maps
        for name, arr in rows.items():
            ds = f[name]
            ds.resize(m + k, axis=0)
            ds[m:m + k] = arr
        f.flush()
        f.attrs["count"] = m + k  # commit point: rows below count are complete
        f.flush()
        self.count = m + k
        self.written.add(tokens[sel].tolist(), range(m, m + k))
        return k

    def finish(self, extra_attrs: dict | None = None, before_rename=None) -> str:
        """Hash the descriptors, mark complete and rename `<path>.partial` to `path`.

        `before_rename(f, sha256)` runs on the open partial file (e.g. to store the index), so
        whatever it writes is part of the atomic commit.
        """
        f = self._f
        if self.count == 0:
            self.abort(remove=True)
            raise DBError(f"{self.path}: no samples to write (empty set)")
        sha = descriptors_sha256(f["descriptors"])
        f.attrs["descriptors_sha256"] = sha
        f.attrs["datasets_sha256"] = json.dumps({k: dataset_sha256(f, k, self.partial) for k in HASHED if k in f},
                                                sort_keys=True)
        for k, v in _norm_attrs(dict(extra_attrs or {})).items():
            f.attrs[k] = v
        if before_rename is not None:
            before_rename(f, sha)
        f.attrs["complete"] = True
        f.flush()
        f.close()
        self._f = None
        os.replace(self.partial, self.path)
        return self.path

    def abort(self, remove: bool = False) -> None:
        if self._f is not None:
            try:
                self._f.close()
            finally:
                self._f = None
        if remove and os.path.exists(self.partial):
            os.remove(self.partial)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.abort()  # keeps the partial file for a resume; no-op after finish()
        return False


def _s(v) -> str:
    return v.decode() if isinstance(v, bytes) else str(v)


def _poses7(poses, n: int, path: str) -> np.ndarray:
    """N x 7 from N x 7, N x 3 (x, y, z) or N x 2 (x, y); unknown parts are NaN."""
    out = np.full((n, 7), np.nan)
    if poses is None:
        return out
    p = np.asarray(poses, np.float64)
    if p.ndim != 2 or p.shape[0] != n or p.shape[1] not in (2, 3, 7):
        raise DBError(f"{path}: poses must be N x 7, N x 3 or N x 2 for N = {n}, got {tuple(p.shape)}")
    out[:, :p.shape[1]] = p
    return out


def rows_per_read(dim: int) -> int:
    return max(256, READ_BYTES // (4 * max(1, int(dim))))


def descriptors_sha256(ds, chunk: int | None = None) -> str:
    """sha256 of the float32 rows (row order), read chunk by chunk."""
    h = hashlib.sha256()
    chunk = chunk or rows_per_read(ds.shape[1])
    for i in range(0, ds.shape[0], chunk):
        h.update(np.ascontiguousarray(ds[i:i + chunk], dtype="<f4"))
    return h.hexdigest()


def _hash_block(h, block: np.ndarray) -> None:
    """Add rows to a sha256: strings as length-prefixed UTF-8, numbers as little-endian bytes."""
    if block.dtype.kind in "OUS":
        for v in block.tolist():
            b = (v if isinstance(v, bytes) else str(v).encode())
            h.update(len(b).to_bytes(4, "little"))
            h.update(b)
    else:
        h.update(np.ascontiguousarray(block, dtype=block.dtype.newbyteorder("<")))


def array_sha256(a: np.ndarray) -> str:
    """sha256 of an array as `dataset_sha256` hashes the dataset it was read from."""
    h = hashlib.sha256()
    _hash_block(h, np.asarray(a))
    return h.hexdigest()


def _rows_of(ds, cap: int = 65536) -> int:
    """Rows of `ds` per read: about READ_BYTES (large rows such as BEV maps or yaw signatures
    take few), at most `cap`."""
    row_bytes = ds.dtype.itemsize * int(np.prod(ds.shape[1:], dtype=np.int64))
    return max(1, min(cap, READ_BYTES // max(1, row_bytes)))


def dataset_sha256(f: h5py.File, name: str, path: str, rows: int | None = None) -> str:
    """sha256 of one dataset's rows (the integrity hash of every dataset but descriptors), read
    in blocks of about READ_BYTES (the hash does not depend on the block size)."""
    h = hashlib.sha256()
    rows = rows or _rows_of(f[name])
    for i in range(0, f[name].shape[0], rows):
        _hash_block(h, _read(f, name, path, slice(i, i + rows)))
    return h.hexdigest()


def _stored_hashes(attrs: dict, path: str) -> dict:
    try:
        return json.loads(attrs.get("datasets_sha256") or "{}")  # files before the hashes have none
    except (ValueError, TypeError):
        raise DBError(f"{path}: file is damaged (attribute datasets_sha256 unreadable)") from None


def _mismatch(path: str, name: str) -> DBError:
    return DBError(f"{path}: dataset {name} does not match its stored sha256 (file damaged or edited)")


def check_arrays(attrs: dict, path: str, arrays: dict) -> None:
    """Check arrays read from a file (name -> array) against the file's stored hashes."""
    stored = _stored_hashes(attrs, path)
    for name, a in arrays.items():
        if a is not None and name in stored and array_sha256(a) != stored[name]:
            raise _mismatch(path, name)


def verify_datasets(f: h5py.File, path: str, names=HASHED) -> None:
    """Check datasets of an open complete file against their stored hashes, reading them in blocks."""
    stored = _stored_hashes(read_attrs(f), path)
    for name in names:
        if name in stored and name in f and dataset_sha256(f, name, path) != stored[name]:
            raise _mismatch(path, name)


# ----------------------------------------------------------------------------------------------
# Reading

REQUIRED = ("descriptors", "poses", "timestamps", "sample_tokens", "scene_names", "conditions")
OPTIONAL = ("yaw_signatures", "rcs_histograms", "bev_maps")


def _from_h5py(e: BaseException) -> bool:
    """True when the exception was raised inside h5py (a damaged file, not a bug of ours)."""
    tb = e.__traceback__
    while tb is not None:
        if f"{os.sep}h5py{os.sep}" in tb.tb_frame.f_code.co_filename:
            return True
        tb = tb.tb_next
    return False


@contextlib.contextmanager
def damage_guard(path):
    """Turn h5py's KeyError/RuntimeError/... on damaged HDF5 metadata into the one-line DBError."""
    try:
        yield
    except (KeyError, RuntimeError, ValueError, TypeError, OSError, AttributeError) as e:
        if isinstance(e, (DBError, FileNotFoundError)) or not _from_h5py(e):
            raise
        why = (str(e).splitlines() or [type(e).__name__])[0].strip("'\"")
        raise DBError(f"{os.fspath(path)}: file is damaged ({why})") from None


def open_descriptors(path, mode: str = "r", allow_partial: bool = False) -> h5py.File:
    """Open a descriptor file after structural checks (NaN/hash checks happen when reading)."""
    path = os.fspath(path)
    if not os.path.exists(path):
        if os.path.exists(partial_path(path)):
            raise DBError(f"{path}: not complete; {partial_path(path)} holds an interrupted build "
                          "(rerun the same build-db command to resume it)")
        raise FileNotFoundError(2, "no such file", path)
    if os.path.isdir(path):
        raise DBError(f"{path}: is a directory, not a descriptor file")
    try:
        f = h5py.File(path, mode)
    except OSError as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise DBError(f"{path}: not a readable HDF5 descriptor file (truncated or corrupted: {first})") from None
    try:
        with damage_guard(path):
            _check_structure(f, path, allow_partial)
    except BaseException:
        f.close()
        raise
    return f


def _check_structure(f: h5py.File, path: str, allow_partial: bool) -> None:
    try:
        attrs = read_attrs(f)
    except Exception:
        raise DBError(f"{path}: attributes unreadable (file corrupted)") from None
    if attrs.get("kind") != KIND:
        raise DBError(f"{path}: not a crplace descriptor file (attribute kind is {attrs.get('kind')!r})")
    if int(attrs.get("format_version", 0)) > FORMAT_VERSION:
        raise DBError(f"{path}: format version {attrs.get('format_version')} is newer than this crplace "
                      f"supports ({FORMAT_VERSION}); upgrade crplace")
    if not allow_partial and (not bool(attrs.get("complete", False)) or path.endswith(PARTIAL_SUFFIX)):
        raise DBError(f"{path}: incomplete descriptor file (an interrupted build; rerun build-db to resume)")
    missing = [k for k in REQUIRED if k not in f]
    if missing:
        raise DBError(f"{path}: missing dataset(s) {', '.join(missing)}")
    n = int(attrs.get("count", -1))
    for k in REQUIRED + tuple(o for o in OPTIONAL if o in f):
        if not isinstance(f[k], h5py.Dataset):
            raise DBError(f"{path}: file is damaged ({k} is not a dataset)")
        if f[k].shape[0] != n and not (allow_partial and f[k].shape[0] >= n):
            raise DBError(f"{path}: dataset {k} has {f[k].shape[0]} rows, expected {n} (file truncated or corrupted)")
    d = f["descriptors"]
    if d.ndim != 2 or d.shape[1] != int(attrs.get("dim", -1)):
        raise DBError(f"{path}: descriptors of shape {d.shape} do not match attribute dim={attrs.get('dim')}")
    if f["poses"].ndim != 2 or f["poses"].shape[1] != 7:
        raise DBError(f"{path}: poses must be N x 7, got {f['poses'].shape}")


def _read(f, name, path, sl=slice(None)):
    try:
        ds = f[name]
        if ds.dtype.kind == "O" or h5py.check_string_dtype(ds.dtype) is not None:
            return np.asarray(ds.asstr()[sl], dtype=object)
        return ds[sl]
    except (OSError, RuntimeError, ValueError, KeyError, TypeError) as e:
        why = (str(e).splitlines() or [type(e).__name__])[0]
        raise DBError(f"{path}: cannot read dataset {name} (file is damaged: {why})") from None


def scan_descriptors(f: h5py.File, path: str, chunk: int | None = None):
    """Yield (start, float32 block) over the descriptors, checking NaN."""
    ds = f["descriptors"]
    chunk = chunk or rows_per_read(ds.shape[1])
    for i in range(0, ds.shape[0], chunk):
        block = _read(f, "descriptors", path, slice(i, i + chunk))
        if not np.isfinite(block).all():
            row = i + int(np.flatnonzero(~np.isfinite(block).all(axis=1))[0])
            raise DBError(f"{path}: descriptor row {row} holds NaN or Inf (file corrupted)")
        yield i, block


def verify_descriptors(f: h5py.File, path: str) -> str:
    """Scan the descriptors (NaN check) and check them against the stored hash; returns the hash."""
    h = hashlib.sha256()
    for _, block in scan_descriptors(f, path):
        h.update(np.ascontiguousarray(block, dtype="<f4"))
    digest = h.hexdigest()
    stored = _attr_value(f.attrs.get("descriptors_sha256", ""))
    if stored and stored != digest and bool(f.attrs.get("complete", False)):
        raise DBError(f"{path}: descriptors do not match their stored sha256 (file corrupted or edited)")
    return digest


def load(path, descriptors: bool = True, yaw: bool = True, bev: bool = False) -> DescriptorSet:
    """Read a complete descriptor file into memory (descriptors verified: no NaN, hash matches);
    its BEV maps only with `bev` (they are large)."""
    path = os.fspath(path)
    with open_descriptors(path) as f, damage_guard(path):
        attrs = read_attrs(f)
        d = None
        if descriptors:
            n, dim = f["descriptors"].shape
            d = np.empty((n, dim), np.float32)
            h = hashlib.sha256()
            for i, block in scan_descriptors(f, path):
                d[i:i + len(block)] = block
                h.update(np.ascontiguousarray(block, dtype="<f4"))
            if attrs.get("descriptors_sha256") and attrs["descriptors_sha256"] != h.hexdigest():
                raise DBError(f"{path}: descriptors do not match their stored sha256 (file corrupted or edited)")
        tokens = _read(f, "sample_tokens", path)
        if len(set(tokens.tolist())) != len(tokens):
            raise DBError(f"{path}: sample tokens are not unique")
        ys = _read(f, "yaw_signatures", path) if yaw and "yaw_signatures" in f else None
        rows = dict(sample_tokens=tokens, poses=_read(f, "poses", path), timestamps=_read(f, "timestamps", path),
                    scene_names=_read(f, "scene_names", path), conditions=_read(f, "conditions", path),
                    yaw_signatures=ys, rcs_histograms=_read(f, "rcs_histograms", path) if "rcs_histograms" in f else None,
                    bev_maps=_read(f, "bev_maps", path) if bev and "bev_maps" in f else None)
        check_arrays(attrs, path, rows)
        return DescriptorSet(path=path, attrs=attrs, descriptors=d, **rows)


def is_descriptor_file(path) -> bool:
    """True when `path` is an HDF5 file whose kind attribute is "descriptors" (partial or not)."""
    try:
        if not os.path.isfile(path) or not h5py.is_hdf5(path):
            return False
        with h5py.File(path, "r") as f:
            return _attr_value(f.attrs.get("kind", "")) == KIND
    except Exception:
        return False


def describe(path, verify: bool = True) -> dict:
    """A summary for `crplace info`: size, model, checkpoint, index, conditions, poses, ...

    Partial files are described (with "complete": False) instead of rejected; corrupted or
    NaN-holding ones raise DBError. `verify` scans the descriptors (NaN + hash).
    """
    path = os.fspath(path)
    with open_descriptors(path, allow_partial=True) as f, damage_guard(path):
        a = read_attrs(f)
        n = int(a.get("count", 0))
        complete = bool(a.get("complete", False)) and not path.endswith(PARTIAL_SUFFIX)
        if verify and complete:
            verify_descriptors(f, path)
            verify_datasets(f, path)
        # aggregated block by block so that describing a large map takes little memory
        counts = {"rain": 0, "night": 0, "clear_day": 0}
        poses_known, scene_set, t_lo, t_hi = 0, set(), None, None
        for i in range(0, n, 65536):
            sl = slice(i, min(n, i + 65536))
            cond = _read(f, "conditions", path, sl)
            counts["rain"] += int(((cond & 1) > 0).sum())
            counts["night"] += int(((cond & 2) > 0).sum())
            counts["clear_day"] += int((cond == 0).sum())
            poses_known += int(np.isfinite(_read(f, "poses", path, sl)[:, :2]).all(axis=1).sum())
            scene_set.update(_read(f, "scene_names", path, sl).tolist())
            ts = _read(f, "timestamps", path, sl)
            ts = ts[ts >= 0]
            if len(ts):
                t_lo = int(ts.min()) if t_lo is None else min(t_lo, int(ts.min()))
                t_hi = int(ts.max()) if t_hi is None else max(t_hi, int(ts.max()))
        try:
            config = json.loads(a.get("config") or "{}")
        except ValueError:
            config = a.get("config")
        index = None
        if "index" in f:
            g = f["index"]
            ia = read_attrs(g)
            index = {"factory": ia.get("factory"), "ntotal": ia.get("ntotal"),
                     "bytes": int(g["bytes"].shape[0]) if "bytes" in g else 0,
                     "fresh": ia.get("descriptors_sha256") == a.get("descriptors_sha256")}
        out = {
            "path": path, "kind": KIND, "complete": complete, "format_version": a.get("format_version"),
            "samples": n, "dim": a.get("dim"), "metric": a.get("metric"), "model": a.get("model"),
            "config": config, "checkpoint": a.get("checkpoint"), "checkpoint_sha256": a.get("checkpoint_sha256"),
            "dataset": a.get("dataset"), "created": a.get("created"), "crplace_version": a.get("crplace_version"),
            "file_bytes": os.path.getsize(path),
            "scenes": len(scene_set - {""}),
            "conditions": counts,
            "poses_known": poses_known,
            "time_range_us": [t_lo, t_hi] if t_lo is not None else None,
            "yaw_signatures": list(f["yaw_signatures"].shape[1:]) if "yaw_signatures" in f else None,
            "rcs_histogram_bins": int(f["rcs_histograms"].shape[1]) if "rcs_histograms" in f else None,
            "bev_maps": list(f["bev_maps"].shape[1:]) if "bev_maps" in f else None,
            "index": index,
        }
        for k in ("shard", "source"):
            if k in a:
                out[k] = a[k]
        return out


def identity_mismatch(a: dict, b: dict) -> list[str]:
    """Names of identity attributes that differ between two files (config compared as JSON)."""
    out = []
    for k in IDENTITY_ATTRS:
        va, vb = a.get(k, ""), b.get(k, "")
        if k == "config":
            try:
                va, vb = json.loads(va or "{}"), json.loads(vb or "{}")
            except ValueError:
                pass
        if (va != vb) if k == "config" else (str(va) != str(vb)):
            out.append(k)
    return out


def iter_rows(path, chunk: int | None = None):
    """Yield dicts of row blocks of a complete file (flat memory: used by merge-db; the block
    size follows the largest row of any dataset)."""
    path = os.fspath(path)
    with open_descriptors(path) as f, damage_guard(path):
        has_yaw = "yaw_signatures" in f
        if chunk is None:
            chunk = min([rows_per_read(f["descriptors"].shape[1])] + [_rows_of(f[k]) for k in OPTIONAL if k in f])
        for i, block in scan_descriptors(f, path, chunk):
            sl = slice(i, i + len(block))
            yield dict(descriptors=block, sample_tokens=_read(f, "sample_tokens", path, sl),
                       poses=_read(f, "poses", path, sl), timestamps=_read(f, "timestamps", path, sl),
                       scene_names=_read(f, "scene_names", path, sl), conditions=_read(f, "conditions", path, sl),
                       yaw_signatures=_read(f, "yaw_signatures", path, sl) if has_yaw else None,
                       rcs_histograms=_read(f, "rcs_histograms", path, sl) if "rcs_histograms" in f else None,
                       bev_maps=_read(f, "bev_maps", path, sl) if "bev_maps" in f else None)
