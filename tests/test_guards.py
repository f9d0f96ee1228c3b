"""Outputs never replace inputs; complete outputs need --overwrite; a resume needs the same inputs."""
import json
import os
import shutil

import numpy as np
import pytest

from crplace_cli.guards import check_outputs, file_identity, input_files, inputs_identity
from crplace_cli.errors import CRPlaceError
from db.store import load
from test_cmd_db import _direct, _npz, encoded, run  # noqa: F401  (encoded is a fixture)


def _bytes(p):
    return open(p, "rb").read()


@pytest.fixture()
def built(tmp_path):
    _npz(tmp_path / "s.npz", n=50)
    r = run("build-db", "--from-npz", tmp_path / "s.npz", "-o", tmp_path / "m.h5")
    assert r.exit_code == 0, r.output
    return tmp_path


def test_every_command_refuses_an_output_that_is_an_input(built):
    t = built
    os.link(t / "s.npz", t / "hard.npz")
    os.symlink(t / "m.h5", t / "soft.h5")
    before = {p: _bytes(t / p) for p in ("s.npz", "m.h5")}
    cases = [
        ("build-db", "--from-npz", t / "s.npz", "-o", t / "s.npz"),
        ("build-db", "--from-npz", t / "s.npz", "-o", t / "hard.npz", "--overwrite"),  # same inode
        ("build-db", "--from-npz", t / "hard.npz", "-o", t / "s.npz", "--overwrite"),
        ("query", t / "m.h5", t / "m.h5", "-o", t / "m.h5"),
        ("query", t / "m.h5", t / "m.h5", "-o", t / "soft.h5"),  # a symlink to the map
        ("eval", t / "m.h5", t / "m.h5", "--pr-csv", t / "m.h5"),
        ("eval", t / "soft.h5", t / "m.h5", "--pr-curve", t / "m.h5"),
        ("merge-db", t / "m.h5", "-o", t / "soft.h5", "--overwrite"),
    ]
    for args in cases:
        r = run(*args)
        assert r.exit_code == 1, (args, r.output)
        assert "also an input" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert {p: _bytes(t / p) for p in before} == before  # nothing touched
    r = run("eval", t / "m.h5", t / "m.h5", "--pr-csv", t / "pr.csv", "--pr-curve", t / "pr.csv")
    assert r.exit_code == 1 and "two outputs" in r.stderr and not (t / "pr.csv").exists()


def test_checkpoint_and_cache_are_inputs_too(encoded, tmp_path):
    root, cache, ckpt = encoded
    before = _bytes(ckpt)
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "best.pt").write_bytes(b"weights")
    for args in (("build-db", cache, "--checkpoint", ckpt, "-o", ckpt, "--overwrite"),
                 ("build-db", cache, "--checkpoint", ckpt, "-o", cache / "samples.h5", "--overwrite"),
                 ("build-db", root, "--version", "v1.0-mini", "--checkpoint", ckpt, "-o",
                  root / "v1.0-mini" / "scene.json", "--overwrite"),
                 ("train", cache, "-o", tmp_path / "run", "--set", f"backbone_weights={tmp_path / 'run' / 'best.pt'}")):
        r = run(*args)
        assert r.exit_code == 1, (args, r.output)
        assert "also an input" in r.stderr or "replace a file of the input" in r.stderr, (args, r.output)
    assert _bytes(ckpt) == before
    assert (tmp_path / "run" / "best.pt").read_bytes() == b"weights"


def test_show_refuses_to_draw_over_its_inputs(encoded):
    """`crplace show -o` on the cache file, a dataroot table or the checkpoint would replace it by
    a PNG (it did, exit 0)."""
    from crplace_cli.cache import SampleCache

    root, cache, ckpt = encoded
    with SampleCache(cache) as c:
        tok = c.tokens("database")[0]
    victims = [cache / "samples.h5", cache / "split.json", root / "v1.0-mini" / "scene.json", ckpt]
    before = {p: _bytes(p) for p in victims}
    for args in ((cache, tok, "-o", cache / "samples.h5"), (cache, tok, "-o", cache / "split.json"),
                 (root, tok, "-o", root / "v1.0-mini" / "scene.json"),
                 (cache, tok, "-o", ckpt, "--checkpoint", ckpt)):
        r = run("show", *args)
        assert r.exit_code == 1, (args, r.output)
        assert ("also an input" in r.stderr or "replace a file of the input" in r.stderr) and \
            len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert {p: _bytes(p) for p in victims} == before


