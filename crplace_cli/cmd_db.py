"""`crplace build-db`, `query`, `eval`, `merge-db`: the descriptor database commands.

Each command parses its arguments, calls one step from `db/` (or `crplace_cli.encode` for the
network), and prints: data on stdout (a rich table, or JSON with --json), logs on stderr.
"""
from __future__ import annotations

import json
import os

import click

from .common import check_writable, command, emit_json, info
from .dataroot import selection_args
from .dbfiles import build_from_npz, merge_files, parse_shard
from .errors import CRPlaceError
from .evaluate import evaluate_files, query_files
from .guards import check_outputs, map_checkpoint, refuse_existing

INDEX_HELP = ("Index: flat (exact L2, default), hnsw, ivfpq (compressed; a map of fewer than 64 vectors, too few to train "
              "it, gets flat), or any FAISS factory string (e.g. 'IVF1024,Flat').")
SCENE_HELP = ("Only the samples of this scene (repeatable): read and preprocessed from a dataroot batch by batch, "
              "no split, any location.")
SAMPLE_HELP = "Only this sample token (repeatable; '-' reads tokens from stdin, one a line); read like --scene."


RCSHR_K = 20  # AutoPlace's candidates per query


def rerank_options(f):
    """--rerank / --rerank-k / --rerank-alpha / --rerank-shift of query and eval (db/rerank.py)."""
    from db.rerank import BEV_ALIGN_K, BEV_ALIGN_SHIFT

    f = click.option("--rerank-shift", type=int, default=BEV_ALIGN_SHIFT, show_default=True,
                     help="bev-align: cells (about 3.2 m) of translation the BEV matching tolerates.")(f)
    f = click.option("--rerank-alpha", type=float, default=0.5, show_default=True,
                     help="RCSHR weight: score = A * KL(RCS histograms) + (1 - A) * descriptor distance.")(f)
    f = click.option("--rerank-k", type=int, default=None,
                     help=f"Candidates per query the re-ranker re-sorts [default: {RCSHR_K} for rcshr, "
                          f"{BEV_ALIGN_K} for bev-align (chosen on validation queries)].")(f)
    return click.option("--rerank", type=click.Choice(["none", "rcshr", "bev-align"]), default="none", show_default=True,
                        help="Query-time re-ranking: rcshr = AutoPlace's RCS-histogram re-ranking (files need RCS "
                             "histograms); bev-align = ours, not the paper's: the top-K re-sorted by the cosine of "
                             "their radar BEV maps, tolerating a shift and the 180-degree turn (both files made "
                             "with build-db --bev-maps). The re-sorted ranks' distances become the re-ranker's "
                             "score (RCSHR's mix; 1 - that cosine), the ranks beyond K keep theirs.")(f)


def parse_rerank(name: str, k: int | None, alpha: float, shift: int):
    """(name, K, alpha for rcshr / the shift for bev-align) for evaluate.py, or None; bad values
    are one-line errors."""
    from db.rerank import BEV_ALIGN_K

    if name == "none":
        return None
    if k is None:
        k = BEV_ALIGN_K if name == "bev-align" else RCSHR_K
    if k < 1:
        raise CRPlaceError(f"--rerank-k must be >= 1, got {k}")
    if name == "bev-align":
        if shift < 0:
            raise CRPlaceError(f"--rerank-shift must be >= 0, got {shift}")
        return name, k, shift
    if not 0.0 <= alpha <= 1.0:
        raise CRPlaceError(f"--rerank-alpha must be in [0, 1], got {alpha}")
    return name, k, alpha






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








# ----------------------------------------------------------------------------------------------
# inputs: a descriptor file, a cache, or a dataroot (encoded with a checkpoint)














def check_counts(**opts) -> None:
    """--batch-size / --threads must be >= 1 when given (0 or -1 used to be ignored or fail deep inside)."""
    for name, v in opts.items():
        if v is not None and v < 1:
            raise CRPlaceError(f"--{name.replace('_', '-')} must be >= 1, got {v}")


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
  crplace build-db DATAROOT --sample - --checkpoint best.pt -o new.h5 < tokens.txt
  crplace build-db cache --set database --checkpoint best.pt --shard 2/4 -o map.2.h5
  crplace build-db --from-npz mine.npz -o mine.h5 --index hnsw
