"""benchmarks/reproduce_tables.py goal checks on crafted results (the full run is an hour of CPU)."""
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import reproduce_tables as rt  # noqa: E402


def _res(all_, clear, rain, night):
    return {"eval": {"recall": {"1": all_}, "conditions": {"rain": {"recall": {"1": rain}}, "night": {"recall": {"1": night}},
                                                      "clear": {"recall": {"1": clear}}}},
            "clear": {"recall": {"1": clear}}}


COUNTS = {"test": {"n": 200, "clear": 100, "rain": 70, "night": 30}}


def test_goals_by_hand():
    results = {"crplace": _res(0.70, 0.80, 0.78, 0.35), "bevfusion-cr": _res(0.60, 0.7, 0.6, 0.2),
               "bevfusion-c": _res(0.50, 0.65, 0.40, 0.0), "bevfusion-r": _res(0.40, 0.4, 0.4, 0.3),
               "netvlad-front": _res(0.30, 0.4, 0.2, 0.0), "crplace-no-bamg": _res(0.69, 0.8, 0.7, 0.3),
               "bamg-convfuser": _res(0.50, 0.6, 0.5, 0.2), "crplace-gem": _res(0.2, 0.2, 0.2, 0.2),
               "crplace-netvlad": _res(0.75, 0.8, 0.7, 0.3)}
    baselines = {"camera": {"all": 0.55, "clear": 0.65, "rain": 0.45, "night": 0.0},
                 "radar": {"all": 0.3, "clear": 0.3, "rain": 0.3, "night": 0.05}}
    goals = {g["goal"][:3]: g for g in rt.check_goals(results, baselines, COUNTS)}
    assert goals["1. "]["met"] is True            # +15, +15, +33 points and night 35
    assert goals["2a."]["met"] is True
    assert goals["2b."]["met"] is True
    assert "inside the noise" in goals["2b."]["detail"]  # 70 vs 69 on 200 queries
    assert goals["2c."]["met"] is False           # NetVLAD head 75 > DFT 70
    assert goals["2d."]["met"] is True            # bevfusion-c -25, crplace -2
    results["crplace"] = _res(0.70, 0.80, 0.70, 0.25)
    goals = {g["goal"][:3]: g for g in rt.check_goals(results, baselines, COUNTS)}
    assert goals["1. "]["met"] is False and goals["2d."]["met"] is False
    goals = {g["goal"][:3]: g for g in rt.check_goals({}, None, COUNTS)}
    assert all(g["met"] is None for g in goals.values()) and "1r." not in goals
    # the re-ranked row gets goal 1 on a line of its own, from its own numbers
    results["crplace-bevalign"] = _res(0.72, 0.85, 0.60, 0.40)
    goals = {g["goal"][:3]: g for g in rt.check_goals(results, baselines, COUNTS)}
    assert goals["1. "]["met"] is False and goals["1r."]["met"] is True
    assert "crplace-bevalign 85.0 vs camera baseline 65.0 = +20.0 points" in goals["1r."]["detail"]


def test_noise_is_two_standard_errors():
    assert abs(rt._noise(0.5, 0.5, 100) - 200 * (0.5 / 100) ** 0.5) < 1e-12
    assert rt._augment_text({}) == "none" and rt._augment_text({"yaw": True, "photometric": 0.5}) == "`yaw,photometric=0.5`"


def _city(tmp_path):
    """A 4-scene city (one rain, one night) and its cache at 64x160."""
    from conftest_split import SceneSpec, make_dataset
    from crplace_cli.preprocess import PreprocessConfig, preprocess

    scenes = (SceneSpec("scene-0101", "boston-seaport", 0.0, speed=6.0, n_samples=12),
              SceneSpec("scene-0102", "boston-seaport", 5.0, y=0.5, speed=6.0, n_samples=12),
              SceneSpec("scene-0103", "boston-seaport", 120.0, y=1.0, speed=6.0, n_samples=12, description="Rain"),
              SceneSpec("scene-0104", "boston-seaport", 130.0, y=-1.0, speed=6.0, n_samples=12, description="Night"))
    city, cache = tmp_path / "city", tmp_path / "cache"
    make_dataset(city, scenes=scenes, lidar_points=200)
    preprocess(city, ["v1.0-mini"], cache, PreprocessConfig(sweeps=2, image_size=(64, 160)))
    return city, cache