def test_preprocess_refuses_to_write_over_its_dataset(tmp_path):
    root = tmp_path / "root"
    (root / "v1.0-mini").mkdir(parents=True)
    (root / "v1.0-mini" / "scene.json").write_text("[]")
    (root / "v1.0-mini" / "split.json").write_text("[]")  # a table file named like a cache file
    r = run("preprocess", root, "--version", "v1.0-mini", "-o", root / "v1.0-mini")
    assert r.exit_code == 1 and "is also the input folder" in r.stderr, r.output      # a version folder is an input
    (root / "maps").mkdir()
    r = run("preprocess", root, "--version", "v1.0-mini", "-o", root / "maps")
    assert r.exit_code == 1 and "is also the input folder" in r.stderr, r.output      # so are the data folders
    assert (root / "v1.0-mini" / "split.json").read_text() == "[]"


def test_an_output_folder_that_is_the_input_folder_is_refused(encoded, tmp_path):
    root, cache, ckpt = encoded
    before = sorted(os.listdir(cache)), sorted(os.listdir(root))
    for args, what in (((("preprocess", root, "--version", "v1.0-mini", "-o", root)), "cache"),
                       (("preprocess", root, "--version", "v1.0-mini", "-o", os.path.join(str(root), ".")), "cache"),
                       (("train", cache, "-o", cache, "--preset", "tiny", "--epochs", "1"), "run"),
                       (("train", cache, "-o", tmp_path / "x", "--extra-anchors", tmp_path / "x"), None)):
        if what is None:                     # an extra-anchors cache is an input folder too
            (tmp_path / "x").mkdir()
            what = "run"
        r = run(*args)
        assert r.exit_code == 1, (args, r.output)
        assert "is also the input folder" in r.stderr and f"write the {what} to a folder of its own" in r.stderr, r.output
    assert (sorted(os.listdir(cache)), sorted(os.listdir(root))) == before


def test_complete_outputs_need_overwrite(built):
    t = built
    before = _bytes(t / "m.h5")
    _npz(t / "other.npz", n=60, seed=3)
    for args in (("build-db", "--from-npz", t / "other.npz", "-o", t / "m.h5"),
                 ("merge-db", t / "m.h5", "-o", t / "other.npz")):
        r = run(*args)
        assert r.exit_code == 1 and "already exists; pass --overwrite" in r.stderr, r.output
    assert _bytes(t / "m.h5") == before
    r = run("build-db", "--from-npz", t / "other.npz", "-o", t / "m.h5", "--overwrite")
    assert r.exit_code == 0, r.output
    assert len(load(t / "m.h5")) == 60


def test_check_outputs_unit(tmp_path):
    a = tmp_path / "a"
    a.write_text("x")
    check_outputs([tmp_path / "b"], [a, None])  # a new file is fine
    with pytest.raises(CRPlaceError, match="also an input"):
        check_outputs([tmp_path / "." / "a"], [a])  # same file, other spelling
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "split.json").write_text("{}")
    assert str(cache / "samples.h5") in input_files(cache)
    check_outputs([cache / "map.h5"], [cache])  # a new file beside the cache is fine


def test_file_identity_small_and_large(tmp_path, monkeypatch):
    import crplace_cli.guards as g

    p = tmp_path / "f.bin"
    p.write_bytes(b"a" * 5000)
    i1 = file_identity(p)
    assert set(i1) == {"size", "sha256"}
    p.write_bytes(b"a" * 4999 + b"b")  # same size, one byte differs
    assert file_identity(p) != i1
    monkeypatch.setattr(g, "FULL_HASH_BYTES", 1000)
    monkeypatch.setattr(g, "EDGE_BYTES", 100)
    big = file_identity(p)
    assert set(big) == {"size", "mtime_ns", "edges_sha256"}
    os.utime(p, ns=(1, 1))  # same bytes, another mtime: a large file counts as changed
    assert file_identity(p) != big
    assert inputs_identity([p]) == inputs_identity([p]) and inputs_identity([p]) != inputs_identity([])


