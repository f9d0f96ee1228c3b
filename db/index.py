"""The FAISS index over a descriptor file's `descriptors` (exact L2 by default).

Kinds: `flat` (exact L2), `hnsw` (HNSW32 graph), `ivfpq` (inverted lists + product quantiser,
about D/4 bytes a vector), or any FAISS factory string ("IVF1024,Flat", "HNSW16", "OPQ32,IVF256,PQ32").

The index lives inside the HDF5 file, group `index`: attributes `factory`, `search` (JSON search
parameters: nprobe, efSearch), `ntotal`, `descriptors_sha256`; dataset `bytes` =
`faiss.serialize_index`. A flat index stores no bytes (it would duplicate the descriptors; it is
rebuilt from them in one read). On load the descriptors are hashed; an index whose hash, size or
factory does not match is stale and is rebuilt (and stored again when the file is writable).
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import sys

import h5py
import numpy as np

from . import DBError
from .store import _attr_value, damage_guard, open_descriptors, read_attrs, scan_descriptors



def _faiss():
    import faiss

    return faiss


def set_threads(n: int | None) -> None:
    """Number of OpenMP threads FAISS uses (None or 0: leave FAISS's default)."""
    if n:
        _faiss().omp_set_num_threads(int(n))


def resolve_factory(kind: str, n: int, dim: int) -> tuple[str, dict]:
    """Turn `flat|hnsw|ivfpq|FACTORY` into a FAISS factory string and default search parameters."""
    k = (kind or "flat").strip()
    low = k.lower()
    if low == "flat":
        return "Flat", {}
    if low == "hnsw":
        return "HNSW32", {"efSearch": 128}
    if low in ("ivfpq", "ivf-pq"):
        if n < 64:  # too few vectors to train quantisers: exact search is as good and as small
            return "Flat", {}
        nlist = _nlist(n)
        m = _pq_m(dim)
        # 4-bit fast-scan codes (m/2 bytes a vector): seconds to train where 8-bit PQ takes
        # minutes on 2 cores, and about as accurate at the same code size.
        return f"IVF{nlist},PQ{m}x4fs", {"nprobe": _nprobe(nlist)}
    # any factory string: default search parameters by structure
    params = {}
    if "IVF" in k.upper():
        try:
            nlist = int("".join(ch for ch in k.upper().split("IVF", 1)[1].split(",")[0].split("_")[0] if ch.isdigit()))
            params["nprobe"] = _nprobe(nlist)
        except ValueError:
            params["nprobe"] = 16
    if "HNSW" in k.upper():
        params["efSearch"] = 128
    return k, params


def _nlist(n: int) -> int:
    """Inverted lists: ~sqrt(N) (1024 at 1e6), at least 39 training points each, a power of two."""
    target = max(1, min(math.sqrt(max(n, 1)), n / 39))
    return max(1, 1 << int(round(math.log2(target))) if target >= 1 else 1)


def _nprobe(nlist: int) -> int:
    return int(min(nlist, max(8, nlist // 32)))


def _pq_m(dim: int) -> int:
    """Sub-quantisers: the largest even divisor of dim that is <= dim/4 (4 bits each)."""
    for m in range(max(2, dim // 4), 1, -1):
        if dim % m == 0 and m % 2 == 0:
            return m
    return 2 if dim % 2 == 0 else 1


def _faiss_msg(e: Exception) -> str:
    """The useful part of a FAISS exception, on one line."""
    msg = " ".join(str(e).split())
    if "Error: " in msg:
        msg = msg.split("Error: ", 2)[-1]
    elif msg.startswith("Error in ") and ": " in msg:
        msg = msg.rsplit(": ", 1)[-1]
    return msg[:160]


def new_index(factory: str, dim: int):
    faiss = _faiss()
    if any(part.strip().startswith("IDMap") for part in str(factory).split(",")):
        # add() fails on an IDMap (it needs add_with_ids); the rows' order is the id here anyway
        raise DBError(f"index factory string {factory!r}: IDMap is not supported (search results are already the "
                      "map's row numbers); drop the IDMap prefix")
    try:
        index = faiss.index_factory(int(dim), factory, faiss.METRIC_L2)
    except (RuntimeError, ValueError) as e:
        raise DBError(f"invalid FAISS index factory string {factory!r} for dim {dim} ({_faiss_msg(e)})") from None
    # Polysemous training (on by default for IVFPQ) only serves Hamming-filtered search, which
    # we do not use, and costs seconds even on tiny sets.
    try:
        ivf = faiss.downcast_index(faiss.extract_index_ivf(index))
        if hasattr(ivf, "do_polysemous_training"):
            ivf.do_polysemous_training = False
        # small maps train on fewer points than FAISS likes; that is fine, but its warnings
        # (printed straight to stderr) are not: quiet them.
        ivf.cp.min_points_per_centroid = 1
        if hasattr(ivf, "pq"):
            ivf.pq.cp.min_points_per_centroid = 1
    except RuntimeError:
        pass
    return index


def check_factory(kind: str, n: int, dim: int) -> str:
    """Resolve `kind` and make sure FAISS accepts it for this dim (before any work is done)."""
    fac, _ = resolve_factory(kind, n, dim)
    new_index(fac, dim)
    return fac


def apply_search_params(index, params: dict, k: int = 1) -> None:
    """Set nprobe / efSearch on an index (or the IVF/HNSW inside it)."""
    faiss = _faiss()
    if not params:
        return
    if "nprobe" in params:
        try:
            ivf = faiss.extract_index_ivf(index)
            ivf.nprobe = int(min(params["nprobe"], ivf.nlist))
        except RuntimeError:
            pass
    if "efSearch" in params:
        sub = index
        for _ in range(3):
            if hasattr(sub, "hnsw"):
                sub.hnsw.efSearch = int(max(params["efSearch"], k))
                break
            if hasattr(sub, "base_index"):
                sub = faiss.downcast_index(sub.base_index)
            elif hasattr(sub, "index"):
                sub = faiss.downcast_index(sub.index)
            else:
                break


def build_index(descriptors: np.ndarray, factory: str = "Flat", threads: int | None = None,
                train_size: int = 100_000, seed: int = 0):
    """Build an index over an in-memory [N, D] float32 array."""
    x = np.ascontiguousarray(descriptors, dtype=np.float32)
    if x.ndim != 2 or x.shape[0] == 0:
        raise DBError(f"cannot index an empty descriptor set (shape {x.shape})")
    set_threads(threads)
    index = new_index(factory, x.shape[1])
    if not index.is_trained:
        rng = np.random.default_rng(seed)
        sample = x if len(x) <= train_size else x[np.sort(rng.choice(len(x), train_size, replace=False))]
        _train(index, sample, factory)
    step = 65536
    for i in range(0, len(x), step):
        index.add(x[i:i + step])
    return index


@contextlib.contextmanager
def _quiet_native_stderr():
    """Silence FAISS's C++ training warnings (written straight to fd 2); errors still raise.

    Set CRPLACE_FAISS_VERBOSE=1 to see them.
    """
    if os.environ.get("CRPLACE_FAISS_VERBOSE"):
        yield
        return
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError, AttributeError):
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def _train(index, sample: np.ndarray, factory: str) -> None:
    try:
        with _quiet_native_stderr():
            index.train(np.ascontiguousarray(sample, dtype=np.float32))
    except RuntimeError as e:
        raise DBError(f"cannot train index {factory!r} on {len(sample)} descriptors "
                      f"({_faiss_msg(e)}); use --index flat or a smaller factory") from None


def build_from_file(f: h5py.File, path: str, factory: str, threads: int | None = None,
                    train_size: int = 100_000, seed: int = 0):
    """Build from the descriptors of an open file, reading in chunks; returns (index, sha256).

    Memory: the index itself plus one chunk plus the training sample.
    """

    set_threads(threads)
    n, dim = f["descriptors"].shape
    if n == 0:
        raise DBError(f"{path}: no descriptors to index")
    index = new_index(factory, dim)
    h = hashlib.sha256()
    hashed = False
    if not index.is_trained:
        rng = np.random.default_rng(seed)
        take = np.zeros(n, bool)
        take[rng.choice(n, min(n, train_size), replace=False)] = True
        parts = []
        for i, block in scan_descriptors(f, path):
            h.update(np.ascontiguousarray(block, dtype="<f4"))
            parts.append(block[take[i:i + len(block)]])
        hashed = True
        _train(index, np.concatenate(parts), factory)
        del parts
    for i, block in scan_descriptors(f, path):
        if not hashed:
            h.update(np.ascontiguousarray(block, dtype="<f4"))
        index.add(np.ascontiguousarray(block, dtype=np.float32))
    return index, h.hexdigest()


def serialize(index) -> np.ndarray:
    return _faiss().serialize_index(index)


def deserialize(buf: np.ndarray):
    return _faiss().deserialize_index(np.ascontiguousarray(buf, dtype=np.uint8))


def index_nbytes(index) -> int:
    """Size of the serialised index (what it costs on disk and, roughly, in memory)."""
    return int(serialize(index).nbytes)


def write_index_group(f: h5py.File, index, factory: str, params: dict, sha: str, ntotal: int | None = None) -> None:
    """Store the index in group `index` of an open writable file (replaces any old one).

    For "Flat", `index` may be None (only the record is stored; give `ntotal`).
    """
    tmp = "index_new"
    if tmp in f:
        del f[tmp]
    g = f.create_group(tmp)
    g.attrs["factory"] = factory
    g.attrs["search"] = json.dumps(params, sort_keys=True)
    g.attrs["ntotal"] = int(index.ntotal if index is not None else ntotal)
    g.attrs["descriptors_sha256"] = sha
    if factory != "Flat":
        buf = serialize(index)
        g.create_dataset("bytes", data=buf, dtype=np.uint8)
        g.attrs["bytes_sha256"] = hashlib.sha256(np.ascontiguousarray(buf)).hexdigest()  # damaged bytes: rebuilt
    f.flush()
    if "index" in f:
        del f["index"]
    f.move(tmp, "index")
    f.flush()


def stored_index_info(f: h5py.File) -> dict | None:
    if "index" not in f:
        return None
    g = f["index"]
    a = {k: _attr_value(v) for k, v in g.attrs.items()}
    try:
        a["search"] = json.loads(a.get("search") or "{}")
    except ValueError:
        a["search"] = {}
    a["has_bytes"] = "bytes" in g
    return a


def load_index(path, factory: str | None = None, threads: int | None = None, save: bool = True,
               search_params: dict | None = None):
    """The index of a descriptor file, rebuilt when missing, stale or of another factory.

    Returns (index, info) with info = {factory, search, rebuilt: bool, saved: bool, reason}.
    """
    path = os.fspath(path)
    set_threads(threads)
    with open_descriptors(path) as f, damage_guard(path):
        a = read_attrs(f)
        n, dim = f["descriptors"].shape
        stored = stored_index_info(f)
        want = None
        if factory is not None:
            want = resolve_factory(factory, n, dim)
        elif stored is not None:
            want = (stored.get("factory") or "Flat", stored.get("search") or {})
        else:
            want = ("Flat", {})
        fac, params = want
        params = {**params, **(search_params or {})}
        reason = None
        if stored is None:
            reason = "missing" if fac != "Flat" else None
        elif stored.get("factory") != fac:
            reason = f"factory {stored.get('factory')} -> {fac}"
        elif int(stored.get("ntotal", -1)) != n or stored.get("descriptors_sha256") != a.get("descriptors_sha256"):
            reason = "stale"
        elif fac != "Flat" and not stored.get("has_bytes"):
            reason = "missing"
        index = None
        if reason is None and fac != "Flat":
            # verify the descriptors still hash to what the index was built from
            from .store import verify_descriptors

            sha = verify_descriptors(f, path)
            if sha != stored.get("descriptors_sha256"):
                reason = "stale"
            else:
                try:
                    buf = f["index"]["bytes"][:]
                    if stored.get("bytes_sha256") and hashlib.sha256(buf).hexdigest() != stored["bytes_sha256"]:
                        reason = "damaged"
                    else:
                        index = deserialize(buf)
                except Exception:
                    reason = "unreadable"
                if index is not None and (index.ntotal != n or index.d != dim):
                    index, reason = None, "stale"
        rebuilt = index is None
        if rebuilt:
            index, sha = build_from_file(f, path, fac, threads)
            if a.get("descriptors_sha256") and sha != a["descriptors_sha256"]:
                raise DBError(f"{path}: descriptors do not match their stored sha256 (file corrupted or edited)")
    saved = False
    if rebuilt and save and (reason is not None or stored is None):
        try:
            with h5py.File(path, "r+") as f:
                write_index_group(f, index, fac, params, sha)
            saved = True
        except OSError:
            saved = False
    apply_search_params(index, params)
    return index, {"factory": fac, "search": params, "rebuilt": rebuilt and reason is not None, "saved": saved,
                   "reason": reason}


def search(index, queries: np.ndarray, k: int, params: dict | None = None, chunk: int = 4096):
    """Top-k by L2: returns (distances [Q, k] float32 L2 (not squared), indices [Q, k] int64).

    Missing results (an IVF probe that finds fewer than k) have index -1 and distance inf.
    """
    q = np.ascontiguousarray(queries, dtype=np.float32)
    if q.ndim != 2 or q.shape[1] != index.d:
        raise DBError(f"query descriptors of shape {q.shape} do not match the index dimension {index.d}")
    if params:
        apply_search_params(index, params, k)
    ds, ids = [], []
    for i in range(0, len(q), chunk):
        d, j = index.search(q[i:i + chunk], int(k))
        ds.append(d)
        ids.append(j)
    d = np.concatenate(ds) if ds else np.zeros((0, k), np.float32)
    j = np.concatenate(ids) if ids else np.zeros((0, k), np.int64)
    d = np.sqrt(np.maximum(d, 0)).astype(np.float32)
    d[j < 0] = np.inf
    return d, j.astype(np.int64)


def index_for_build(factory_kind: str, threads: int | None = None):
    """A `before_rename` hook for DescriptorWriter.finish that stores the chosen index.

    Flat indexes store only their record (no descriptors are loaded, so a build's memory stays
    flat in N); other kinds are trained and filled from the file in chunks.
    """

    def hook(f: h5py.File, sha: str) -> None:
        n, dim = f["descriptors"].shape
        fac, params = resolve_factory(factory_kind, n, dim)
        if fac == "Flat":
            write_index_group(f, None, fac, params, sha, ntotal=n)
            return
        index, sha2 = build_from_file(f, f.filename, fac, threads)
        write_index_group(f, index, fac, params, sha2)

    return hook
