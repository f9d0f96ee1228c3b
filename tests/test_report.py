"""`crplace eval --report DIR`: the page parses, every picture it references is a PNG beside it,
the gallery rows are the eval JSON's failures (checked against a brute-force top-1), and a
missing `--images` source is handled."""
from __future__ import annotations

import json
import os
from html.parser import HTMLParser

import numpy as np
import pytest
from PIL import Image

from db.store import load
from test_cmd_db import encoded, mapq, run  # noqa: F401  (fixtures)


class Page(HTMLParser):
    """Collects every src/href, the gallery rows (data-query, data-match, kind) and element ids."""

    def __init__(self):
        super().__init__()
        self.refs, self.rows, self.ids, self.stack, self._kind = [], [], set(), [], None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag not in ("img", "br", "meta"):
            self.stack.append(tag)
        for k in ("src", "href"):
            if a.get(k):
                self.refs.append(a[k])
        if a.get("id"):
            self.ids.add(a["id"])
        if tag == "tr" and "data-query" in a:
            self.rows.append({"query": a["data-query"], "match": a["data-match"], "class": a.get("class")})

    def handle_endtag(self, tag):
        assert self.stack and self.stack[-1] == tag, f"</{tag}> closes <{self.stack[-1] if self.stack else None}>"
        self.stack.pop()


def parse(path) -> Page:
    p = Page()
    p.feed(open(path, encoding="utf-8").read())
    p.close()
    assert p.stack == [], p.stack  # every element closed
    return p


def assert_refs_are_local_pngs(report_dir, page: Page) -> list[str]:
    pngs = []
    for ref in page.refs:
        assert "://" not in ref and not ref.startswith("/"), ref  # self-contained: no network, no absolute paths
        path = os.path.join(report_dir, ref)
        assert os.path.isfile(path), ref
        if ref.endswith(".png"):
            with Image.open(path) as im:
                assert im.format == "PNG"
                im.verify()
            pngs.append(ref)
    return pngs


def brute_force_top1(map_path, q_path, radius=9.0):
    """(token, descriptor distance, metric distance, correct) per query from the raw files."""
    m, q = load(map_path), load(q_path)
    d = np.linalg.norm(q.descriptors[:, None, :].astype(np.float64) - m.descriptors[None].astype(np.float64), axis=-1)
    j = d.argmin(1)
    md = np.linalg.norm(m.xy[j] - q.xy, axis=1)
    return {str(t): (str(m.sample_tokens[j[i]]), d[i, j[i]], md[i], md[i] <= radius) for i, t in enumerate(q.sample_tokens)}


def test_report_without_images(mapq):
    tmp, *_ = mapq
    rep = tmp / "rep"
    r = run("eval", tmp / "map.h5", tmp / "q.h5", "--report", rep, "--json", "-q")
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert json.load(open(rep / "eval.json")) == out
    assert set(out["conditions"]) == {"rain", "night", "clear"}   # the report's table holds every condition
    page = parse(rep / "index.html")
    pngs = assert_refs_are_local_pngs(rep, page)
    assert {"pr.png", "recall.png", "trajectory.png"} <= set(pngs) and "eval.json" in page.refs
    assert "gallery-note" in page.ids and "--images" in open(rep / "index.html").read()
    assert not (rep / "gallery").exists()

    # failures = the queries whose brute-force top-1 lies beyond 9 m, most confident first
    ref = brute_force_top1(tmp / "map.h5", tmp / "q.h5")
    wrong = sorted((t for t, v in ref.items() if not v[3]), key=lambda t: ref[t][1])
    assert len(wrong) >= 3                               # the 3 queries without a map frame near
    assert [f["query"] for f in out["failures"]] == wrong
    for f in out["failures"]:
        tok, dd, md, _ = ref[f["query"]]
        assert f["match"] == tok and f["descriptor_distance"] == pytest.approx(dd, abs=1e-5)
        assert f["metric_distance"] == pytest.approx(md) and f["correct"] is False
    assert sum(not f["has_positive"] for f in out["failures"]) == 3
    # gallery: the first failures (all of them here), then successes
    fails = [x for x in page.rows if x["class"] == "fail"]
    assert [(x["query"], x["match"]) for x in fails] == [(f["query"], f["match"]) for f in out["failures"][:12]]
    ok = [x for x in page.rows if x["class"] == "ok"]
    assert 0 < len(ok) <= 6 and all(ref[x["query"]][3] and ref[x["query"]][0] == x["match"] for x in ok)
    # metrics unchanged by --report (the extra top-25 columns do not change Recall@1/5/10)
    plain = json.loads(run("eval", tmp / "map.h5", tmp / "q.h5", "--by-condition", "--json", "-q").stdout)
    assert {k: v for k, v in out.items() if k != "failures"} == plain
    # Recall@N curve: recall.png drawn from the same hits (N = 1 reproduces R@1)
    assert out["recall"]["1"] == pytest.approx(np.mean([v[3] for v in ref.values()]))


