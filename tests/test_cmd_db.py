"""build-db --from-npz -> query -> eval -> merge-db through the CLI: outputs, JSON shape, exit codes."""
import csv
import json

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from crplace_cli.cli import cli
from db.store import load


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def _npz(path, n=120, dim=16, seed=0, prefix="m", offset=0.0, poses=None, **extra):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, dim)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    xy = np.c_[np.arange(n) * 5.0, np.zeros(n)] + offset if poses is None else poses
    arrays = dict(descriptors=d, poses=xy, sample_tokens=np.array([f"{prefix}{i:04d}" for i in range(n)]),
                  timestamps=np.arange(n, dtype=np.int64), conditions=(np.arange(n) % 4).astype(np.uint8))
    arrays.update(extra)
    np.savez(path, **arrays)
    return arrays


@pytest.fixture()
def mapq(tmp_path):
    """A map of 120 places 5 m apart and 30 queries near the first 30 of them (3 with no place near)."""
    m = _npz(tmp_path / "map.npz")
    rng = np.random.default_rng(1)
    qd = m["descriptors"][:30] + 0.15 * rng.normal(size=(30, 16)).astype(np.float32)
    qxy = m["poses"][:30] + [0.0, 2.0]
    qxy[-3:] = [5000.0, 5000.0]  # no map entry within 9 m
    np.savez(tmp_path / "q.npz", descriptors=qd, poses=qxy, sample_tokens=np.array([f"q{i}" for i in range(30)]),
             conditions=(np.arange(30) % 4).astype(np.uint8))
    assert run("build-db", "--from-npz", tmp_path / "map.npz", "-o", tmp_path / "map.h5").exit_code == 0
    r = run("build-db", "--from-npz", tmp_path / "q.npz", "-o", tmp_path / "q.h5", "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["samples"] == 30
    return tmp_path, m, qd, qxy


def test_query_json_lines_and_outputs(mapq):
    tmp, m, qd, qxy = mapq
    r = run("query", tmp / "map.h5", tmp / "q.h5", "--top-k", 3, "--json")
    assert r.exit_code == 0, r.output
    lines = [json.loads(x) for x in r.stdout.splitlines()]
    assert len(lines) == 30
    d = np.linalg.norm(qd[:, None, :] - m["descriptors"][None], axis=-1)
    best = np.argsort(d, axis=1)[:, :3]
    for i, rec in enumerate(lines):
        assert rec["query"] == f"q{i}" and [x["rank"] for x in rec["matches"]] == [1, 2, 3]
        assert [x["token"] for x in rec["matches"]] == [f"m{j:04d}" for j in best[i]]
        mt = rec["matches"][0]
        assert mt["distance"] == pytest.approx(d[i, best[i, 0]], abs=1e-5)
        assert mt["x"] == pytest.approx(m["poses"][best[i, 0], 0])
        assert mt["metric_distance"] == pytest.approx(np.linalg.norm(m["poses"][best[i, 0]] - qxy[i]))
        assert set(mt) == {"rank", "token", "distance", "x", "y", "metric_distance", "heading_deg"}
    # table on stdout by default; -o csv file
    r = run("query", tmp / "map.h5", tmp / "q.h5", "--top-k", 2)
    assert r.exit_code == 0 and "q0" in r.stdout and "m0000" in r.stdout
    r = run("query", tmp / "map.h5", tmp / "q.h5", "--top-k", 2, "-o", tmp / "res.csv")
    assert r.exit_code == 0
    rows = list(csv.DictReader(open(tmp / "res.csv")))
    assert len(rows) == 60 and rows[0]["query"] == "q0" and rows[0]["rank"] == "1"
    # top-k larger than the map: clamped with a warning
    r = run("query", tmp / "map.h5", tmp / "q.h5", "--top-k", 500, "--json")
    assert r.exit_code == 0 and "larger than the map" in r.stderr
    assert len(json.loads(r.stdout.splitlines()[0])["matches"]) == 120


@pytest.mark.parametrize("cmd", ["query", "eval"])
def test_selection_options_on_a_descriptor_file_are_refused_or_warned(mapq, cmd):
    tmp = mapq[0]
    for sel in (["--scene", "scene-0001"], ["--sample", "q3"]) if cmd == "query" else ():   # (eval has no selection)
        r = run(cmd, tmp / "map.h5", tmp / "q.h5", *sel, "--json")
        assert r.exit_code == 1 and "is a descriptor file, whose queries are all used" in r.output, r.output
        assert r.stdout == ""
    r = run(cmd, tmp / "map.h5", tmp / "q.h5", "--checkpoint", tmp / "none.pt", "--json")
    assert r.exit_code == 0, r.output
    assert "--checkpoint not used" in r.stderr
    assert json.loads(r.stdout.splitlines()[0])                     # the data still on stdout, as JSON


def test_eval_json_shape_and_values(mapq):
    tmp, m, qd, qxy = mapq
    r = run("eval", tmp / "map.h5", tmp / "q.h5", "--json", "--by-condition", "--pr-curve", tmp / "pr.png",
            "--pr-csv", tmp / "pr.csv")
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    assert set(res) == {"queries", "no_positive", "recall", "max_f1", "ap", "ap_standard", "conditions"}
    assert res["queries"] == 30 and res["no_positive"] == 3
    assert set(res["recall"]) == {"1", "5", "10"}
    d = np.linalg.norm(qd[:, None, :] - m["descriptors"][None], axis=-1)
    ranked = np.argsort(d, axis=1)
    for n in (1, 5, 10):
        hits = [(np.linalg.norm(m["poses"][ranked[i, :n]] - qxy[i], axis=1) <= 9).any() for i in range(30)]
        assert res["recall"][str(n)] == pytest.approx(np.mean(hits))
    assert 0 <= res["recall"]["1"] <= res["recall"]["5"] <= res["recall"]["10"] <= 27 / 30
    # standard AP by brute force: each right top-1 match scores the precision of all matches no farther
    top = d[np.arange(30), ranked[:, 0]]
    right = np.linalg.norm(m["poses"][ranked[:, 0]] - qxy, axis=1) <= 9
    want = np.mean([right[top <= top[i]].mean() for i in np.flatnonzero(right)])
    assert res["ap_standard"] == pytest.approx(want, abs=1e-6)
    assert set(res["conditions"]) == {"rain", "night", "clear"} and res["conditions"]["rain"]["queries"] == 15
    assert res["conditions"]["clear"]["queries"] == 8  # flags 0 of 0..3 repeating: rows 0, 4, ..., 28
    assert (tmp / "pr.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = list(csv.DictReader(open(tmp / "pr.csv")))
    f1 = max(float(x["f1"]) for x in rows)
    assert f1 == pytest.approx(res["max_f1"], abs=1e-6)
    r = run("eval", tmp / "map.h5", tmp / "q.h5", "--recall-at", "1,3", "--radius", 4)
    assert r.exit_code == 0 and "R@3" in r.stdout and "R@5" not in r.stdout


def test_mismatch_and_bad_inputs_exit_1_with_one_line(mapq, tmp_path):
    tmp, *_ = mapq
    _npz(tmp / "other.npz", dim=8, prefix="o")
    assert run("build-db", "--from-npz", tmp / "other.npz", "-o", tmp / "other.h5").exit_code == 0
    r = run("eval", tmp / "map.h5", tmp / "other.h5")
    assert r.exit_code == 1 and "dimension" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    _npz(tmp / "mdl.npz", prefix="x")
    assert run("build-db", "--from-npz", tmp / "mdl.npz", "-o", tmp / "mdl.h5", "--model", "netvlad").exit_code == 0
    r = run("query", tmp / "map.h5", tmp / "mdl.h5", "--json")
    assert r.exit_code == 1 and "different model" in r.stderr and "--allow-mismatch" in r.stderr
    r = run("query", tmp / "map.h5", tmp / "mdl.h5", "--json", "--allow-mismatch")
    assert r.exit_code == 0 and "different model" in r.stderr
    # missing poses
    _npz(tmp / "nopose.npz", prefix="p", poses=np.full((120, 2), np.nan))
    assert run("build-db", "--from-npz", tmp / "nopose.npz", "-o", tmp / "nopose.h5").exit_code == 0
    r = run("eval", tmp / "map.h5", tmp / "nopose.h5")
    assert r.exit_code == 1 and "no pose" in r.stderr
    # npz without poses, empty npz, corrupted map, missing file
    np.savez(tmp / "bad.npz", descriptors=np.zeros((3, 4), np.float32), sample_tokens=np.array(["a", "b", "c"]))
    r = run("build-db", "--from-npz", tmp / "bad.npz", "-o", tmp / "bad.h5")
    assert r.exit_code == 1 and "poses" in r.stderr and not (tmp / "bad.h5").exists()
    np.savez(tmp / "empty.npz", descriptors=np.zeros((0, 4), np.float32), poses=np.zeros((0, 2)), sample_tokens=np.array([], dtype=str))
    r = run("build-db", "--from-npz", tmp / "empty.npz", "-o", tmp / "empty.h5")
    assert r.exit_code == 1 and "empty.npz" in r.stderr and not (tmp / "empty.h5").exists()
    raw = (tmp / "map.h5").read_bytes()
    (tmp / "cut.h5").write_bytes(raw[: len(raw) // 3])
    r = run("query", tmp / "cut.h5", tmp / "q.h5")
    assert r.exit_code == 1 and "cut.h5" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = run("eval", tmp / "nothere.h5", tmp / "q.h5")
    assert r.exit_code == 1 and "nothere.h5" in r.stderr
    r = run("query", tmp / "map.h5", tmp / "q.h5", "--top-k", 0)
    assert r.exit_code == 1
    for args in (("query", tmp / "map.h5", tmp / "q.h5", "--batch-size", 0), ("query", tmp / "map.h5", tmp / "q.h5", "--threads", -1),
                 ("eval", tmp / "map.h5", tmp / "q.h5", "--threads", 0), ("merge-db", tmp / "map.h5", "-o", tmp / "t.h5", "--threads", 0),
                 ("build-db", "--from-npz", tmp / "map.npz", "-o", tmp / "t.h5", "--threads", 0)):
        r = run(*args)
        assert r.exit_code == 1 and f"--{args[-2].lstrip('-')} must be >= 1" in r.stderr, (args, r.output)
        assert not (tmp / "t.h5").exists()
    for bad in ("-1", "0", "nan", "inf"):
        r = run("eval", tmp / "map.h5", tmp / "q.h5", "--radius", bad, "--json")
        assert r.exit_code == 1 and "--radius" in r.stderr and r.stdout == "", (bad, r.output)


def test_unwritable_outputs_fail_before_any_work_with_one_line(mapq):
    tmp, *_ = mapq
    (tmp / "afile").write_text("")
    cases = [
        ("query", tmp / "map.h5", tmp / "q.h5", "-o", tmp / "afile" / "r.jsonl"),
        ("eval", tmp / "map.h5", tmp / "q.h5", "--pr-csv", tmp / "pr.csv", "--pr-curve", tmp / "afile" / "pr.png"),
        ("build-db", "--from-npz", tmp / "map.npz", "-o", tmp / "afile" / "x.h5"),
        ("merge-db", tmp / "map.h5", "-o", tmp / "afile" / "m.h5"),
    ]
    for args in cases:
        r = run(*args)
        out = str(args[args.index("--pr-curve") + 1] if "--pr-curve" in args else args[args.index("-o") + 1])
        assert r.exit_code == 1, (args, r.output)
        assert r.stderr.strip().splitlines() == [r.stderr.strip()], r.stderr
        assert out in r.stderr and "not a directory" in r.stderr, r.stderr
        assert r.stdout == ""
    assert not (tmp / "pr.csv").exists()  # nothing half-written before the failing output


def test_interrupted_result_writes_leave_nothing(tmp_path, monkeypatch):
    import db.plots as plots
    from crplace_cli import cmd_db

    recs = [{"query": "q0", "matches": []}, {"query": "q1", "matches": [], "bad": object()}]  # 2nd row fails
    with pytest.raises(TypeError):
        cmd_db._write_results(str(tmp_path / "r.jsonl"), recs)
    curve = {"threshold": [0.1, 0.2], "precision": [1.0, 0.5], "recall": [0.5, 1.0], "f1": [0.6, 0.6]}

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(plots.csv, "writer", lambda fh: type("W", (), {"writerow": lambda self, r: fh.write("x\n") and interrupted()})())
    with pytest.raises(KeyboardInterrupt):
        plots.write_pr_csv(tmp_path / "pr.csv", curve)
    monkeypatch.undo()
    import matplotlib.figure

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", lambda self, fn, **k: (open(fn, "w").write("half"), interrupted()))
    with pytest.raises(KeyboardInterrupt):
        plots.plot_pr(tmp_path / "pr.png", {"q": curve})
    assert list(tmp_path.iterdir()) == []  # neither outputs nor temporary files


def test_shards_merge_to_the_unsharded_file(tmp_path):
    _npz(tmp_path / "a.npz", n=101)
    assert run("build-db", "--from-npz", tmp_path / "a.npz", "-o", tmp_path / "full.h5").exit_code == 0
    parts = []
    for k in (1, 2, 3):
        out = tmp_path / f"part{k}.h5"
        r = run("build-db", "--from-npz", tmp_path / "a.npz", "-o", out, "--shard", f"{k}/3")
        assert r.exit_code == 0, r.output
        parts.append(out)
    sizes = [len(load(p)) for p in parts]
    assert sum(sizes) == 101 and min(sizes) >= 33
    r = run("merge-db", parts[2], parts[0], parts[1], "-o", tmp_path / "merged.h5", "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["samples"] == 101
    full, merged = load(tmp_path / "full.h5"), load(tmp_path / "merged.h5")
    assert merged.sample_tokens.tolist() == full.sample_tokens.tolist()  # shard order restored
    for k in ("descriptors", "poses", "timestamps", "conditions"):
        np.testing.assert_array_equal(getattr(merged, k), getattr(full, k))
    with h5py.File(tmp_path / "merged.h5", "r") as f:
        assert f.attrs["descriptors_sha256"] == load(tmp_path / "full.h5").attrs["descriptors_sha256"]
    # a missing shard is refused (the merged map would look complete), unless asked for
    r = run("merge-db", parts[0], parts[2], "-o", tmp_path / "gap.h5")
    assert r.exit_code == 1 and "do not cover 1..3 (missing 2)" in r.stderr and "--allow-missing-shards" in r.stderr
    assert not (tmp_path / "gap.h5").exists() and not (tmp_path / "gap.h5.partial").exists()
    r = run("merge-db", parts[0], parts[2], "-o", tmp_path / "gap.h5", "--allow-missing-shards", "--json")
    assert r.exit_code == 0 and "the map is incomplete" in r.stderr
    assert json.loads(r.stdout)["samples"] == sizes[0] + sizes[2]
    # parts of different splits are refused too
    r = run("build-db", "--from-npz", tmp_path / "a.npz", "-o", tmp_path / "half2.h5", "--shard", "2/2")
    assert r.exit_code == 0, r.output
    r = run("merge-db", parts[0], tmp_path / "half2.h5", "-o", tmp_path / "mix.h5")
    assert r.exit_code == 1 and "come from splits into 2 and 3 parts" in r.stderr, r.output
    # overlapping tokens and other models are refused
    r = run("merge-db", parts[0], tmp_path / "full.h5", "-o", tmp_path / "x.h5")
    assert r.exit_code == 1 and "overlapping" in r.stderr and not (tmp_path / "x.h5").exists()
    _npz(tmp_path / "b.npz", n=10, prefix="b")
    assert run("build-db", "--from-npz", tmp_path / "b.npz", "-o", tmp_path / "b.h5", "--model", "other").exit_code == 0
    r = run("merge-db", parts[0], tmp_path / "b.h5", "-o", tmp_path / "y.h5")
    assert r.exit_code == 1 and "same model" in r.stderr
    r = run("build-db", "--from-npz", tmp_path / "a.npz", "-o", tmp_path / "z.h5", "--shard", "0/3")
    assert r.exit_code == 1 and "shard" in r.stderr


def test_index_kinds_from_the_cli(tmp_path):
    _npz(tmp_path / "a.npz", n=300)
    for kind in ("hnsw", "ivfpq", "IVF4,Flat"):
        r = run("build-db", "--from-npz", tmp_path / "a.npz", "-o", tmp_path / "m.h5", "--index", kind, "--json", "--overwrite")
        assert r.exit_code == 0, r.output
        assert json.loads(r.stdout)["index"]["bytes"] > 0
        r = run("query", tmp_path / "m.h5", tmp_path / "m.h5", "--top-k", 1, "--json")
        assert r.exit_code == 0
        top = [json.loads(x)["matches"][0]["token"] for x in r.stdout.splitlines()]
        assert np.mean([t == f"m{i:04d}" for i, t in enumerate(top)]) > 0.9  # each finds itself
    r = run("build-db", "--from-npz", tmp_path / "a.npz", "-o", tmp_path / "bad.h5", "--index", "Bogus12")
    assert r.exit_code == 1 and "factory" in r.stderr and "Bogus12" in r.stderr
    assert not (tmp_path / "bad.h5").exists() and not (tmp_path / "bad.h5.partial").exists()  # checked before any work


# --- the encoding path: a real (tiny) model over a real (tiny) cache and dataroot ---------------

HW = (64, 160)


@pytest.fixture(scope="module")
def encoded(tmp_path_factory):
    import models
    from conftest_split import SceneSpec, make_dataset
    from crplace_cli.preprocess import PreprocessConfig, preprocess

    scenes = (SceneSpec("scene-0201", "boston-seaport", 0.0, speed=6.0, n_samples=9),
              SceneSpec("scene-0202", "boston-seaport", 120.0, y=1.0, speed=6.0, n_samples=9, description="Rain"))
    root = tmp_path_factory.mktemp("nus")
    make_dataset(root, scenes=scenes, lidar_points=100)
    cache = tmp_path_factory.mktemp("cache") / "c"
    preprocess(root, ["v1.0-mini"], cache, PreprocessConfig(image_size=HW))  # default sweeps, as on the fly
    net = models.build_model("crplace", preset="tiny", image_size=HW)
    ckpt = tmp_path_factory.mktemp("run") / "best.pt"
    models.save_checkpoint(ckpt, net)
    return root, cache, ckpt


def _direct(cache_path, ckpt, tokens):
    import torch

    import models
    from crplace_cli.cache import SampleCache

    net = models.load_checkpoint(ckpt).eval()
    with SampleCache(cache_path) as c, torch.inference_mode():
        out = net(c.batch(tokens))
    return out["descriptor"].numpy(), out["yaw_signature"].numpy()


def test_build_db_from_cache_equals_direct_forward_and_queries(encoded, tmp_path):
    from crplace_cli.cache import SampleCache

    root, cache, ckpt = encoded
    r = run("build-db", cache, "--set", "database", "--checkpoint", ckpt, "-o", tmp_path / "map.h5", "--batch-size", 3)
    assert r.exit_code == 0, r.output
    m = load(tmp_path / "map.h5")
    with SampleCache(cache) as c:
        tokens = c.tokens("database")
        meta = c.meta(tokens)
    assert m.sample_tokens.tolist() == tokens
    d, y = _direct(cache, ckpt, tokens)
    np.testing.assert_allclose(m.descriptors, d, atol=1e-5)
    np.testing.assert_allclose(m.yaw_signatures, y, atol=1e-5)
    np.testing.assert_array_equal(m.poses, meta["poses"])
    np.testing.assert_array_equal(m.conditions, meta["conditions"])
    assert m.attrs["model"] == "crplace" and m.attrs["checkpoint_sha256"] and json.loads(m.attrs["config"])["image_size"] == list(HW)
    # query straight from the cache (encoded with the map's checkpoint); self-heading is 0
    r = run("query", tmp_path / "map.h5", cache, "--set", "database", "--top-k", 2, "--json")
    assert r.exit_code == 0, r.output
    recs = [json.loads(x) for x in r.stdout.splitlines()]
    assert [x["matches"][0]["token"] for x in recs] == tokens
    assert all(abs(x["matches"][0]["heading_deg"]) < 1e-6 and x["matches"][0]["metric_distance"] == 0 for x in recs)
    # shards: 2 parts merged equal the whole
    for k in (1, 2):
        r = run("build-db", cache, "--set", "database", "--checkpoint", ckpt, "-o", tmp_path / f"s{k}.h5", "--shard", f"{k}/2")
        assert r.exit_code == 0, r.output
    assert run("merge-db", tmp_path / "s1.h5", tmp_path / "s2.h5", "-o", tmp_path / "merged.h5").exit_code == 0
    np.testing.assert_allclose(load(tmp_path / "merged.h5").descriptors, m.descriptors, atol=1e-6)
    # eval of the test set against the map; mismatched checkpoint refused
    assert run("build-db", cache, "--set", "test", "--checkpoint", ckpt, "-o", tmp_path / "q.h5").exit_code == 0
    r = run("eval", tmp_path / "map.h5", tmp_path / "q.h5", "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["queries"] == len(load(tmp_path / "q.h5"))
    # queries encoded with another checkpoint are refused
    with h5py.File(tmp_path / "q.h5", "r+") as f:
        f.attrs["checkpoint_sha256"] = "0" * 64
    r = run("eval", tmp_path / "map.h5", tmp_path / "q.h5")
    assert r.exit_code == 1 and "checkpoint_sha256" in r.stderr


def test_build_db_resumes_and_reads_a_dataroot(encoded, tmp_path, monkeypatch):
    from crplace_cli import encode

    root, cache, ckpt = encoded
    calls = {"n": 0}
    real = encode.encode_batch

    def crashing(model, batch, device, *a):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(model, batch, device, *a)

    monkeypatch.setattr(encode, "encode_batch", crashing)
    r = run("build-db", cache, "--checkpoint", ckpt, "-o", tmp_path / "map.h5", "--batch-size", 2)
    assert r.exit_code == 130 and not (tmp_path / "map.h5").exists()
    monkeypatch.setattr(encode, "encode_batch", real)
    counted = {"n": 0}

    def counting(model, batch, device, *a):
        counted["n"] += batch.batch_size
        return real(model, batch, device, *a)

    monkeypatch.setattr(encode, "encode_batch", counting)
    r = run("build-db", cache, "--checkpoint", ckpt, "-o", tmp_path / "map.h5", "--batch-size", 2)
    assert r.exit_code == 0, r.output
    whole = load(tmp_path / "map.h5")
    assert counted["n"] == len(whole) - 4  # the 2 batches written before the crash are not encoded again
    d, _ = _direct(cache, ckpt, whole.sample_tokens.tolist())
    np.testing.assert_allclose(whole.descriptors, d, atol=1e-5)
    # a dataroot is preprocessed on the fly and gives the same map
    r = run("build-db", root, "--version", "v1.0-mini", "--set", "database", "--checkpoint", ckpt, "-o", tmp_path / "dr.h5")
    assert r.exit_code == 0, r.output
    dr = load(tmp_path / "dr.h5")
    assert dr.sample_tokens.tolist() == whole.sample_tokens.tolist()
    np.testing.assert_allclose(dr.descriptors, whole.descriptors, atol=1e-5)
    r = run("build-db", root, "--version", "v1.0-mini", "--scene", "scene-0202", "--checkpoint", ckpt, "-o", tmp_path / "sc.h5")
    assert r.exit_code == 0, r.output
    assert set(load(tmp_path / "sc.h5").scene_names.tolist()) == {"scene-0202"}


def test_image_fit_follows_the_checkpoint(encoded, tmp_path):
    """A model made for whole frames (image_fit=full) refuses a cropped cache with one line that
    says how to preprocess, writes nothing; on a dataroot it streams whole frames, equal to a
    cache preprocessed with --image-fit full."""
    import models

    root, cache, _ = encoded
    net = models.build_model("crplace", preset="tiny", image_size=HW, image_fit="full")
    ckpt = tmp_path / "full.pt"
    models.save_checkpoint(ckpt, net)
    r = run("build-db", cache, "--set", "database", "--checkpoint", ckpt, "-o", tmp_path / "m.h5")
    assert r.exit_code == 1 and "(crop)" in r.stderr and "--image-fit full" in r.stderr and "Traceback" not in r.output
    assert not (tmp_path / "m.h5").exists() and not (tmp_path / "m.h5.partial").exists()
    r = run("preprocess", root, "--version", "v1.0-mini", "-o", tmp_path / "full", "--image-size", "x".join(map(str, HW)),
            "--image-fit", "full")
    assert r.exit_code == 0, r.output
    r = run("build-db", tmp_path / "full", "--set", "database", "--checkpoint", ckpt, "-o", tmp_path / "m.h5")
    assert r.exit_code == 0, r.output
    r = run("build-db", root, "--version", "v1.0-mini", "--set", "database", "--checkpoint", ckpt, "-o", tmp_path / "dr.h5")
    assert r.exit_code == 0, r.output
    np.testing.assert_allclose(load(tmp_path / "dr.h5").descriptors, load(tmp_path / "m.h5").descriptors, atol=1e-5)
    d_crop, _ = _direct(cache, ckpt, load(tmp_path / "m.h5").sample_tokens.tolist())
    assert np.abs(d_crop - load(tmp_path / "m.h5").descriptors).max() > 1e-3   # the fit reaches the descriptor


def test_an_empty_pr_curve_plots_without_a_warning(tmp_path):
    import warnings

    from db import plots

    empty = {"recall": [], "precision": [], "f1": [], "thresholds": []}
    with warnings.catch_warnings():
        warnings.simplefilter("error")          # matplotlib's "No artists with labels" leaked to stderr under -q
        plots.plot_pr(tmp_path / "pr.png", {"q": empty})
    assert (tmp_path / "pr.png").stat().st_size > 0


def test_eval_warns_when_the_queries_are_map_samples(mapq):
    tmp = mapq[0]
    r = run("eval", tmp / "map.h5", tmp / "map.h5", "--json")
    assert r.exit_code == 0 and json.loads(r.stdout)["recall"]["1"] == 1.0
    assert "120 of 120 queries are also samples of the map" in r.stderr
    r = run("eval", tmp / "map.h5", tmp / "q.h5", "--json")
    assert r.exit_code == 0 and "also samples of the map" not in r.stderr
