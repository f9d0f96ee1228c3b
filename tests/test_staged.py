"""Staged training: `crplace train --init PART=CKPT --freeze PART` (crplace_cli/train.py start_from)."""
from __future__ import annotations

import json

import pytest
import torch
from click.testing import CliRunner

import models
from crplace_cli.cli import cli
from crplace_cli.errors import CRPlaceError
from crplace_cli.train import train
from test_train import HW, _cfg, cache  # noqa: F401  (the tiny cache fixture)


def _saved(tmp_path, variant, seed, name, **overrides):
    """An untrained checkpoint of `variant` (weights from `seed`): a stand-in for a trained run."""
    torch.manual_seed(seed)
    m = models.build_model(variant, preset="tiny", image_size=HW, **overrides)
    path = tmp_path / f"{name}.pt"
    models.save_checkpoint(path, m, epoch=0)
    return path, m


def _state(module):
    return {k: v.clone() for k, v in module.state_dict().items()}


def _equal(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture()
def streams(tmp_path):
    cam, cam_m = _saved(tmp_path, "bevfusion-c", 11, "cam")
    rad, rad_m = _saved(tmp_path, "bevfusion-r", 12, "rad")
    return cam, _state(cam_m.camera), rad, _state(rad_m.radar)


def test_init_loads_the_parts_and_freeze_keeps_them_through_training_and_resume(cache, tmp_path, streams):  # noqa: F811
    cam, cam_w, rad, rad_w = streams
    logs = []
    staged = dict(init={"camera": str(cam), "radar": str(rad)}, freeze=["camera", "radar"])
    train(cache, tmp_path / "run", _cfg(epochs=1, **staged), log=logs.append)
    m = models.load_checkpoint(tmp_path / "run" / "last.pt")
    # weights and BatchNorm statistics of the frozen streams are the sources', bit for bit
    assert _equal(_state(m.camera), cam_w) and _equal(_state(m.radar), rad_w)
    torch.manual_seed(3)
    fresh = models.build_model("crplace", preset="tiny", image_size=HW)
    assert not _equal(_state(m.bsf), _state(fresh.bsf))      # the fusion trained
    assert not _equal(_state(fresh.camera), cam_w)          # (the seed's camera is another one)
    assert any("camera starts from" in line for line in logs), logs
    # a resume freezes them again: still the sources' after a second epoch
    train(cache, tmp_path / "run", _cfg(epochs=2, **staged), resume=True)
    m = models.load_checkpoint(tmp_path / "run" / "last.pt")
    assert _equal(_state(m.camera), cam_w) and _equal(_state(m.radar), rad_w)
    # --init without --freeze: the loaded camera is a starting point and trains on
    train(cache, tmp_path / "thaw", _cfg(epochs=1, init={"camera": str(cam)}))
    m = models.load_checkpoint(tmp_path / "thaw" / "last.pt")
    assert not _equal(_state(m.camera), cam_w)


def test_a_frozen_camera_drops_the_depth_loss(cache, tmp_path, streams, monkeypatch):  # noqa: F811
    import models.depth

    calls = []
    real = models.depth.depth_loss
    monkeypatch.setattr(models.depth, "depth_loss", lambda *a, **k: calls.append(1) or real(*a, **k))
    cam = streams[0]
    train(cache, tmp_path / "a", _cfg(epochs=1, val_every=0, init={"camera": str(cam)}))
    assert calls, "the depth loss should train an unfrozen camera"
    calls.clear()
    train(cache, tmp_path / "b", _cfg(epochs=1, val_every=0, init={"camera": str(cam)}, freeze=["camera"]))
    assert not calls


def test_the_cli_passes_init_and_freeze_and_refuses_bad_ones_in_one_line(cache, tmp_path, streams):  # noqa: F811
    cam, cam_w, rad, _ = streams
    base = ["train", str(cache), "--preset", "tiny", "--epochs", "1", "--batch-size", "2", "--negatives", "2",
            "--max-queries", "2", "--val-every", "0"]
    run = CliRunner()
    r = run.invoke(cli, base + ["-o", str(tmp_path / "ok"), "--init", f"camera={cam}", "--freeze", "camera"])
    assert r.exit_code == 0, r.output
    saved = json.loads((tmp_path / "ok" / "config.json").read_text())["train"]
    assert saved["init"] == {"camera": str(cam)} and saved["freeze"] == ["camera"]
    assert _equal(_state(models.load_checkpoint(tmp_path / "ok" / "last.pt").camera), cam_w)

    def refused(args, code, *needles):
        r = run.invoke(cli, base + ["-o", str(tmp_path / "bad")] + args)
        assert r.exit_code == code and "Traceback" not in r.output, r.output
        for n in needles:
            assert n in r.output, (n, r.output)
    refused(["--init", f"cameras={cam}"], 1, "no part 'cameras'", "camera, ")
    refused(["--freeze", "fuser"], 1, "no part 'fuser'")
    refused(["--init", f"camera={rad}"], 1, str(rad), "bevfusion-r model has no part 'camera'")
    refused(["--init", str(cam)], 2, "expected PART=CHECKPOINT")
    refused(["--init", f"camera={cam}", "--init", f"camera={rad}"], 2, "camera given twice")
    refused(["--init", f"camera={tmp_path / 'missing.pt'}"], 1, "missing.pt")
    wide, _ = _saved(tmp_path, "bevfusion-c", 11, "wide", context_channels=12)
    refused(["--init", f"camera={wide}"], 1, str(wide), "does not fit this model's")
    everything = [a for p in ("camera", "radar", "bamg", "bsf", "head") for a in ("--freeze", p)]
    refused(everything, 1, "leaves nothing of crplace to train")
    # the output run may not be its own starting point
    refused(["--init", f"camera={tmp_path / 'bad' / 'best.pt'}"], 1, "best.pt")


def test_options_that_differ_between_the_runs_are_logged(cache, tmp_path):  # noqa: F811
    other, _ = _saved(tmp_path, "bevfusion-c", 11, "mean", camera_pool="mean")
    logs = []
    train(cache, tmp_path / "r", _cfg(epochs=1, val_every=0, init={"camera": str(other)}), log=logs.append)
    line = next(m for m in logs if "camera starts from" in m)
    assert "warning" in line and "camera_pool='mean' (here 'sum')" in line and "only the options camera uses" in line, line
    with pytest.raises(CRPlaceError, match="no part"):
        train(cache, tmp_path / "r2", _cfg(epochs=1, freeze=["nothing"]))
