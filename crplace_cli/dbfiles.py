"""Descriptor files without the network: import from .npz, shard arithmetic, merge shards.

`build_from_npz` brings descriptors computed by any method into the project's HDF5 format so the
same metrics score them; `merge_files` joins `build-db --shard K/N` parts into one map.
"""
from __future__ import annotations

import os

from .common import info, progress, warn
from .errors import CRPlaceError
from .guards import check_outputs, inputs_identity


def report_resume(w, what: str) -> None:
    """Say whether a DescriptorWriter resumed its partial file, or why it started again."""
    if w.restarted:
        warn(w.restarted)
    if w.resumed:
        info(f"resuming {w.partial}: {w.resumed} {what}")


def parse_shard(value: str | None):
    """'K/N' (1 <= K <= N) -> (K, N); None -> None."""
    if not value:
        return None
    try:
        k, n = (int(v) for v in value.split("/"))
    except ValueError:
        raise CRPlaceError(f"--shard {value!r}: expected K/N, e.g. 2/4") from None
    if not (1 <= k <= n):
        raise CRPlaceError(f"--shard {value!r}: need 1 <= K <= N (K counts from 1)")
    return k, n


def shard_rows(n: int, shard) -> "slice":
    """Rows of the K-th of N contiguous, disjoint parts of n rows (merging 1..N restores order)."""
    if shard is None:
        return slice(0, n)
    import numpy as np

    k, m = shard
    bounds = np.linspace(0, n, m + 1).round().astype(int)
    return slice(int(bounds[k - 1]), int(bounds[k]))


def _npz_arrays(path: str):
    """{name: (shape, dtype, reader(start, stop))} for an .npz, reading rows lazily (flat memory)."""
    import zipfile

    import numpy as np

    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as e:
        raise CRPlaceError(f"{path}: not a readable .npz file ({e})") from None
    out = {}
    for name in zf.namelist():
        if not name.endswith(".npy"):
            continue
        key = name[:-4]
        with zf.open(name) as fh:
            try:
                version = np.lib.format.read_magic(fh)
                read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                shape, fortran, dtype = read_header(fh)
            except ValueError as e:
                raise CRPlaceError(f"{path}: array {key} is not a valid .npy member ({e})") from None
            offset = fh.tell()
        if dtype.hasobject:
            raise CRPlaceError(f"{path}: array {key} holds Python objects; save strings as fixed-width "
                               "unicode (np.array(tokens, dtype=str))")
        if fortran and len(shape) > 1:
            arr = np.load(path)[key]  # rare: Fortran order; read whole
            out[key] = (shape, dtype, (lambda a: (lambda s, e: a[s:e]))(arr))
            continue
        out[key] = (shape, dtype, _row_reader(zf, name, offset, shape, dtype))
    return out


def _row_reader(zf, name, offset, shape, dtype):
    import numpy as np

    row_items = int(np.prod(shape[1:])) if len(shape) > 1 else 1
    row_bytes = row_items * dtype.itemsize
    state = {"fh": None, "pos": None}

    def read(start: int, stop: int):
        fh = state["fh"]
        if fh is None or state["pos"] != start:
            if fh is not None:
                fh.close()
            fh = zf.open(name)
            fh.seek(offset + start * row_bytes)
            state["fh"] = fh
        n = max(0, stop - start)
        buf = fh.read(n * row_bytes)
        if len(buf) != n * row_bytes:
            raise CRPlaceError(f"{zf.filename}: array {name[:-4]} is truncated")
        state["pos"] = stop
        return np.frombuffer(buf, dtype=dtype).reshape((n, *shape[1:]))

    return read


# name -> (allowed dtype kinds, ndim, what the rows hold); the import checks every array against it
NPZ_ARRAYS = {
    "descriptors": ("fiu", 2, "N x D numbers"),
    "poses": ("fiu", 2, "N x 7, N x 3 or N x 2 numbers (x, y, z, qw, qx, qy, qz)"),
    "sample_tokens": ("US", 1, "N strings"),
    "scene_names": ("US", 1, "N strings"),
    "timestamps": ("iu", 1, "N integers (µs, -1 = unknown)"),
    "conditions": ("iub", 1, "N integers 0-3 (bit 1 rain, bit 2 night)"),
    "yaw_signatures": ("fiu", 3, "N x rings x sectors numbers"),
}


