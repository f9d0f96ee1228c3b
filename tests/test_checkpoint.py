"""Checkpoints: round trip with the config embedded, clear ModelErrors for misfits and corrupt files."""
import os
import pathlib

import pytest
import torch

import models
from models.errors import ModelError

TINY = models.PRESETS["tiny"].replace(cameras=2, image_size=(32, 96))


def _eval_out(net, batch):
    with torch.no_grad():
        return net.eval()(batch)["descriptor"]


def test_round_trip_crplace(tmp_path):
    torch.manual_seed(0)
    net = models.build_model("crplace", TINY, bsf_blocks=2)
    batch = models.example_batch(TINY, batch_size=2, seed=1)
    net.train()(batch)  # move BN running statistics away from their init
    with torch.no_grad():
        net.bamg.radius.fill_(1.7)
    path = models.save_checkpoint(tmp_path / "sub" / "best.pt", net, epoch=3, where=pathlib.Path("/x/y"), hist=[{"r1": 0.5}])
    assert [p.name for p in path.parent.iterdir()] == ["best.pt"]  # no temp file left behind
    umask = os.umask(0o022)
    os.umask(umask)
    assert (path.stat().st_mode & 0o777) == 0o666 & ~umask       # as the run's other files (mkstemp makes 0600)
    loaded = models.load_checkpoint(path)
    assert loaded.config == net.config and loaded.config.bsf_blocks == 2
    assert loaded.bamg.radius.item() == pytest.approx(1.7)
    assert loaded.checkpoint_extra == {"epoch": 3, "where": "/x/y", "hist": [{"r1": 0.5}]}
    torch.testing.assert_close(_eval_out(loaded, batch), _eval_out(net, batch))


def test_load_into_given_model_and_variant_check(tmp_path):
    net = models.build_model("bevfusion-r", TINY)
    path = models.save_checkpoint(tmp_path / "r.pt", net)
    same = models.build_model("bevfusion-r", TINY)
    assert models.load_checkpoint(path, model=same, variant="bevfusion-r") is same
    with pytest.raises(ModelError, match=r"r\.pt: checkpoint is a 'bevfusion-r' model, not 'crplace'"):
        models.load_checkpoint(path, variant="crplace")
    other = models.build_model("bevfusion-r", TINY, pillar_channels=16)
    with pytest.raises(ModelError, match=r"r\.pt: checkpoint does not fit the requested model: pillar_channels=8"):
        models.load_checkpoint(path, model=other)


def test_weights_that_do_not_fit_are_a_model_error(tmp_path):
    net = models.build_model("bevfusion-r", TINY)
    path = models.save_checkpoint(tmp_path / "r.pt", net)
    state = torch.load(path, weights_only=True)
    state["state_dict"]["radar.linear.weight"] = torch.zeros(3, 3)
    torch.save(state, tmp_path / "bad.pt")
    with pytest.raises(ModelError, match=r"bad\.pt: weights do not fit a 'bevfusion-r' model"):
        models.load_checkpoint(tmp_path / "bad.pt")
    del state["state_dict"]["radar.linear.weight"]
    torch.save(state, tmp_path / "missing.pt")
    with pytest.raises(ModelError, match=r"missing\.pt: weights do not fit"):
        models.load_checkpoint(tmp_path / "missing.pt")
    state["config"]["no_such_field"] = 1
    torch.save(state, tmp_path / "cfg.pt")
    with pytest.raises(ModelError, match=r"cfg\.pt: bad embedded model config"):
        models.load_checkpoint(tmp_path / "cfg.pt")


def test_corrupt_and_foreign_files(tmp_path):
    net = models.build_model("bevfusion-r", TINY)
    good = models.save_checkpoint(tmp_path / "good.pt", net)
    data = good.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(data[: len(data) // 2])
    (tmp_path / "junk.pt").write_bytes(os.urandom(1000))
    torch.save({"weights": torch.zeros(2)}, tmp_path / "foreign.pt")
    (tmp_path / "empty.pt").write_bytes(b"")
    (tmp_path / "cfg.json").write_text('{"a": 1}')
    for name, why in (("trunc.pt", "truncated"), ("junk.pt", "not a torch file"), ("empty.pt", "empty file"),
                      ("cfg.json", "not a torch file")):
        with pytest.raises(ModelError, match=rf"{name}: not a readable crplace checkpoint \(.*{why}") as ei:
            models.load_checkpoint(tmp_path / name)
        assert "\n" not in str(ei.value) and "weights_only" not in str(ei.value)
    with pytest.raises(ModelError, match=r"foreign\.pt: not a crplace checkpoint"):
        models.load_checkpoint(tmp_path / "foreign.pt")
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        models.load_checkpoint(tmp_path / "nope.pt")


def test_failed_save_keeps_the_old_file(tmp_path, monkeypatch):
    net = models.build_model("bevfusion-r", TINY)
    path = models.save_checkpoint(tmp_path / "c.pt", net, epoch=1)

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(OSError):
        models.save_checkpoint(path, net, epoch=2)
    monkeypatch.undo()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.pt"]
    assert models.load_checkpoint(path).checkpoint_extra == {"epoch": 1}