def test_missing_images_source_is_one_line_and_writes_nothing(mapq):
    tmp, *_ = mapq
    r = run("eval", tmp / "map.h5", tmp / "q.h5", "--report", tmp / "rep", "--images", tmp / "nope")
    assert r.exit_code == 1 and "nope" in r.stderr and "Traceback" not in r.output
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp / "rep").exists()
    r = run("eval", tmp / "map.h5", tmp / "q.h5", "--report", tmp / "rep", "--images", tmp)  # neither cache nor dataroot
    assert r.exit_code == 1 and "not a sample cache" in r.stderr and not (tmp / "rep").exists()
    r = run("eval", tmp / "map.h5", tmp / "q.h5", "--images", tmp)
    assert r.exit_code == 1 and "--report" in r.stderr


def test_images_without_the_samples_leave_rows_without_pictures(mapq, encoded):
    tmp, *_ = mapq
    _, cache, _ = encoded
    r = run("eval", tmp / "map.h5", tmp / "q.h5", "--report", tmp / "rep", "--images", cache, "-q")
    assert r.exit_code == 0, r.output
    page = parse(tmp / "rep" / "index.html")
    assert not any(x.startswith("gallery/") for x in assert_refs_are_local_pngs(tmp / "rep", page))
    assert "gallery-note" in page.ids and "not in" in open(tmp / "rep" / "index.html").read()


@pytest.mark.parametrize("source", ["cache", "dataroot"])
def test_report_gallery_pictures_from_cache_and_dataroot(encoded, tmp_path, source):
    root, cache, ckpt = encoded
    for s in ("database", "test"):
        assert run("build-db", cache, "--set", s, "--checkpoint", ckpt, "-o", tmp_path / f"{s}.h5", "-q").exit_code == 0
    rep = tmp_path / "rep"
    r = run("eval", tmp_path / "database.h5", tmp_path / "test.h5", "--report", rep, "--images",
            cache if source == "cache" else root, "--json", "-q")
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    page = parse(rep / "index.html")
    pngs = assert_refs_are_local_pngs(rep, page)
    n_q = len(load(tmp_path / "test.h5"))
    assert len(page.rows) == min(len(out["failures"]), 12) + min(n_q - len(out["failures"]), 6)
    assert sorted(x for x in pngs if x.startswith("gallery/")) == [f"gallery/{i:02d}.png" for i in range(len(page.rows))]
    assert "gallery-note" not in page.ids
    # yaw signatures present: every shown row has a heading
    assert all(f["heading_deg"] is not None for f in out["failures"])
    ref = brute_force_top1(tmp_path / "database.h5", tmp_path / "test.h5")
    assert [f["query"] for f in out["failures"]] == sorted((t for t, v in ref.items() if not v[3]), key=lambda t: ref[t][1])


def _files(folder) -> dict:
    return {os.path.relpath(os.path.join(d, n), folder): open(os.path.join(d, n), "rb").read()
            for d, _, names in os.walk(folder) for n in names}


