"""`crplace train`: the loss functions, mining, and short real runs on a tiny cache (resume, DDP)."""
from __future__ import annotations

import csv
import math
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from conftest_split import SceneSpec, make_dataset
from crplace_cli.cli import cli
from crplace_cli.errors import CRPlaceError
from crplace_cli.preprocess import PreprocessConfig, preprocess
from crplace_cli.train import (TrainConfig, group_batches, inbatch_infonce_loss, inbatch_triplet_loss, infonce_loss, mine_cached,
                               pairwise_within, train, triplet_loss)

HW = (64, 160)
# Two early drives (database + training queries) and two late ones (val/test), 25 m/s apart in x
# so that every query has negatives beyond 18 m.
SCENES = (
    SceneSpec("scene-0101", "boston-seaport", 0.0, speed=6.0, n_samples=14),
    SceneSpec("scene-0102", "boston-seaport", 5.0, y=0.5, speed=6.0, n_samples=14),
    SceneSpec("scene-0103", "boston-seaport", 120.0, y=1.0, speed=6.0, n_samples=14, description="Rain"),
    SceneSpec("scene-0104", "boston-seaport", 130.0, y=-1.0, speed=6.0, n_samples=14, description="Night"),
)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("nus")
    make_dataset(root, scenes=SCENES, lidar_points=200)
    out = tmp_path_factory.mktemp("cache") / "c"
    preprocess(root, ["v1.0-mini"], out, PreprocessConfig(sweeps=2, image_size=HW))
    return out


def _cfg(**kw):
    base = dict(model="crplace", preset="tiny", epochs=2, batch_size=2, negatives=2, max_queries=4, eval_batch_size=8, seed=3)
    base.update(kw)
    return TrainConfig(**base)


def test_triplet_loss_matches_the_paper_formula():
    g = torch.Generator().manual_seed(0)
    q, p, n = torch.randn(3, 5, generator=g), torch.randn(3, 5, generator=g), torch.randn(3, 4, 5, generator=g)
    ref = 0.0
    for i in range(3):
        for k in range(4):
            ref += max(float((q[i] - p[i]).norm() - (q[i] - n[i, k]).norm()) + 0.1, 0.0)
    assert float(triplet_loss(q, p, n, 0.1)) == pytest.approx(ref / 3, rel=1e-5)


def test_inbatch_loss_uses_only_geographic_negatives():
    q = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    p = torch.tensor([[0.9, 0.1], [0.1, 0.9]])
    near = torch.tensor([[0.0, 0.0], [5.0, 0.0]])          # both queries within 18 m: no negatives
    assert float(inbatch_triplet_loss(q, p, near, near, 2, 0.1, 18.0)) == 0.0
    far = torch.tensor([[0.0, 0.0], [100.0, 0.0]])
    loss = inbatch_triplet_loss(q, p, far, far, 1, 5.0, 18.0)  # huge margin: every triplet active
    # query 0's hardest negative is p1 (closest of q1, p1 in descriptor space)
    d = lambda a, b: float((a - b).norm())
    ref = ((d(q[0], p[0]) - d(q[0], p[1]) + 5.0) + (d(q[1], p[1]) - d(q[1], p[0]) + 5.0)) / 2
    assert float(loss) == pytest.approx(ref, rel=1e-5)


def test_infonce_loss_matches_its_formula():
    g = torch.Generator().manual_seed(1)
    unit = lambda x: torch.nn.functional.normalize(x, dim=-1)
    q, p, n = unit(torch.randn(3, 5, generator=g)), unit(torch.randn(3, 5, generator=g)), unit(torch.randn(3, 4, 5, generator=g))
    t, ref = 0.07, 0.0
    for i in range(3):
        e = [math.exp(float(q[i] @ p[i]) / t)] + [math.exp(float(q[i] @ n[i, k]) / t) for k in range(4)]
        ref += -math.log(e[0] / sum(e))
    assert float(infonce_loss(q, p, n, t)) == pytest.approx(ref / 3, rel=1e-5)
    valid = torch.tensor([[True, False, True, True]] * 3)      # a masked negative does not count
    ref = sum(-math.log(math.exp(float(q[i] @ p[i]) / t) / (math.exp(float(q[i] @ p[i]) / t)
                        + sum(math.exp(float(q[i] @ n[i, k]) / t) for k in (0, 2, 3)))) for i in range(3)) / 3
    assert float(infonce_loss(q, p, n, t, valid)) == pytest.approx(ref, rel=1e-5)
    # the gradient pulls the query towards its positive and away from the negatives
    qq = q.clone().requires_grad_(True)
    infonce_loss(qq, p, n, t).backward()
    assert float(((-qq.grad) * (p - n.mean(1))).sum()) > 0


def test_inbatch_infonce_uses_only_geographic_negatives():
    q = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.6, 0.8]])
    p = torch.tensor([[0.8, 0.6], [0.6, 0.8], [0.0, 1.0]])
    xy = torch.tensor([[0.0, 0.0], [100.0, 0.0], [105.0, 0.0]])  # queries 1 and 2 are within 18 m of each other
    loss = inbatch_infonce_loss(q, p, xy, xy, 0.1, 18.0)
    negs = {0: [1, 2, 4, 5], 1: [0, 3], 2: [0, 3]}                 # indices into [q0 q1 q2 p0 p1 p2]
    allv = torch.cat([q, p])
    ref = 0.0
    for i, js in negs.items():
        pos = math.exp(float(q[i] @ p[i]) / 0.1)
        ref += -math.log(pos / (pos + sum(math.exp(float(q[i] @ allv[j]) / 0.1) for j in js)))
    assert float(loss) == pytest.approx(ref / 3, rel=1e-5)


def test_mining_picks_closest_positive_and_hardest_negatives():
    db = np.array([[0.0, 0], [1, 0], [0, 1], [5, 5], [0.2, 0.1]], np.float32)
    q = np.array([[0.1, 0.1]], np.float32)
    pos, neg = mine_cached(q, db, [np.array([1, 4])], [np.array([1, 4])], 2, 100, np.random.default_rng(0))
    assert pos[0] == 4
    assert list(neg[0]) == [0, 2]


def test_pairwise_within_is_inclusive():
    a = np.array([[0.0, 0.0]])
    b = np.array([[9.0, 0.0], [9.0001, 0.0], [-3.0, 4.0]])
    assert list(pairwise_within(a, b, 9.0)[0]) == [0, 2]


def _weights(path):
    import models

    return {k: v.clone() for k, v in models.load_checkpoint(path).state_dict().items()}


