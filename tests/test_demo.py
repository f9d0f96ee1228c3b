"""`crplace demo` orchestration on the tiny synthetic city (the real demo is the README's first command)."""
from __future__ import annotations

import json

from click.testing import CliRunner

from crplace_cli.cli import cli
from crplace_cli.demo import DemoConfig, run_demo


def test_demo_runs_every_step_then_reuses_them(tmp_path):
    cfg = DemoConfig(workdir=str(tmp_path / "w"), synth_preset="tiny", preset="tiny", epochs=1, max_queries=8)
    logs = []
    res = run_demo(cfg, log=logs.append)
    p = res["paths"]
    for k in ("map", "queries", "checkpoint", "eval", "pr_png", "pr_csv", "query_results"):
        assert (tmp_path / "w").joinpath(p[k].split("/w/", 1)[1]).exists(), k
    ev = json.loads(open(p["eval"]).read())
    assert set(ev) == {"queries", "no_positive", "recall", "max_f1", "ap", "conditions"}
    assert set(ev["conditions"]) == {"rain", "night"}
    # eval.json is exactly what `crplace eval --json` prints for the same files
    r = CliRunner().invoke(cli, ["eval", p["map"], p["queries"], "--by-condition", "--json", "-q"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output.strip().splitlines()[-1]) == ev
    from db.store import load

    n_map = len(load(p["map"], descriptors=False, yaw=False))
    assert res["queries"] and all(len(q["matches"]) == min(5, n_map) for q in res["queries"])

    logs.clear()
    again = run_demo(cfg, log=logs.append)
    reused = [l for l in logs if "up to date" in l]
    assert len(reused) == 5, logs                 # synth, preprocess, train, build-db, queries
    assert again["eval"] == res["eval"]