def test_the_bev_align_row_re_ranks_crplace_with_stored_maps(tmp_path, monkeypatch, capsys):
    """crplace-bevalign reuses crplace's run, encodes with the radar BEV maps, and re-ranks; its
    learning curve (crplace's) is drawn once."""
    import json

    import crplace_cli.viz as viz
    from db.store import describe

    drawn = []
    monkeypatch.setattr(viz, "plot_learning_curves", lambda runs, path: drawn.extend(runs))

    city, cache = _city(tmp_path)
    work = tmp_path / "work"
    rc = rt.main(["--workdir", str(work), "--city", str(city), "--cache", str(cache), "--preset", "tiny", "--epochs", "1",
                  "--batch-size", "2", "--max-queries", "4", "--variants", "crplace,crplace-bevalign", "--threads", "1",
                  "--no-baselines", "--extra-cities", "0", "--out", str(tmp_path / "r.md"), "--curves", str(tmp_path / "c.png")])
    assert rc == 0
    tables = work / "tables"
    assert not (tables / "crplace-bevalign" / "metrics.csv").exists()          # no training of its own
    assert describe(tables / "crplace-bevalign" / "map.h5")["bev_maps"] == [8, 16, 16]
    assert describe(tables / "crplace" / "map.h5")["bev_maps"] is None
    res = json.loads((tables / "crplace-bevalign" / "result.json").read_text())
    assert res["checkpoint_sha256"] == json.loads((tables / "crplace" / "result.json").read_text())["checkpoint_sha256"]
    # its all / clear R@1 are the re-ranked ones: the brute-force top-5 re-sorted by rerank_bev
    import numpy as np

    from db.rerank import BEV_ALIGN_K, BEV_ALIGN_SHIFT, rerank_bev
    from db.store import load

    m, q = load(tables / "crplace-bevalign" / "map.h5", bev=True), load(tables / "crplace-bevalign" / "queries.h5", bev=True)
    d = np.linalg.norm(q.descriptors[:, None].astype(np.float64) - m.descriptors[None], axis=-1)
    top = np.argsort(d, axis=1, kind="stable")[:, :BEV_ALIGN_K]
    _, idx = rerank_bev(q.bev_maps, m.bev_maps, np.take_along_axis(d, top, 1), top, BEV_ALIGN_K, BEV_ALIGN_SHIFT)
    hit = np.linalg.norm(q.xy - m.xy[idx[:, 0]], axis=1) <= 9
    assert (idx[:, 0] != top[:, 0]).any()        # the re-ranking moved something: a real check of it
    assert res["eval"]["recall"]["1"] == pytest.approx(hit.mean())
    rain, clear = (q.conditions & 1) > 0, q.conditions == 0
    assert rain.any() and res["eval"]["conditions"]["rain"]["recall"]["1"] == pytest.approx(hit[rain].mean())
    assert res["clear"] == res["eval"]["conditions"]["clear"]     # the re-ranked subset, not the brute-force one
    assert res["clear"]["recall"]["1"] == (pytest.approx(hit[clear].mean()) if clear.any() else None)
    assert len(res["curve"]["threshold"]) > 0
    text = (tmp_path / "r.md").read_text()
    assert "| CRPlace + bev-align re-ranking (ours, not in the paper) (C+R) |  |  |  | `crplace-bevalign` |" in text
    assert drawn == ["crplace"]
    # another re-ranking setting is evaluated again, the same one is reused
    args = ["--workdir", str(work), "--city", str(city), "--cache", str(cache), "--preset", "tiny", "--epochs", "1",
            "--batch-size", "2", "--max-queries", "4", "--variants", "crplace,crplace-bevalign", "--threads", "1",
            "--no-baselines", "--extra-cities", "0", "--out", str(tmp_path / "r2.md"), "--curves", str(tmp_path / "c2.png")]
    monkeypatch.setitem(rt.RERANK, "crplace-bevalign", ("bev-align", 3, 0))
    assert rt.main(args) == 0
    assert json.loads((tables / "crplace-bevalign" / "result.json").read_text())["rerank"] == ["bev-align", 3, 0]
    assert "[crplace-bevalign] evaluation up to date" not in capsys.readouterr().out
    assert rt.main(args) == 0
    assert "[crplace-bevalign] evaluation up to date" in capsys.readouterr().out


