"""Radar PCD and LiDAR .pcd.bin parsing: devkit-equal values on crafted files, and clear errors."""
from __future__ import annotations

import struct

import numpy as np
import pytest

from crplace_cli.errors import CRPlaceError
from crplace_cli.nuscenes import (RADAR_FIELDS, read_lidar_bin, read_radar_pcd, write_lidar_bin,
                                  write_radar_pcd)
from crplace_cli.nuscenes.pcd import radar_header
from conftest import radar_sweep_points

SIZES = (4, 4, 4, 1, 2, 4, 4, 4, 4, 4, 1, 1, 1, 1, 1, 1, 1, 1)
TYPES = "F F F I I F F F F F I I I I I I I I".split()
LUT = {"F": {2: "e", 4: "f", 8: "d"}, "I": {1: "b", 2: "h", 4: "i", 8: "q"}, "U": {1: "B", 2: "H", 4: "I", 8: "Q"}}


def devkit_style_decode(path, filtered=True):
    """Reference: the devkit's algorithm (header by line index, struct per value, NaN-first = empty,
    then the invalid/dynprop/ambig filters), written out independently as an oracle."""
    with open(path, "rb") as f:
        meta = []
        for line in f:
            line = line.strip().decode("utf-8")
            meta.append(line)
            if line.startswith("DATA"):
                break
        data = f.read()
    sizes = [int(s) for s in meta[3].split(" ")[1:]]
    types = meta[4].split(" ")[1:]
    width = int(meta[6].split(" ")[1])
    fmt = "<" + "".join(LUT[t][s] for t, s in zip(types, sizes))
    step = struct.calcsize(fmt)
    points = [struct.unpack(fmt, data[i * step:(i + 1) * step]) for i in range(width)]
    if np.any(np.isnan(np.array(points[0], dtype=float))):
        return np.zeros((0, len(types)))
    pts = np.array(points, dtype=float)
    if filtered:
        pts = pts[[p in [0] for p in pts[:, -4]]]
        pts = pts[[p in range(7) for p in pts[:, 3]]]
        pts = pts[[p in [3] for p in pts[:, 11]]]
    return pts


def write_pcd(path, fields, sizes, types, rows, width=None, data="binary", height=1, trailing=b"\n", counts=None):
    """A PCD file with any fields/types, packed with struct (independent of the writer)."""
    width = len(rows) if width is None else width
    counts = counts or ["1"] * len(fields)
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
              f"FIELDS {' '.join(fields)}\nSIZE {' '.join(map(str, sizes))}\nTYPE {' '.join(types)}\n"
              f"COUNT {' '.join(counts)}\nWIDTH {width}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\n"
              f"POINTS {width}\nDATA {data}\n").encode()
    fmt = "<" + "".join(LUT[t][s] for t, s in zip(types, sizes))
    path.write_bytes(header + b"".join(struct.pack(fmt, *r) for r in rows) + trailing)
    return path


def radar_rows(pts):
    return [tuple(int(v) if t == "I" else float(v) for v, t in zip(row, TYPES)) for row in pts]


def test_radar_file_equals_devkit_algorithm_filtered_and_not(tmp_path):
    pts = radar_sweep_points(np.random.default_rng(1), 200)
    pts[0, 3], pts[1, 3] = 7, 6            # dyn_prop 7 is filtered, 6 kept
    pts[2, 4], pts[3, 4] = -32768, 32767    # int16 extremes
    pts[4, 12], pts[5, 12] = -128, 127      # int8 extremes
    path = write_pcd(tmp_path / "r.pcd", RADAR_FIELDS, SIZES, TYPES, radar_rows(pts))
    for filtered in (True, False):
        ours = read_radar_pcd(path, filtered=filtered)
        ref = devkit_style_decode(path, filtered=filtered)
        assert ours.dtype == np.float64 and ours.shape[1] == 18
        np.testing.assert_array_equal(ours, ref)
    assert len(read_radar_pcd(path)) < len(read_radar_pcd(path, filtered=False)) == 200


def test_filters_keep_exactly_the_devkit_default_states(tmp_path):
    rows = []
    for inv in (0, 1, 4):
        for dyn in range(8):
            for amb in range(5):
                p = np.zeros(18)
                p[[0, 1, 2, 3, 11, 14]] = (1.0, 2.0, 0.5, dyn, amb, inv)
                rows.append(p)
    path = write_pcd(tmp_path / "s.pcd", RADAR_FIELDS, SIZES, TYPES, radar_rows(np.array(rows)))
    kept = read_radar_pcd(path)
    assert len(kept) == 7                   # invalid 0, dyn_prop 0..6, ambig 3
    assert set(kept[:, 3]) == set(range(7)) and set(kept[:, 11]) == {3} and set(kept[:, 14]) == {0}
    assert len(read_radar_pcd(path, filtered=False)) == 3 * 8 * 5
    assert len(read_radar_pcd(path, dynprop_states=[0, 2, 6])) == 3


def test_all_pcd_field_types(tmp_path):
    types = [("F", 2), ("F", 4), ("F", 8), ("I", 1), ("I", 2), ("I", 4), ("I", 8), ("U", 1), ("U", 2), ("U", 4), ("U", 8)]
    fields = [f"f{i}" for i in range(len(types))]
    rows = [(1.5, -2.25, 1e300, -128, -32768, -2**31, -2**53, 255, 65535, 2**32 - 1, 2**53),
            (0.0, 3.0e38, -7.125, 127, 32767, 2**31 - 1, 2**53, 0, 0, 0, 0)]
    path = write_pcd(tmp_path / "t.pcd", fields, [s for _, s in types], [t for t, _ in types], rows)
    ours = read_radar_pcd(path, filtered=False)
    np.testing.assert_array_equal(ours, devkit_style_decode(path, filtered=False))
    np.testing.assert_array_equal(ours[0, 3:], np.array(rows[0][3:], dtype=float))
    with pytest.raises(CRPlaceError, match="not the nuScenes radar fields"):
        read_radar_pcd(path, filtered=True)