def test_a_failed_report_leaves_the_earlier_one_whole(encoded, tmp_path, monkeypatch):
    """A second `--report DIR` that fails midway (here: drawing the trajectory) or has a damaged
    --images dataroot (found before any work) leaves DIR's earlier report as it was, with no
    staging folder, instead of new curves beside an old index.html."""
    import shutil

    from crplace_cli import viz
    from crplace_cli.errors import CRPlaceError

    root, cache, ckpt = encoded
    for s in ("database", "test"):
        assert run("build-db", cache, "--set", s, "--checkpoint", ckpt, "-o", tmp_path / f"{s}.h5", "-q").exit_code == 0
    rep = tmp_path / "rep"
    args = ("eval", tmp_path / "database.h5", tmp_path / "test.h5", "--report", rep, "-q")
    assert run(*args, "--images", cache).exit_code == 0
    before = _files(rep)
    assert "index.html" in before and any(k.startswith("gallery") for k in before)

    def broken(*a, **k):
        raise CRPlaceError("disk trouble")

    monkeypatch.setattr(viz, "plot_trajectory", broken)
    r = run(*args, "--images", cache)
    assert r.exit_code == 1 and "disk trouble" in r.stderr
    assert _files(rep) == before and sorted(os.listdir(rep)) == sorted({k.split(os.sep)[0] for k in before})
    monkeypatch.undo()
    # a damaged --images dataroot is found before any work
    bad_root = tmp_path / "nus"
    shutil.copytree(root, bad_root)
    os.remove(bad_root / "v1.0-mini" / "calibrated_sensor.json")
    import crplace_cli.cmd_db as cmd_db

    def no_work(*a, **k):
        raise AssertionError("evaluated before checking --images")

    monkeypatch.setattr(cmd_db, "evaluate_files", no_work)
    r = run(*args, "--images", bad_root)
    assert r.exit_code == 1 and "calibrated_sensor.json" in r.stderr and "evaluated before" not in r.output
    assert _files(rep) == before
    monkeypatch.undo()
    # a move that fails while the files are swapped (a plain file named gallery where the new
    # pictures go): everything put back, the error names it
    gallery = {k: v for k, v in before.items() if k.startswith("gallery")}
    shutil.rmtree(rep / "gallery")
    (rep / "gallery").write_text("not a folder")
    r = run(*args, "--images", cache)
    assert r.exit_code == 1 and "gallery: cannot replace the report's file" in r.stderr, r.output
    assert _files(rep) == dict({k: v for k, v in before.items() if k not in gallery}, gallery=b"not a folder")
    os.remove(rep / "gallery")
    # a report without pictures replaces the old pictures; a user's own files and a killed run's
    # staging folder: the first kept, the second removed
    (rep / "gallery").mkdir()
    (rep / "gallery" / "00.png").write_bytes(b"old picture")
    (rep / "gallery" / "my-notes.txt").write_text("mine")
    (rep / "notes.txt").write_text("mine too")
    dead = rep / ".partial-999999999"
    dead.mkdir()
    assert run(*args).exit_code == 0
    assert _files(rep).keys() == {"pr.png", "recall.png", "trajectory.png", "eval.json", "index.html",
                                  os.path.join("gallery", "my-notes.txt"), "notes.txt"}
    assert not dead.exists()
    shutil.rmtree(rep / "gallery")
    assert run(*args).exit_code == 0 and not (rep / "gallery").exists()   # no empty gallery folder
    os.remove(rep / "index.html")
    (rep / "index.html").mkdir()
    r = run(*args)
    assert r.exit_code == 1 and "index.html: is a folder; remove it or choose another --report" in r.stderr


def test_a_dataroot_without_the_gallery_samples_only_warns(mapq, encoded):
    """--images with a dataroot that lacks the matched samples: rows without pictures and a
    warning, as with a cache (it raised KeyError before)."""
    tmp, *_ = mapq
    root, _, _ = encoded
    r = run("eval", tmp / "map.h5", tmp / "q.h5", "--report", tmp / "rep", "--images", root)
    assert r.exit_code == 0, r.output
    assert "gallery samples not found" in r.stderr and "Traceback" not in r.output
    assert "gallery-note" in parse(tmp / "rep" / "index.html").ids