def test_jobs_train_side_by_side_and_the_tables_reuse_them(tmp_path, capsys):
    """--jobs 2: the variants are trained and evaluated in child processes (autoplace-rcshr in the
    same unit as autoplace, which it re-ranks), then the parent renders every row from their runs
    without training or encoding anything itself."""
    import csv

    city, cache = _city(tmp_path)
    work = tmp_path / "work"
    rows = ["bevfusion-r", "autoplace", "autoplace-rcshr"]
    rc = rt.main(["--workdir", str(work), "--city", str(city), "--cache", str(cache), "--preset", "tiny", "--epochs", "1",
                  "--batch-size", "2", "--max-queries", "4", "--variants", ",".join(rows), "--jobs", "2", "--threads", "1",
                  "--no-baselines", "--extra-cities", "0", "--out", str(tmp_path / "r.md"), "--curves", str(tmp_path / "c.png")])
    out = capsys.readouterr().out
    assert rc == 0
    logs = sorted(p.name for p in (work / "jobs").glob("*.log"))
    assert logs == ["autoplace.log", "bevfusion-r.log"]
    for unit in ("autoplace", "bevfusion-r"):
        assert f"[jobs] {unit}: done" in out
        assert "training " in (work / "jobs" / f"{unit}.log").read_text()
    for name in rows:   # the parent reused the children's runs and evaluations
        assert f"[{name}] evaluation up to date" in out
    assert "[bevfusion-r] training complete" in out and "[autoplace] training complete" in out
    text = (tmp_path / "r.md").read_text()
    with open(work / "tables" / "bevfusion-r" / "metrics.csv") as f:
        h0, h1 = list(csv.DictReader(f))   # epoch 0: the untrained network's validation; epoch 1
    assert (h0["epoch"], h0["loss"], h1["epoch"]) == ("0", "", "1")
    # an epoch's seconds include its validation (train.py); the untrained validation is counted too
    want = float(h1["seconds"]) + float(h0["val_seconds"])
    line = next(ln for ln in text.splitlines() if ln.startswith("| `bevfusion-r` |") and "train" not in ln and ln.count("|") == 11)
    assert line.split("|")[4].strip() == f"{want:.0f}"
    assert line.split("|")[8].strip() == rt._pct(float(h0["val_r1"]))
    assert "2 variant(s) at a time" in text
    assert "**Smoke run" in text and f"Only 3 of the {len(rt.VARIANTS)} variants" in text and "Partial run" not in text


def test_extra_caches_val_every_and_lr_step_reach_every_variant(tmp_path, capsys):
    """--extra-cache / --val-every / --lr-step: the run is trained with the other cache's samples
    as extra anchors, validated only every N epochs (the best epoch chosen among those) and the lr
    stepped as asked; results.md states all three."""
    import csv
    import json

    from conftest_split import SceneSpec, make_dataset
    from crplace_cli.preprocess import PreprocessConfig, preprocess

    scenes = (SceneSpec("scene-0101", "boston-seaport", 0.0, speed=6.0, n_samples=12),
              SceneSpec("scene-0102", "boston-seaport", 5.0, y=0.5, speed=6.0, n_samples=12),
              SceneSpec("scene-0103", "boston-seaport", 120.0, y=1.0, speed=6.0, n_samples=12, description="Rain"),
              SceneSpec("scene-0104", "boston-seaport", 130.0, y=-1.0, speed=6.0, n_samples=12, description="Night"))
    caches = []
    for i, version in enumerate(("v1.0-mini", "v1.0-trainval")):   # other version: other tokens
        make_dataset(tmp_path / f"city{i}", version=version, scenes=scenes, lidar_points=200, seed=i)
        preprocess(tmp_path / f"city{i}", [version], tmp_path / f"cache{i}", PreprocessConfig(sweeps=2, image_size=(64, 160)))
        caches.append(tmp_path / f"cache{i}")
    work = tmp_path / "work"
    args = ["--workdir", str(work), "--city", str(tmp_path / "city0"), "--cache", str(caches[0]), "--preset", "tiny",
            "--epochs", "3", "--batch-size", "2", "--max-queries", "4", "--variants", "bevfusion-r", "--threads", "1",
            "--no-baselines", "--out", str(tmp_path / "r.md"), "--curves", str(tmp_path / "c.png"),
            "--val-every", "2", "--lr-step", "1", "--extra-cities", "0", "--extra-cache", str(caches[1])]
    assert rt.main(args) == 0
    run = work / "tables" / "bevfusion-r"
    cfg = json.loads((run / "config.json").read_text())["train"]
    assert cfg["extra_anchors"] == [str(caches[1].resolve())] and cfg["val_every"] == 2 and cfg["lr_step"] == 1
    with open(run / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["epoch"] for r in rows] == ["0", "1", "2", "3"]
    assert rows[1]["val_r1"] == "" and rows[2]["val_r1"] != "" and rows[3]["val_r1"] != ""   # epochs 2 and 3 (the last)
    assert [float(r["lr"]) for r in rows[1:]] == pytest.approx([0.005, 0.0025, 0.00125])   # the demo's lr 0.01, halved each epoch
    text = (tmp_path / "r.md").read_text()
    assert "samples of 1 other cache(s)" in text and str(caches[1]) in text and "x0.5 every 1 epochs" in text
    assert "except the extra anchors, lr step 1, validation every 2 epochs" in text
    assert "validated every 2 epochs and after the last" in text
    best = rt.best_row(rows[1:])
    assert best["epoch"] in ("2", "3") and best["val_r1"] != ""
    # a missing extra cache is refused before anything runs
    with pytest.raises(SystemExit):
        rt.main(args[:-1] + [str(tmp_path / "nowhere")])
    assert "not a preprocess cache" in capsys.readouterr().err


