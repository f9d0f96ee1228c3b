"""benchmarks/offset_separation.py: the per-offset separation of descriptors from far pairs."""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from offset_separation import separation  # noqa: E402


def test_a_descriptor_that_encodes_position_separates_near_from_far_and_a_random_one_does_not():
    rng = np.random.default_rng(0)
    db_xy = rng.uniform(0, 400, (300, 2))
    q_xy = db_xy[:60] + rng.normal(0, 1.0, (60, 2))
    args = (q_xy, db_xy, ["q"] * 60, ["d"] * 300)
    smooth = lambda xy: np.concatenate([np.sin(xy / 40.0), np.cos(xy / 40.0)], 1)  # near places: near descriptors
    rows = separation(smooth(q_xy), smooth(db_xy), *args)
    assert rows[0]["bin_m"] == [0, 2] and rows[-1]["bin_m"] == [100.0, None]
    assert rows[0]["far_closer"] < 0.05 and rows[0]["median"] < rows[-1]["median"]
    rand = separation(rng.normal(size=(60, 8)), rng.normal(size=(300, 8)), *args)
    assert 0.2 < rand[0]["far_closer"] < 0.8
    # pairs of the same scene are left out
    same = separation(smooth(q_xy), smooth(db_xy), q_xy, db_xy, ["d"] * 60, ["d"] * 300)
    assert same == [{"bin_m": [100.0, None], "pairs": 0, "median": same[0]["median"], "far_closer": 0.5}]