def _interrupt_npz_build(monkeypatch, npz, out, after_batches=1):
    """Run build-db --from-npz and stop it (Ctrl-C) after `after_batches` batches."""
    from db import store

    real = store.DescriptorWriter.append
    calls = {"n": 0}

    def append(self, *a, **k):
        calls["n"] += 1
        if calls["n"] > after_batches:
            raise KeyboardInterrupt
        return real(self, *a, **k)

    monkeypatch.setattr(store.DescriptorWriter, "append", append)
    r = run("build-db", "--from-npz", npz, "-o", out)
    monkeypatch.setattr(store.DescriptorWriter, "append", real)
    assert r.exit_code == 130 and os.path.exists(str(out) + ".partial")


def test_resume_only_from_the_same_npz(tmp_path, monkeypatch):
    npz, out = tmp_path / "mix.npz", tmp_path / "mix.h5"
    _npz(npz, n=9000, seed=0)  # 3 batches of 4096
    _interrupt_npz_build(monkeypatch, npz, out)
    r = run("build-db", "--from-npz", npz, "-o", out)  # same file: resumed
    assert r.exit_code == 0 and "resuming" in r.stderr and "not resumed" not in r.stderr, r.output
    os.remove(out)
    _interrupt_npz_build(monkeypatch, npz, out)
    new = _npz(npz, n=9000, seed=7)  # regenerated under the same name
    r = run("build-db", "--from-npz", npz, "-o", out)
    assert r.exit_code == 0, r.output
    assert "not resumed" in r.stderr and "input files" in r.stderr and "resuming" not in r.stderr
    got = load(out)
    np.testing.assert_array_equal(got.descriptors, new["descriptors"])  # no stale row left


def test_resume_only_with_the_same_checkpoint_and_cache(encoded, tmp_path, monkeypatch):
    import models
    from crplace_cli import encode

    root, cache0, ckpt0 = encoded
    cache, ckpt = tmp_path / "cache", tmp_path / "best.pt"
    shutil.copytree(cache0, cache)
    shutil.copy(ckpt0, ckpt)
    real = encode.encode_batch

    def interrupt():
        calls = {"n": 0}

        def crashing(model, batch, device, *a):
            calls["n"] += 1
            if calls["n"] == 3:
                raise KeyboardInterrupt
            return real(model, batch, device, *a)

        monkeypatch.setattr(encode, "encode_batch", crashing)
        r = run("build-db", cache, "--checkpoint", ckpt, "-o", tmp_path / "map.h5", "--batch-size", 2)
        monkeypatch.setattr(encode, "encode_batch", real)
        assert r.exit_code == 130 and (tmp_path / "map.h5.partial").exists()

    # another checkpoint under the same name
    interrupt()
    import torch

    torch.manual_seed(123)
    models.save_checkpoint(ckpt, models.build_model("crplace", preset="tiny", image_size=(64, 160)))
    r = run("build-db", cache, "--checkpoint", ckpt, "-o", tmp_path / "map.h5", "--batch-size", 2)
    assert r.exit_code == 0 and "not resumed" in r.stderr and "checkpoint" in r.stderr, r.output
    m = load(tmp_path / "map.h5")
    d, _ = _direct(cache, ckpt, m.sample_tokens.tolist())
    np.testing.assert_allclose(m.descriptors, d, atol=1e-5)  # every row from the new checkpoint
    # a cache rebuilt under the same path (here: its split file rewritten)
    os.remove(tmp_path / "map.h5")
    interrupt()
    doc = json.loads((cache / "split.json").read_text())
    (cache / "split.json").write_text(json.dumps(doc, indent=1))
    r = run("build-db", cache, "--checkpoint", ckpt, "-o", tmp_path / "map.h5", "--batch-size", 2)
    assert r.exit_code == 0 and "not resumed" in r.stderr and "input files" in r.stderr, r.output