def test_prepare_extra_cities_makes_each_seed_once_and_keeps_only_its_cache(tmp_path, monkeypatch):
    made = []

    def fake_prepare(city, cache, seed, workers, image_size, image_fit="crop"):
        made.append(seed)
        city.mkdir(parents=True)
        cache.mkdir(parents=True)
        (cache / "split.json").write_text("{}")
        return {}

    monkeypatch.setattr(rt, "prepare_data", fake_prepare)
    caches, _ = rt.prepare_extra_cities(tmp_path, 0, 2, 1, (64, 192))
    assert made == [1, 2] and caches == [tmp_path / "extra-cities" / "seed1" / "cache", tmp_path / "extra-cities" / "seed2" / "cache"]
    assert not (tmp_path / "extra-cities" / "seed1" / "city").exists()
    caches2, _ = rt.prepare_extra_cities(tmp_path, 0, 3, 1, (64, 192))   # complete caches are reused
    assert made == [1, 2, 3] and caches2[:2] == caches


def test_budget_freezes_image_backbones_as_the_demo_does():
    from crplace_cli.demo import DemoConfig, model_overrides

    b = rt.Budget()
    assert b.backbone_frozen == DemoConfig().backbone_frozen
    for name, (model, over) in rt.VARIANTS.items():
        cfg = rt.train_config(name, b)
        assert cfg.overrides == {**model_overrides(DemoConfig(model=model)), **over}, name   # the demo's model options
        assert cfg.overrides.get("backbone_frozen", False) == (model not in ("bevfusion-r", "autoplace")), name
        assert "backbone_frozen" not in rt.train_config(name, rt.Budget(backbone_frozen=False)).overrides


def test_goal_1_is_measured_against_the_best_of_every_non_learned_baseline():
    """The random-cnn baseline counts like the thumbnail: crplace 15 points above the thumbnail
    but below random features misses goal 1; a baselines file from before it is scored again."""
    results = {"crplace": _res(0.70, 0.80, 0.78, 0.35)}
    baselines = {"camera": {"all": 0.55, "clear": 0.65, "rain": 0.45, "night": 0.0},
                 "radar": {"all": 0.3, "clear": 0.3, "rain": 0.3, "night": 0.05},
                 "random-cnn": {"all": 0.65, "clear": 0.72, "rain": 0.6, "night": 0.0}}
    goal = next(g for g in rt.check_goals(results, baselines, COUNTS) if g["goal"].startswith("1."))
    assert goal["met"] is False and "random-cnn baseline 65.0" in goal["detail"]
    assert "random-cnn" in rt.BASELINES and rt.baseline_r1({"camera": {}}, "random-cnn", "all") is None


def test_a_baselines_file_without_random_cnn_is_scored_again(tmp_path, monkeypatch):
    import json

    import synth_difficulty

    city = tmp_path / "city"
    city.mkdir()
    old = {"city": str(city.resolve()), "camera": {"all": 0.5}, "radar": {"all": 0.3}}
    (tmp_path / "baselines.json").write_text(json.dumps(old))
    calls = []
    monkeypatch.setattr(synth_difficulty, "evaluate", lambda c, v: calls.append(c) or {w: {"all": 0.1} for w in rt.BASELINES})
    res = rt.run_baselines(city, tmp_path)
    assert calls == [city] and "random-cnn" in res
    assert rt.run_baselines(city, tmp_path) == res and calls == [city]       # complete now: reused