def check_npz_layout(npz: str, arrs: dict) -> tuple[int, int]:
    """Shape and dtype kind of every array (no data read); returns (N, D)."""
    for req in ("descriptors", "poses", "sample_tokens"):
        if req not in arrs:
            raise CRPlaceError(f"{npz}: missing array {req!r} (need descriptors, poses, sample_tokens)")
    for name in sorted(set(arrs) - set(NPZ_ARRAYS)):
        warn(f"{npz}: array {name!r} is not used (known: {', '.join(NPZ_ARRAYS)})")
    shape = arrs["descriptors"][0]
    if len(shape) != 2 or 0 in shape:
        raise CRPlaceError(f"{npz}: descriptors must be a non-empty N x D array, got shape {tuple(shape)}")
    n = shape[0]
    for name, (kinds, ndim, what) in NPZ_ARRAYS.items():
        if name not in arrs:
            continue
        shape, dtype, _ = arrs[name]
        if dtype.kind not in kinds:
            raise CRPlaceError(f"{npz}: array {name} has dtype {dtype} ({_KIND_WORDS.get(dtype.kind, dtype.kind)}); "
                               f"expected {what}")
        if len(shape) != ndim or (name == "poses" and shape[1] not in (2, 3, 7)) or 0 in shape[1:]:
            raise CRPlaceError(f"{npz}: array {name} has shape {tuple(shape)}; expected {what}")
        if shape[0] != n:
            raise CRPlaceError(f"{npz}: array {name} has {shape[0]} rows, descriptors have {n}")
    return n, arrs["descriptors"][0][1]


_KIND_WORDS = {"c": "complex numbers", "U": "strings", "S": "byte strings", "b": "booleans", "V": "raw records",
               "M": "dates", "m": "time spans", "f": "floats", "i": "integers", "u": "unsigned integers"}


def _bad_row(npz: str, name: str, ok, start: int, why: str):
    import numpy as np

    row = start + int(np.flatnonzero(~ok)[0])
    return CRPlaceError(f"{npz}: array {name} row {row} {why}")


def check_npz_values(npz: str, arrs: dict, rows: slice, batch: int) -> None:
    """Value range of every array over `rows`, read block by block: finite descriptors and yaw
    signatures, no infinite pose, timestamps >= -1, conditions 0-3, unique UTF-8 tokens."""
    import numpy as np

    tokens = set()
    for s in range(rows.start, rows.stop, batch):
        e = min(rows.stop, s + batch)
        get = {k: arrs[k][2](s, e) for k in NPZ_ARRAYS if k in arrs}
        for k in ("descriptors", "yaw_signatures"):
            if k in get:
                ok = np.isfinite(get[k].reshape(e - s, -1)).all(axis=1)
                if not ok.all():
                    raise _bad_row(npz, k, ok, s, "holds NaN or Inf")
        ok = ~np.isinf(get["poses"].astype(np.float64)).any(axis=1)
        if not ok.all():
            raise _bad_row(npz, "poses", ok, s, "holds Inf (use NaN for unknown)")
        if "timestamps" in get:
            t = get["timestamps"]
            ok = (t >= -1) & (t <= np.iinfo(np.int64).max) if t.dtype.kind == "u" else t >= -1
            if not ok.all():
                raise _bad_row(npz, "timestamps", ok, s, f"is {t[~ok][0]}; expected µs >= 0 or -1 (unknown)")
        if "conditions" in get:
            c = get["conditions"].astype(np.int64)
            ok = (c >= 0) & (c <= 3)
            if not ok.all():
                raise _bad_row(npz, "conditions", ok, s, f"is {c[~ok][0]}; expected 0-3 (bit 1 rain, bit 2 night)")
        for k in ("sample_tokens", "scene_names"):
            if k in get and get[k].dtype.kind == "S":
                try:
                    [v.decode("utf-8") for v in get[k].tolist()]
                except UnicodeDecodeError:
                    raise CRPlaceError(f"{npz}: array {k} holds bytes that are not UTF-8") from None
        toks = [t.decode() if isinstance(t, bytes) else str(t) for t in get["sample_tokens"].tolist()]
        if "" in toks:
            raise CRPlaceError(f"{npz}: array sample_tokens row {s + toks.index('')} is empty")
        tokens.update(toks)
        if len(tokens) != e - rows.start:
            raise CRPlaceError(f"{npz}: array sample_tokens holds duplicates (every token must be unique)")


def build_from_npz(npz: str, out: str, index: str = "flat", shard=None, model: str | None = None,
                   threads: int | None = None, batch: int = 4096, force: bool = True) -> str:
    """Write a descriptor file from FILE.npz (descriptors, poses, sample_tokens, ...)."""
    from db.index import index_for_build
    from db.store import DescriptorWriter

    if not os.path.exists(npz):
        raise FileNotFoundError(2, "no such file", npz)
    arrs = _npz_arrays(npz)
    n, dim = check_npz_layout(npz, arrs)
    yaw = arrs.get("yaw_signatures")
    rows = shard_rows(n, shard)
    from db.index import check_factory

    check_factory(index, rows.stop - rows.start, dim)
    check_npz_values(npz, arrs, rows, batch)  # all of it before anything is written
    attrs = {"model": model or "external", "dataset": os.path.abspath(npz), "source": "npz",
             "inputs": inputs_identity([npz])}
    if shard:
        attrs["shard"] = f"{shard[0]}/{shard[1]}"
    with DescriptorWriter(out, dim, attrs, yaw_shape=None if yaw is None else tuple(yaw[0][1:]),
                          yaw_dtype=None if yaw is None else yaw[1], overwrite=force) as w:
        report_resume(w, "samples already written")
        total = rows.stop - rows.start
        with progress(total, "build-db") as bar:
            for s in range(rows.start, rows.stop, batch):
                e = min(rows.stop, s + batch)
                get = lambda k: arrs[k][2](s, e) if k in arrs else None  # noqa: E731
                w.append(get("descriptors"), get("sample_tokens"), get("poses"), get("timestamps"),
                         get("scene_names"), get("conditions"), get("yaw_signatures"))
                bar.advance(e - s)
        return w.finish(before_rename=index_for_build(index, threads))


