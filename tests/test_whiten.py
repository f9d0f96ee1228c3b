"""`crplace whiten`: the descriptor's PCA-whitening fitted on training samples, carried by the checkpoint."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner

import models
from crplace_cli.cache import SampleCache
from crplace_cli.cli import cli
from crplace_cli.train import encode_tokens
from test_train import HW, cache  # noqa: F401  (the tiny cache fixture)


@pytest.fixture()
def checkpoint(tmp_path):
    torch.manual_seed(0)
    path = tmp_path / "m.pt"
    models.save_checkpoint(path, models.build_model("crplace", preset="tiny", image_size=HW), epoch=3, val={"val_r1": 0.5})
    return path


def test_the_whitened_checkpoint_encodes_as_numpy_whitening_of_the_raw_descriptors(cache, tmp_path, checkpoint):  # noqa: F811
    out = tmp_path / "w.pt"
    r = CliRunner().invoke(cli, ["whiten", str(checkpoint), str(cache), "-o", str(out), "--dims", "5", "--shrink", "0.5", "--json"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    raw_m, white_m = models.load_checkpoint(checkpoint), models.load_checkpoint(out)
    with SampleCache(cache) as c:
        fit = c.tokens("train") + c.tokens("database")
        assert summary["samples"] == {str(cache): len(fit)} and summary["dims"] == 5
        x = encode_tokens(raw_m, c, fit, torch.device("cpu")).astype(np.float64)
        q_tok = c.tokens("test")
        assert len(q_tok) > 0 and len(fit) > 6
        raw_q = encode_tokens(raw_m, c, q_tok, torch.device("cpu")).astype(np.float64)
        white_q = encode_tokens(white_m, c, q_tok, torch.device("cpu"))
    mu = x.mean(0)
    _, s, vt = np.linalg.svd(x - mu, full_matrices=False)
    var = s[:5] ** 2 / len(x)
    want = (raw_q - mu) @ (vt[:5].T / np.sqrt(var + 0.5 * var.mean()))
    want /= np.linalg.norm(want, axis=1, keepdims=True)
    assert white_q.shape == (len(q_tok), 5) and white_m.descriptor_dim == 5 and white_m.config.whiten_dims == 5
    assert np.allclose(np.abs(white_q), np.abs(want), atol=1e-4)        # each direction up to its sign
    assert summary["first_direction_variance_share"] == pytest.approx(s[0] ** 2 / (s ** 2).sum(), abs=1e-3)
    # everything but the whitening is the source's; the source's record travels with it
    a, b = raw_m.state_dict(), white_m.state_dict()
    assert set(b) - set(a) == {"whitening.mean", "whitening.proj"} and all(torch.equal(a[k], b[k]) for k in a)
    assert white_m.checkpoint_extra["epoch"] == 3 and white_m.checkpoint_extra["whitening"]["dims"] == 5


def test_build_db_and_eval_read_the_whitened_checkpoint(cache, tmp_path, checkpoint):  # noqa: F811
    out = tmp_path / "w.pt"
    run = CliRunner()
    assert run.invoke(cli, ["whiten", str(checkpoint), str(cache), "-o", str(out), "--dims", "4"]).exit_code == 0
    for s in ("database", "test"):
        r = run.invoke(cli, ["build-db", str(cache), "--set", s, "--checkpoint", str(out), "-o", str(tmp_path / f"{s}.h5")])
        assert r.exit_code == 0, r.output
    import h5py

    with h5py.File(tmp_path / "database.h5") as f:
        d = f["descriptors"][()]
    assert d.shape[1] == 4 and np.allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)
    r = run.invoke(cli, ["eval", str(tmp_path / "database.h5"), str(tmp_path / "test.h5"), "--json"])
    assert r.exit_code == 0, r.output


def test_bad_whiten_input_is_a_one_line_error_and_writes_nothing(cache, tmp_path, checkpoint):  # noqa: F811
    run = CliRunner()
    out = tmp_path / "w.pt"

    def refused(args, *needles):
        r = run.invoke(cli, ["whiten", *args])
        assert r.exit_code != 0 and "Traceback" not in r.output, r.output
        for n in needles:
            assert n in r.output, (n, r.output)
        assert not out.exists()
    refused([str(tmp_path / "nope.pt"), str(cache), "-o", str(out)], "nope.pt")
    refused([str(checkpoint), str(tmp_path / "nocache"), "-o", str(out)], "nocache")
    refused([str(checkpoint), str(cache), "-o", str(checkpoint)], str(checkpoint))          # would replace its input
    refused([str(checkpoint), str(cache), "-o", str(out), "--dims", "0"], "--dims")
    assert run.invoke(cli, ["whiten", str(checkpoint), str(cache), "-o", str(out), "--dims", "4"]).exit_code == 0
    again = tmp_path / "ww.pt"
    r = run.invoke(cli, ["whiten", str(out), str(cache), "-o", str(again)])
    assert r.exit_code == 1 and "already whitened" in r.output and not again.exists()
    r = run.invoke(cli, ["train", str(cache), "-o", str(tmp_path / "run"), "--preset", "tiny", "--set", "whiten_dims=4"])
    assert r.exit_code == 1 and "fitted after training by `crplace whiten`" in r.output and not (tmp_path / "run").exists()
    with pytest.raises(models.ModelError, match="exceeds"):
        models.build_model("crplace", preset="tiny", whiten_dims=10**6)
