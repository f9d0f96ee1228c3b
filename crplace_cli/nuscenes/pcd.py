"""nuScenes radar `.pcd` files (PCD v0.7, binary), read and written without per-point Python loops.

Layout (DESIGN §3): an ASCII header of 11 lines, then WIDTH packed little-endian points of 43
bytes with the 18 fields below, then (in real files) at least one trailing byte. The official
devkit's `RadarPointCloud.from_file` decodes point by point with `struct`; `read_radar_pcd` gives
the same values (float64, the file's field order) from one `np.frombuffer` over a structured dtype.
"""
from __future__ import annotations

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


def _parse_header(buf: bytes, path) -> tuple[np.dtype, int, int]:
    """(point dtype, number of points, offset of the binary data) from a PCD header."""
    meta: dict[str, list[str]] = {}
    pos = 0
    first = True
    while "DATA" not in meta:
        end = buf.find(b"\n", pos)
        if end < 0 or pos > 4096:
            raise CRPlaceError(f"{path}: malformed radar PCD header (no 'DATA' line)")
        try:
            line = buf[pos:end].decode("ascii").strip()
        except UnicodeDecodeError:
            raise CRPlaceError(f"{path}: malformed radar PCD header (non-ASCII bytes before 'DATA')") from None
        pos = end + 1
        if first and not line.startswith("#") and not line.startswith("VERSION"):
            raise CRPlaceError(f"{path}: not a PCD file (first line {line[:30]!r})")
        first = False
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        meta[key.upper()] = values
    for key in ("FIELDS", "SIZE", "TYPE", "WIDTH", "HEIGHT"):
        if key not in meta:
            raise CRPlaceError(f"{path}: malformed radar PCD header (no {key} line)")
    fields, sizes, types = meta["FIELDS"], meta["SIZE"], meta["TYPE"]
    counts = meta.get("COUNT", ["1"] * len(fields))
    if not (len(fields) == len(sizes) == len(types) == len(counts)) or not fields:
        raise CRPlaceError(f"{path}: malformed radar PCD header (FIELDS/SIZE/TYPE/COUNT lengths differ)")
    if any(c != "1" for c in counts):
        raise CRPlaceError(f"{path}: radar PCD with COUNT other than 1 is not supported")
    try:
        formats = [_NUMPY_TYPE[t.upper(), int(s)] for t, s in zip(types, sizes)]
        width, height = int(meta["WIDTH"][0]), int(meta["HEIGHT"][0])
    except (KeyError, ValueError, IndexError):
        raise CRPlaceError(f"{path}: malformed radar PCD header (bad SIZE/TYPE/WIDTH/HEIGHT)") from None
    if height != 1:
        raise CRPlaceError(f"{path}: radar PCD with HEIGHT {height} is not supported (expected 1)")
    if width < 0:
        raise CRPlaceError(f"{path}: malformed radar PCD header (WIDTH {width})")
    data = meta["DATA"][0].lower() if meta["DATA"] else ""
    if data != "binary":
        raise CRPlaceError(f"{path}: radar PCD 'DATA {data}' is not supported (expected binary)")
    if len(set(fields)) != len(fields):
        raise CRPlaceError(f"{path}: malformed radar PCD header (repeated field names)")
    return np.dtype({"names": fields, "formats": formats}), width, pos


def read_radar_pcd_structured(path) -> np.ndarray:
    """All points of a radar PCD as a structured array with the file's fields (no filtering).

    A NaN in the first point means an empty cloud (as in the devkit): 0 points are returned.
    """
    buf = read_bytes(path)
    dtype, n, offset = _parse_header(buf, path)
    have = len(buf) - offset
    if have < n * dtype.itemsize:
        raise CRPlaceError(f"{path}: truncated radar PCD: {have} bytes of point data, "
                           f"header promises {n} points x {dtype.itemsize} bytes")
    arr = np.frombuffer(buf, dtype=dtype, count=n, offset=offset)
    if n and any(dtype[name].kind == "f" and np.isnan(arr[name][0]) for name in dtype.names):
        return arr[:0]
    return arr


def radar_filter_mask(points: np.ndarray, invalid_states=DEFAULT_INVALID_STATES,
                      dynprop_states=DEFAULT_DYNPROP_STATES, ambig_states=DEFAULT_AMBIG_STATES) -> np.ndarray:
    """Boolean mask of the rows of an (N, 18) radar array that pass the devkit's state filters."""
    return (np.isin(points[:, COL["invalid_state"]], list(invalid_states))
            & np.isin(points[:, COL["dyn_prop"]], list(dynprop_states))
            & np.isin(points[:, COL["ambig_state"]], list(ambig_states)))


def read_radar_pcd(path, filtered: bool = True, *, invalid_states=DEFAULT_INVALID_STATES,
                   dynprop_states=DEFAULT_DYNPROP_STATES, ambig_states=DEFAULT_AMBIG_STATES) -> np.ndarray:
    """(N, 18) float64 points in the file's field order, equal to the devkit's
    `RadarPointCloud.from_file(path).points.T`.

    filtered=True applies the devkit's default state filters (invalid_state in {0}, dyn_prop in
    0..6, ambig_state in {3}; override with the keyword arguments); filtered=False keeps every
    point. Unlike the devkit, a file without the trailing byte is accepted, and WIDTH 0 means empty.
    """
    arr = read_radar_pcd_structured(path)
    names = arr.dtype.names
    out = np.empty((len(arr), len(names)), dtype=np.float64)
    for i, name in enumerate(names):
        out[:, i] = arr[name]
    if filtered:
        if tuple(names) != RADAR_FIELDS:
            raise CRPlaceError(f"{path}: radar PCD fields {' '.join(names)} are not the nuScenes radar fields; "
                               "cannot apply the state filters")
        out = out[radar_filter_mask(out, invalid_states, dynprop_states, ambig_states)]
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