def merge_files(inputs: list[str], out: str, index_kind: str | None = None, threads: int | None = None,
                allow_missing_shards: bool = False) -> str:
    """Concatenate descriptor files of one model; refuses other models, checkpoints or shared tokens."""
    from db.index import index_for_build, stored_index_info
    from db.store import (DescriptorWriter, identity_mismatch, iter_rows, open_descriptors, partial_path, read_attrs,
                          verify_datasets, verify_descriptors)

    check_outputs([out, partial_path(out)], inputs)
    metas = []
    for p in inputs:
        with open_descriptors(p) as f:
            a = read_attrs(f)
            yaw = tuple(f["yaw_signatures"].shape[1:]) if "yaw_signatures" in f else None
            ydt = f["yaw_signatures"].dtype if yaw else None
            st = stored_index_info(f)
            tokens = f["sample_tokens"].asstr()[:]
            verify_descriptors(f, p)  # a damaged input must not be half-merged
            verify_datasets(f, p)
            rcs = f["rcs_histograms"].shape[1] if "rcs_histograms" in f else None
            bev = tuple(f["bev_maps"].shape[1:]) if "bev_maps" in f else None
        metas.append((p, a, (yaw, rcs, bev), ydt, st, tokens))
    p0, a0, y0, ydt0, st0, _ = metas[0]
    for p, a, y, _, _, _ in metas[1:]:
        diff = identity_mismatch(a0, a)
        if diff:
            raise CRPlaceError(f"{p}: not from the same model as {p0} (differs in {', '.join(diff)}); refusing to merge")
        if y != y0:
            raise CRPlaceError(f"{p}: (yaw signature shape, RCS histogram bins, BEV map shape) {y} differ from {p0} ({y0}); refusing to merge")
    seen: dict[str, str] = {}
    for p, _, _, _, _, tokens in metas:
        for t in tokens:
            if t in seen:
                raise CRPlaceError(f"{p}: sample token {t} is also in {seen[t]}; overlapping inputs, refusing to merge")
            seen[t] = p
    del seen
    shards = [a.get("shard") for _, a, *_ in metas]
    if all(shards):
        try:
            parsed = [tuple(int(v) for v in s.split("/")) for s in shards]
        except ValueError:
            parsed = None
        if parsed:
            ns = sorted({n for _, n in parsed})
            ks = sorted(k for k, _ in parsed)
            msg = None
            if len(ns) > 1:                    # parts of different splits can never make one whole map
                msg = f"shards {', '.join(shards)} come from splits into {' and '.join(map(str, ns))} parts"
            elif ks != list(range(1, ns[0] + 1)):   # (repeats are refused above as overlapping tokens)
                missing = [str(k) for k in range(1, ns[0] + 1) if k not in ks]
                msg = f"shards {', '.join(shards)} do not cover 1..{ns[0]} (missing {', '.join(missing)})"
            if msg:
                if not allow_missing_shards:   # a merged file looks complete: a silent gap would be lost data
                    raise CRPlaceError(f"{metas[0][0]}: {msg}; pass --allow-missing-shards to merge them anyway")
                warn(f"{msg}; the map is incomplete")
            metas = [m for _, m in sorted(zip(parsed, metas), key=lambda t: t[0][0])]
    kind = index_kind or ((st0 or {}).get("factory") or "flat")
    attrs = {k: v for k, v in a0.items() if k in ("model", "config", "checkpoint_sha256", "checkpoint", "dataset", "metric")}
    datasets = sorted({str(a.get("dataset", "")) for _, a, *_ in metas})
    if len(datasets) > 1:
        attrs["dataset"] = ";".join(datasets)
    attrs["inputs"] = inputs_identity([p for p, *_ in metas])
    with DescriptorWriter(out, int(a0["dim"]), attrs, yaw_shape=y0[0], yaw_dtype=ydt0 or "float32", rcs_bins=y0[1],
                          bev_shape=y0[2]) as w:
        report_resume(w, "samples already written")
        for p, *_ in metas:
            for rows in iter_rows(p):
                w.append(**rows)
        return w.finish({"source": "merge-db"}, before_rename=index_for_build(kind, threads))

