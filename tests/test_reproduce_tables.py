"""benchmarks/reproduce_tables.py goal checks on crafted results (the full run is an hour of CPU)."""
import sys
from pathlib import Path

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
    assert all(g["met"] is None for g in goals.values())


def test_noise_is_two_standard_errors():
    assert abs(rt._noise(0.5, 0.5, 100) - 200 * (0.5 / 100) ** 0.5) < 1e-12
    assert rt._augment_text({}) == "none" and rt._augment_text({"yaw": True, "photometric": 0.5}) == "`yaw,photometric=0.5`"


def test_jobs_train_side_by_side_and_the_tables_reuse_them(tmp_path, capsys):
    """--jobs 2: the variants are trained and evaluated in child processes (autoplace-rcshr in the
    same unit as autoplace, which it re-ranks), then the parent renders every row from their runs
    without training or encoding anything itself."""
    import csv

    from conftest_split import SceneSpec, make_dataset
    from crplace_cli.preprocess import PreprocessConfig, preprocess

    scenes = (SceneSpec("scene-0101", "boston-seaport", 0.0, speed=6.0, n_samples=12),
              SceneSpec("scene-0102", "boston-seaport", 5.0, y=0.5, speed=6.0, n_samples=12),
              SceneSpec("scene-0103", "boston-seaport", 120.0, y=1.0, speed=6.0, n_samples=12, description="Rain"),
              SceneSpec("scene-0104", "boston-seaport", 130.0, y=-1.0, speed=6.0, n_samples=12, description="Night"))
    city, cache, work = tmp_path / "city", tmp_path / "cache", tmp_path / "work"
    make_dataset(city, scenes=scenes, lidar_points=200)
    preprocess(city, ["v1.0-mini"], cache, PreprocessConfig(sweeps=2, image_size=(64, 160)))
    rows = ["bevfusion-r", "autoplace", "autoplace-rcshr"]
    rc = rt.main(["--workdir", str(work), "--city", str(city), "--cache", str(cache), "--preset", "tiny", "--epochs", "1",
                  "--batch-size", "2", "--max-queries", "4", "--variants", ",".join(rows), "--jobs", "2", "--threads", "1",
                  "--no-baselines", "--out", str(tmp_path / "r.md"), "--curves", str(tmp_path / "c.png")])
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
