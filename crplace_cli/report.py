"""`crplace eval --report DIR`: a self-contained HTML page of one evaluation.

DIR/index.html (written last, atomically: its presence means the report is complete) references
only files beside it: pr.png, recall.png (Recall@N, N = 1..25), trajectory.png, gallery/NN.png,
and eval.json (the `crplace eval --json` object with `failures`). No network, no scripts.

Gallery: the worst failures, then some successes. A failure is a query whose top-1 lies beyond
the radius; the worst are the most confident ones (smallest descriptor distance first), since
those are what a threshold cannot reject and what limits max F1. Successes are spread evenly over
the correct queries sorted by descriptor distance. Each row shows the query's and the retrieved
frame's front camera and radar points side by side, with the metric distance, the descriptor
distance and the estimated relative heading. The pictures come from `--images` (a sample cache
or a dataroot); without it the gallery says so and the rest is written.
"""
from __future__ import annotations

import contextlib
import html
import json
import os
import re
from dataclasses import dataclass

import numpy as np

from .common import warn
from .errors import CRPlaceError

COND_NAMES = {1: "rain", 2: "night"}


@dataclass
class ReportConfig:
    failures: int = 12          # worst failures shown in the gallery
    successes: int = 6          # successes shown in the gallery
    recall_curve_n: int = 25    # Recall@N curve for N = 1 .. this


def _num(v):
    v = float(v)
    return v if np.isfinite(v) else None


def query_rows(q, m, matches, radius: float, has_pos) -> list[dict]:
    """One dict per query about its top-1: tokens, positions, descriptor distance, metric
    distance, relative heading (None without yaw signatures), correct, has_positive."""
    rows = []
    for i in range(len(q)):
        j = int(matches.indices[i, 0])
        md = _num(matches.metric[i, 0]) if j >= 0 else None
        hd = None if matches.heading is None or j < 0 else _num(matches.heading[i, 0])
        c = int(q.conditions[i])
        rows.append({"query": str(q.sample_tokens[i]), "scene": str(q.scene_names[i]),
                     "conditions": [n for b, n in COND_NAMES.items() if c & b],
                     "query_x": _num(q.xy[i, 0]), "query_y": _num(q.xy[i, 1]),
                     "match": str(m.sample_tokens[j]) if j >= 0 else None,
                     "match_x": _num(m.xy[j, 0]) if j >= 0 else None, "match_y": _num(m.xy[j, 1]) if j >= 0 else None,
                     "descriptor_distance": _num(matches.distances[i, 0]), "metric_distance": md,
                     "heading_deg": hd, "correct": md is not None and md <= radius,
                     "has_positive": bool(has_pos[i])})
    return rows


def failures_of(rows: list[dict]) -> list[dict]:
    """Wrong top-1s, worst (most confident: smallest descriptor distance) first."""
    bad = [r for r in rows if not r["correct"]]
    return sorted(bad, key=lambda r: (np.inf if r["descriptor_distance"] is None else r["descriptor_distance"]))


def successes_of(rows: list[dict], n: int) -> list[dict]:
    """`n` correct top-1s spread evenly from the most to the least confident."""
    good = sorted((r for r in rows if r["correct"]), key=lambda r: r["descriptor_distance"])
    if len(good) <= n:
        return good
    return [good[int(i)] for i in np.unique(np.linspace(0, len(good) - 1, n).round().astype(int))]


# --------------------------------------------------------------------------- pictures


