"""`crplace demo` orchestration on the tiny synthetic city (the real demo is the README's first command)."""
from __future__ import annotations

import json

from crplace_cli.demo import DemoConfig, run_demo


def test_demo_runs_every_step_then_reuses_them(tmp_path):
    cfg = DemoConfig(workdir=str(tmp_path / "w"), synth_preset="tiny", preset="tiny", epochs=1, max_queries=8)
    logs = []
    res = run_demo(cfg, log=logs.append)
    p = res["paths"]
    for k in ("map", "queries", "checkpoint", "eval", "pr_png", "pr_csv", "query_results"):
        assert (tmp_path / "w").joinpath(p[k].split("/w/", 1)[1]).exists(), k
    ev = json.loads(open(p["eval"]).read())
    assert set(ev) == {"queries", "no_positive", "recall", "max_f1", "ap", "ap_standard", "conditions"}
    assert set(ev["conditions"]) == {"rain", "night", "clear"}
    n_cond = {c: ev["conditions"][c]["queries"] for c in ("rain", "night", "clear")}
    assert n_cond["clear"] <= ev["queries"] and n_cond["clear"] + n_cond["rain"] >= ev["queries"] - n_cond["night"]
    # the non-learned camera baseline on the same test queries, for the comparison the demo prints
    cam = res["baseline"]["camera"]
    assert set(cam) == {"all", "clear", "rain", "night"}
    assert all(v is None or 0.0 <= v <= 1.0 for v in cam.values())
    # eval.json against a brute-force evaluation of the files it names (exact L2, d <= 9 m)
    import numpy as np

    from db.store import load

    m, q = load(p["map"]), load(p["queries"])
    dd = np.linalg.norm(q.descriptors[:, None, :].astype(np.float64) - m.descriptors[None], axis=-1)
    ranked = np.argsort(dd, axis=1, kind="stable")
    metric = np.linalg.norm(q.xy[:, None, :] - m.xy[ranked], axis=-1)
    assert ev["queries"] == len(q)
    assert ev["no_positive"] == int((np.linalg.norm(q.xy[:, None] - m.xy[None], axis=-1) > 9).all(axis=1).sum())
    for n in (1, 5, 10):
        assert abs(ev["recall"][str(n)] - (metric[:, :n] <= 9).any(axis=1).mean()) < 1e-9

    # peak memory after each timed step: never falls, a torch process holds > 100 MB, and no
    # figure exceeds this process's peak now
    import resource

    peaks = [res["peak_rss_mb"][k]["process"] for k in res["seconds"]]
    assert set(res["peak_rss_mb"]) == set(res["seconds"]) and peaks == sorted(peaks)
    assert 100 < peaks[0] and peaks[-1] <= resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 + 1

    # crplace reads radar: both files hold the BEV maps and the test queries are also scored after
    # the bev-align re-ranking, which re-sorts the brute-force top-5 by db/rerank.py's score
    from db.rerank import BEV_ALIGN_K, BEV_ALIGN_SHIFT, rerank_bev

    mb, qb = load(p["map"], bev=True), load(p["queries"], bev=True)
    k = min(BEV_ALIGN_K, len(mb))
    _, idx = rerank_bev(qb.bev_maps, mb.bev_maps, np.take_along_axis(dd, ranked[:, :k], 1), ranked[:, :k], k, BEV_ALIGN_SHIFT)
    r1 = (np.linalg.norm(q.xy - m.xy[idx[:, 0]], axis=1) <= 9).mean()
    assert (idx[:, 0] != ranked[:, 0]).any()     # the re-ranking moved something: a real check of it
    assert json.loads(open(p["eval_rerank"]).read()) == res["eval_rerank"]
    assert abs(res["eval_rerank"]["recall"]["1"] - r1) < 1e-9 and set(res["eval_rerank"]["conditions"]) == {"rain", "night", "clear"}

    n_map = len(load(p["map"], descriptors=False, yaw=False))
    assert res["queries"] and all(len(q["matches"]) == min(5, n_map) for q in res["queries"])

    logs.clear()
    again = run_demo(cfg, log=logs.append)
    reused = [l for l in logs if "up to date" in l]
    assert len(reused) == 6, logs                 # synth, preprocess, train, build-db, queries, baseline
    assert again["eval"] == res["eval"] and again["eval_rerank"] == res["eval_rerank"]

    # a demo whose model reads other images refuses the cache it left, naming the way out
    import pytest

    from crplace_cli.errors import CRPlaceError

    other = DemoConfig(**{**cfg.__dict__, "overrides": {"image_fit": "full"}})
    with pytest.raises(CRPlaceError, match=r"cache: made for 64x160 images \(crop fit\).*\(full fit\); delete .*--workdir"):
        run_demo(other, log=logs.append)


