"""benchmarks/compare_runs.py on crafted metrics.csv files."""
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import compare_runs as cr  # noqa: E402


def _run(path: Path, rows):
    path.mkdir(parents=True)
    lines = ["epoch,loss,lr,val_r1,val_r5,val_r10,seconds,val_seconds"]
    lines += [f"{e},{loss},0.01,{r1},{r5},,1,0" for e, loss, r1, r5 in rows]
    (path / "metrics.csv").write_text("\n".join(lines) + "\n")
    return path


def test_groups_are_averaged_and_paired_run_by_run(tmp_path, capsys):
    a0 = _run(tmp_path / "a0", [(0, "", 0.2, 0.4), (1, 0.5, "", ""), (2, 0.4, 0.3, 0.5)])
    a1 = _run(tmp_path / "a1", [(1, 0.5, "", ""), (2, 0.4, 0.5, 0.7)])
    b0 = _run(tmp_path / "b0", [(1, 0.6, "", ""), (2, 0.5, 0.4, 0.6)])
    b1 = _run(tmp_path / "b1", [(1, 0.6, "", ""), (2, 0.5, 0.5, 0.8)])
    assert cr.main([f"a={a0},{a1}", f"b={b0},{b1}"]) == 0
    out = capsys.readouterr().out
    # epoch 0 only in a0: the group's mean covers epoch 2, the one both runs validated
    assert "a mean           e2 0.400/0.600" in out
    assert "b - a, val R@1 points by epoch (run by run): e2 +10.0 +0.0; mean +5.0, 1 of 2 ahead, 1 level" in out
    res = cr.compare({"a": [cr.read_run(a0), cr.read_run(a1)], "b": [cr.read_run(b0), cr.read_run(b1)]})
    assert res["groups"]["b"][2]["r5"] == pytest.approx(0.7)
    assert res["paired"]["b"]["by_epoch"][2] == pytest.approx([0.1, 0.0])


def test_a_directory_without_metrics_is_refused(tmp_path):
    with pytest.raises(SystemExit, match="no metrics.csv"):
        cr.main([f"a={tmp_path}"])
    with pytest.raises(SystemExit, match="expected NAME=RUN"):
        cr.main([str(tmp_path)])
