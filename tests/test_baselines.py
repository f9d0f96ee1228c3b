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