def _gallery_pictures(out_dir: str, shown: list[dict], images) -> tuple[list, str | None]:
    """PNG path (relative to out_dir, or None) per shown row, and a note for the page."""
    from . import viz

    if images is None:
        return [None] * len(shown), "No pictures: run eval with --images CACHE|DATAROOT to see the cameras and radar points."
    from .samples import open_samples, radar_xy

    src = open_samples(images)
    pics, missing = [], 0
    try:
        for n, r in enumerate(shown):
            try:
                sides = []
                for tok in (r["query"], r["match"]):
                    s = src.sample(tok)
                    sides.append((s["images"][0], *radar_xy(src, s)))
            except CRPlaceError:
                missing += 1
                pics.append(None)
                continue
            rel = f"gallery/{n:02d}.png"
            viz.plot_pair(os.path.join(out_dir, rel), sides[0], sides[1],
                          (f"query {r['query'][:12]}", f"top-1 {r['match'][:12]}"))
            pics.append(rel)
    finally:
        src.close()
    note = None
    if missing:
        note = f"{missing} of {len(shown)} rows have no pictures: their samples are not in {images}."
        warn(f"{images}: {missing} of {len(shown)} gallery samples not found; those rows have no pictures")
    return pics, note


# --------------------------------------------------------------------------- the page

CSS = """body{font-family:sans-serif;margin:1.5em;max-width:1150px;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1em}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f0f0f0}tr.pics td{border-top:none;padding-bottom:10px}td.l,th.l{text-align:left}tr.fail td.kind{color:#b00}tr.ok td.kind{color:#070}
.figs img{max-width:49%;vertical-align:top}img.pair{max-width:100%}code{font-size:90%}.note{color:#a60}"""


def _pct(v) -> str:
    return "–" if v is None else f"{100 * v:.1f}"


def _f(v, spec=".3f") -> str:
    return "–" if v is None else format(v, spec)


def metric_table(res: dict, ns) -> str:
    head = "".join(f"<th>R@{n} [%]</th>" for n in ns)
    out = [f"<table id='metrics'><tr><th class='l'>queries</th>{head}<th>max F1</th><th>AP</th><th>n</th><th>no positive</th></tr>"]
    for label, r in [("all", res), *res.get("conditions", {}).items()]:
        rec = "".join(f"<td>{_pct(r['recall'].get(str(n)))}</td>" for n in ns)
        out.append(f"<tr><td class='l'>{html.escape(label)}</td>{rec}<td>{_f(r['max_f1'])}</td><td>{_f(r['ap'])}</td>"
                   f"<td>{r['queries']}</td><td>{r['no_positive']}</td></tr>")
    out.append("</table>")
    return "\n".join(out)


def gallery_table(shown: list[dict], kinds: list[str], pics: list) -> str:
    out = ["<table id='gallery'><tr><th>#</th><th class='l'>kind</th><th class='l'>query / top-1</th>"
           "<th>metric dist. [m]</th><th>desc. dist.</th><th>heading [°]</th></tr>"]
    for n, (r, kind, pic) in enumerate(zip(shown, kinds, pics)):
        cls = "fail" if kind == "failure" else "ok"
        cond = f" ({', '.join(r['conditions'])})" if r["conditions"] else ""
        note = "" if r["has_positive"] else "<br><span class='note'>no map frame within the radius</span>"
        img = (f"<tr class='pics'><td></td><td colspan='5' class='l'><img class='pair' src='{html.escape(pic)}' "
               "alt='query (left) and top-1 (right): front camera and radar points'></td></tr>") if pic else ""
        out.append(f"<tr class='{cls}' data-query='{html.escape(r['query'])}' data-match='{html.escape(str(r['match']))}'>"
                   f"<td>{n + 1}</td><td class='l kind'>{kind}</td>"
                   f"<td class='l'><code>{html.escape(r['query'])}</code>{html.escape(cond)}<br><code>{html.escape(str(r['match']))}</code>{note}</td>"
                   f"<td>{_f(r['metric_distance'], '.1f')}</td><td>{_f(r['descriptor_distance'], '.4f')}</td>"
                   f"<td>{_f(r['heading_deg'], '.1f')}</td></tr>{img}")
    out.append("</table>")
    return "\n".join(out)


REPORT_FILES = ("pr.png", "recall.png", "trajectory.png", "eval.json", "index.html")  # index.html last
GALLERY = re.compile(r"^gallery/\d\d\.png$")


