"""Query and evaluation steps: a map file + queries (descriptor file, cache or dataroot) -> results.

`query_files` gives the top-k matches per query (token, descriptor distance, position, metric
distance, relative heading); `evaluate_files` gives the DESIGN §8 metrics (Recall@N, PR curve,
max F1, AP) and writes the PR plot/CSV. Both encode a cache or dataroot on the fly with the
checkpoint recorded in the map.
"""
from __future__ import annotations

import contextlib
import os
import tempfile

from .common import info, warn
from .errors import CRPlaceError


def resolve_descriptors(input_path: str, set_name: str | None, checkpoint: str | None, map_attrs: dict | None,
                        tmpdir: str, *, version: str | None = None, scenes=(), samples=(), device: str = "auto",
                        batch_size: int = 8, threads: int | None = None, bev_maps: bool = False) -> str:
    """Path of a descriptor file for INPUT, encoding a cache or dataroot when needed (with the
    BEV maps of bev-align re-ranking when `bev_maps`)."""
    from db.store import is_descriptor_file

    if is_descriptor_file(input_path):
        if scenes or samples:       # a user would take the results for the selection's
            raise CRPlaceError(f"{input_path}: is a descriptor file, whose queries are all used; --scene/--sample "
                               "select samples of a cache or dataroot (or use merge-db / build-db to make a smaller file)")
        unused = [o for o, v in (("--checkpoint", checkpoint), ("--version", version)) if v]   # (--set has a default)
        if unused:
            warn(f"{' and '.join(unused)} not used: {input_path} is a descriptor file (already encoded)")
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
    encode.encode_input(input_path, out, ckpt, set_name=set_name, version=version, scenes=scenes, samples=samples,
                        device=device, batch_size=batch_size, threads=threads, bev_maps=bev_maps)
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
    from .dataroot import other_location_warning

    where = other_location_warning(map_attrs, q_attrs, map_path, q_path)
    if where:
        warn(where)


def warn_shared_samples(m, q, map_path: str, q_path: str) -> None:
    """Warn when queries are also map entries: each finds itself at distance 0, which inflates recall
    (e.g. the same file given as map and queries)."""
    shared = len(set(map(str, m.sample_tokens)) & set(map(str, q.sample_tokens)))
    if shared:
        warn(f"{q_path}: {shared} of {len(q)} queries are also samples of the map {map_path}; they find themselves "
             "(recall counts them as correct)")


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


@contextlib.contextmanager
def _map_rows(map_path: str, needed: bool):
    """The open map file (h5py) when `needed` (rows to read: exact re-ranking, yaw signatures), else None."""
    from db.store import damage_guard, open_descriptors

    if not needed:
        yield None
        return
    f = open_descriptors(map_path)
    try:
        with damage_guard(map_path):
            yield f
    finally:
        f.close()


def _clamp_k(k: int, n: int, map_path: str) -> int:
    if k < 1:
        raise CRPlaceError(f"--top-k must be >= 1, got {k}")
    if k > n:
        warn(f"top-k {k} is larger than the map {map_path} ({n} entries); using {n}")
        return n
    return k


def _search_k(k: int, rerank, n: int) -> int:
    """Candidates to search: enough for the re-ranker's top-K too (at most the map's n)."""
    return k if rerank is None or rerank[0] == "none" else min(n, max(k, int(rerank[1])))


def _needs_bev(rerank) -> bool:
    return rerank is not None and rerank[0] == "bev-align"


def _check_bev_map(map_path: str, rerank) -> None:
    """For bev-align, before any query is encoded: the map holds BEV maps, unedited (checked against
    their hash, read in blocks), and the shift fits them."""
    if not _needs_bev(rerank):
        return
    from db.store import damage_guard, open_descriptors, verify_datasets

    with open_descriptors(map_path) as f, damage_guard(map_path):
        if "bev_maps" not in f:
            raise CRPlaceError(f"{map_path}: has no BEV maps (bev_maps); rebuild it with build-db --bev-maps "
                               "to re-rank with bev-align")
        g, s = int(f["bev_maps"].shape[-1]), int(rerank[2])
        if not 0 <= 2 * s < g:
            raise CRPlaceError(f"--rerank-shift must be in [0, {(g - 1) // 2}] for the {g}x{g} BEV maps of {map_path}, got {s}")
        verify_datasets(f, map_path, ("bev_maps",))


