"""query / build-db on a dataroot with --scene / --sample: only those samples are read, in memory, with
the same arrays (and so descriptors) as through a cache; names checked first; any location."""
import json

import numpy as np
import pytest
from click.testing import CliRunner

from crplace_cli.cli import cli
from db.store import load

HW = (64, 160)


def run(*args, input=None):
    return CliRunner().invoke(cli, [str(a) for a in args], input=input)


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    """Two Boston scenes (split + cached) and one Singapore scene, a tiny model, a map of the cache."""
    import models
    from conftest_split import SceneSpec, make_dataset
    from crplace_cli.preprocess import PreprocessConfig, preprocess

    scenes = (SceneSpec("scene-0201", "boston-seaport", 0.0, speed=6.0, n_samples=9),
              SceneSpec("scene-0202", "boston-seaport", 120.0, y=1.0, speed=6.0, n_samples=9, description="Rain"),
              SceneSpec("scene-0203", "singapore-onenorth", 10.0, n_samples=5))
    base = tmp_path_factory.mktemp("city")
    fx = make_dataset(base / "root", scenes=scenes, lidar_points=100)
    preprocess(base / "root", ["v1.0-mini"], base / "cache", PreprocessConfig(image_size=HW))
    models.save_checkpoint(base / "best.pt", models.build_model("crplace", preset="tiny", image_size=HW))
    r = run("build-db", base / "cache", "--checkpoint", base / "best.pt", "-o", base / "map.h5")
    assert r.exit_code == 0, r.output
    return base, fx


@pytest.fixture()
def reads(monkeypatch):
    """Tokens that preprocess.process_sample is called on (the sensor-file reads)."""
    from crplace_cli import preprocess

    seen = []
    real = preprocess.process_sample

    def counting(ds, token, cfg, **kw):
        seen.append(token)
        return real(ds, token, cfg, **kw)

    monkeypatch.setattr(preprocess, "process_sample", counting)
    return seen


def test_streamed_batch_equals_the_cached_batch(city):
    """The in-memory path gives the very tensors the cache gives (images through the same JPEG)."""
    from crplace_cli.cache import SampleCache
    from crplace_cli.dataroot import DatarootSamples

    base, _ = city
    src = DatarootSamples(str(base / "root"), ["v1.0-mini"], HW)
    with SampleCache(base / "cache") as c:
        toks = c.tokens("database")[:3]
        a, b = src.batch(toks, with_depth=True), c.batch(toks, with_depth=True)
        meta = c.meta(toks)
    for f in ("images", "intrinsics", "cam2lidar", "img_aug", "radar_points", "radar_batch", "dynamic_points",
              "dynamic_batch", "depth"):
        np.testing.assert_array_equal(getattr(a, f).numpy(), getattr(b, f).numpy(), err_msg=f)
    assert a.dynamic_points.shape[0] > 0 and a.depth.count_nonzero() > 0  # the comparison covers something
    m = src.meta(toks)
    np.testing.assert_array_equal(m["poses"], meta["poses"])
    np.testing.assert_array_equal(m["timestamps"], meta["timestamps"])
    np.testing.assert_array_equal(m["conditions"], meta["conditions"])
    assert m["scene_names"] == meta["scene_names"]


def test_scene_from_dataroot_equals_scene_from_cache(city, tmp_path, reads):
    base, fx = city
    r = run("build-db", base / "cache", "--scene", "scene-0202", "--checkpoint", base / "best.pt", "-o", tmp_path / "c.h5")
    assert r.exit_code == 0, r.output
    assert reads == []  # a cache is read, not the dataroot
    # --loader-workers 0: the reads are counted in this process (workers would read the same, elsewhere)
    r = run("build-db", base / "root", "--scene", "scene-0202", "--checkpoint", base / "best.pt", "-o", tmp_path / "d.h5",
            "--batch-size", 4, "--loader-workers", 0)
    assert r.exit_code == 0, r.output
    assert reads == fx.sample_tokens["scene-0202"]  # every sample of the scene, once, in order; nothing else
    c, d = load(tmp_path / "c.h5"), load(tmp_path / "d.h5")
    assert d.sample_tokens.tolist() == fx.sample_tokens["scene-0202"]  # no split: scene ends kept
    row = {t: i for i, t in enumerate(d.sample_tokens.tolist())}
    rows = [row[t] for t in c.sample_tokens.tolist()]
    assert 0 < len(rows) < len(d)  # the cache holds the trimmed scene
    np.testing.assert_allclose(d.descriptors[rows], c.descriptors, atol=1e-6)
    np.testing.assert_allclose(d.yaw_signatures[rows], c.yaw_signatures, atol=1e-6)
    np.testing.assert_array_equal(d.poses[rows], c.poses)
    assert set(d.scene_names.tolist()) == {"scene-0202"} and (d.conditions == 1).all()  # rain
    assert d.attrs["locations"] == "boston-seaport"


def test_query_a_scene_of_another_location(city, reads):
    base, fx = city
    r = run("query", base / "map.h5", base / "root", "--scene", "scene-0203", "--top-k", 2, "--json")
    assert r.exit_code == 0, r.output
    recs = [json.loads(x) for x in r.stdout.splitlines()]
    assert [x["query"] for x in recs] == fx.sample_tokens["scene-0203"] == reads
    assert all(len(x["matches"]) == 2 for x in recs)
    warning = [x for x in r.stderr.splitlines() if "singapore-onenorth" in x]
    assert len(warning) == 1 and "boston-seaport" in warning[0] and str(base / "map.h5") in warning[0]
    assert "crplace-" not in r.stderr and "/tmp" not in r.stderr.replace(str(base), "")  # names only the user's files
    # a query set of the map's own location gives no such warning
    r = run("query", base / "map.h5", base / "root", "--scene", "scene-0201", "--top-k", 2, "--json")
    assert r.exit_code == 0, r.output
    assert len(r.stdout.splitlines()) == 9 and "queries from" not in r.stderr