def test_a_run_from_before_a_new_train_setting_is_still_reused(tmp_path):
    import dataclasses
    import json

    from crplace_cli.train import TrainConfig

    cfg = TrainConfig(mining="inbatch", epochs=4)
    saved = dataclasses.asdict(cfg)
    del saved["loss"], saved["temperature"]            # a run trained before --loss existed
    (tmp_path / "config.json").write_text(json.dumps({"train": saved}))
    rt.check_run_matches(tmp_path, cfg)                # its defaults are what the run did
    with pytest.raises(SystemExit, match="loss='triplet' \\(asked 'infonce'\\)"):
        rt.check_run_matches(tmp_path, dataclasses.replace(cfg, loss="infonce"))
    saved["mining"] = "cached"
    (tmp_path / "config.json").write_text(json.dumps({"train": saved}))
    with pytest.raises(SystemExit, match="mining='cached' \\(asked 'inbatch'\\)"):
        rt.check_run_matches(tmp_path, cfg)


def test_the_whiten_row_whitens_crplaces_run_and_is_reused_until_its_setting_changes(tmp_path, monkeypatch, capsys):
    import json

    import models
    from crplace_cli.cache import SampleCache
    from db.store import describe

    city, cache = _city(tmp_path)
    work = tmp_path / "work"
    args = ["--workdir", str(work), "--city", str(city), "--cache", str(cache), "--preset", "tiny", "--epochs", "1",
            "--batch-size", "2", "--max-queries", "4", "--variants", "crplace,crplace-whiten", "--threads", "1",
            "--no-baselines", "--extra-cities", "0", "--out", str(tmp_path / "r.md"), "--curves", str(tmp_path / "c.png")]
    assert rt.main(args) == 0
    tables = work / "tables"
    assert not (tables / "crplace-whiten" / "metrics.csv").exists()           # no training of its own
    w = models.load_checkpoint(tables / "crplace-whiten" / "best-whitened.pt")
    with SampleCache(cache) as c:
        n_fit = len(c.tokens("train")) + len(c.tokens("database"))
    raw_dim = models.load_checkpoint(tables / "crplace" / "best.pt").descriptor_dim
    assert w.config.whiten_dims == min(128, n_fit - 1, raw_dim) < raw_dim
    assert describe(tables / "crplace-whiten" / "map.h5")["dim"] == w.config.whiten_dims
    res = json.loads((tables / "crplace-whiten" / "result.json").read_text())
    assert res["whiten"] == [128, 1.0] and res["dim"] == w.config.whiten_dims
    assert res["checkpoint_sha256"] == json.loads((tables / "crplace" / "result.json").read_text())["checkpoint_sha256"]
    assert "| CRPlace + PCA-whitening (ours, not in the paper) (C+R) |  |  |  | `crplace-whiten` |" in (tmp_path / "r.md").read_text()
    capsys.readouterr()
    assert rt.main(args) == 0
    assert "[crplace-whiten] evaluation up to date" in capsys.readouterr().out
    monkeypatch.setitem(rt.WHITEN, "crplace-whiten", (4, 0.0))
    assert rt.main(args) == 0
    assert "[crplace-whiten] evaluation up to date" not in capsys.readouterr().out
    assert describe(tables / "crplace-whiten" / "map.h5")["dim"] == 4


