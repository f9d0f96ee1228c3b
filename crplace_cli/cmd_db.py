"""`crplace build-db`, `query`, `eval`, `merge-db`: the descriptor database commands.

Each command parses its arguments, calls one step from `db/` (or `crplace_cli.encode` for the
network), and prints: data on stdout (a rich table, or JSON with --json), logs on stderr.
"""
from __future__ import annotations

import json
import os

import click

from .common import command, emit_json, info, progress, warn
from .errors import CRPlaceError

INDEX_HELP = "Index: flat (exact L2, default), hnsw, ivfpq, or any FAISS factory string (e.g. 'IVF1024,Flat')."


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


def parse_recall_at(value: str) -> list[int]:
    try:
        ns = sorted({int(v) for v in value.split(",") if v.strip()})
    except ValueError:
        raise CRPlaceError(f"--recall-at {value!r}: expected comma-separated integers, e.g. 1,5,10") from None
    if not ns or ns[0] < 1:
        raise CRPlaceError(f"--recall-at {value!r}: values must be >= 1")
    return ns


# ----------------------------------------------------------------------------------------------
# build-db from an npz file (descriptors computed elsewhere)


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


# ----------------------------------------------------------------------------------------------
# inputs: a descriptor file, a cache, or a dataroot (encoded with a checkpoint)


def resolve_descriptors(input_path: str, set_name: str | None, checkpoint: str | None, map_attrs: dict | None,
                        tmpdir: str, *, version: str | None = None, scenes=(), device: str = "auto",
                        batch_size: int = 8, threads: int | None = None) -> str:
    """Path of a descriptor file for INPUT, encoding a cache or dataroot when needed."""
    from db.store import is_descriptor_file

    if is_descriptor_file(input_path):
        return input_path
    if not os.path.exists(input_path):
        if os.path.exists(input_path + ".partial"):
            from db.store import open_descriptors

            open_descriptors(input_path)  # raises the one-line "incomplete" error
        raise FileNotFoundError(2, "no such file or directory", input_path)
    if os.path.isfile(input_path):
        from db.store import open_descriptors

        open_descriptors(input_path)  # raises "not a readable/descriptor file"
    ckpt = checkpoint or (map_attrs or {}).get("checkpoint")
    if not ckpt:
        raise CRPlaceError(f"{input_path}: is not a descriptor file; encoding it needs --checkpoint "
                           "(the map records none)")
    if not os.path.exists(ckpt):
        raise CRPlaceError(f"{ckpt}: checkpoint not found (the one recorded in the map; pass --checkpoint)")
    from . import encode

    out = os.path.join(tmpdir, "queries.h5")
    encode.encode_input(input_path, out, ckpt, set_name=set_name, version=version, scenes=scenes,
                        device=device, batch_size=batch_size, threads=threads)
    return out


def check_compatible(map_attrs: dict, q_attrs: dict, map_path: str, q_path: str, allow_mismatch: bool) -> None:
    from db.store import identity_mismatch

    if int(map_attrs.get("dim", -1)) != int(q_attrs.get("dim", -2)):
        raise CRPlaceError(f"{q_path}: descriptor dimension {q_attrs.get('dim')} does not match the map "
                           f"{map_path} ({map_attrs.get('dim')})")
    diff = [k for k in identity_mismatch(map_attrs, q_attrs) if k != "dim"]
    if diff:
        what = ", ".join(f"{k} {str(q_attrs.get(k, ''))[:16] or '-'} vs {str(map_attrs.get(k, ''))[:16] or '-'}"
                         for k in diff if k != "config") or "config"
        if "config" in diff and "config" not in what:
            what += ", config"
        msg = f"{q_path}: encoded with a different model than {map_path} ({what})"
        if not allow_mismatch:
            raise CRPlaceError(msg + "; pass --allow-mismatch to compare anyway")
        warn(msg)


def _open_map(map_path: str, threads):
    from db.index import load_index
    from db.store import load

    m = load(map_path, descriptors=False, yaw=False)
    if len(m) == 0:
        raise CRPlaceError(f"{map_path}: the map is empty")
    index, iinfo = load_index(map_path, threads=threads)
    if iinfo["rebuilt"]:
        warn(f"{map_path}: index {iinfo['factory']} was {iinfo['reason']}; rebuilt"
             + (" and stored" if iinfo["saved"] else " (file not writable; not stored)"))
    return m, index, iinfo


