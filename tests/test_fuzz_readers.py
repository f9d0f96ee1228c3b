"""Fuzz of the PCD and table readers: random truncations and byte flips of real files.

The only outcomes allowed are a read (of the right shape) or the one-line CRPlaceError naming the
file; a fixed seed and a bounded count keep it to a few seconds in CI.
"""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from crplace_cli.errors import CRPlaceError
from crplace_cli.nuscenes import open_dataset, read_lidar_bin, read_radar_pcd

TRIALS = 60


def _mutants(data: bytes, rng):
    """Yield damaged copies: truncations (header and body) and 1-3 flipped bytes (biased to the start)."""
    for t in range(TRIALS):
        b = bytearray(data)
        if t % 3 == 0:
            yield bytes(b[:int(rng.integers(0, len(b)))])
            continue
        for _ in range(int(rng.integers(1, 4))):
            i = int(rng.integers(0, min(len(b), 400))) if t % 3 == 1 else int(rng.integers(0, len(b)))
            b[i] ^= int(rng.integers(1, 256))
        yield bytes(b)


def _one_line(e: CRPlaceError, name: str) -> None:
    msg = str(e)
    assert "\n" not in msg and name in msg, msg


def test_radar_pcd_reader_reads_or_gives_one_line(nusc_tiny, tmp_path):
    rng = np.random.default_rng(20240613)
    src = next(p for p in sorted((nusc_tiny.root / "samples").rglob("*.pcd")))
    good = read_radar_pcd(src, filtered=False)
    bad = tmp_path / "bad.pcd"
    read_ok = errors = 0
    for data in _mutants(src.read_bytes(), rng):
        bad.write_bytes(data)
        try:
            pts = read_radar_pcd(bad, filtered=False)
        except CRPlaceError as e:
            _one_line(e, "bad.pcd")
            errors += 1
            continue
        assert pts.ndim == 2 and pts.shape[1] == good.shape[1] and pts.dtype == good.dtype
        read_ok += 1
    assert errors > 0 and read_ok + errors == TRIALS


def test_lidar_reader_reads_or_gives_one_line(nusc_tiny, tmp_path):
    """A truncation at a whole point is a shorter sweep; anything else, or a flip that makes a
    value NaN / inf, is the one-line error; a flip to another finite float reads (nothing to see)."""
    rng = np.random.default_rng(11)
    src = next(p for p in sorted((nusc_tiny.root / "samples").rglob("*.pcd.bin")))
    good = read_lidar_bin(src)
    bad = tmp_path / "bad.pcd.bin"
    errors = 0
    for data in _mutants(src.read_bytes(), rng):
        bad.write_bytes(data)
        try:
            pts = read_lidar_bin(bad)
        except CRPlaceError as e:
            _one_line(e, "bad.pcd.bin")
            errors += 1
            continue
        assert pts.shape[1] == good.shape[1] and len(pts) == len(data) // 20 and np.isfinite(pts).all()
    assert errors > 0
    nan = good.copy()
    nan[3, 1] = np.nan
    bad.write_bytes(nan.astype("<f4").tobytes())
    with pytest.raises(CRPlaceError, match="not finite"):
        read_lidar_bin(bad)


@pytest.mark.parametrize("table", ["scene", "sample_data", "calibrated_sensor"])
def test_table_reader_reads_or_gives_one_line(nusc_tiny, tmp_path, table):
    rng = np.random.default_rng(7)
    root = tmp_path / "root"
    shutil.copytree(nusc_tiny.root / nusc_tiny.version, root / nusc_tiny.version)
    path = root / nusc_tiny.version / f"{table}.json"
    data = path.read_bytes()
    errors = 0
    for mutant in _mutants(data, rng):
        path.write_bytes(mutant)
        try:
            open_dataset(root, nusc_tiny.version)
        except CRPlaceError as e:
            _one_line(e, nusc_tiny.version)
            errors += 1
    assert errors > 0