def test_seed_rows_are_named_by_their_training_seed_and_averaged():
    assert rt.split_row("crplace") == ("crplace", None) and rt.split_row("crplace-whiten@s12") == ("crplace-whiten", 12)
    assert rt.unit_of("crplace-whiten@s2") == "crplace@s2" and rt.unit_of("autoplace-rcshr") == "autoplace"
    for bad in ("crplace@sx", "crplace@s", "nope@s1", "nope"):
        with pytest.raises(ValueError):
            rt.split_row(bad)
    results = {"crplace": _res(0.50, 0.60, 0.40, 0.20), "crplace@s2": _res(0.40, 0.50, 0.30, 0.10),
               "crplace@s1": _res(0.30, 0.40, 0.20, 0.00), "bevfusion-r": _res(0.2, 0.2, 0.2, 0.2)}
    assert rt.seed_rows(results, "crplace") == ["crplace", "crplace@s1", "crplace@s2"]
    assert rt.mean_r1(results, "crplace", "rain") == pytest.approx(0.30)
    m, sd, k = rt.seed_spread(results, "crplace")
    assert (m, sd, k) == (pytest.approx(40.0), pytest.approx(10.0), 3)
    assert rt.seed_spread(results, "bevfusion-r") is None          # one seed: no spread
    baselines = {"camera": {"all": 0.35, "clear": 0.45, "rain": 0.15, "night": 0.0}}
    goals = {g["goal"][:3]: g for g in rt.check_goals(results, baselines, COUNTS)}
    # the first seed alone meets goal 1 on all / clear / rain (+15 each) but not night; the mean
    # (40 / 50 / 30 / 10) is +5 / +5 / +15: not met, and said so on its own line
    assert "mean of crplace 40.0 vs camera baseline 35.0 = +5.0 points" in goals["1m."]["detail"]
    assert goals["1m."]["met"] is False and "3 training seeds" in goals["1m."]["goal"]
    assert "crplace 50.0 vs camera baseline 35.0 = +15.0 points" in goals["1. "]["detail"]
    text = rt._seed_section({n: {**r, "history": []} for n, r in results.items()}, ["crplace"], 0, {"test": {"n": 200, "clear": 100, "rain": 70, "night": 30}})
    assert "| `crplace` mean ± sd | 3 seeds | 40.0 ± 10.0 | 50.0 ± 10.0 | 30.0 ± 10.0 | 10.0 ± 10.0 |  |" in text
    assert "| `crplace` | 1 | 30.0 | 40.0 | 20.0 | 0.0 | – |" in text and "under 28.3 points" in text


def test_seeds_train_crplace_again_with_other_seeds_side_by_side(tmp_path, capsys):
    """--seeds 2 --jobs 2: crplace's unit trained again with training seed 1 (its whitened row
    reading that run), in its own child; results.md shows both seeds and their mean; the rerun
    reuses everything."""
    import json

    city, cache = _city(tmp_path)
    work = tmp_path / "work"
    args = ["--workdir", str(work), "--city", str(city), "--cache", str(cache), "--preset", "tiny", "--epochs", "1",
            "--batch-size", "2", "--max-queries", "4", "--variants", "crplace,crplace-whiten", "--seeds", "2",
            "--jobs", "2", "--threads", "1", "--no-baselines", "--extra-cities", "0",
            "--out", str(tmp_path / "r.md"), "--curves", str(tmp_path / "c.png")]
    assert rt.main(args) == 0
    out = capsys.readouterr().out
    tables = work / "tables"
    assert sorted(p.name for p in (work / "jobs").glob("*.log")) == ["crplace.log", "crplace@s1.log"]
    cfg0 = json.loads((tables / "crplace" / "config.json").read_text())["train"]
    cfg1 = json.loads((tables / "crplace@s1" / "config.json").read_text())["train"]
    assert (cfg0["seed"], cfg1["seed"]) == (0, 1) and {**cfg0, "seed": 1} == cfg1
    assert not (tables / "crplace-whiten@s1" / "metrics.csv").exists()
    r = {n: json.loads((tables / n / "result.json").read_text()) for n in ("crplace", "crplace@s1", "crplace-whiten@s1")}
    assert r["crplace-whiten@s1"]["checkpoint_sha256"] == r["crplace@s1"]["checkpoint_sha256"] != r["crplace"]["checkpoint_sha256"]
    assert r["crplace-whiten@s1"]["whiten"] == [128, 1.0] and r["crplace@s1"]["whiten"] is None
    text = (tmp_path / "r.md").read_text()
    assert "## Training-seed spread" in text
    vals = [100 * r[n]["eval"]["recall"]["1"] for n in ("crplace", "crplace@s1")]
    m, sd = sum(vals) / 2, abs(vals[0] - vals[1]) / 2 ** 0.5
    assert f"| `crplace` mean ± sd | 2 seeds | {m:.1f} ± {sd:.1f} |" in text
    assert "| `crplace-whiten` mean ± sd | 2 seeds |" in text
    assert "the `--seeds` rows" in text
    assert "[crplace@s1] training complete" in out and "[crplace-whiten@s1] evaluation up to date" in out
    capsys.readouterr()
    assert rt.main(args) == 0
    out = capsys.readouterr().out
    assert "[crplace@s1] training complete" in out and "training crplace" not in out
    with pytest.raises(SystemExit):
        rt.main(args[:-4] + ["--seed-variants", "nope", "--out", str(tmp_path / "r.md")])
    assert "unknown variant(s) nope" in capsys.readouterr().err