def _report_entries(folder: str) -> list[str]:
    """The report's own files in `folder` (relative paths): the fixed names and gallery/NN.png;
    anything else a user keeps there is not touched."""
    names = [n for n in REPORT_FILES[:-1] if os.path.lexists(os.path.join(folder, n))]
    gal = os.path.join(folder, "gallery")
    if os.path.isdir(gal):
        names += sorted(f"gallery/{n}" for n in os.listdir(gal) if GALLERY.match(f"gallery/{n}"))
    return names + (["index.html"] if os.path.lexists(os.path.join(folder, "index.html")) else [])


def _publish(stage: str, out_dir: str) -> None:
    """Move the staged report into `out_dir`: first every file of the earlier report aside (into
    the stage), then the new ones in, index.html last. If any move fails, what was moved is put
    back, so `out_dir` holds the earlier report whole, and the error names the file."""
    old_dir = os.path.join(stage, ".old")
    moved_old, moved_new = [], []
    try:
        for rel in _report_entries(out_dir):
            dst = os.path.join(old_dir, rel)
            os.makedirs(os.path.dirname(dst), exist_ok=True)
            os.replace(os.path.join(out_dir, rel), dst)
            moved_old.append(rel)
        for rel in _report_entries(stage):
            dst = os.path.join(out_dir, rel)
            os.makedirs(os.path.dirname(dst), exist_ok=True)
            os.replace(os.path.join(stage, rel), dst)
            moved_new.append(rel)
    except OSError as e:
        for rel in reversed(moved_new):
            with contextlib.suppress(OSError):
                os.replace(os.path.join(out_dir, rel), os.path.join(stage, rel))
        for rel in reversed(moved_old):
            with contextlib.suppress(OSError):
                os.replace(os.path.join(old_dir, rel), os.path.join(out_dir, rel))
        where = os.path.join(out_dir, os.path.relpath(e.filename, stage)) if e.filename and \
            os.path.abspath(e.filename).startswith(os.path.abspath(stage)) else (e.filename or out_dir)
        raise CRPlaceError(f"{where}: cannot replace the report's file there ({e.strerror or e}); "
                           "the earlier report is kept") from None
    gal = os.path.join(out_dir, "gallery")
    if os.path.isdir(gal) and not os.path.islink(gal) and not os.listdir(gal):
        os.rmdir(gal)            # the new report has no pictures: no empty folder left behind


def _remove_stale_stages(out_dir: str) -> None:
    """Staging folders of runs that were killed (their process is gone)."""
    import shutil

    for n in os.listdir(out_dir):
        m = re.match(r"^\.partial-(\d+)$", n)
        if m and int(m.group(1)) != os.getpid():
            try:
                os.kill(int(m.group(1)), 0)
            except ProcessLookupError:
                shutil.rmtree(os.path.join(out_dir, n), ignore_errors=True)
            except OSError:       # alive under another user, or no way to tell: leave it
                pass


def write_report(out_dir: str, res: dict, curve: dict, matches, q, m, radius: float, ns, has_pos, *,
                 title: str, sources: dict, images=None, cfg: ReportConfig = ReportConfig()) -> dict:
    """Write the report; returns {"index": DIR/index.html, "failures": [rows, worst first]}.

    `res`: the `crplace eval --json` dict; `matches`: db.retrieval.Matches with k >= 1 columns
    (the Recall@N curve uses up to `cfg.recall_curve_n` of them). Every file is first written to a
    staging folder inside DIR and moved in only once all are done, index.html last (`_publish`): a
    run that fails midway leaves an earlier report in DIR as it was, not a mix of two runs. Only
    the report's own files are replaced (other files in DIR and DIR/gallery are kept)."""
    import shutil

    os.makedirs(out_dir, exist_ok=True)
    _remove_stale_stages(out_dir)
    stage = os.path.join(out_dir, f".partial-{os.getpid()}")
    shutil.rmtree(stage, ignore_errors=True)
    os.makedirs(stage)
    try:
        failures = _write_report_files(stage, res, curve, matches, q, m, radius, ns, has_pos, title=title,
                                       sources=sources, images=images, cfg=cfg)
        _publish(stage, out_dir)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return {"index": os.path.join(out_dir, "index.html"), "failures": failures}


