"""Non-learned baselines: nearest neighbour by hand, and a sample always finds itself."""
import numpy as np

from crplace_cli import baselines
from crplace_cli.nuscenes.tables import open_dataset


def test_top1_hits_by_hand():
    db = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    db_xy = np.array([[0.0, 0.0], [100.0, 0.0], [0.0, 9.0]])
    q = np.array([[0.9, 0.1], [0.1, 0.8], [0.0, 0.1]])
    q_xy = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 9.5]])
    # nearest descriptors: 1 (100 m away: wrong), 2 (9 m: right, inclusive), 0 (9.5 m: wrong)
    assert baselines.top1_hits(q, q_xy, db, db_xy).tolist() == [False, True, False]
    r = baselines.by_condition(np.array([True, False, True, True]), np.array([True, True, False, False]),
                               np.array([False, False, False, True]))
    assert r == {"all": 0.75, "clear": 1.0, "rain": 0.5, "night": 1.0}


def test_every_sample_retrieves_itself(nusc_tiny):
    ds = open_dataset(nusc_tiny.root, nusc_tiny.version)
    toks = [t for scene in nusc_tiny.sample_tokens.values() for t in scene][:6]
    xy = np.array([[100.0 * i, 0.0] for i in range(len(toks))])  # far apart: only itself is within 9 m
    none = np.zeros(len(toks), bool)
    res = baselines.score(ds, toks, toks, xy, xy, none, none)
    assert res["camera"]["all"] == 1.0 and res["radar"]["all"] == 1.0
    d = [baselines.camera_descriptor(ds, ds.get("sample", t)) for t in toks[:2]]
    assert d[0].shape == (6 * 32 * 18,) and not np.allclose(d[0], d[1])


def test_cache_thumbnail_reads_the_model_input(tmp_path):
    """cache_camera_descriptor thumbnails the cache's images: a whole-frame (--image-fit full)
    cache gives nearly the frames' own descriptor, BEVFusion's bottom crop a farther one, and the
    benchmark prints both beside the frames'."""
    import json

    from conftest_split import make_dataset
    from crplace_cli.cache import SampleCache
    from crplace_cli.preprocess import PreprocessConfig, preprocess

    fx = make_dataset(tmp_path / "nus")
    ds = open_dataset(fx.root, "v1.0-mini")
    caches = {}
    for fit in ("full", "crop"):
        caches[fit] = tmp_path / fit
        preprocess(fx.root, ["v1.0-mini"], caches[fit], PreprocessConfig(sweeps=1, image_size=(64, 192), image_fit=fit))
    toks = SampleCache(caches["full"]).tokens("database")
    for t in toks:
        frames = baselines.camera_descriptor(ds, ds.get("sample", t))
        near = {fit: np.linalg.norm(baselines.cache_camera_descriptor(SampleCache(c), t) - frames) for fit, c in caches.items()}
        assert near["full"] < 0.5 * near["crop"], near
    # random-cnn: on frames already at its input size, the dataset's and the cache's forms agree
    # exactly; on the whole-frame cache (64 x 192, its input size) nearly, the crop farther
    t = toks[0]
    sample = ds.get("sample", t)
    from PIL import Image

    frames = []
    for ch in baselines.CAMERAS:
        with Image.open(ds.path(ds.sample_data(sample, ch))) as im:
            frames.append(np.asarray(im.convert("RGB").resize(baselines.RANDOM_CNN_SIZE, Image.BILINEAR)))
    want = baselines.random_cnn_descriptor(ds, sample)
    assert want.shape == (6 * 512,) and np.allclose(baselines.random_cnn_frames(frames), want, atol=1e-6)
    near = {fit: np.linalg.norm(baselines.cache_random_cnn_descriptor(SampleCache(c), t) - want) for fit, c in caches.items()}
    assert near["full"] < 0.5 * near["crop"], near
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "input_thumbnail.py"
    out = subprocess.run([sys.executable, str(script), str(caches["full"]), str(caches["crop"]), "--dataroot",
                          str(fx.root), "--set", "database", "--json"], capture_output=True, text=True, check=True)
    rows = json.loads(out.stdout)["rows"]
    assert [r["fit"] for r in rows] == ["-", "full", "crop"]
    assert rows[0]["r1"] == 1.0 and rows[1]["r1"] == 1.0   # database against itself: every frame finds itself


def test_random_cnn_baseline_is_fixed_per_camera_and_leaves_the_rng_alone(nusc_tiny):
    import torch

    ds = open_dataset(nusc_tiny.root, nusc_tiny.version)
    toks = [t for scene in nusc_tiny.sample_tokens.values() for t in scene][:4]
    torch.manual_seed(123)
    state = torch.random.get_rng_state()
    d = np.stack([baselines.random_cnn_descriptor(ds, ds.get("sample", t)) for t in toks])
    assert torch.equal(torch.random.get_rng_state(), state)            # the caller's draws are unchanged
    assert d.shape == (4, 6 * 512) and d.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(d.reshape(4, 6, 512), axis=2), 6 ** -0.5, rtol=1e-5)
    assert not np.allclose(d[0], d[1])
    # the same network in a fresh process state: the same descriptor (seeded, not drawn anew)
    baselines._RANDOM_CNN.clear()
    np.testing.assert_allclose(baselines.random_cnn_descriptor(ds, ds.get("sample", toks[0])), d[0], rtol=1e-5, atol=1e-6)
    xy = np.array([[100.0 * i, 0.0] for i in range(len(toks))])
    none = np.zeros(len(toks), bool)
    assert baselines.score(ds, toks, toks, xy, xy, none, none, which=("random-cnn",))["random-cnn"]["all"] == 1.0