def test_samples_from_stdin_and_arguments(city, tmp_path, reads):
    base, fx = city
    a, b = fx.sample_tokens["scene-0201"][3], fx.sample_tokens["scene-0203"][0]
    r = run("query", base / "map.h5", base / "root", "--sample", "-", "--json", "-q", input=f"{b}\n\n  {a}\n{b}\n")
    assert r.exit_code == 0, r.output
    assert [json.loads(x)["query"] for x in r.stdout.splitlines()] == [b, a] == reads
    # --scene and --sample together: the scene's samples, then the extra token (once)
    c = fx.sample_tokens["scene-0202"][0]
    r = run("build-db", base / "root", "--scene", "scene-0203", "--sample", c, "--sample", b,
            "--checkpoint", base / "best.pt", "-o", tmp_path / "m.h5")
    assert r.exit_code == 0, r.output
    assert load(tmp_path / "m.h5").sample_tokens.tolist() == fx.sample_tokens["scene-0203"] + [c]
    assert load(tmp_path / "m.h5").attrs["locations"] == "boston-seaport,singapore-onenorth"
    r = run("query", base / "map.h5", base / "root", "--sample", "-", input="\n")
    assert r.exit_code == 1 and r.stderr.strip() == "crplace: error: --sample -: no sample tokens on stdin (one a line)"


@pytest.fixture()
def no_work(monkeypatch):
    """Fail the test if a sensor file is read or the model is loaded."""
    from crplace_cli import encode, preprocess

    def boom(*a, **k):
        raise AssertionError("work started before the names were checked")

    monkeypatch.setattr(preprocess, "process_sample", boom)
    monkeypatch.setattr(encode, "load_model", boom)


def test_unknown_names_fail_first_in_one_line(city, tmp_path, no_work):
    base, fx = city
    root = base / "root"
    r = run("query", base / "map.h5", root, "--scene", "scene-203")
    assert r.exit_code == 1
    line, = r.stderr.strip().splitlines()
    assert line.startswith(f"crplace: error: {root} (v1.0-mini): no scene 'scene-203'; closest: scene-0203, ")
    r = run("query", base / "map.h5", root, "--scene", "Boston")
    assert r.stderr.strip() == (f"crplace: error: {root} (v1.0-mini): no scene 'Boston'; it has 3 scenes, "
                                "e.g. scene-0201, scene-0202, scene-0203")
    r = run("build-db", root, "--scene", "scene-0201", "--scene", "elsewhere", "--scene", "nope",
            "--checkpoint", base / "best.pt", "-o", tmp_path / "x.h5")
    assert r.exit_code == 1 and len(r.stderr.strip().splitlines()) == 1
    assert "no scene 'elsewhere' (and 1 more unknown)" in r.stderr and "v1.0-mini" in r.stderr
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "x.h5.partial").exists()
    good = fx.sample_tokens["scene-0201"][0]
    r = run("query", base / "map.h5", root, "--sample", "-", input=f"{good}\nbad-token\n")
    assert r.exit_code == 1 and r.stderr.strip() == f"crplace: error: {root} (v1.0-mini): no sample 'bad-token'"
    # a cache is checked the same way
    r = run("query", base / "map.h5", base / "cache", "--scene", "scene-0203")
    assert r.exit_code == 1 and f"{base / 'cache'}: no scene 'scene-0203'" in r.stderr


def test_set_is_not_used_with_a_selection(city, tmp_path):
    base, fx = city
    r = run("build-db", base / "root", "--set", "test", "--scene", "scene-0203", "--checkpoint", base / "best.pt",
            "-o", tmp_path / "s.h5")
    assert r.exit_code == 0, r.output
    assert "--set test is not used with --scene/--sample" in r.stderr
    assert load(tmp_path / "s.h5").sample_tokens.tolist() == fx.sample_tokens["scene-0203"]
    r = run("build-db", base / "root", "--set", "bogus", "--checkpoint", base / "best.pt", "-o", tmp_path / "b.h5")
    assert r.exit_code == 1 and "--set 'bogus'" in r.stderr


def test_select_tokens_reference():
    """The selection rule on a hand-made table: scenes in the order asked, then tokens, each once."""
    from crplace_cli.dataroot import select_tokens

    order = [("a1", "A"), ("b1", "B"), ("a2", "A"), ("c1", "C")]
    assert select_tokens(order, ["C", "A"], ["b1", "a1"]) == ["c1", "a1", "a2", "b1"]
    assert select_tokens(order, (), ["c1", "c1"]) == ["c1"]


def test_a_cache_without_samples_h5_is_not_called_a_dataroot(tmp_path):
    from crplace_cli.dataroot import versions_of
    from crplace_cli.errors import CRPlaceError

    (tmp_path / "split.json").write_text("{}")
    with pytest.raises(CRPlaceError, match="a sample cache without samples.h5 .*preprocess again"):
        versions_of(str(tmp_path), None)
    (tmp_path / "split.json").unlink()
    with pytest.raises(CRPlaceError, match="no nuScenes version folder"):
        versions_of(str(tmp_path), None)