def test_empty_clouds(tmp_path):
    pts = radar_sweep_points(np.random.default_rng(2), 3)
    nan_first = pts.copy()
    nan_first[0, 0] = np.nan
    p1 = write_pcd(tmp_path / "nan.pcd", RADAR_FIELDS, SIZES, TYPES, radar_rows(nan_first))
    assert read_radar_pcd(p1, filtered=False).shape == (0, 18)
    assert devkit_style_decode(p1, filtered=False).shape == (0, 18)
    nan_later = pts.copy()
    nan_later[1, 5] = np.nan                # only the first point marks 'empty'
    p2 = write_pcd(tmp_path / "nan2.pcd", RADAR_FIELDS, SIZES, TYPES, radar_rows(nan_later))
    assert read_radar_pcd(p2, filtered=False).shape == (3, 18)
    p3 = write_pcd(tmp_path / "w0.pcd", RADAR_FIELDS, SIZES, TYPES, [])
    assert read_radar_pcd(p3).shape == (0, 18)
    p4 = write_radar_pcd(tmp_path / "written_empty.pcd", np.zeros((0, 18)))
    assert read_radar_pcd(p4, filtered=False).shape == (0, 18)
    assert devkit_style_decode(p4, filtered=False).shape == (0, 18)


def test_truncated_and_malformed(tmp_path):
    pts = radar_sweep_points(np.random.default_rng(3), 10)
    good = write_pcd(tmp_path / "good.pcd", RADAR_FIELDS, SIZES, TYPES, radar_rows(pts))
    data = good.read_bytes()
    short = tmp_path / "short.pcd"
    short.write_bytes(data[:-50])
    with pytest.raises(CRPlaceError, match=r"short\.pcd: truncated"):
        read_radar_pcd(short)
    # exactly the points but no trailing byte: accepted
    exact = tmp_path / "exact.pcd"
    exact.write_bytes(data[:-1])
    np.testing.assert_array_equal(read_radar_pcd(exact, filtered=False), pts)
    bad_cases = {
        "nodata.pcd": data[:data.index(b"DATA")],
        "garbage.pcd": bytes(range(256)) * 4,
        "ascii.pcd": data.replace(b"DATA binary", b"DATA ascii"),
        "height.pcd": data.replace(b"HEIGHT 1", b"HEIGHT 2"),
        "sizes.pcd": data.replace(b"SIZE 4 4 4 1 2", b"SIZE 4 4 4 1"),
        "type.pcd": data.replace(b"TYPE F F F I", b"TYPE F F F X"),
        "width.pcd": data.replace(b"WIDTH 10", b"WIDTH ten"),
        "count.pcd": data.replace(b"COUNT 1", b"COUNT 2"),
    }
    for name, content in bad_cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(CRPlaceError) as e:
            read_radar_pcd(tmp_path / name)
        assert name in str(e.value) and "\n" not in str(e.value), name
    with pytest.raises(CRPlaceError, match="missing.pcd: file not found"):
        read_radar_pcd(tmp_path / "missing.pcd")


def test_writer_round_trip_header_and_trailing_byte(tmp_path):
    pts = radar_sweep_points(np.random.default_rng(4), 25)
    path = write_radar_pcd(tmp_path / "w.pcd", pts)
    raw = path.read_bytes()
    header = radar_header(25)
    assert raw.startswith(header) and header.count(b"\n") == 11
    assert len(raw) == len(header) + 25 * 43 + 1        # one trailing byte
    np.testing.assert_array_equal(read_radar_pcd(path, filtered=False), pts)
    np.testing.assert_array_equal(read_radar_pcd(path, filtered=False), devkit_style_decode(path, False))
    with pytest.raises(ValueError):
        write_radar_pcd(tmp_path / "bad.pcd", np.zeros((3, 17)))
    big = pts.copy()
    big[0, 3] = 300                                       # dyn_prop is int8
    with pytest.raises(ValueError, match="dyn_prop"):
        write_radar_pcd(tmp_path / "bad2.pcd", big)
    assert not (tmp_path / "bad2.pcd").exists()


def test_lidar_bin(tmp_path):
    pts = np.random.default_rng(5).normal(size=(33, 5)).astype(np.float32)
    path = write_lidar_bin(tmp_path / "l.pcd.bin", pts)
    back = read_lidar_bin(path)
    assert back.dtype == np.float32 and back.shape == (33, 5)
    np.testing.assert_array_equal(back, pts)
    np.testing.assert_array_equal(np.fromfile(path, dtype=np.float32).reshape(-1, 5), pts)
    four = read_lidar_bin(write_lidar_bin(tmp_path / "l4.pcd.bin", pts[:, :4]))
    np.testing.assert_array_equal(four[:, 4], 0)
    (tmp_path / "t.pcd.bin").write_bytes(path.read_bytes()[:-3])
    with pytest.raises(CRPlaceError, match=r"t\.pcd\.bin: truncated"):
        read_lidar_bin(tmp_path / "t.pcd.bin")
    with pytest.raises(CRPlaceError, match="file not found"):
        read_lidar_bin(tmp_path / "none.pcd.bin")