class _MapFile:
    """The open map file (h5py) with `.approximate` set when its index gives approximate distances."""

    def __init__(self, f, approximate: bool):
        self._f, self.approximate = f, approximate

    def __getitem__(self, k):
        return self._f[k]

    def __contains__(self, k):
        return k in self._f


class _open_map_rows:
    """Context: the open map when needed (approximate index, or `always`), else None."""

    def __init__(self, map_path: str, iinfo: dict, always: bool = False):
        self.path, self.iinfo, self.always, self.f = map_path, iinfo, always, None

    def __enter__(self):
        from db.retrieval import is_approximate
        from db.store import open_descriptors

        approx = is_approximate(self.iinfo.get("factory", ""))
        if not approx and not self.always:
            return None
        self.f = open_descriptors(self.path)
        return _MapFile(self.f, approx)

    def __exit__(self, *exc):
        if self.f is not None:
            self.f.close()


def _clamp_k(k: int, n: int, map_path: str) -> int:
    if k < 1:
        raise CRPlaceError(f"--top-k must be >= 1, got {k}")
    if k > n:
        warn(f"top-k {k} is larger than the map {map_path} ({n} entries); using {n}")
        return n
    return k


def _short(t: str, n: int = 12) -> str:
    return t if len(t) <= n else t[:n - 1] + "…"


# ----------------------------------------------------------------------------------------------