def test_train_writes_run_and_resume_equals_uninterrupted(cache, tmp_path):
    full = tmp_path / "full"
    res = train(cache, full, _cfg())
    for f in ("config.json", "last.pt", "best.pt", "metrics.csv"):
        assert (full / f).exists(), f
    rows = list(csv.DictReader(open(full / "metrics.csv")))
    assert [int(r["epoch"]) for r in rows] == [1, 2]
    assert all(np.isfinite(float(r["loss"])) for r in rows)
    _assert_val_r1_by_brute_force(cache, full / "last.pt", float(rows[-1]["val_r1"]))
    assert res["best"]["epoch"] in (1, 2)
    cfgj = json.loads((full / "config.json").read_text())
    assert cfgj["train"]["margin"] == 0.1 and cfgj["model"]["variant"] == "crplace"

    part = tmp_path / "part"
    train(cache, part, _cfg(epochs=1))
    train(cache, part, _cfg(epochs=2), resume=True)
    a, b = _weights(full / "last.pt"), _weights(part / "last.pt")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    # training really changed the weights
    import models

    torch.manual_seed(3)
    init = dict(models.build_model("crplace", preset="tiny", image_size=HW).named_parameters())
    # trainable parameters (not BatchNorm buffers) moved, and not only by weight decay, which
    # would move each one parallel to itself
    def moved_by_gradient(k):
        w0, delta = init[k].detach().flatten().double(), (a[k] - init[k].detach()).flatten().double()
        return float(delta.norm()) > 0 and abs(float(torch.dot(w0, delta))) < 0.99 * float(w0.norm() * delta.norm())
    assert any(moved_by_gradient(k) for k in init)


def _assert_val_r1_by_brute_force(cache, checkpoint, val_r1):
    """val R@1 re-derived from the checkpoint: each val query's nearest database descriptor by a
    plain loop, a hit when its frame lies within 9 m."""
    import models
    from crplace_cli.cache import SampleCache
    from crplace_cli.train import encode_tokens

    c, model = SampleCache(cache), models.load_checkpoint(checkpoint)
    db, val = c.tokens("database"), c.tokens("val")
    db_d, val_d = encode_tokens(model, c, db, torch.device("cpu")), encode_tokens(model, c, val, torch.device("cpu"))
    db_xy, val_xy = c.meta(db)["xy"], c.meta(val)["xy"]
    hits = 0
    for i in range(len(val)):
        j = min(range(len(db)), key=lambda j: float(np.sum((val_d[i] - db_d[j]) ** 2)))
        hits += float(np.hypot(*(val_xy[i] - db_xy[j]))) <= 9.0
    assert val_r1 == pytest.approx(hits / len(val))