def _reranker(rerank, m_path: str, q, f, k_out: int):
    """The `retrieve(rerank=...)` callable of `rerank` = (name, K, alpha for rcshr or the shift in
    cells for bev-align) or None, reading map rows from `f`; it keeps the first `k_out` ranks."""
    if rerank is None or rerank[0] == "none":
        return None
    from db.rerank import rerank_bev, rerank_rcshr

    name, k, alpha = rerank
    if name == "bev-align":  # the map's BEV maps were checked by _check_bev_map
        if q.bev_maps is None:
            raise CRPlaceError(f"{q.path}: has no BEV maps (bev_maps); rebuild it with build-db --bev-maps "
                               "to re-rank with bev-align")
        if tuple(q.bev_maps.shape[1:]) != tuple(f["bev_maps"].shape[1:]):
            raise CRPlaceError(f"{q.path}: BEV maps of shape {tuple(q.bev_maps.shape[1:])} do not match the map "
                               f"{m_path} ({tuple(f['bev_maps'].shape[1:])})")
        return lambda dist, idx: tuple(a[:, :k_out] for a in rerank_bev(q.bev_maps, f["bev_maps"], dist, idx, k, alpha))

    def no_histograms(path, model):
        from models.config import VARIANTS
        from models.network import READS_RADAR

        if model in VARIANTS and model not in READS_RADAR:    # rebuilding would not help: the model reads no radar
            return CRPlaceError(f"{path}: has no RCS histograms: re-ranking with {name} needs a model that reads radar; "
                                f"{model} does not")
        return CRPlaceError(f"{path}: has no RCS histograms (rcs_histograms); rebuild it with build-db to re-rank with {name}")

    if "rcs_histograms" not in f:
        raise no_histograms(m_path, str(f.attrs.get("model", "")))
    if q.rcs_histograms is None:
        raise no_histograms(q.path, str(q.attrs.get("model", "")))
    return lambda dist, idx: tuple(a[:, :k_out] for a in rerank_rcshr(q.rcs_histograms, f["rcs_histograms"], dist, idx, k, alpha))


def _load_queries(input_path, set_name, checkpoint, map_attrs, *, yaw: bool, bev: bool = False, **encode_kw):
    from db.store import load

    with tempfile.TemporaryDirectory(prefix="crplace-q-") as tmp:
        qpath = resolve_descriptors(input_path, set_name, checkpoint, map_attrs, tmp, bev_maps=bev, **encode_kw)
        q = load(qpath, yaw=yaw, bev=bev)
    if len(q) == 0:
        raise CRPlaceError(f"{input_path}: no queries")
    return q


def _map_yaw(f, qyaw, input_path: str, map_path: str):
    """The map's yaw-signature dataset when it and the queries' signatures are comparable, else None."""
    myaw = f["yaw_signatures"] if f is not None and "yaw_signatures" in f else None
    if myaw is not None and qyaw is not None:
        from db.store import verify_datasets

        verify_datasets(f, map_path, ("yaw_signatures",))  # headings come from these rows
    if myaw is not None and qyaw is not None and myaw.shape[1:] != qyaw.shape[1:]:
        warn(f"yaw signatures of {input_path} and {map_path} differ in shape; no headings")
        return None
    return myaw


def query_files(map_path: str, input_path: str, top_k: int = 10, *, set_name: str = "test", checkpoint=None,
                version=None, scenes=(), samples=(), device: str = "auto", batch_size: int = 8, threads=None,
                allow_mismatch: bool = False, rerank=None) -> list[dict]:
    """Top-k matches of every query as records (see `db.retrieval.matches_to_records`)."""
    from db.retrieval import is_approximate, matches_to_records, retrieve

    m, index, iinfo = _open_map(map_path, threads)
    _check_bev_map(map_path, rerank)
    q = _load_queries(input_path, set_name, checkpoint, m.attrs, yaw=True, bev=_needs_bev(rerank), version=version,
                      scenes=scenes, samples=samples, device=device, batch_size=batch_size, threads=threads)
    check_compatible(m.attrs, q.attrs, map_path, input_path, allow_mismatch)
    k = _clamp_k(top_k, len(m), map_path)
    qyaw = q.yaw_signatures
    approx = is_approximate(iinfo.get("factory", ""))
    with _map_rows(map_path, approx or qyaw is not None or rerank is not None) as f:
        myaw = _map_yaw(f, qyaw, input_path, map_path)
        res = retrieve(index, m.xy, q.descriptors, _search_k(k, rerank, len(m)), query_xy=q.xy, map_yaw=myaw,
                       query_yaw=qyaw, params=iinfo["search"], exact_rows=f["descriptors"] if approx else None,
                       rerank=_reranker(rerank, map_path, q, f, k))
    return matches_to_records(res, q.sample_tokens, m.sample_tokens, m.xy, q.xy)