def register(group) -> None:
    """Add build-db, query, eval and merge-db to the `crplace` group."""

    @command(group, "build-db", help="Encode a run into a descriptor file (HDF5) with a FAISS index.",
             epilog="""\b
Examples:
  crplace build-db cache --set database --checkpoint run/best.pt -o map.h5
  crplace build-db cache --set test --checkpoint run/best.pt -o queries.h5
  crplace build-db /data/nuscenes --version v1.0-trainval --scene scene-0061 --checkpoint best.pt -o map.h5
  crplace build-db cache --set database --checkpoint best.pt --shard 2/4 -o map.2.h5
  crplace build-db --from-npz mine.npz -o mine.h5 --index hnsw
A rerun of an interrupted build resumes it (OUT.partial).""")
    @click.argument("input_path", metavar="INPUT", required=False)
    @click.option("-o", "--output", "out", required=True, type=click.Path(dir_okay=False), help="Descriptor file to write.")
    @click.option("--checkpoint", type=click.Path(dir_okay=False), help="Trained model checkpoint (.pt).")
    @click.option("--set", "set_name", default=None, help="Split set of a cache/dataroot: database, train, val, test (default database).")
    @click.option("--version", "version", default=None, help="nuScenes version(s) of a dataroot, e.g. v1.0-trainval (comma-separated).")
    @click.option("--scene", "scenes", multiple=True, help="Scene name(s) of a dataroot to encode (repeatable).")
    @click.option("--index", "index_kind", default="flat", show_default=True, help=INDEX_HELP)
    @click.option("--batch-size", type=int, default=8, show_default=True, help="Samples per forward pass.")
    @click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
    @click.option("--shard", default=None, help="Encode only the K-th of N disjoint parts, e.g. 2/4; join with merge-db.")
    @click.option("--threads", type=int, default=None, help="CPU threads for torch and FAISS.")
    @click.option("--from-npz", "npz", type=click.Path(dir_okay=False), default=None,
                  help="Bring descriptors computed elsewhere: arrays descriptors, poses (N x 7/3/2), sample_tokens, optional timestamps, conditions, scene_names.")
    @click.option("--model", "model_name", default=None, help="Model name recorded with --from-npz (default 'external').")
    @click.option("--json", "as_json", is_flag=True, help="Print the file summary as JSON.")
    def build_db(input_path, out, checkpoint, set_name, version, scenes, index_kind, batch_size, device, shard,
                 threads, npz, model_name, as_json):
        from db.store import describe

        sh = parse_shard(shard)
        if npz:
            if input_path:
                raise CRPlaceError("give either INPUT or --from-npz, not both")
            path = build_from_npz(npz, out, index_kind, sh, model_name, threads)
        else:
            if not input_path:
                raise CRPlaceError("missing INPUT (a cache directory or a nuScenes dataroot), or use --from-npz FILE")
            if not checkpoint:
                raise CRPlaceError("--checkpoint is required to encode INPUT (or use --from-npz)")
            if batch_size < 1:
                raise CRPlaceError(f"--batch-size must be >= 1, got {batch_size}")
            from . import encode

            path = encode.encode_input(input_path, out, checkpoint, set_name=set_name or "database", version=version,
                                       scenes=scenes, device=device, batch_size=batch_size, shard=sh,
                                       threads=threads, index=index_kind)
        d = describe(path, verify=False)
        if as_json:
            emit_json(d)
        idx = d.get("index") or {}
        info(f"wrote {path}: {d['samples']} samples, {d['dim']}-d, model {d['model']}, index {idx.get('factory')}"
             f" ({idx.get('bytes', 0) / 1e6:.1f} MB)")

    @command(group, "query", help="Top-k places for each query: token, distance, position, heading.",
             epilog="""\b
Examples:
  crplace query map.h5 queries.h5 --top-k 5
  crplace query map.h5 cache --set test --json | jq -c '.matches[0]'
  crplace query map.h5 queries.h5 -o results.jsonl     # or results.csv""")
    @click.argument("map_path", metavar="MAP.h5", type=click.Path(dir_okay=False))
    @click.argument("input_path", metavar="INPUT")
    @click.option("--set", "set_name", default="test", show_default=True, help="Split set when INPUT is a cache or dataroot.")
    @click.option("--top-k", "top_k", type=int, default=10, show_default=True)
    @click.option("--json", "as_json", is_flag=True, help="One JSON object per query per line on stdout.")
    @click.option("-o", "--output", "out", type=click.Path(dir_okay=False), default=None, help="Write the results to a .jsonl or .csv file.")
    @click.option("--checkpoint", type=click.Path(dir_okay=False), default=None, help="Checkpoint to encode INPUT (default: the map's).")
    @click.option("--version", default=None, help="nuScenes version(s) when INPUT is a dataroot.")
    @click.option("--scene", "scenes", multiple=True, help="Scene name(s) when INPUT is a dataroot.")
    @click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
    @click.option("--batch-size", type=int, default=8, show_default=True)
    @click.option("--threads", type=int, default=None, help="CPU threads for torch and FAISS.")
    @click.option("--allow-mismatch", is_flag=True, help="Query even if map and queries come from different models.")
    def query(map_path, input_path, set_name, top_k, as_json, out, checkpoint, version, scenes, device, batch_size,
              threads, allow_mismatch):
        import tempfile

        from db.retrieval import matches_to_records, retrieve
        from db.store import load

        m, index, iinfo = _open_map(map_path, threads)
        with tempfile.TemporaryDirectory(prefix="crplace-query-") as tmp:
            qpath = resolve_descriptors(input_path, set_name, checkpoint, m.attrs, tmp, version=version, scenes=scenes,
                                        device=device, batch_size=batch_size, threads=threads)
            q = load(qpath)
        if len(q) == 0:
            raise CRPlaceError(f"{input_path}: no queries")
        check_compatible(m.attrs, q.attrs, map_path, input_path, allow_mismatch)
        k = _clamp_k(top_k, len(m), map_path)
        qyaw = q.yaw_signatures
        with _open_map_rows(map_path, iinfo, always=qyaw is not None) as f:
            myaw = f["yaw_signatures"] if f is not None and "yaw_signatures" in f else None
            if myaw is not None and qyaw is not None and myaw.shape[1:] != qyaw.shape[1:]:
                warn(f"yaw signatures of {input_path} and {map_path} differ in shape; no headings")
                myaw = None
            res = retrieve(index, m.xy, q.descriptors, k, query_xy=q.xy, map_yaw=myaw, query_yaw=qyaw,
                           params=iinfo["search"], exact_rows=f["descriptors"] if f is not None and f.approximate else None)
        recs = matches_to_records(res, q.sample_tokens, m.sample_tokens, m.xy, q.xy)
        if out:
            _write_results(out, recs)
            info(f"wrote {out}: {len(recs)} queries x top-{k}")
        if as_json:
            for r in recs:
                emit_json(r)
        elif not out:
            _print_query_table(recs, k)

    @command(group, "eval", help="Recall@N, max F1 and AP of a query set against a map (DESIGN §8).",
             epilog="""\b
Examples:
  crplace eval map.h5 queries.h5
  crplace eval map.h5 queries.h5 --by-condition --pr-curve pr.png --pr-csv pr.csv
  crplace eval map.h5 queries.h5 --json | jq '.recall["1"]'""")
    @click.argument("map_path", metavar="MAP.h5", type=click.Path(dir_okay=False))
    @click.argument("queries_path", metavar="QUERIES")
    @click.option("--radius", type=float, default=9.0, show_default=True, help="A match is correct within this many metres (<=).")
    @click.option("--recall-at", "recall_at", default="1,5,10", show_default=True, help="Comma-separated N for Recall@N.")
    @click.option("--by-condition", is_flag=True, help="Add rows for rain and night queries.")
    @click.option("--pr-curve", "pr_png", type=click.Path(dir_okay=False), default=None, help="Write the PR curve plot (PNG).")
    @click.option("--pr-csv", "pr_csv", type=click.Path(dir_okay=False), default=None, help="Write the PR curve points (CSV).")
    @click.option("--json", "as_json", is_flag=True, help="Print the metrics as one JSON object.")
    @click.option("--set", "set_name", default="test", show_default=True, help="Split set when QUERIES is a cache or dataroot.")
    @click.option("--checkpoint", type=click.Path(dir_okay=False), default=None, help="Checkpoint to encode QUERIES (default: the map's).")
    @click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
    @click.option("--threads", type=int, default=None, help="CPU threads for torch and FAISS.")
    @click.option("--allow-mismatch", is_flag=True, help="Evaluate even if map and queries come from different models.")
    def eval_cmd(map_path, queries_path, radius, recall_at, by_condition, pr_png, pr_csv, as_json, set_name,
                 checkpoint, device, threads, allow_mismatch):
        import tempfile

        from db.metrics import evaluate, has_positive
        from db.retrieval import rerank_exact, top_k
        from db.store import load

        ns = parse_recall_at(recall_at)
        if radius <= 0:
            raise CRPlaceError(f"--radius must be positive, got {radius}")
        m, index, iinfo = _open_map(map_path, threads)
        with tempfile.TemporaryDirectory(prefix="crplace-eval-") as tmp:
            qpath = resolve_descriptors(queries_path, set_name, checkpoint, m.attrs, tmp, device=device, threads=threads)
            q = load(qpath, yaw=False)
        if len(q) == 0:
            raise CRPlaceError(f"{queries_path}: no queries")
        check_compatible(m.attrs, q.attrs, map_path, queries_path, allow_mismatch)
        if not m.has_poses().all():
            raise CRPlaceError(f"{map_path}: {int((~m.has_poses()).sum())} map entries have no pose; cannot evaluate")
        if not q.has_poses().all():
            raise CRPlaceError(f"{queries_path}: {int((~q.has_poses()).sum())} queries have no pose; cannot evaluate")
        k = max(ns)
        if k > len(m):
            warn(f"Recall@{k} asked but the map {map_path} has {len(m)} entries; using top-{len(m)}")
            k = len(m)
        dist, idx = top_k(index, q.descriptors, k, iinfo["search"])
        with _open_map_rows(map_path, iinfo) as f:
            if f is not None:
                dist, idx = rerank_exact(f["descriptors"], q.descriptors, dist, idx)
        pos = has_positive(q.xy, m.xy, radius)
        res = evaluate(q.xy, m.xy, idx, dist, radius, ns, q.conditions, by_condition, positives=pos)
        curve = res.pop("curve")
        if pr_csv:
            from db.plots import write_pr_csv

            write_pr_csv(pr_csv, curve)
            info(f"wrote {pr_csv}: {len(curve['threshold'])} points")
        if pr_png:
            from db.plots import plot_pr

            plot_pr(pr_png, {os.path.basename(queries_path): curve},
                    title=f"PR (top-1, d <= {radius:g} m): {m.attrs.get('model') or 'model'}")
            info(f"wrote {pr_png}")
        out = {"queries": res["queries"], "no_positive": res["no_positive"], "recall": res["recall"],
               "max_f1": res["max_f1"], "ap": res["ap"], "conditions": res["conditions"]}
        if res["no_positive"]:
            warn(f"{res['no_positive']} of {res['queries']} queries have no map entry within {radius:g} m "
                 "(they count as misses)")
        if as_json:
            emit_json(out)
        else:
            _print_eval_table(out, ns, m.attrs.get("model") or "model", radius)

    @command(group, "merge-db", help="Join descriptor files (e.g. build-db --shard parts) into one map.",
             epilog="""\b
Examples:
  crplace merge-db map.1.h5 map.2.h5 map.3.h5 map.4.h5 -o map.h5
  crplace merge-db a.h5 b.h5 -o map.h5 --index hnsw""")
    @click.argument("inputs", nargs=-1, required=True, type=click.Path(dir_okay=False))
    @click.option("-o", "--output", "out", required=True, type=click.Path(dir_okay=False))
    @click.option("--index", "index_kind", default=None, help=INDEX_HELP + " Default: the first input's kind.")
    @click.option("--threads", type=int, default=None)
    @click.option("--json", "as_json", is_flag=True, help="Print the merged file's summary as JSON.")
    def merge_db(inputs, out, index_kind, threads, as_json):
        from db.store import describe

        path = merge_files(list(inputs), out, index_kind, threads)
        d = describe(path, verify=False)
        if as_json:
            emit_json(d)
        info(f"wrote {path}: {d['samples']} samples from {len(inputs)} files")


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
        metas.append((p, a, yaw, ydt, st, tokens))
    p0, a0, y0, ydt0, st0, _ = metas[0]
    for p, a, y, _, _, _ in metas[1:]:
        diff = identity_mismatch(a0, a)
        if diff:
            raise CRPlaceError(f"{p}: not from the same model as {p0} (differs in {', '.join(diff)}); refusing to merge")
        if y != y0:
            raise CRPlaceError(f"{p}: yaw signatures {y} differ from {p0} ({y0}); refusing to merge")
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
    with DescriptorWriter(out, int(a0["dim"]), attrs, yaw_shape=y0, yaw_dtype=ydt0 or "float32") as w:
        for p, *_ in metas:
            for rows in iter_rows(p):
                w.append(**rows)
        return w.finish({"source": "merge-db"}, before_rename=index_for_build(kind, threads))