def test_val_every_0_never_validates_and_keeps_the_last_epoch(cache, tmp_path, monkeypatch):
    import crplace_cli.train as T

    def no_validation(*a, **k):
        raise AssertionError("validated with val_every=0")

    monkeypatch.setattr(T, "validate", no_validation)
    res = train(cache, tmp_path / "r", _cfg(epochs=2, mining="inbatch", val_every=0))
    assert res["best"] == {"epoch": 2}
    rows = list(csv.DictReader(open(tmp_path / "r" / "metrics.csv")))
    assert [r["epoch"] for r in rows] == ["1", "2"] and all(r["val_r1"] == "" for r in rows)
    a, b = _weights(tmp_path / "r" / "last.pt"), _weights(tmp_path / "r" / "best.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)
    r = CliRunner().invoke(cli, ["train", str(cache), "-o", str(tmp_path / "c"), "--preset", "tiny", "--mining", "inbatch",
                                 "--epochs", "1", "--batch-size", "2", "--max-queries", "2", "--no-depth-loss", "--val-every", "0"])
    assert r.exit_code == 0, r.output
    assert "last epoch 1 (not validated)" in r.output


def test_a_cache_without_val_queries_trains_when_the_run_never_validates(cache, tmp_path):
    import shutil

    c = tmp_path / "noval"
    shutil.copytree(cache, c)
    doc = json.loads((c / "split.json").read_text())
    doc["sets"]["test"] += doc["sets"]["val"]
    doc["sets"]["val"] = []
    (c / "split.json").write_text(json.dumps(doc))
    res = train(c, tmp_path / "r", _cfg(epochs=1, mining="inbatch", val_every=0, depth_loss=False))
    assert res["best"] == {"epoch": 1}
    for kw in (dict(val_every=1), dict(val_every=0, val_initial=True)):
        with pytest.raises(CRPlaceError, match="'val' is empty"):
            train(c, tmp_path / f"v{len(kw)}", _cfg(epochs=1, mining="inbatch", depth_loss=False, **kw))


def test_cli_stream_loss_passes_its_weight_and_builds_the_stream_heads(cache, tmp_path, monkeypatch):
    import crplace_cli.gradcache as G

    weights, real = [], G.grad_cache_step
    monkeypatch.setattr(G, "grad_cache_step", lambda *a, **k: weights.append(k["stream_weight"]) or real(*a, **k))
    r = CliRunner().invoke(cli, ["train", str(cache), "-o", str(tmp_path / "s"), "--preset", "tiny", "--mining", "inbatch",
                                 "--epochs", "1", "--batch-size", "2", "--max-queries", "2", "--no-depth-loss",
                                 "--val-every", "0", "--stream-loss", "0.5"])
    assert r.exit_code == 0, r.output
    assert weights and set(weights) == {0.5}
    saved = json.load(open(tmp_path / "s" / "config.json"))
    assert saved["train"]["stream_loss"] == 0.5 and saved["model"]["stream_heads"] == "shared"
    r = CliRunner().invoke(cli, ["train", str(cache), "-o", str(tmp_path / "c"), "--preset", "tiny", "--model", "bevfusion-c",
                                 "--epochs", "1", "--stream-loss", "0.5"])
    assert r.exit_code == 1 and "--stream-loss needs a model with a camera and a radar" in r.output, r.output
    assert not (tmp_path / "c").exists()


@pytest.mark.parametrize("mining", ["inbatch", "cached"])
def test_cli_loss_infonce_trains_with_infonce_only(cache, tmp_path, monkeypatch, mining):
    import crplace_cli.train as T

    def refuse(*a, **k):
        raise AssertionError("triplet loss used with --loss infonce")

    used = []
    real = T.infonce_loss
    monkeypatch.setattr(T, "triplet_loss", refuse)
    monkeypatch.setattr(T, "inbatch_triplet_loss", refuse)
    monkeypatch.setattr(T, "infonce_loss", lambda *a, **k: used.append(k) or real(*a, **k))
    r = CliRunner().invoke(cli, ["train", str(cache), "-o", str(tmp_path / "n"), "--preset", "tiny", "--mining", mining,
                                 "--negatives", "2", "--epochs", "1", "--batch-size", "2", "--max-queries", "2",
                                 "--no-depth-loss", "--val-every", "0", "--loss", "infonce", "--temperature", "0.2"])
    assert r.exit_code == 0, r.output
    assert used
    saved = json.load(open(tmp_path / "n" / "config.json"))["train"]
    assert saved["loss"] == "infonce" and saved["temperature"] == 0.2


def test_loss_settings_are_checked_and_kept_on_resume(cache, tmp_path):
    base = ["train", str(cache), "--preset", "tiny", "--mining", "inbatch", "--epochs", "1", "--batch-size", "2",
            "--max-queries", "2", "--no-depth-loss", "--val-every", "0"]
    for opt in (["--temperature", "nan"], ["--temperature", "inf"], ["--margin", "nan"]):
        r = CliRunner().invoke(cli, base + ["-o", str(tmp_path / "bad")] + opt + ["--loss", "infonce"])
        assert r.exit_code == 1 and "must be a finite number > 0" in r.output, (opt, r.output)
    with pytest.raises(CRPlaceError, match="unknown loss 'InfoNCE'"):
        train(cache, tmp_path / "api", _cfg(mining="inbatch", loss="InfoNCE", val_every=0))
    r = CliRunner().invoke(cli, base + ["-o", str(tmp_path / "r"), "--loss", "infonce", "--temperature", "0.2"])
    assert r.exit_code == 0, r.output
    more = [a if a != "1" else "2" for a in base] + ["-o", str(tmp_path / "r"), "--resume"]
    r = CliRunner().invoke(cli, more)                       # the default (triplet) would switch the loss
    assert r.exit_code == 1 and "loss='infonce' (not 'triplet')" in r.output and "temperature=0.2" in r.output, r.output
    r = CliRunner().invoke(cli, more + ["--loss", "infonce", "--temperature", "0.2"])
    assert r.exit_code == 0, r.output


def test_cli_lr_step_and_gamma_set_the_schedule(cache, tmp_path):
    base = ["train", str(cache), "--preset", "tiny", "--mining", "inbatch", "--epochs", "2", "--batch-size", "2",
            "--max-queries", "2", "--no-depth-loss", "--val-every", "0", "--lr", "0.01"]
    r = CliRunner().invoke(cli, base + ["-o", str(tmp_path / "s"), "--lr-step", "1", "--lr-gamma", "0.1"])
    assert r.exit_code == 0, r.output
    lrs = [float(row["lr"]) for row in csv.DictReader(open(tmp_path / "s" / "metrics.csv"))]
    assert lrs == pytest.approx([1e-3, 1e-4])  # the lr after each epoch's scheduler step
    assert json.loads((tmp_path / "s" / "config.json").read_text())["train"]["lr_step"] == 1
    r = CliRunner().invoke(cli, base + ["-o", str(tmp_path / "d")])  # default: x0.5 every 5 epochs
    assert r.exit_code == 0, r.output
    assert [float(row["lr"]) for row in csv.DictReader(open(tmp_path / "d" / "metrics.csv"))] == pytest.approx([0.01, 0.01])
    r = CliRunner().invoke(cli, base + ["-o", str(tmp_path / "b"), "--lr-gamma", "0"])
    assert r.exit_code == 2 and "--lr-gamma" in r.output


def test_save_every_keeps_those_epochs_and_metrics_record_memory(cache, tmp_path):
    """--save-every 2 over 3 epochs keeps epoch2.pt (the weights after epoch 2, which last.pt then
    moves past); metrics.csv has the peak RSS per epoch (non-decreasing, in MiB: a torch process
    is > 100) and, with --in-memory, what the store holds (empty without it)."""
    base = ["train", str(cache), "--preset", "tiny", "--mining", "inbatch", "--batch-size", "2",
            "--max-queries", "2", "--no-depth-loss", "--val-every", "0"]
    r = CliRunner().invoke(cli, base + ["-o", str(tmp_path / "s"), "--epochs", "2", "--save-every", "2", "--in-memory"])
    assert r.exit_code == 0, r.output
    kept = _weights(tmp_path / "s" / "epoch2.pt")
    last = _weights(tmp_path / "s" / "last.pt")
    assert all(torch.equal(kept[k], last[k]) for k in last)
    assert not (tmp_path / "s" / "epoch1.pt").exists()
    rows = list(csv.DictReader(open(tmp_path / "s" / "metrics.csv")))
    rss = [float(row["peak_rss_mb"]) for row in rows]
    assert 100 < rss[0] <= rss[1] and all(0.1 < float(row["in_memory_mb"]) < 100 for row in rows)
    r = CliRunner().invoke(cli, base + ["-o", str(tmp_path / "s"), "--epochs", "3", "--save-every", "2", "--resume"])
    assert r.exit_code == 0, r.output
    later = _weights(tmp_path / "s" / "last.pt")
    assert any(not torch.equal(later[k], kept[k]) for k in kept)                            # epoch 3 moved on
    assert all(torch.equal(_weights(tmp_path / "s" / "epoch2.pt")[k], kept[k]) for k in kept)  # epoch2.pt kept
    assert not (tmp_path / "s" / "epoch3.pt").exists()
    rows = list(csv.DictReader(open(tmp_path / "s" / "metrics.csv")))
    assert rows[-1]["in_memory_mb"] == "" and float(rows[-1]["peak_rss_mb"]) > 100   # resumed without --in-memory


def test_val_initial_validates_the_untrained_network_first_and_never_keeps_it(cache, tmp_path, monkeypatch):
    import models

    import crplace_cli.train as T

    built, seen = {}, []
    real_build, real_validate = models.build_model, T.validate

    def build_spy(*a, **k):
        net = real_build(*a, **k)
        built.update({n: p.detach().clone() for n, p in net.named_parameters()})
        return net

    def validate_spy(model, *a, **k):
        seen.append({n: p.detach().clone() for n, p in model.named_parameters()})
        return real_validate(model, *a, **k)

    monkeypatch.setattr(models, "build_model", build_spy)
    monkeypatch.setattr(T, "validate", validate_spy)
    res = train(cache, tmp_path / "r", _cfg(epochs=1, mining="inbatch", val_initial=True))
    rows = list(csv.DictReader(open(tmp_path / "r" / "metrics.csv")))
    assert [r["epoch"] for r in rows] == ["0", "1"] and rows[0]["loss"] == "" and 0 <= float(rows[0]["val_r1"]) <= 1
    assert len(seen) == 2 and all(torch.equal(seen[0][n], built[n]) for n in built)   # the untrained weights
    assert any(not torch.equal(seen[1][n], built[n]) for n in built)                   # then the trained ones
    assert res["best"]["epoch"] == 1  # epoch 0 is never best.pt, even were its recall higher
    seen.clear()
    train(cache, tmp_path / "r", _cfg(epochs=2, mining="inbatch", val_initial=True), resume=True)
    rows = list(csv.DictReader(open(tmp_path / "r" / "metrics.csv")))
    assert [r["epoch"] for r in rows] == ["0", "1", "2"] and len(seen) == 1  # not validated again on resume


@pytest.mark.parametrize("model,camera", [("vdisco", True), ("netvlad-front", True), ("bevfusion-c", True), ("bevfusion-r", False)])
def test_augmentation_reaches_the_images_of_every_model_that_reads_them(cache, tmp_path, monkeypatch, model, camera):
    """vDiSCO (BEVFormer camera stream) and NetVLAD (front camera) read images without the LSS
    stream's has_camera flag; their training batches must still get the photometric changes."""
    import crplace_cli.train as T

    flags, real = [], T.augment_batch

    def spy(batch, aug, gen, **kw):
        flags.append(kw["has_camera"])
        return real(batch, aug, gen, **kw)

    monkeypatch.setattr(T, "augment_batch", spy)
    train(cache, tmp_path / "r", _cfg(model=model, epochs=1, mining="inbatch", max_queries=2, val_every=0,
                                      augment={"photometric": 1.0}))
    assert flags and all(f is camera for f in flags)


def test_recall_of_counts_a_query_at_the_first_rank_within_the_radius():
    from crplace_cli.train import recall_of

    db_d = np.array([[0.0, 0.0], [1.0, 0.0], [5.0, 0.0]], np.float32)
    db_xy = np.array([[0.0, 0.0], [100.0, 0.0], [3.0, 0.0]])
    q_d = np.array([[0.9, 0.0], [0.1, 0.0]], np.float32)  # nearest: db 1 (100 m off), db 0 (on the spot)
    q_xy = np.array([[0.0, 0.0], [0.0, 0.0]])
    r = recall_of(q_d, db_d, q_xy, db_xy, 9.0)
    assert r["r1"] == 0.5 and r["r5"] == 1.0 and r["r10"] == 1.0
    assert recall_of(q_d, db_d, q_xy, db_xy, 2.0)["r1"] == 0.5  # db 2 (3 m) does not count at 2 m


def test_encode_tokens_passes_each_batch_through_the_transform(cache):
    """The hook modality_ablation.py removes a modality with: blanking the images changes a fusion
    model's descriptors, an identity transform does not."""
    import models
    from crplace_cli.augment import Augment, augment_batch
    from crplace_cli.cache import SampleCache
    from crplace_cli.train import encode_tokens

    torch.manual_seed(0)
    c, model = SampleCache(cache), models.build_model("crplace", "tiny", image_size=HW)
    tok, cpu = c.tokens("val")[:4], torch.device("cpu")

    def blank(b):
        return augment_batch(b, Augment(camera_dropout=1.0), torch.Generator().manual_seed(0))

    plain = encode_tokens(model, c, tok, cpu)
    assert np.array_equal(encode_tokens(model, c, tok, cpu, transform=lambda b: b), plain)
    assert not np.allclose(encode_tokens(model, c, tok, cpu, transform=blank), plain)


def test_inbatch_mode_trains(cache, tmp_path):
    """One step of 8 queries, k = 1, margin 100, negatives beyond 1 m: the training queries lie
    more than 1 m apart (checked below from the positions), so every query of the step has a
    negative, each term is active and equals |q-p| - |q-n| + 100, within 2 of 100 for unit
    descriptors."""
    from crplace_cli.cache import SampleCache

    c = SampleCache(cache)
    xy = c.meta(c.tokens("train"))["xy"]
    d = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1))
    assert len(xy) >= 8 and (d[~np.eye(len(xy), dtype=bool)] > 1.0).all()
    res = train(cache, tmp_path / "ib", _cfg(mining="inbatch", epochs=1, batch_size=8, max_queries=8, negatives=1,
                                             margin=100.0, neg_radius=1.0, depth_loss=False))
    assert abs(res["history"][0]["loss"] - 100.0) <= 2.0


