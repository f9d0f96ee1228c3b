"""nuScenes radar `.pcd` files (PCD v0.7, binary), read and written without per-point Python loops.

Layout (DESIGN §3): an ASCII header of 11 lines, then WIDTH packed little-endian points of 43
bytes with the 18 fields below, then (in real files) at least one trailing byte. The official
devkit's `RadarPointCloud.from_file` decodes point by point with `struct`; `read_radar_pcd` gives
the same values (float64, the file's field order) from one `np.frombuffer` over a structured dtype.
"""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from crplace_cli.errors import CRPlaceError
from crplace_cli.nuscenes._files import atomic_write_bytes, read_bytes

RADAR_FIELDS = ("x", "y", "z", "dyn_prop", "id", "rcs", "vx", "vy", "vx_comp", "vy_comp",
                "is_quality_valid", "ambig_state", "x_rms", "y_rms", "invalid_state", "pdh0",
                "vx_rms", "vy_rms")
RADAR_SIZES = (4, 4, 4, 1, 2, 4, 4, 4, 4, 4, 1, 1, 1, 1, 1, 1, 1, 1)
RADAR_TYPES = ("F", "F", "F", "I", "I", "F", "F", "F", "F", "F", "I", "I", "I", "I", "I", "I", "I", "I")
COL = {name: i for i, name in enumerate(RADAR_FIELDS)}   # column index of each field in the (N, 18) array

# The devkit's default filters (RadarPointCloud.invalid_states / dynprop_states / ambig_states).
DEFAULT_INVALID_STATES = (0,)
DEFAULT_DYNPROP_STATES = tuple(range(7))
DEFAULT_AMBIG_STATES = (3,)

