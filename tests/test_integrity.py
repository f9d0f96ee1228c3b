"""A damaged descriptor file never gives a result: every result-changing dataset is hashed, and
damaged HDF5 metadata gives the one-line "file is damaged" error (seeded fuzz, bounded count)."""
import shutil

import h5py
import numpy as np
import pytest

from test_cmd_db import run

N = 60


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    t = tmp_path_factory.mktemp("integrity")
    rng = np.random.default_rng(0)
    np.savez(t / "m.npz", descriptors=rng.normal(size=(N, 8)).astype("f4"),
             poses=np.c_[np.arange(N) * 5.0, np.zeros(N)], sample_tokens=np.array([f"m{i}" for i in range(N)]),
             scene_names=np.array([f"s{i // 10}" for i in range(N)]), timestamps=np.arange(N),
             conditions=(np.arange(N) % 4).astype("u1"), yaw_signatures=rng.normal(size=(N, 2, 8)).astype("f4"))
    for kind in ("flat", "hnsw"):
        r = run("build-db", "--from-npz", t / "m.npz", "-o", t / f"{kind}.h5", "--index", kind)
        assert r.exit_code == 0, r.output
    return t


def _flip_raw(path, dataset, byte=3):
    """Flip one byte of a dataset's first chunk in the raw file (as a disk error would)."""
    with h5py.File(path, "r") as f:
        off = f[dataset].id.get_chunk_info(0).byte_offset
    with open(path, "r+b") as fh:
        fh.seek(off + byte)
        b = fh.read(1)
        fh.seek(off + byte)
        fh.write(bytes([b[0] ^ 0x40]))


def _one_line_error(r):
    lines = r.stderr.strip().splitlines()
    return r.exit_code == 1 and lines and lines[-1].startswith("crplace: error: ") and "internal" not in r.stderr


@pytest.mark.parametrize("dataset,cmd", [("poses", "eval"), ("timestamps", "info"), ("conditions", "eval"),
                                         ("scene_names", "info"), ("sample_tokens", "query"),
                                         ("yaw_signatures", "query"), ("descriptors", "eval")])
def test_a_flipped_byte_in_any_dataset_is_refused(good, tmp_path, dataset, cmd):
    bad = tmp_path / "bad.h5"
    shutil.copy(good / "flat.h5", bad)
    _flip_raw(bad, dataset)
    args = {"eval": ("eval", good / "flat.h5", bad, "--by-condition"), "query": ("query", bad, bad, "--json"),
            "info": ("info", bad)}[cmd]
    if dataset == "poses":
        args = ("eval", bad, good / "flat.h5")  # the map's poses
    r = run(*args)
    assert _one_line_error(r), r.output
    assert dataset in r.stderr and "bad.h5" in r.stderr and any(w in r.stderr for w in ("sha256", "NaN", "damaged"))


def test_flipped_index_bytes_are_rebuilt_not_used(good, tmp_path):
    bad = tmp_path / "bad.h5"
    shutil.copy(good / "hnsw.h5", bad)
    with h5py.File(bad, "r") as f:
        off, size = f["index/bytes"].id.get_offset(), f["index/bytes"].shape[0]
    with open(bad, "r+b") as fh:  # the middle of the graph's neighbour lists
        fh.seek(off + size // 2)
        fh.write(b"\xff\xff\xff\x7f")
    want = run("query", good / "hnsw.h5", good / "hnsw.h5", "--json", "--top-k", 3).stdout
    r = run("query", bad, good / "hnsw.h5", "--json", "--top-k", 3)
    assert r.exit_code == 0 and "damaged; rebuilt" in r.stderr, r.output
    assert r.stdout == want


def test_fuzzed_files_give_the_same_result_or_one_line(good, tmp_path):
    """Random byte flips (biased to the metadata at both ends) and truncations of a real map."""
    rng = np.random.default_rng(1234)
    data = (good / "flat.h5").read_bytes()
    want = {c: run(c, good / "flat.h5", good / "flat.h5", "--json").stdout for c in ("query", "eval")}
    assert all(want.values())
    bad = tmp_path / "bad.h5"
    outcomes = {"same": 0, "error": 0}
    for trial in range(24):
        b = bytearray(data)
        if trial % 4 == 3:
            b = b[:int(rng.integers(0, len(b)))]
        else:
            for _ in range(int(rng.integers(1, 4))):
                edge = int(rng.integers(0, 4096))
                i = [edge, len(b) - 1 - edge, int(rng.integers(0, len(b)))][trial % 3]
                b[i] ^= int(rng.integers(1, 256))
        bad.write_bytes(bytes(b))
        for c in ("query", "eval"):
            r = run(c, bad, bad, "--json")
            if r.exit_code == 0:
                assert r.stdout == want[c], (trial, c)  # a flip in unused bytes: the very same answer
                outcomes["same"] += 1
            else:
                assert _one_line_error(r), (trial, c, r.output)
                outcomes["error"] += 1
    assert outcomes["error"] > 0  # the fuzz did reach something that matters