A rerun of an interrupted build resumes it (OUT.partial) when its inputs are unchanged.
An existing OUT is replaced only with --overwrite.""")
    @click.argument("input_path", metavar="INPUT", required=False)
    @click.option("-o", "--output", "out", required=True, type=click.Path(dir_okay=False), help="Descriptor file to write.")
    @click.option("--checkpoint", type=click.Path(dir_okay=False), help="Trained model checkpoint (.pt).")
    @click.option("--set", "set_name", default=None, help="Split set of a cache or of a whole dataroot: database, train, val, test (default database). Not used with --scene/--sample.")
    @click.option("--version", "version", default=None, help="nuScenes version(s) of a dataroot, e.g. v1.0-trainval (comma-separated).")
    @click.option("--scene", "scenes", multiple=True, help=SCENE_HELP)
    @click.option("--sample", "sample_args", multiple=True, metavar="TOKEN", help=SAMPLE_HELP)
    @click.option("--index", "index_kind", default="flat", show_default=True, help=INDEX_HELP)
    @click.option("--batch-size", type=int, default=8, show_default=True, help="Samples per forward pass.")
    @click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
    @click.option("--shard", default=None, help="Encode only the K-th of N disjoint parts, e.g. 2/4; join with merge-db.")
    @click.option("--threads", type=int, default=None, help="CPU threads for torch and FAISS.")
    @click.option("--loader-workers", type=click.IntRange(0), default=None,
                  help="Processes that read and decode samples ahead of the model (not --threads); 0 = in this process [default: on CUDA one per two CPU cores, at most 8; on CPU 0].")
    @click.option("--from-npz", "npz", type=click.Path(dir_okay=False), default=None,
                  help="Bring descriptors computed elsewhere: arrays descriptors, poses (N x 7/3/2), sample_tokens, optional timestamps, conditions, scene_names.")
    @click.option("--model", "model_name", default=None, help="Model name recorded with --from-npz (default 'external').")
    @click.option("--skip-bad", is_flag=True, help="With a dataroot: skip samples with unreadable files (as preprocess does).")
    @click.option("--bev-maps", "bev_maps", is_flag=True,
                  help="Also store each sample's radar BEV, average-pooled to cells of about 3.2 m (float16, C x 32 x 32 "
                       "over +-51.2 m: 64 KB a sample at the small preset, 160 KB at the paper's), for query/eval "
                       "--rerank bev-align. Models with a radar stream only.")
    @click.option("--overwrite", is_flag=True, help="Replace OUT if it exists.")
    @click.option("--json", "as_json", is_flag=True, help="Print the file summary as JSON.")
    def build_db(input_path, out, checkpoint, set_name, version, scenes, sample_args, index_kind, batch_size, device,
                 shard, threads, loader_workers, npz, model_name, skip_bad, bev_maps, overwrite, as_json):
        from db.store import describe, partial_path

        sh = parse_shard(shard)
        check_counts(batch_size=batch_size, threads=threads)
        check_outputs([out, partial_path(out)], [input_path, npz, checkpoint])
        refuse_existing(out, overwrite)
        check_writable(out, "descriptor file")
        if npz:
            if input_path:
                raise CRPlaceError("give either INPUT or --from-npz, not both")
            if bev_maps:
                raise CRPlaceError("--bev-maps needs a model to encode INPUT; --from-npz brings descriptors only")
            path = build_from_npz(npz, out, index_kind, sh, model_name, threads)
        else:
            if not input_path:
                raise CRPlaceError("missing INPUT (a cache directory or a nuScenes dataroot), or use --from-npz FILE")
            if not checkpoint:
                raise CRPlaceError("--checkpoint is required to encode INPUT (or use --from-npz)")
            from . import encode

            set_name, scenes, samples = selection_args(set_name, scenes, sample_args, "database")
            path = encode.encode_input(input_path, out, checkpoint, set_name=set_name, version=version,
                                       scenes=scenes, samples=samples, device=device, batch_size=batch_size, shard=sh,
                                       threads=threads, index=index_kind, skip_bad=skip_bad, loader_workers=loader_workers,
                                       bev_maps=bev_maps)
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
  crplace query map.h5 DATAROOT --scene scene-0103 --json | jq -c '{q: .query, best: .matches[0].token}'
  crplace query map.h5 DATAROOT --sample - --json < tokens.txt
  crplace query map.h5 queries.h5 -o results.jsonl     # or results.csv
  crplace query map.h5 queries.h5 --rerank rcshr --rerank-k 20 --rerank-alpha 0.5
  crplace query map.h5 queries.h5 --rerank bev-align    # both files from build-db --bev-maps""")
    @click.argument("map_path", metavar="MAP.h5", type=click.Path(dir_okay=False))
    @click.argument("input_path", metavar="INPUT")
    @click.option("--set", "set_name", default=None, help="Split set of a cache or of a whole dataroot (default test). Not used with --scene/--sample.")
    @click.option("--top-k", "top_k", type=int, default=10, show_default=True)
    @click.option("--json", "as_json", is_flag=True, help="One JSON object per query per line on stdout.")
    @click.option("-o", "--output", "out", type=click.Path(dir_okay=False), default=None, help="Write the results to a file: CSV when its name ends in .csv, JSON lines otherwise (e.g. .jsonl).")
    @click.option("--checkpoint", type=click.Path(dir_okay=False), default=None, help="Checkpoint to encode INPUT (default: the map's).")
    @click.option("--version", default=None, help="nuScenes version(s) when INPUT is a dataroot.")
    @click.option("--scene", "scenes", multiple=True, help=SCENE_HELP)
    @click.option("--sample", "sample_args", multiple=True, metavar="TOKEN", help=SAMPLE_HELP)
    @click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
    @click.option("--batch-size", type=int, default=8, show_default=True)
    @click.option("--threads", type=int, default=None, help="CPU threads for torch and FAISS.")
    @click.option("--allow-mismatch", is_flag=True, help="Query even if map and queries come from different models.")
    @rerank_options
    def query(map_path, input_path, set_name, top_k, as_json, out, checkpoint, version, scenes, sample_args, device,
              batch_size, threads, allow_mismatch, rerank, rerank_k, rerank_alpha, rerank_shift):
        check_counts(batch_size=batch_size, threads=threads)
        if out:
            check_outputs([out], [map_path, input_path, checkpoint or map_checkpoint(map_path)])
            check_writable(out, "results")
        set_name, scenes, samples = selection_args(set_name, scenes, sample_args, "test")
        recs = query_files(map_path, input_path, top_k, set_name=set_name, checkpoint=checkpoint, version=version,
                           scenes=scenes, samples=samples, device=device, batch_size=batch_size, threads=threads,
                           allow_mismatch=allow_mismatch, rerank=parse_rerank(rerank, rerank_k, rerank_alpha, rerank_shift))
        if out:
            _write_results(out, recs)
            info(f"wrote {out}: {len(recs)} queries x top-{len(recs[0]['matches']) if recs else 0}")
        if as_json:
            for r in recs:
                emit_json(r)
        elif not out:
            print_query_table(recs)

    @command(group, "eval", help="Recall@N, max F1 and AP of a query set against a map (DESIGN §8).\n\n"
             "AP is AutoPlace's definition (strict d < tau, recall from the first point), kept to compare with "
             "published tables; a perfect ranking scores below 1 there. AP std (ap_standard in --json) is the usual "
             "average precision: the area under the step PR curve from recall 0, thresholds at every top-1 "
             "distance inclusive; a perfect ranking scores 1.",
             epilog="""\b
Examples:
  crplace eval map.h5 queries.h5
  crplace eval map.h5 queries.h5 --by-condition --pr-curve pr.png --pr-csv pr.csv
  crplace eval map.h5 queries.h5 --json | jq '.recall["1"]'
  crplace eval map.h5 queries.h5 --rerank rcshr --rerank-k 20 --rerank-alpha 0.5
  crplace eval map.h5 queries.h5 --rerank bev-align --rerank-k 20 --rerank-shift 1
  crplace eval map.h5 queries.h5 --report report --images cache   # then open report/index.html""")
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
    @click.option("--report", "report", type=click.Path(file_okay=False), default=None,
                  help="Write an HTML report to this folder (DIR/index.html: metrics with the rain/night rows, PR and Recall@N curves, trajectory map, gallery of the worst failures); adds `failures` to --json.")
    @click.option("--images", "images", metavar="CACHE|DATAROOT", default=None,
                  help="Where the report's gallery finds the cameras and radar points (a sample cache or nuScenes dataroot).")
    @rerank_options
    def eval_cmd(map_path, queries_path, radius, recall_at, by_condition, pr_png, pr_csv, as_json, set_name,
                 checkpoint, device, threads, allow_mismatch, report, images, rerank, rerank_k, rerank_alpha,
                 rerank_shift):
        ns = parse_recall_at(recall_at)
        rr = parse_rerank(rerank, rerank_k, rerank_alpha, rerank_shift)
        check_counts(threads=threads)
        check_outputs([pr_png, pr_csv, report and os.path.join(report, "index.html")],
                      [map_path, queries_path, checkpoint or map_checkpoint(map_path)])
        if report and os.path.isdir(os.path.join(report, "index.html")):
            raise CRPlaceError(f"{os.path.join(report, 'index.html')}: is a folder; remove it or choose another --report")
        if images and not report:
            raise CRPlaceError("--images is for the gallery of --report DIR; give --report too")
        if images:
            from .samples import check_source

            check_source(images)
        for p, what in ((pr_png, "PR plot"), (pr_csv, "PR points"), (report and os.path.join(report, "index.html"), "report")):
            if p:
                check_writable(p, what)
        out = evaluate_files(map_path, queries_path, radius, ns, by_condition=by_condition, pr_png=pr_png, pr_csv=pr_csv,
                             set_name=set_name, checkpoint=checkpoint, device=device, threads=threads,
                             allow_mismatch=allow_mismatch, rerank=rr, report=report, images=images)
        model = out.pop("model")
        if as_json:
            emit_json(out)
        else:
            print_eval_table(out, ns, model, radius)

    @command(group, "merge-db", help="Join descriptor files (e.g. build-db --shard parts) into one map.",
             epilog="""\b
Examples:
  crplace merge-db map.1.h5 map.2.h5 map.3.h5 map.4.h5 -o map.h5
  crplace merge-db a.h5 b.h5 -o map.h5 --index hnsw
  crplace merge-db map.1.h5 map.3.h5 -o part.h5 --allow-missing-shards   # knowingly without shard 2""")
    @click.argument("inputs", nargs=-1, required=True, type=click.Path(dir_okay=False))
    @click.option("-o", "--output", "out", required=True, type=click.Path(dir_okay=False))
    @click.option("--index", "index_kind", default=None, help=INDEX_HELP + " Default: the first input's kind.")
    @click.option("--threads", type=int, default=None)
    @click.option("--overwrite", is_flag=True, help="Replace OUT if it exists.")
    @click.option("--allow-missing-shards", is_flag=True,
                  help="Merge shards of build-db --shard K/N that do not cover 1..N (refused by default: the merged map would lack their samples).")
    @click.option("--json", "as_json", is_flag=True, help="Print the merged file's summary as JSON.")
    def merge_db(inputs, out, index_kind, threads, overwrite, allow_missing_shards, as_json):
        from db.store import describe, partial_path

        check_counts(threads=threads)
        check_outputs([out, partial_path(out)], inputs)
        refuse_existing(out, overwrite)
        check_writable(out, "merged file")
        path = merge_files(list(inputs), out, index_kind, threads, allow_missing_shards=allow_missing_shards)
        d = describe(path, verify=False)
        if as_json:
            emit_json(d)
        info(f"wrote {path}: {d['samples']} samples from {len(inputs)} files")




