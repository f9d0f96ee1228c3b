"""build-db --from-npz checks shape, dtype kind and value range of every array before writing."""
import numpy as np
import pytest

from db.store import load
from test_cmd_db import run

N = 10


def _base():
    rng = np.random.default_rng(0)
    return dict(descriptors=rng.random((N, 4)).astype("f4"), poses=rng.random((N, 2)),
                sample_tokens=np.array([f"t{i}" for i in range(N)]))


BAD = {  # case -> (arrays replacing the base ones, words the one-line error must hold)
    "yaw 1-D": (dict(yaw_signatures=np.ones(N, "f4")), "yaw_signatures has shape (10,)"),
    "yaw 2-D": (dict(yaw_signatures=np.ones((N, 8), "f4")), "yaw_signatures has shape (10, 8)"),
    "yaw NaN": (dict(yaw_signatures=np.full((N, 2, 8), np.nan, "f4")), "yaw_signatures row 0 holds NaN"),
    "conditions 300": (dict(conditions=np.full(N, 300)), "conditions row 0 is 300"),
    "conditions -1": (dict(conditions=np.r_[np.zeros(N - 1, int), -1]), "conditions row 9 is -1"),
    "complex descriptors": (dict(descriptors=np.ones((N, 4), "c8")), "descriptors has dtype complex64"),
    "string descriptors": (dict(descriptors=np.full((N, 4), "a")), "descriptors has dtype <U1"),
    "string poses": (dict(poses=np.full((N, 2), "a")), "poses has dtype <U1"),
    "string timestamps": (dict(timestamps=np.full(N, "x")), "timestamps has dtype <U1"),
    "float timestamps": (dict(timestamps=np.full(N, 1.5)), "timestamps has dtype float64"),
    "negative timestamp": (dict(timestamps=np.full(N, -5)), "timestamps row 0 is -5"),
    "scalar timestamps": (dict(timestamps=np.array(5)), "timestamps has shape ()"),
    "int tokens": (dict(sample_tokens=np.arange(N)), "sample_tokens has dtype int64"),
    "duplicate tokens": (dict(sample_tokens=np.array(["a"] * N)), "duplicates"),
    "empty token": (dict(sample_tokens=np.array([""] + [f"t{i}" for i in range(1, N)])), "sample_tokens row 0 is empty"),
    "non-UTF-8 tokens": (dict(sample_tokens=np.array([b"\xff%d" % i for i in range(N)])), "not UTF-8"),
    "NaN descriptor": (dict(descriptors=np.r_[np.ones((N - 1, 4)), np.full((1, 4), np.nan)].astype("f4")),
                       "descriptors row 9 holds NaN"),
    "Inf pose": (dict(poses=np.r_[np.zeros((N - 1, 2)), [[np.inf, 0]]]), "poses row 9 holds Inf"),
    "poses 4 columns": (dict(poses=np.zeros((N, 4))), "poses has shape (10, 4)"),
    "short poses": (dict(poses=np.zeros((N - 1, 2))), "poses has 9 rows"),
    "3-D descriptors": (dict(descriptors=np.zeros((N, 2, 2), "f4")), "non-empty N x D"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_arrays_are_refused_before_anything_is_written(tmp_path, case):
    arrays, words = BAD[case]
    a = _base()
    a.update(arrays)
    np.savez(tmp_path / "x.npz", **a)
    r = run("build-db", "--from-npz", tmp_path / "x.npz", "-o", tmp_path / "x.h5")
    assert r.exit_code == 1, r.output
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("crplace: error: ") and "x.npz" in err[0] and words in err[0], err
    assert "internal" not in err[0]
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "x.h5.partial").exists()


def test_good_arrays_of_other_dtypes_are_converted_exactly(tmp_path):
    a = _base()
    a.update(descriptors=np.arange(N * 4, dtype=np.int16).reshape(N, 4), conditions=np.array([0, 1, 2, 3] * 2 + [0, 0], np.uint16),
             timestamps=np.arange(N, dtype=np.uint32), sample_tokens=np.array([b"t%d" % i for i in range(N)]),
             yaw_signatures=np.ones((N, 2, 8), np.float64))
    np.savez(tmp_path / "ok.npz", **a, notes=np.arange(3))
    r = run("build-db", "--from-npz", tmp_path / "ok.npz", "-o", tmp_path / "ok.h5")
    assert r.exit_code == 0, r.output
    assert "'notes' is not used" in r.stderr
    m = load(tmp_path / "ok.h5")
    np.testing.assert_array_equal(m.descriptors, np.arange(N * 4).reshape(N, 4))
    assert m.sample_tokens.tolist() == [f"t{i}" for i in range(N)]
    assert m.yaw_signatures.shape == (N, 2, 8)
    assert m.conditions.tolist() == [0, 1, 2, 3] * 2 + [0, 0] and m.timestamps.tolist() == list(range(N))
