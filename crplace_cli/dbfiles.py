"""Descriptor files without the network: import from .npz, shard arithmetic, merge shards.

`build_from_npz` brings descriptors computed by any method into the project's HDF5 format so the
same metrics score them; `merge_files` joins `build-db --shard K/N` parts into one map.
"""
from __future__ import annotations

import os

from .common import info, progress, warn
from .errors import CRPlaceError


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


def build_from_npz(npz: str, out: str, index: str = "flat", shard=None, model: str | None = None,
                   threads: int | None = None, batch: int = 4096, force: bool = True) -> str:
    """Write a descriptor file from FILE.npz (descriptors, poses, sample_tokens, ...)."""
    from db.index import index_for_build
    from db.store import DescriptorWriter

    if not os.path.exists(npz):
        raise FileNotFoundError(2, "no such file", npz)
    arrs = _npz_arrays(npz)
    for req in ("descriptors", "poses", "sample_tokens"):
        if req not in arrs:
            raise CRPlaceError(f"{npz}: missing array {req!r} (need descriptors, poses, sample_tokens)")
    (n, *rest), _, _ = arrs["descriptors"]
    if len(rest) != 1 or n == 0 or rest[0] == 0:
        raise CRPlaceError(f"{npz}: descriptors must be a non-empty N x D array, got shape {(n, *rest)}")
    dim = rest[0]
    for name in ("poses", "sample_tokens", "timestamps", "conditions", "scene_names", "yaw_signatures"):
        if name in arrs and arrs[name][0][0] != n:
            raise CRPlaceError(f"{npz}: array {name} has {arrs[name][0][0]} rows, descriptors have {n}")
    pshape = arrs["poses"][0]
    if len(pshape) != 2 or pshape[1] not in (2, 3, 7):
        raise CRPlaceError(f"{npz}: poses must be N x 7, N x 3 or N x 2, got shape {tuple(pshape)}")
    yaw = arrs.get("yaw_signatures")
    rows = shard_rows(n, shard)
    from db.index import check_factory

    check_factory(index, rows.stop - rows.start, dim)
    attrs = {"model": model or "external", "dataset": os.path.abspath(npz), "source": "npz"}
    if shard:
        attrs["shard"] = f"{shard[0]}/{shard[1]}"
    with DescriptorWriter(out, dim, attrs, yaw_shape=None if yaw is None else tuple(yaw[0][1:]),
                          yaw_dtype=None if yaw is None else yaw[1], overwrite=force) as w:
        if w.resumed:
            info(f"resuming {w.partial}: {w.resumed} samples already written")
        total = rows.stop - rows.start
        with progress(total, "build-db") as bar:
            for s in range(rows.start, rows.stop, batch):
                e = min(rows.stop, s + batch)
                get = lambda k: arrs[k][2](s, e) if k in arrs else None  # noqa: E731
                w.append(get("descriptors"), get("sample_tokens"), get("poses"), get("timestamps"),
                         get("scene_names"), get("conditions"), get("yaw_signatures"))
                bar.advance(e - s)
        return w.finish(before_rename=index_for_build(index, threads))


def merge_files(inputs: list[str], out: str, index_kind: str | None = None, threads: int | None = None) -> str:
    """Concatenate descriptor files of one model; refuses other models, checkpoints or shared tokens."""
    from db.index import index_for_build, stored_index_info
    from db.store import DescriptorWriter, identity_mismatch, iter_rows, open_descriptors, read_attrs

    if os.path.abspath(out) in {os.path.abspath(p) for p in inputs}:
        raise CRPlaceError(f"{out}: the output cannot also be an input")
    metas = []
    for p in inputs:
        with open_descriptors(p) as f:
            a = read_attrs(f)
            yaw = tuple(f["yaw_signatures"].shape[1:]) if "yaw_signatures" in f else None
            ydt = f["yaw_signatures"].dtype if yaw else None
            st = stored_index_info(f)
            tokens = f["sample_tokens"].asstr()[:]
            rcs = f["rcs_histograms"].shape[1] if "rcs_histograms" in f else None
        metas.append((p, a, (yaw, rcs), ydt, st, tokens))
    p0, a0, y0, ydt0, st0, _ = metas[0]
    for p, a, y, _, _, _ in metas[1:]:
        diff = identity_mismatch(a0, a)
        if diff:
            raise CRPlaceError(f"{p}: not from the same model as {p0} (differs in {', '.join(diff)}); refusing to merge")
        if y != y0:
            raise CRPlaceError(f"{p}: (yaw signature shape, RCS histogram bins) {y} differ from {p0} ({y0}); refusing to merge")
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
            ns = {n for _, n in parsed}
            ks = sorted(k for k, _ in parsed)
            if len(ns) == 1 and ks != list(range(1, next(iter(ns)) + 1)):
                warn(f"shards {', '.join(shards)} do not cover 1..{next(iter(ns))}; the map is incomplete")
            metas = [m for _, m in sorted(zip(parsed, metas), key=lambda t: t[0][0])]
    kind = index_kind or ((st0 or {}).get("factory") or "flat")
    attrs = {k: v for k, v in a0.items() if k in ("model", "config", "checkpoint_sha256", "checkpoint", "dataset", "metric")}
    datasets = sorted({str(a.get("dataset", "")) for _, a, *_ in metas})
    if len(datasets) > 1:
        attrs["dataset"] = ";".join(datasets)
    with DescriptorWriter(out, int(a0["dim"]), attrs, yaw_shape=y0[0], yaw_dtype=ydt0 or "float32", rcs_bins=y0[1]) as w:
        for p, *_ in metas:
            for rows in iter_rows(p):
                w.append(**rows)
        return w.finish({"source": "merge-db"}, before_rename=index_for_build(kind, threads))