def _write_results(out: str, recs: list[dict]) -> None:
    tmp = os.path.join(os.path.dirname(os.path.abspath(out)), f".{os.path.basename(out)}.tmp{os.getpid()}")
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    try:
        _write_records(tmp, out, recs)
        os.replace(tmp, out)
    except BaseException:  # Ctrl-C, full disk: no half-written file, no litter
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _write_records(tmp: str, out: str, recs: list[dict]) -> None:
    import csv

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


def _fmt(v, spec: str = ".2f") -> str:
    return "–" if v is None else format(v, spec)


def print_query_table(recs: list[dict]) -> None:
    """Rich table of query results on stdout."""
    from rich.console import Console
    from rich.table import Table

    k = max((len(r["matches"]) for r in recs), default=0)
    t = Table(title=f"top-{k} matches", show_lines=False)
    for col in ("query", "rank", "match", "desc. dist", "x", "y", "dist [m]", "heading [°]"):
        t.add_column(col, justify="left" if col in ("query", "match") else "right")
    for r in recs:
        for j, mt in enumerate(r["matches"]):
            t.add_row(_short(r["query"]) if j == 0 else "", str(mt["rank"]), _short(mt["token"]), f"{mt['distance']:.4f}",
                      _fmt(mt["x"]), _fmt(mt["y"]), _fmt(mt["metric_distance"]), _fmt(mt["heading_deg"], ".1f"))
        t.add_section()
    Console().print(t)


def print_eval_table(res: dict, ns, model: str, radius: float) -> None:
    """The paper-style metrics table (all queries, then one row per condition) on stdout."""
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"{model}: place recognition (d <= {radius:g} m)")
    t.add_column("queries", justify="left")
    for n in ns:
        t.add_column(f"R@{n} [%]", justify="right")
    for col in ("max F1", "AP", "AP std", "n", "no positive"):
        t.add_column(col, justify="right")

    def row(label, r):
        rec = [_fmt(None if r["recall"].get(str(n)) is None else 100 * r["recall"][str(n)], ".1f") for n in ns]
        t.add_row(label, *rec, _fmt(r["max_f1"]), _fmt(r["ap"]), _fmt(r.get("ap_standard")), str(r["queries"]),
                  str(r["no_positive"]))

    row("all", res)
    for name, r in res["conditions"].items():
        row(name, r)
    Console().print(t)