def test_group_batches_puts_lookalike_far_places_together():
    """Four clusters of 8 look-alike descriptors, the rows 40 m apart on a grid, shuffled: each
    batch of 8 is one cluster. Two rows of a cluster 5 m apart never share a batch; NaN rows come
    last; every row appears once."""
    rng = np.random.default_rng(0)
    centres = np.eye(4, 16) * 10
    desc = np.concatenate([c + 0.1 * rng.normal(size=(8, 16)) for c in centres])
    xy = np.stack(np.meshgrid(np.arange(8) * 40.0, np.arange(4) * 40.0), -1).reshape(-1, 2)
    perm = rng.permutation(32)
    order = group_batches(desc[perm], xy[perm], 8, 18.0, np.random.default_rng(1))
    assert sorted(order.tolist()) == list(range(32))
    for b in range(4):
        assert len({int(perm[i]) // 8 for i in order[b * 8:(b + 1) * 8]}) == 1
    near = xy.copy()
    near[1] = near[0] + [5.0, 0.0]                   # rows 0 and 1 (cluster 0) now 5 m apart
    desc_nan = np.concatenate([desc, np.full((3, 16), np.nan)])
    order = group_batches(desc_nan, np.concatenate([near, np.zeros((3, 2))]), 8, 18.0, np.random.default_rng(2))
    assert sorted(order.tolist()) == list(range(35)) and set(order[-3:].tolist()) == {32, 33, 34}
    batch_of = {int(r): i // 8 for i, r in enumerate(order)}
    assert batch_of[0] != batch_of[1]


def test_grouped_mining_trains_and_resume_equals_uninterrupted(cache, tmp_path):
    """Grouped batches come from the last validation's database descriptors; last.pt keeps them,
    so a run resumed after epoch 1 trains epoch 2 on the same batches as an uninterrupted run."""
    from models.checkpoint import read_checkpoint

    from crplace_cli.cache import SampleCache

    cfg = dict(mining="grouped", batch_size=2, max_queries=6, depth_loss=False, neg_radius=10.0)
    train(cache, tmp_path / "full", _cfg(epochs=2, **cfg))
    train(cache, tmp_path / "part", _cfg(epochs=1, **cfg))
    grouping = read_checkpoint(tmp_path / "part" / "last.pt")["extra"]["grouping"]
    assert grouping["tokens"] == SampleCache(cache).tokens("database") and np.isfinite(np.asarray(grouping["desc"])).all()
    train(cache, tmp_path / "part", _cfg(epochs=2, **cfg), resume=True)
    a, b = _weights(tmp_path / "full" / "last.pt"), _weights(tmp_path / "part" / "last.pt")
    for k in a:
        assert torch.equal(a[k], b[k]), k
    train(cache, tmp_path / "random", _cfg(epochs=2, **{**cfg, "mining": "inbatch"}))  # same draws, random batches
    c = _weights(tmp_path / "random" / "last.pt")
    assert any(not torch.equal(a[k], c[k]) for k in a)
    r = CliRunner().invoke(cli, ["train", str(cache), "-o", str(tmp_path / "cli"), "--preset", "tiny", "--mining", "grouped",
                                 "--epochs", "1", "--batch-size", "2", "--max-queries", "2", "--no-depth-loss", "--margin", "0.25", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "cli" / "config.json").read_text())["train"]["margin"] == 0.25


@pytest.mark.parametrize("model", ["autoplace", "vdisco"])
def test_baseline_variants_train(cache, tmp_path, model, monkeypatch):
    """AutoPlace (its sequences from the real cache index) and vDiSCO train and validate: the
    loss is finite, and the saved weights moved away from the ones the model was built with
    (most parameters, all finite)."""
    import models

    built = {}
    real_build = models.build_model

    def spy(*a, **k):  # the weights train() starts from
        net = real_build(*a, **k)
        built.update({n: p.detach().clone() for n, p in net.named_parameters()})
        return net

    monkeypatch.setattr(models, "build_model", spy)
    res = train(cache, tmp_path / model, _cfg(model=model, epochs=1))
    h = res["history"][0]
    assert np.isfinite(h["loss"]) and 0 <= h["val_r1"] <= 1
    after = dict(models.load_checkpoint(tmp_path / model / "last.pt", variant=model).named_parameters())
    assert built and set(built) == set(after)
    moved = [n for n in built if not torch.equal(built[n], after[n])]
    assert all(torch.isfinite(p).all() for p in after.values())
    assert len(moved) >= len(after) // 2, f"only {len(moved)} of {len(after)} parameters moved"


def test_cli_train_errors_are_one_line(cache, tmp_path):
    r = CliRunner().invoke(cli, ["train", str(cache), "-o", str(tmp_path / "r"), "--resume", "--preset", "tiny"])
    assert r.exit_code == 1 and "nothing to resume" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(cli, ["train", str(cache), "-o", str(tmp_path / "r"), "--model", "nope", "--preset", "tiny"])
    assert r.exit_code == 1 and "unknown model" in r.output
    with pytest.raises(CRPlaceError, match="no such cache"):
        train(tmp_path / "missing", tmp_path / "r", _cfg())


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_distributed_training_two_cpu_processes(cache, tmp_path):
    """torchrun-style launch (WORLD_SIZE/RANK env): 2 gloo processes train one epoch together."""
    script = tmp_path / "ddp.py"
    script.write_text(
        "import os, sys, torch\n"
        "torch.set_num_threads(1)\n"
        "from crplace_cli.train import TrainConfig, train\n"
        "cfg = TrainConfig(model='crplace', preset='tiny', epochs=1, batch_size=2, negatives=2, max_queries=4, eval_batch_size=8, seed=3,\n"
        "                  margin=100.0, depth_loss=False)\n"
        "train(sys.argv[1], sys.argv[2], cfg)\n"
    )
    env = dict(os.environ, MASTER_ADDR="127.0.0.1", MASTER_PORT=str(_free_port()), WORLD_SIZE="2")
    procs = [subprocess.Popen([sys.executable, str(script), str(cache), str(tmp_path / "ddp")],
                              env=dict(env, RANK=str(r), LOCAL_RANK=str(r)), cwd=Path(__file__).parent,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for r in range(2)]
    outs = [p.communicate(timeout=300)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    rows = list(csv.DictReader(open(tmp_path / "ddp" / "metrics.csv")))
    # margin 100: all k = 2 terms active, each |q-p| - |q-n| + 100 within 2 of 100 (unit
    # descriptors), so the ranks' mean loss is within 4 of 200 (a sum over ranks would give 400)
    assert len(rows) == 1 and abs(float(rows[0]["loss"]) - 200.0) <= 4.0


def test_existing_run_is_not_overwritten_without_resume(cache, tmp_path):
    run = tmp_path / "r"
    run.mkdir()
    (run / "last.pt").write_bytes(b"x")
    with pytest.raises(CRPlaceError, match="already holds a run"):
        train(cache, run, _cfg(epochs=1))
    assert (run / "last.pt").read_bytes() == b"x"
    # a run whose last.pt was deleted to save space (it is twice best.pt) is a run too
    kept = tmp_path / "k"
    kept.mkdir()
    (kept / "best.pt").write_bytes(b"best")
    (kept / "metrics.csv").write_text("epoch\n1\n")
    with pytest.raises(CRPlaceError, match=r"already holds a run \(best.pt, metrics.csv\)"):
        train(cache, kept, _cfg(epochs=1))
    assert (kept / "best.pt").read_bytes() == b"best"


def test_a_resume_refuses_other_recipe_options_and_may_change_validation(cache, tmp_path):
    """Options the saved optimiser / scheduler / model would ignore, or that change the recipe
    halfway, are refused on --resume (they were ignored while config.json recorded them, or
    crashed: another optimizer, another backbone lr scale); --epochs and validation may change
    (a --val-every 0 run resumed with validation crashed on its best record)."""
    base = ["train", str(cache), "-o", str(tmp_path / "r"), "--preset", "tiny", "--mining", "inbatch", "--batch-size", "2",
            "--max-queries", "2", "--no-depth-loss"]
    r = CliRunner().invoke(cli, base + ["--epochs", "1", "--val-every", "0"])
    assert r.exit_code == 0, r.output
    saved = (tmp_path / "r" / "config.json").read_text()
    for opt, shown in ((["--lr", "0.05"], "lr=0.001 (not 0.05)"), (["--optimizer", "adamw"], "optimizer='sgd'"),
                       (["--backbone-lr-scale", "0.1"], "backbone_lr_scale=1.0"), (["--lr-step", "1"], "lr_step=5"),
                       (["--set", "bsf_blocks=2"], "overrides={}"), (["--aggregator", "gem"], "overrides={}")):
        r = CliRunner().invoke(cli, base + ["--epochs", "2", "--resume"] + opt)
        assert r.exit_code == 1 and shown in r.output and "pass the same options" in r.output, (opt, r.output)
        assert len(r.output.strip().splitlines()) == 1 and "Traceback" not in r.output
        assert (tmp_path / "r" / "config.json").read_text() == saved     # nothing recorded that was not applied
    r = CliRunner().invoke(cli, base + ["--epochs", "2", "--resume", "--val-every", "1", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["best"]["epoch"] == 2 and 0 <= out["best"]["val_r1"] <= 1 and len(out["history"]) == 2


@pytest.mark.parametrize("opt", [["--lr", "nan"], ["--lr", "-1"], ["--lr-gamma", "nan"], ["--backbone-lr-scale", "nan"],
                                 ["--backbone-lr-scale", "-0.5"], ["--positive-heading", "nan"],
                                 ["--stream-loss", "nan"]])
def test_non_finite_or_negative_numbers_are_one_line_errors(cache, tmp_path, opt):
    r = CliRunner().invoke(cli, ["train", str(cache), "-o", str(tmp_path / "r"), "--preset", "tiny", "--epochs", "1"] + opt)
    assert r.exit_code in (1, 2) and opt[0] in r.output and "Traceback" not in r.output, r.output
    assert not (tmp_path / "r" / "best.pt").exists()


def test_a_loss_that_becomes_nan_stops_the_run_and_keeps_the_good_epochs(cache, tmp_path, monkeypatch):
    """NaN weights (a user's backbone file) or a NaN step: the run stops with one line naming the
    epoch, and neither best.pt nor last.pt takes the NaN model (it exited 0 with a NaN best.pt)."""
    import crplace_cli.train as T

    run = tmp_path / "r"
    train(cache, run, _cfg(mining="inbatch", epochs=1, val_every=0, depth_loss=False))
    good = (run / "last.pt").read_bytes(), (run / "best.pt").read_bytes()
    real = T.inbatch_triplet_loss
    monkeypatch.setattr(T, "inbatch_triplet_loss", lambda *a, **k: real(*a, **k) * float("nan"))
    with pytest.raises(CRPlaceError, match="training loss became nan in epoch 2"):
        train(cache, run, _cfg(mining="inbatch", epochs=2, val_every=0, depth_loss=False), resume=True)
    assert ((run / "last.pt").read_bytes(), (run / "best.pt").read_bytes()) == good
    assert len(open(run / "metrics.csv").read().splitlines()) == 2          # header + epoch 1


def test_database_anchors_and_cross_scene_positives(cache):
    from crplace_cli.cache import SampleCache
    from crplace_cli.train import TupleIndex

    c = SampleCache(cache)
    base = TupleIndex.build(c, _cfg())
    both = TupleIndex.build(c, _cfg(anchors="train+database"))
    assert set(base.queries) <= set(both.queries) and len(both.queries) > len(base.queries)
    db_pos = {t: i for i, t in enumerate(both.database)}
    for q, p in zip(both.queries, both.positives):
        if q in db_pos:
            assert db_pos[q] not in p          # a database anchor is never its own positive
    cross = TupleIndex.build(c, _cfg(anchors="train+database", cross_scene_positives=True))
    scene_of = dict(zip(c.tokens("database"), c.meta(c.tokens("database"))["scene_names"]))
    q_scene = dict(zip(cross.queries, c.meta(cross.queries)["scene_names"]))
    for q, p in zip(cross.queries, cross.positives):
        assert len(p) and all(scene_of[cross.database[i]] != q_scene[q] for i in p)


def test_positive_heading_keeps_only_positives_facing_the_anchors_way(cache, monkeypatch):
    from crplace_cli import train as T
    from crplace_cli.cache import SampleCache
    from crplace_cli.train import TupleIndex, heading_difference

    assert heading_difference(170.0, -170.0) == 20.0 and heading_difference(-90.0, 90.0) == 180.0
    q = np.array([0.0, 0.0, 0.0, 0.9238795, 0.0, 0.0, 0.3826834])          # a 45-degree turn
    assert abs(T.pose_yaws(q[None])[0] - 45.0) < 1e-4
    # the tiny city drives every street one way: headings from the pose's x (half of the samples
    # turned round) so that positives from the other direction exist
    monkeypatch.setattr(T, "pose_yaws", lambda poses: 180.0 * (np.floor(np.asarray(poses)[:, 0] / 3.0) % 2))
    pose_yaws = T.pose_yaws
    c = SampleCache(cache)
    cfg = dict(anchors="train+database", cross_scene_positives=True)
    every, facing = TupleIndex.build(c, _cfg(**cfg)), TupleIndex.build(c, _cfg(positive_heading=45.0, **cfg))
    db_yaw = dict(zip(every.database, pose_yaws(c.meta(every.database)["poses"])))
    q_yaw = dict(zip(every.queries, pose_yaws(c.meta(every.queries)["poses"])))
    all_pos = dict(zip(every.queries, every.positives))
    kept = dict(zip(facing.queries, facing.positives))
    turned = 0
    for q, p in all_pos.items():
        diff = heading_difference(q_yaw[q], np.array([db_yaw[every.database[i]] for i in p]))
        facing_p = p[diff <= 45.0]
        if len(facing_p):                   # exactly the facing ones
            assert sorted(kept[q]) == sorted(facing_p)
        else:                               # an anchor seen only from other directions is dropped
            assert q not in kept
        turned += int((diff > 45.0).sum())
    assert turned > 0                       # the city has positives seen from another direction
    assert set(kept) <= set(all_pos)


def test_cli_missing_cache_is_exit_1_like_the_other_commands(tmp_path):
    r = CliRunner().invoke(cli, ["train", str(tmp_path / "nowhere"), "-o", str(tmp_path / "r")])
    assert r.exit_code == 1 and "no such cache directory" in r.output


def test_cpu_bf16_autocast_only_where_the_cpu_has_native_bf16(monkeypatch):
    """_autocast turns bf16 on for the CPU only with amp and native bf16; a conv then runs in bf16."""
    from crplace_cli import train as T

    conv, x, cpu = torch.nn.Conv2d(3, 4, 3), torch.randn(1, 3, 8, 8), torch.device("cpu")
    for native, amp, want in ((True, True, torch.bfloat16), (True, False, torch.float32), (False, True, torch.float32)):
        monkeypatch.setattr(T, "cpu_has_native_bf16", lambda: native)
        with T._autocast(cpu, amp):
            assert conv(x).dtype == want, (native, amp)


@pytest.mark.parametrize("cap, want", [(None, True), ("AVX512_CORE_VNNI", False), ("avx2", False),
                                       ("AVX512_CORE_BF16", True), ("AVX512_CORE_AMX", True)])
def test_onednn_isa_cap_below_bf16_counts_as_no_native_bf16(monkeypatch, cap, want):
    """A CPU with AVX512-BF16 (faked) whose oneDNN is capped below AVX512_CORE_BF16 (how
    time_demo.sh --isa emulates an older Xeon) trains in fp32, not in emulated bf16."""
    from crplace_cli import train as T

    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: True, raising=False)
    monkeypatch.delenv("DNNL_MAX_CPU_ISA", raising=False)
    if cap is None:
        monkeypatch.delenv("ONEDNN_MAX_CPU_ISA", raising=False)
    else:
        monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", cap)
    assert T.cpu_has_native_bf16() is want
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False, raising=False)
    assert T.cpu_has_native_bf16() is False         # a cap never adds what the CPU lacks


@pytest.mark.parametrize("native", [True, False])
def test_train_in_bf16_on_cpu_with_native_bf16(cache, tmp_path, monkeypatch, native):
    """With native bf16 (faked) a training epoch runs in bf16: its loss differs from --no-amp's,
    stays finite; without native bf16 amp changes nothing."""
    from crplace_cli import train as T

    monkeypatch.setattr(T, "cpu_has_native_bf16", lambda: native)
    logs = {True: [], False: []}
    runs = {amp: train(cache, tmp_path / f"amp{amp}", _cfg(epochs=1, depth_loss=False, amp=amp, device="cpu"),
                       log=logs[amp].append)
            for amp in (True, False)}
    loss = {amp: r["history"][0]["loss"] for amp, r in runs.items()}
    assert all(np.isfinite(v) for v in loss.values())
    assert (loss[True] != loss[False]) == native, loss
    # the log says which path ran (a CPU without native bf16 gives other numbers, README)
    said = {amp: next(line for line in lines if line.startswith("training ")) for amp, lines in logs.items()}
    assert "device cpu (bf16)" in said[True] if native else "device cpu (fp32)" in said[True], said
    assert "device cpu (fp32)" in said[False], said


def test_ranked_hits_marks_each_rank_within_the_radius():
    from crplace_cli.train import ranked_hits

    db_d = np.array([[0.0, 0.0], [1.0, 0.0], [5.0, 0.0]], np.float32)
    db_xy = np.array([[0.0, 0.0], [20.0, 0.0], [3.0, 0.0]])
    q_d = np.array([[0.9, 0.0]], np.float32)   # nearest descriptors: db 1, then db 0, then db 2
    hits = ranked_hits(q_d, db_d, np.zeros((1, 2)), db_xy, 9.0, k=3)
    assert hits.tolist() == [[False, True, True]]


@pytest.fixture(scope="module")
def extra_cache(tmp_path_factory):
    """The same drives under another version name: other tokens, the same positions as `cache`."""
    root = tmp_path_factory.mktemp("nus-extra")
    make_dataset(root, version="v1.0-trainval", scenes=SCENES, lidar_points=200, seed=1)
    out = tmp_path_factory.mktemp("cache-extra") / "c"
    preprocess(root, ["v1.0-trainval"], out, PreprocessConfig(sweeps=2, image_size=HW))
    return out


def test_extra_anchors_pair_only_within_their_own_cache(cache, extra_cache):
    """--extra-anchors: the other cache's train + database samples become anchors whose positives
    are its own database frames, although its drives lie on the very positions of the main cache's;
    validation keeps the main cache's val queries and database."""
    from crplace_cli.cache import CacheUnion, SampleCache
    from crplace_cli.train import TupleIndex, validation_database

    main, extra = SampleCache(cache), SampleCache(extra_cache)
    union = CacheUnion(SampleCache(cache), [SampleCache(extra_cache)])
    cfg = _cfg(anchors="train+database", cross_scene_positives=True)
    alone, idx = TupleIndex.build(main, cfg), TupleIndex.build(union, cfg)
    owner = {t: 0 for s in ("train", "database") for t in main.tokens(s)}
    owner.update({t: 1 for s in ("train", "database") for t in extra.tokens(s)})
    from_extra = [q for q in idx.queries if owner[q] == 1]
    # an anchor needs a negative beyond 18 m: the other cache's frames (100 km away) can be one
    assert from_extra and set(alone.queries) <= set(idx.queries) - set(from_extra)
    assert set(idx.database) == set(main.tokens("database")) | set(extra.tokens("database"))
    for q, p in zip(idx.queries, idx.positives):
        assert len(p) and all(owner[idx.database[i]] == owner[q] for i in p), q
    # the extra cache's anchors have the same positives as in a training run on that cache alone
    by_token = dict(zip(idx.queries, idx.positives))
    own = TupleIndex.build(extra, cfg)
    assert set(own.queries) <= set(from_extra)
    for q, p in zip(own.queries + alone.queries, own.positives + alone.positives):
        ref = own.database if owner[q] else alone.database
        assert sorted(idx.database[i] for i in by_token[q]) == sorted(ref[i] for i in p)
    assert union.tokens("val") == main.tokens("val")
    assert validation_database(union, cfg) == validation_database(main, cfg)
    assert union.meta(from_extra[:1])["scene_names"][0].startswith("1:")
    assert len(union.meta([])["xy"]) == 0
    mixed = union.meta([from_extra[0], alone.queries[0]])   # rows keep the order asked for
    np.testing.assert_allclose(mixed["xy"][1], main.meta(alone.queries[:1])["xy"][0])
    np.testing.assert_allclose(mixed["xy"][0], extra.meta(from_extra[:1])["xy"][0] + [1e5, 0])


def test_extra_anchors_refuse_a_cache_twice_or_other_images(cache, extra_cache, tmp_path):
    from crplace_cli.cache import CacheUnion, SampleCache

    with pytest.raises(CRPlaceError, match="pass each cache once"):
        CacheUnion(SampleCache(cache), [SampleCache(extra_cache), SampleCache(extra_cache)])
    with pytest.raises(CRPlaceError, match="pass each cache once"):
        CacheUnion(SampleCache(cache), [SampleCache(cache)])
    root = tmp_path / "nus"
    make_dataset(root, version="v1.0-test", scenes=SCENES[:2], lidar_points=50)
    preprocess(root, ["v1.0-test"], tmp_path / "small", PreprocessConfig(sweeps=1, image_size=(32, 96)))
    with pytest.raises(CRPlaceError, match=r"small: cache images are 32x96 .* the main cache"):
        CacheUnion(SampleCache(cache), [SampleCache(tmp_path / "small")])


def test_train_with_extra_anchors_cli(cache, extra_cache, tmp_path):
    """A short run through the CLI: more anchors, the option in config.json, validation unchanged."""
    args = ["train", str(cache), "--model", "bevfusion-r", "--preset", "tiny", "--epochs", "1", "--batch-size", "2",
            "--mining", "inbatch", "--anchors", "train+database", "--cross-scene-positives", "--max-queries", "4", "--json"]
    one = CliRunner().invoke(cli, args + ["-o", str(tmp_path / "one")])
    two = CliRunner().invoke(cli, args + ["-o", str(tmp_path / "two"), "--extra-anchors", str(extra_cache)])
    assert one.exit_code == 0 and two.exit_code == 0, (one.output, two.output)
    n = [int(r.output.split(" on ")[1].split()[0]) for r in (one, two)]
    assert n[1] > n[0]
    cfg = json.loads((tmp_path / "two" / "config.json").read_text())
    assert cfg["train"]["extra_anchors"] == [str(extra_cache)]
    bad = CliRunner().invoke(cli, args + ["-o", str(tmp_path / "bad"), "--extra-anchors", str(tmp_path / "nowhere")])
    assert bad.exit_code == 1 and "nowhere: no such cache directory" in bad.output and not (tmp_path / "bad" / "last.pt").exists()


def test_in_memory_store_is_one_capped_store_for_every_cache(cache, extra_cache, tmp_path, monkeypatch):
    """--in-memory with --extra-anchors: one DecodedStore, capped by --in-memory-gb, serves the main
    cache and the extra one (so the cap holds for the process); the cap is in config.json; a cap of
    0, or a cap without --in-memory, is a usage error."""
    from crplace_cli import cache as cache_mod

    made = []

    class Recorded(cache_mod.DecodedStore):
        def __init__(self, max_bytes):
            super().__init__(max_bytes)
            made.append(self)

    monkeypatch.setattr(cache_mod, "DecodedStore", Recorded)
    args = ["train", str(cache), "--model", "bevfusion-r", "--preset", "tiny", "--epochs", "1", "--batch-size", "2",
            "--mining", "inbatch", "--anchors", "train+database", "--cross-scene-positives", "--max-queries", "4",
            "--extra-anchors", str(extra_cache), "--in-memory", "--in-memory-gb", "0.5", "--val-every", "0"]
    r = CliRunner().invoke(cli, args + ["-o", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    assert len(made) == 1 and made[0].max_bytes == 2**29
    paths = {k[0] for k in made[0]._items}
    assert paths == {str(cache / "samples.h5"), str(extra_cache / "samples.h5")}, paths
    assert json.loads((tmp_path / "run" / "config.json").read_text())["train"]["in_memory_gb"] == 0.5
    bad = CliRunner().invoke(cli, args[:-4] + ["--in-memory-gb", "0", "-o", str(tmp_path / "bad")])
    assert bad.exit_code == 2 and "--in-memory-gb" in bad.output
    no_flag = [a for a in args if a != "--in-memory"]
    bad = CliRunner().invoke(cli, no_flag + ["-o", str(tmp_path / "bad2")])
    assert bad.exit_code == 2 and "--in-memory-gb needs --in-memory" in bad.output and not (tmp_path / "bad2").exists()


def test_epoch_order_gives_the_main_cache_its_share():
    """--main-share: round(share * n) of an epoch's anchors from the main cache, each drawn as
    evenly as cycling gives; without it the old draw (a prefix of one permutation)."""
    from crplace_cli.train import epoch_order

    main = np.array([True] * 10 + [False] * 30)
    for share, n in ((0.5, 16), (0.75, 40), (1.0, 12), (0.0, 8)):
        o = epoch_order(main, n, share, np.random.default_rng(1))
        assert len(o) == n and main[o].sum() == round(share * n), (share, n)
        counts = np.bincount(o[main[o]], minlength=10)[:10]
        if share * n >= 10:
            assert counts.max() - counts.min() <= 1, counts   # passes through the main anchors, reshuffled
    o = epoch_order(main, 16, None, np.random.default_rng([0, 1]))
    np.testing.assert_array_equal(o, np.random.default_rng([0, 1]).permutation(40)[:16])
    only_main = epoch_order(np.ones(5, bool), 4, 0.5, np.random.default_rng(0))   # no extra cache: all main
    assert len(only_main) == 4 and len(set(only_main.tolist())) == 4


def test_main_share_cli_trains_on_the_main_cache_only_at_share_1(cache, extra_cache, tmp_path, monkeypatch):
    from crplace_cli import loader
    from crplace_cli.cache import SampleCache

    seen = []
    real = loader.iter_batches

    def recording(c, token_lists, *a, **k):
        seen.extend(t for toks in token_lists for t in toks)
        return real(c, token_lists, *a, **k)

    monkeypatch.setattr(loader, "iter_batches", recording)
    args = ["train", str(cache), "--model", "bevfusion-r", "--preset", "tiny", "--epochs", "1", "--batch-size", "2",
            "--mining", "inbatch", "--anchors", "train+database", "--cross-scene-positives", "--max-queries", "6",
            "--extra-anchors", str(extra_cache), "--val-every", "0"]
    r = CliRunner().invoke(cli, args + ["--main-share", "1", "-o", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    extra = SampleCache(extra_cache)
    extra_tokens = set(extra.tokens("train")) | set(extra.tokens("database"))
    assert len(seen) == 12 and not extra_tokens & set(seen)
    assert json.loads((tmp_path / "run" / "config.json").read_text())["train"]["main_share"] == 1.0
    seen.clear()
    r = CliRunner().invoke(cli, args + ["--main-share", "0", "-o", str(tmp_path / "run0")])
    assert r.exit_code == 0 and len(seen) == 12 and set(seen) <= extra_tokens, r.output
    alone = [a for a in args if a not in ("--extra-anchors", str(extra_cache))]
    bad = CliRunner().invoke(cli, alone + ["--main-share", "0.5", "-o", str(tmp_path / "bad")])
    assert bad.exit_code == 2 and "--main-share needs --extra-anchors" in bad.output and not (tmp_path / "bad").exists()


_FRAGMENT = """
import sys, numpy as np
from crplace_cli.train import freed_memory_trimmer
def rss():
    return next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmRSS")) / 1024
big = np.ones(8 << 20, np.uint8); del big      # freeing it raises glibc's dynamic threshold to 8 MiB
base = rss()
blocks = [np.ones(1 << 20, np.uint8) for _ in range(200)]
keep = blocks[::10]; del blocks                 # 180 MiB freed between 20 live blocks
if sys.argv[1] == "trim":
    freed_memory_trimmer()()
print(rss() - base)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc_trim: Linux only")
def test_freed_memory_trimmer_hands_freed_blocks_back(tmp_path):
    """Issue 14: with glibc's default the holes between live 1 MiB blocks stay resident once a
    larger block has been freed; the trimmer gives them back to the OS."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1])
    held = {m: float(subprocess.run([sys.executable, "-c", _FRAGMENT, m], env=env, capture_output=True, text=True, check=True).stdout)
            for m in ("keep", "trim")}
    assert held["trim"] < 60 and held["keep"] > 150, held   # the scenario does show glibc keeping them


def test_train_trims_the_heap_after_every_step(cache, tmp_path, monkeypatch):
    from crplace_cli import train as T

    calls = []
    monkeypatch.setattr(T, "freed_memory_trimmer", lambda: lambda: calls.append(1))
    r = CliRunner().invoke(cli, ["train", str(cache), "-o", str(tmp_path / "run"), "--model", "bevfusion-r", "--preset", "tiny",
                                 "--epochs", "2", "--batch-size", "2", "--max-queries", "6", "--no-depth-loss", "--val-every", "0",
                                 "--mining", "inbatch"])
    assert r.exit_code == 0 and len(calls) == 2 * 3, (r.output, calls)


def test_backbone_lr_scale_puts_the_image_backbone_in_its_own_group():
    import models
    from crplace_cli.train import make_optimizer

    net = models.build_model("crplace", preset="tiny")
    backbone = {id(p) for p in net.camera.backbone.parameters()}
    plain = make_optimizer(net, _cfg(lr=0.01))
    assert all(g["lr"] == 0.01 for g in plain.param_groups)
    opt = make_optimizer(net, _cfg(lr=0.01, backbone_lr_scale=0.1))
    assert opt.param_groups[0]["lr"] == 0.01               # group 0 (logged) is the rest of the network
    slow = [g for g in opt.param_groups if abs(g["lr"] - 0.001) < 1e-12]
    assert len(slow) == 1 and {id(p) for p in slow[0]["params"]} == backbone
    n_all = sum(len(g["params"]) for g in opt.param_groups)
    assert n_all == len(list(net.parameters()))            # every parameter exactly once
    bamg_r = [g for g in opt.param_groups if g.get("weight_decay") == 0.0]
    assert len(bamg_r) == 1 and not backbone & {id(p) for p in bamg_r[0]["params"]}


def test_condition_coverage_warns_when_val_has_a_condition_training_never_pairs():
    from types import SimpleNamespace

    from crplace_cli.train import condition_coverage

    cond = {"a0": 0, "a1": 2, "d0": 0, "d1": 0, "d2": 2, "d3": 1, "v0": 1, "v1": 0}

    class FakeCache:
        split = {"val": ["v0", "v1"]}

        def tokens(self, s):
            return self.split[s]

        def meta(self, toks):
            return {"conditions": np.array([cond[t] for t in toks], np.uint8)}

    idx = SimpleNamespace(queries=["a0", "a1"], database=["d0", "d1", "d2", "d3"], positives=[np.array([0, 1]), np.array([2])])
    line, warnings = condition_coverage(FakeCache(), idx)
    assert line == "anchors by condition: clear 1, rain 0, night 1; their positives: clear 2, rain 0, night 1"
    assert len(warnings) == 1 and warnings[0].startswith("no training anchor or positive is rain, though 1 val queries are")
    idx.positives = [np.array([0, 3]), np.array([2])]       # a rain frame as a positive: covered
    assert condition_coverage(FakeCache(), idx)[1] == []


@pytest.mark.parametrize("setting, expected", [
    ("bev_channels=abc", "bev_channels: expected an integer, got 'abc'"),
    ("bev_channels=-4", "bev_channels: expected a positive integer, got -4"),
    ("bev_channels=2.5", "bev_channels: expected an integer, got 2.5"),
    ("cameras=0", "cameras: expected a positive integer, got 0"),
    ("backbone_frozen=maybe", "backbone_frozen: expected true or false, got 'maybe'"),
    ("depth_loss_weight=abc", "depth_loss_weight: expected a number, got 'abc'"),
    ("dbound=[1,2]", "dbound: expected 3 numbers"),
    ("image_size=abc", "image_size: expected 2 integers"),
])
def test_cli_set_with_a_value_of_the_wrong_type_is_a_one_line_error(cache, tmp_path, setting, expected):
    r = CliRunner().invoke(cli, ["train", str(cache), "-o", str(tmp_path / "r"), "--preset", "tiny", "--mining", "inbatch",
                                 "--epochs", "1", "--batch-size", "2", "--max-queries", "2", "--no-depth-loss",
                                 "--val-every", "0", "--set", setting])
    assert r.exit_code == 1, r.output
    assert expected in r.output and "Traceback" not in r.output and "internal error" not in r.output
    assert not (tmp_path / "r" / "last.pt").exists()