def _write_report_files(out_dir: str, res: dict, curve: dict, matches, q, m, radius: float, ns, has_pos, *,
                        title: str, sources: dict, images, cfg: ReportConfig) -> list:
    """The report's files in `out_dir` (write_report's staging folder); returns the failures."""
    from db.metrics import planar_distances, recall_at
    from db.plots import atomic_path, plot_pr

    from . import viz

    rows = query_rows(q, m, matches, radius, has_pos)
    failures = failures_of(rows)
    n_fail = min(len(failures), cfg.failures)
    shown = failures[:n_fail] + successes_of(rows, cfg.successes)
    kinds = ["failure"] * n_fail + ["success"] * (len(shown) - n_fail)

    hits = planar_distances(q.xy, m.xy, matches.indices[:, :cfg.recall_curve_n]) <= radius
    curve_n = list(range(1, hits.shape[1] + 1))
    recall_n = recall_at(hits, curve_n)
    plot_pr(os.path.join(out_dir, "pr.png"), {"top-1": curve}, title=f"PR (top-1, d <= {radius:g} m)")
    viz.plot_recall_curve(os.path.join(out_dir, "recall.png"), recall_n, radius)
    correct = np.array([r["correct"] for r in rows], bool)
    viz.plot_trajectory(os.path.join(out_dir, "trajectory.png"), m.xy, q.xy, m.xy[matches.indices[:, 0]], correct,
                        np.asarray(has_pos, bool))
    pics, note = _gallery_pictures(out_dir, shown, images)

    doc = dict(res, failures=failures)
    with atomic_path(os.path.join(out_dir, "eval.json")) as tmp, open(tmp, "w") as fh:
        json.dump(doc, fh, indent=1)
    src_rows = "".join(f"<tr><td class='l'>{html.escape(k)}</td><td class='l'><code>{html.escape(str(v))}</code></td></tr>"
                       for k, v in sources.items())
    n_ok = int(correct.sum())
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title><style>{CSS}</style></head>
<body>
<h1>{html.escape(title)}</h1>
<table id='sources'>{src_rows}</table>
<p>{len(rows)} queries; top-1 within {radius:g} m for {n_ok}, wrong for {len(failures)}
({res['no_positive']} have no map frame within {radius:g} m). Machine-readable: <a href="eval.json">eval.json</a>.</p>
<h2>Metrics</h2>
{metric_table(res, ns)}
<h2>Curves</h2>
<div class="figs"><img src="pr.png" alt="precision-recall curve"> <img src="recall.png" alt="Recall@N curve"></div>
<h2>Trajectories</h2>
<p>Map frames grey; queries green when their top-1 lies within {radius:g} m, red when not (a line
to the retrieved frame), orange when no map frame lies within {radius:g} m.</p>
<img src="trajectory.png" alt="trajectory map" style="max-width:820px;width:100%">
<h2>Gallery</h2>
<p>The {n_fail} worst of {len(failures)} failures (most confident first: smallest
descriptor distance), then {len(shown) - n_fail} successes spread from most to least
confident. Heading: the query's yaw relative to the retrieved frame, from the yaw signatures.</p>
{f'<p class="note" id="gallery-note">{html.escape(note)}</p>' if note else ''}
{gallery_table(shown, kinds, pics)}
</body></html>
"""
    with atomic_path(os.path.join(out_dir, "index.html")) as tmp, open(tmp, "w", encoding="utf-8") as fh:
        fh.write(page)
    return failures