_NUMPY_TYPE = {("F", 2): "<f2", ("F", 4): "<f4", ("F", 8): "<f8",
               ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8",
               ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8"}
RADAR_DTYPE = np.dtype({"names": list(RADAR_FIELDS),
                        "formats": [_NUMPY_TYPE[t, s] for t, s in zip(RADAR_TYPES, RADAR_SIZES)]})
assert RADAR_DTYPE.itemsize == 43


class _HeaderError(ValueError):
    """A header problem; the caller adds the file name."""


@functools.lru_cache(maxsize=4096)
def _header_info(header: bytes) -> tuple[np.dtype, int, tuple]:
    """(point dtype, number of points, (block dtype, block spans, integer fields)) of a PCD header
    (the bytes up to and including the DATA line). Cached: real files share a few headers."""
    meta: dict[str, list[str]] = {}
    try:
        lines = header.decode("ascii").split("\n")
    except UnicodeDecodeError:
        raise _HeaderError("malformed radar PCD header (non-ASCII bytes before 'DATA')") from None
    first = lines[0].strip()
    if not (first.startswith("#") or first.startswith("VERSION")):
        raise _HeaderError(f"not a PCD file (first line {first[:30]!r})")
    for line in lines:
        line = line.strip()
        if line and not line.startswith("#"):
            key, *values = line.split()
            meta[key.upper()] = values
    for key in ("FIELDS", "SIZE", "TYPE", "WIDTH", "HEIGHT"):
        if key not in meta:
            raise _HeaderError(f"malformed radar PCD header (no {key} line)")
    fields, sizes, types = meta["FIELDS"], meta["SIZE"], meta["TYPE"]
    counts = meta.get("COUNT", ["1"] * len(fields))
    if not (len(fields) == len(sizes) == len(types) == len(counts)) or not fields:
        raise _HeaderError("malformed radar PCD header (FIELDS/SIZE/TYPE/COUNT lengths differ)")
    if any(c != "1" for c in counts):
        raise _HeaderError("radar PCD with COUNT other than 1 is not supported")
    try:
        formats = [_NUMPY_TYPE[t.upper(), int(s)] for t, s in zip(types, sizes)]
        width, height = int(meta["WIDTH"][0]), int(meta["HEIGHT"][0])
    except (KeyError, ValueError, IndexError):
        raise _HeaderError("malformed radar PCD header (bad SIZE/TYPE/WIDTH/HEIGHT)") from None
    if height != 1:
        raise _HeaderError(f"radar PCD with HEIGHT {height} is not supported (expected 1)")
    if width < 0:
        raise _HeaderError(f"malformed radar PCD header (WIDTH {width})")
    data = meta["DATA"][0].lower() if meta["DATA"] else ""
    if data != "binary":
        raise _HeaderError(f"radar PCD 'DATA {data}' is not supported (expected binary)")
    if len(set(fields)) != len(fields):
        raise _HeaderError("malformed radar PCD header (repeated field names)")
    dtype = np.dtype({"names": fields, "formats": formats})
    # Runs of consecutive fields of one type become one (n, k) subarray field of `blocks`, so a
    # float64 copy needs one strided assignment per run (5 for radar files) instead of one per field.
    runs, col = [], 0
    while col < len(fields):
        end = col
        while end + 1 < len(fields) and formats[end + 1] == formats[col]:
            end += 1
        runs.append((col, end + 1 - col, formats[col], dtype.fields[fields[col]][1]))
        col = end + 1
    blocks = np.dtype({"names": [f"b{i}" for i in range(len(runs))],
                       "formats": [(fmt, (k,)) for _, k, fmt, _ in runs],
                       "offsets": [off for *_, off in runs], "itemsize": dtype.itemsize})
    spans = tuple((f"b{i}", col, col + k) for i, (col, k, _, _) in enumerate(runs))
    int_fields = frozenset(f for f in fields if dtype[f].kind in "iu")
    return dtype, width, (blocks, spans, int_fields)


def _split_header(buf: bytes, path) -> tuple[bytes, int]:
    """(header bytes through the DATA line, offset of the point data)."""
    i = buf.find(b"\nDATA", 0, 8192)
    if i < 0:
        raise CRPlaceError(f"{path}: malformed radar PCD header (no 'DATA' line)")
    j = buf.find(b"\n", i + 1)
    j = len(buf) if j < 0 else j + 1
    return buf[:j], j


def _load(path):
    """(file bytes, data offset, point dtype, number of points, block info)."""
    buf = read_bytes(path)
    header, offset = _split_header(buf, path)
    try:
        dtype, n, info = _header_info(header)
    except _HeaderError as e:
        raise CRPlaceError(f"{path}: {e}") from None
    have = len(buf) - offset
    if have < n * dtype.itemsize:
        raise CRPlaceError(f"{path}: truncated radar PCD: {have} bytes of point data, "
                           f"header promises {n} points x {dtype.itemsize} bytes")
    return buf, offset, dtype, n, info


def read_radar_pcd_structured(path) -> np.ndarray:
    """All points of a radar PCD as a structured array with the file's fields (no filtering).

    A NaN in the first point means an empty cloud (as in the devkit): 0 points are returned.
    """
    buf, offset, dtype, n, _ = _load(path)
    arr = np.frombuffer(buf, dtype=dtype, count=n, offset=offset)
    if n and any(v != v for v in arr[0].tolist()):
        arr = arr[:0]
    return arr


@functools.lru_cache(maxsize=256)
def _state_spec(states: tuple) -> tuple:
    """('eq', v) | ('range', lo, hi) | ('set', values) for a collection of integer states."""
    vals = sorted({int(s) for s in states})
    if len(vals) == 1:
        return ("eq", vals[0])
    if vals and vals == list(range(vals[0], vals[-1] + 1)):
        return ("range", vals[0], vals[-1])
    return ("set", tuple(vals))


def _in_states(col: np.ndarray, states, integer_valued: bool) -> np.ndarray:
    """col in states, without np.isin's overhead where the column holds integers; otherwise
    np.isin (exact equality, so 2.5 is never 'in range(7)', as in the devkit)."""
    states = tuple(states)
    if not integer_valued:
        return np.isin(col, states)
    spec = _state_spec(states)
    if spec[0] == "eq":
        return col == spec[1]
    if spec[0] == "range":
        return (col >= spec[1]) & (col <= spec[2])
    return np.isin(col, spec[1])


def radar_filter_mask(points: np.ndarray, invalid_states=DEFAULT_INVALID_STATES,
                      dynprop_states=DEFAULT_DYNPROP_STATES, ambig_states=DEFAULT_AMBIG_STATES,
                      integer_valued: bool = False) -> np.ndarray:
    """Boolean mask of the rows of an (N, 18) radar array (field order) that pass the devkit's
    state filters. integer_valued=True promises the state columns hold integers (a fast path)."""
    return (_in_states(points[:, COL["invalid_state"]], invalid_states, integer_valued)
            & _in_states(points[:, COL["dyn_prop"]], dynprop_states, integer_valued)
            & _in_states(points[:, COL["ambig_state"]], ambig_states, integer_valued))


_STATE_FIELDS = frozenset({"invalid_state", "dyn_prop", "ambig_state"})


def read_radar_pcd(path, filtered: bool = True, *, invalid_states=DEFAULT_INVALID_STATES,
                   dynprop_states=DEFAULT_DYNPROP_STATES, ambig_states=DEFAULT_AMBIG_STATES) -> np.ndarray:
    """(N, 18) float64 points in the file's field order, equal to the devkit's
    `RadarPointCloud.from_file(path).points.T`.

    filtered=True applies the devkit's default state filters (invalid_state in {0}, dyn_prop in
    0..6, ambig_state in {3}; override with the keyword arguments); filtered=False keeps every
    point. Unlike the devkit, a file without the trailing byte is accepted, and WIDTH 0 means empty.
    Vectorised: one strided float64 copy per run of same-typed fields; headers are cached.
    """
    buf, offset, dtype, n, (blocks, spans, int_fields) = _load(path)
    names = dtype.names
    if filtered and names != RADAR_FIELDS:
        raise CRPlaceError(f"{path}: radar PCD fields {' '.join(names)} are not the nuScenes radar "
                           "fields; cannot apply the state filters")
    out = np.empty((n, len(names)), dtype=np.float64)
    if n:
        arr = np.frombuffer(buf, dtype=blocks, count=n, offset=offset)
        for name, c0, c1 in spans:
            out[:, c0:c1] = arr[name]
        if any(v != v for v in out[0].tolist()):          # NaN in the first point: empty cloud
            return out[:0]
    if filtered:
        out = out[radar_filter_mask(out, invalid_states, dynprop_states, ambig_states,
                                    integer_valued=_STATE_FIELDS <= int_fields)]
    return out


def radar_header(n: int) -> bytes:
    """The 11-line nuScenes radar PCD header for n points."""
    return ("# .PCD v0.7 - Point Cloud Data file format\n"
            "VERSION 0.7\n"
            f"FIELDS {' '.join(RADAR_FIELDS)}\n"
            f"SIZE {' '.join(map(str, RADAR_SIZES))}\n"
            f"TYPE {' '.join(RADAR_TYPES)}\n"
            f"COUNT {' '.join(['1'] * len(RADAR_FIELDS))}\n"
            f"WIDTH {n}\n"
            "HEIGHT 1\n"
            "VIEWPOINT 0 0 0 1 0 0 0\n"
            f"POINTS {n}\n"
            "DATA binary\n").encode("ascii")


def to_radar_struct(points) -> np.ndarray:
    """Structured RADAR_DTYPE array from an (N, 18) array in field order, or a structured array
    holding (at least) the 18 fields. Integer fields are rounded; out-of-range values are an error."""
    points = np.asarray(points)
    out = np.zeros(len(points), dtype=RADAR_DTYPE)
    if points.dtype.names is not None:
        missing = [f for f in RADAR_FIELDS if f not in points.dtype.names]
        if missing:
            raise ValueError(f"radar points lack fields {missing}")
        columns = [points[f] for f in RADAR_FIELDS]
    else:
        if points.ndim != 2 or points.shape[1] != len(RADAR_FIELDS):
            raise ValueError(f"radar points must be (N, {len(RADAR_FIELDS)}), got {points.shape}")
        columns = [points[:, i] for i in range(len(RADAR_FIELDS))]
    for name, col in zip(RADAR_FIELDS, columns):
        kind = RADAR_DTYPE[name]
        if kind.kind in "iu":
            col = np.rint(np.asarray(col, dtype=np.float64))
            info = np.iinfo(kind)
            if len(col) and (col.min() < info.min or col.max() > info.max):
                raise ValueError(f"radar field {name} out of range for {kind}")
        out[name] = col
    return out


def write_radar_pcd(path, points) -> Path:
    """Write radar points ((N, 18) in field order, or structured) as a nuScenes radar PCD.

    Like the real files it ends with one trailing byte after the last point (the devkit's reader
    needs it). An empty cloud is written as one NaN point, the nuScenes convention for 'empty'.
    The file is written under a temporary name and renamed when complete.
    """
    rec = to_radar_struct(points)
    if len(rec) == 0:
        rec = np.zeros(1, dtype=RADAR_DTYPE)
        for name in ("x", "y", "z"):
            rec[name] = np.nan
    return atomic_write_bytes(path, radar_header(len(rec)) + rec.tobytes() + b"\n")