def evaluate_files(map_path: str, queries_path: str, radius: float = 9.0, recall_ns=(1, 5, 10), *,
                   by_condition: bool = False, pr_png=None, pr_csv=None, set_name: str = "test", checkpoint=None,
                   device: str = "auto", threads=None, allow_mismatch: bool = False, rerank=None, report=None,
                   images=None) -> dict:
    """The `crplace eval --json` dict: queries, no_positive, recall {N: fraction}, max_f1, ap, conditions
    (plus `model`); writes the PR curve to `pr_png` / `pr_csv` when given. With `report` (a folder)
    also writes the HTML report there (pictures from `images`, a cache or dataroot; see
    crplace_cli/report.py), implies `by_condition`, and adds `failures` (worst first)."""
    from db.metrics import evaluate
    from db.retrieval import is_approximate, retrieve

    ns = [int(n) for n in recall_ns]
    if not (0 < radius < float("inf")):  # also refuses nan (every comparison false: all queries "no positive")
        raise CRPlaceError(f"--radius must be a positive number of metres, got {radius}")
    m, index, iinfo = _open_map(map_path, threads)
    _check_bev_map(map_path, rerank)
    q = _load_queries(queries_path, set_name, checkpoint, m.attrs, yaw=report is not None, bev=_needs_bev(rerank),
                      device=device, threads=threads)
    check_compatible(m.attrs, q.attrs, map_path, queries_path, allow_mismatch)
    warn_shared_samples(m, q, map_path, queries_path)
    if not m.has_poses().all():
        raise CRPlaceError(f"{map_path}: {int((~m.has_poses()).sum())} map entries have no pose; cannot evaluate")
    if not q.has_poses().all():
        raise CRPlaceError(f"{queries_path}: {int((~q.has_poses()).sum())} queries have no pose; cannot evaluate")
    k = max(ns)
    if k > len(m):
        warn(f"Recall@{k} asked but the map {map_path} has {len(m)} entries; using top-{len(m)}")
        k = len(m)
    if report is not None:
        from .report import ReportConfig

        k, by_condition = min(max(k, ReportConfig.recall_curve_n), len(m)), True
    approx = is_approximate(iinfo.get("factory", ""))
    with _map_rows(map_path, approx or rerank is not None or report is not None) as f:
        # the report also wants metric distances and headings (yaw signatures of the matched rows)
        # (the report shows the top-1 heading only: the other ranks' are not computed)
        extra = {} if report is None else {"query_xy": q.xy, "query_yaw": q.yaw_signatures, "heading_ranks": 1,
                                           "map_yaw": _map_yaw(f, q.yaw_signatures, queries_path, map_path)}
        found = retrieve(index, m.xy, q.descriptors, _search_k(k, rerank, len(m)), params=iinfo["search"],
                         exact_rows=f["descriptors"] if approx else None, rerank=_reranker(rerank, map_path, q, f, k),
                         **extra)
    res = evaluate(q.xy, m.xy, found.indices, found.distances, radius, ns, q.conditions, by_condition)
    curve = res.pop("curve")
    model = m.attrs.get("model") or "model"
    if pr_csv:
        from db.plots import write_pr_csv

        write_pr_csv(pr_csv, curve)
        info(f"wrote {pr_csv}: {len(curve['threshold'])} points")
    if pr_png:
        from db.plots import plot_pr

        plot_pr(pr_png, {os.path.basename(queries_path): curve}, title=f"PR (top-1, d <= {radius:g} m): {model}")
        info(f"wrote {pr_png}")
    if res["no_positive"]:
        warn(f"{res['no_positive']} of {res['queries']} queries have no map entry within {radius:g} m "
             "(they count as misses)")
    out = {"queries": res["queries"], "no_positive": res["no_positive"], "recall": res["recall"],
           "max_f1": res["max_f1"], "ap": res["ap"], "ap_standard": res["ap_standard"], "conditions": res["conditions"]}
    if report is not None:
        from db.metrics import has_positive

        from .report import write_report

        sources = {"map": map_path, "queries": queries_path, "model": model, "checkpoint": m.attrs.get("checkpoint") or "–",
                   "images": images or "– (no --images)"}
        done = write_report(os.fspath(report), out, curve, found, q, m, radius, ns, has_positive(q.xy, m.xy, radius),
                            title=f"crplace eval: {model}, d <= {radius:g} m", sources=sources, images=images)
        out["failures"] = done["failures"]
        info(f"wrote {done['index']}")
    return dict(out, model=model)