def test_baseline_comparison_table_shows_both_rows(capsys):
    from crplace_cli.cmd_train import print_baseline_comparison

    ev = {"recall": {"1": 0.5}, "conditions": {"clear": {"recall": {"1": 0.75}}, "rain": {"recall": {"1": 0.25}}}}
    print_baseline_comparison(ev, {"camera": {"all": 0.4, "clear": 0.6, "rain": 0.125, "night": None}}, "crplace")
    out = capsys.readouterr().out
    assert "crplace (trained)" in out and "thumbnail" in out
    assert "50.0" in out and "75.0" in out and "25.0" in out and "40.0" in out and "12.5" in out
    assert "bev-align" not in out
    rr = {"recall": {"1": 0.625}, "conditions": {"clear": {"recall": {"1": 0.875}}, "rain": {"recall": {"1": 0.375}}}}
    print_baseline_comparison(ev, {"camera": {"all": 0.4, "clear": 0.6, "rain": 0.125, "night": None}}, "crplace", rr)
    line = next(ln for ln in capsys.readouterr().out.splitlines() if "bev-align" in ln)
    assert "62.5" in line and "87.5" in line and "37.5" in line


def test_demo_does_not_validate_unless_asked():
    from crplace_cli.demo import train_config

    assert train_config(DemoConfig()).val_every == 0                       # default: best.pt = last epoch
    assert train_config(DemoConfig(epochs=7)).val_every == 0
    assert train_config(DemoConfig(epochs=6, val_every=2)).val_every == 2  # an explicit choice is kept


def test_demo_freezes_the_image_backbone_of_camera_models_only():
    import models
    from crplace_cli.demo import model_overrides, train_config

    assert train_config(DemoConfig()).overrides == {"backbone_frozen": True}
    for variant in ("crplace", "bevfusion-c", "netvlad-front", "vdisco"):   # an image backbone
        net = models.build_model(variant, preset="tiny", **model_overrides(DemoConfig(model=variant)))
        assert net.config.backbone_frozen
    for variant in ("bevfusion-r", "autoplace"):                              # none: nothing to freeze
        assert model_overrides(DemoConfig(model=variant)) == {}
        models.build_model(variant, preset="tiny", **model_overrides(DemoConfig(model=variant)))
    assert train_config(DemoConfig(backbone_frozen=False)).overrides == {}
    assert model_overrides(DemoConfig(overrides={"backbone_frozen": False})) == {"backbone_frozen": False}


def test_demo_command_passes_its_options_to_the_demo(monkeypatch):
    """The click command itself (the orchestration is stubbed): every option it declares reaches
    its function and the DemoConfig; a stray option shared with `crplace train` breaks this."""
    from click.testing import CliRunner

    import crplace_cli.demo as D
    from crplace_cli.cli import cli

    seen = {}

    def fake_run_demo(cfg, progress=None, log=None):
        seen["cfg"] = cfg
        return {"stub": True}

    monkeypatch.setattr(D, "run_demo", fake_run_demo)
    r = CliRunner().invoke(cli, ["demo", "--workdir", "w", "--epochs", "2", "--model", "bevfusion-r", "--seed", "3",
                                 "--device", "cpu", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output.strip().splitlines()[-1]) == {"stub": True}
    c = seen["cfg"]
    assert (c.workdir, c.epochs, c.model, c.seed, c.device) == ("w", 2, "bevfusion-r", 3, "cpu")


def test_demo_keeps_a_city_folder_that_is_not_its_own(tmp_path):
    """WORKDIR/city without the demo's v1.0-mini tables is not an interrupted demo's (synth writes
    a city whole or not at all): it was replaced (generate(overwrite=True)); now kept, one line."""
    import pytest

    from crplace_cli.errors import CRPlaceError

    city = tmp_path / "w" / "city"
    (city / "v1.0-trainval").mkdir(parents=True)
    (city / "v1.0-trainval" / "scene.json").write_text("[]")
    cfg = DemoConfig(workdir=str(tmp_path / "w"), synth_preset="tiny", preset="tiny", epochs=1, max_queries=8)
    with pytest.raises(CRPlaceError, match="holds no v1.0-mini city of the demo"):
        run_demo(cfg, log=lambda m: None)
    assert (city / "v1.0-trainval" / "scene.json").read_text() == "[]"