def _write_results(out: str, recs: list[dict]) -> None:
    import csv

    tmp = os.path.join(os.path.dirname(os.path.abspath(out)), f".{os.path.basename(out)}.tmp{os.getpid()}")
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with open(tmp, "w", newline="") as fh:
        if out.lower().endswith(".csv"):
            w = csv.writer(fh)
            w.writerow(["query", "query_x", "query_y", "rank", "token", "distance", "x", "y", "metric_distance", "heading_deg"])
            for r in recs:
                for mt in r["matches"]:
                    w.writerow([r["query"], r.get("query_x"), r.get("query_y"), mt["rank"], mt["token"], mt["distance"],
                                mt["x"], mt["y"], mt["metric_distance"], mt["heading_deg"]])
        else:
            for r in recs:
                fh.write(json.dumps(r) + "\n")
    os.replace(tmp, out)


def _fmt(v, spec: str = ".2f") -> str:
    return "–" if v is None else format(v, spec)


def _print_query_table(recs: list[dict], k: int) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"top-{k} matches", show_lines=False)
    for col in ("query", "rank", "match", "desc. dist", "x", "y", "dist [m]", "heading [°]"):
        t.add_column(col, justify="left" if col in ("query", "match") else "right")
    for r in recs:
        for j, mt in enumerate(r["matches"]):
            t.add_row(_short(r["query"]) if j == 0 else "", str(mt["rank"]), _short(mt["token"]), f"{mt['distance']:.4f}",
                      _fmt(mt["x"]), _fmt(mt["y"]), _fmt(mt["metric_distance"]), _fmt(mt["heading_deg"], ".1f"))
        t.add_section()
    Console().print(t)


def _print_eval_table(res: dict, ns, model: str, radius: float) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"{model}: place recognition (d <= {radius:g} m)")
    t.add_column("queries", justify="left")
    for n in ns:
        t.add_column(f"R@{n} [%]", justify="right")
    for col in ("max F1", "AP", "n", "no positive"):
        t.add_column(col, justify="right")

    def row(label, r):
        rec = [_fmt(None if r["recall"].get(str(n)) is None else 100 * r["recall"][str(n)], ".1f") for n in ns]
        t.add_row(label, *rec, _fmt(r["max_f1"]), _fmt(r["ap"]), str(r["queries"]), str(r["no_positive"]))

    row("all", res)
    for name, r in res["conditions"].items():
        row(name, r)
    Console().print(t)
