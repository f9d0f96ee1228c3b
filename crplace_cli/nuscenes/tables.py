"""Reading a nuScenes-format dataset: the 13 JSON tables, token indexes, and the links between them.

`open_dataset(dataroot, version)` loads `DATAROOT/<version>/*.json`, indexes every table by token,
checks every reference this tool follows (a dangling token is an error naming the table file, the
record and the field), and adds the devkit's reverse indexes: each sample_data record gets
`channel` and `sensor_modality`, each sample gets `data` (channel -> key-frame sample_data token).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from crplace_cli.errors import CRPlaceError
from crplace_cli.nuscenes.geometry import transform_matrix

TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
          "log", "scene", "sample", "sample_data", "sample_annotation", "map")

# (table, field, referenced table, may be empty). A list-valued field refers to each of its items.
REFERENCES = (
    ("calibrated_sensor", "sensor_token", "sensor", False),
    ("instance", "category_token", "category", False),
    ("scene", "log_token", "log", False),
    ("scene", "first_sample_token", "sample", False),
    ("scene", "last_sample_token", "sample", False),
    ("sample", "scene_token", "scene", False),
    ("sample", "prev", "sample", True),
    ("sample", "next", "sample", True),
    ("sample_data", "sample_token", "sample", False),
    ("sample_data", "ego_pose_token", "ego_pose", False),
    ("sample_data", "calibrated_sensor_token", "calibrated_sensor", False),
    ("sample_data", "prev", "sample_data", True),
    ("sample_data", "next", "sample_data", True),
    ("sample_annotation", "sample_token", "sample", False),
    ("sample_annotation", "instance_token", "instance", False),
    ("map", "log_tokens", "log", False),
)
# Fields read by this tool, checked in every record: present and of their kind (see FIELD_KINDS).
REQUIRED_FIELDS = {
    "sensor": {"channel": "text", "modality": "text"},
    "calibrated_sensor": {"translation": "vec3", "rotation": "quat", "camera_intrinsic": "intrinsic"},
    "ego_pose": {"translation": "vec3", "rotation": "quat", "timestamp": "int"},
    "log": {"location": "text"},
    "scene": {"name": "text", "description": "text"},
    "sample": {"timestamp": "int"},
    "sample_data": {"filename": "path", "timestamp": "int", "is_key_frame": "bool"},
}


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)


def _utf8(v) -> bool:
    try:
        v.encode("utf-8")  # a JSON escape such as \udcff is no UTF-8 file name or HDF5 string
        return True
    except UnicodeEncodeError:
        return False


# kind -> (check, what the field must hold)
FIELD_KINDS = {
    "text": (lambda v: isinstance(v, str) and _utf8(v), "a string"),
    "path": (lambda v: isinstance(v, str) and v != "" and _utf8(v), "a non-empty UTF-8 file name"),
    "int": (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer"),
    "bool": (lambda v: isinstance(v, bool), "true or false"),
    "vec3": (lambda v: isinstance(v, list) and len(v) == 3 and all(map(_number, v)), "a list of 3 numbers"),
    "quat": (lambda v: isinstance(v, list) and len(v) == 4 and all(map(_number, v)), "a list of 4 numbers (w, x, y, z)"),
    "intrinsic": (lambda v: isinstance(v, list) and (v == [] or (len(v) == 3 and all(
        isinstance(r, list) and len(r) == 3 and all(map(_number, r)) for r in v))), "a 3x3 list of numbers or []"),
}


class Dataset:
    """A loaded nuScenes-format dataset. Build it with `open_dataset`."""

    def __init__(self, dataroot: Path, version: str, tables: dict[str, list[dict]]):
        self.dataroot = Path(dataroot)
        self.version = version
        self._tables = tables
        self._calib_cache: dict[tuple[str, bool], np.ndarray] = {}
        self._index = {name: {r["token"]: r for r in recs} for name, recs in tables.items()}
        self._check()
        self._reverse_index()

    # -- loading checks -------------------------------------------------------------------------
    def table_path(self, name: str) -> Path:
        return self.dataroot / self.version / f"{name}.json"

    def _check(self) -> None:
        for name, recs in self._tables.items():
            if len(self._index[name]) != len(recs):
                raise CRPlaceError(f"{self.table_path(name)}: repeated tokens")
        for name, fields in REQUIRED_FIELDS.items():
            for rec in self._tables[name]:
                for f, kind in fields.items():
                    if f not in rec:
                        raise CRPlaceError(f"{self.table_path(name)}: record {rec['token']} lacks field '{f}'")
                    ok, what = FIELD_KINDS[kind]
                    if not ok(rec[f]):
                        raise CRPlaceError(f"{self.table_path(name)}: record {rec['token']} field '{f}' is "
                                           f"{_shown(rec[f])}; expected {what}")
        for table, field, target, may_be_empty in REFERENCES:
            known = self._index[target]
            for rec in self._tables[table]:
                if field not in rec:
                    raise CRPlaceError(f"{self.table_path(table)}: record {rec['token']} lacks field '{field}'")
                value = rec[field]
                for tok in (value if isinstance(value, list) else (value,)):
                    if not isinstance(tok, str):
                        raise CRPlaceError(f"{self.table_path(table)}: record {rec['token']} field '{field}' is "
                                           f"{_shown(tok)}; expected a token (string)")
                    if tok in known or (may_be_empty and tok == ""):
                        continue
                    raise CRPlaceError(f"{self.table_path(table)}: record {rec['token']} field '{field}' refers to "
                                       f"{target} {tok!r}, which is not in {target}.json")

    def _reverse_index(self) -> None:
        cs_channel = {}
        for cs in self._tables["calibrated_sensor"]:
            cs_channel[cs["token"]] = self._index["sensor"][cs["sensor_token"]]
        for sample in self._tables["sample"]:
            sample["data"] = {}
            sample["anns"] = []
        for sd in self._tables["sample_data"]:
            sensor = cs_channel[sd["calibrated_sensor_token"]]
            sd["channel"] = sensor["channel"]
            sd["sensor_modality"] = sensor["modality"]
            if sd["is_key_frame"]:
                self._index["sample"][sd["sample_token"]]["data"][sd["channel"]] = sd["token"]
        for ann in self._tables["sample_annotation"]:
            self._index["sample"][ann["sample_token"]]["anns"].append(ann["token"])

    # -- records --------------------------------------------------------------------------------
    def table(self, name: str) -> list[dict]:
        """All records of a table (the list itself, do not modify)."""
        if name not in self._tables:
            raise CRPlaceError(f"{self.dataroot / self.version}: no table named {name!r}")
        return self._tables[name]

    def get(self, table: str, token: str) -> dict:
        """The record of `table` with this token."""
        try:
            return self._index[table][token]
        except KeyError:
            if table not in self._index:
                raise CRPlaceError(f"{self.dataroot / self.version}: no table named {table!r}") from None
            raise CRPlaceError(f"{self.table_path(table)}: no record with token {token!r}") from None

    def _rec(self, table: str, rec_or_token) -> dict:
        return self.get(table, rec_or_token) if isinstance(rec_or_token, str) else rec_or_token

    def scenes(self) -> list[dict]:
        """Scene records in table order."""
        return self._tables["scene"]

    def scene_samples(self, scene) -> list[dict]:
        """The samples of a scene in order (first_sample_token, then the `next` chain)."""
        scene = self._rec("scene", scene)
        out, tok = [], scene["first_sample_token"]
        limit = len(self._tables["sample"])
        while tok:
            sample = self.get("sample", tok)
            if sample["scene_token"] != scene["token"] or len(out) >= limit:
                raise CRPlaceError(f"{self.table_path('sample')}: the next-chain of scene {scene['name']} "
                                   f"leaves the scene or loops at sample {tok}")
            out.append(sample)
            tok = sample["next"]
        return out

    def sample_data(self, sample, channel: str) -> dict:
        """The key-frame sample_data record of `channel` for a sample (record or token)."""
        sample = self._rec("sample", sample)
        tok = sample["data"].get(channel)
        if tok is None:
            raise CRPlaceError(f"{self.table_path('sample_data')}: sample {sample['token']} has no key-frame "
                               f"{channel} sample_data")
        return self._index["sample_data"][tok]

    def sweeps(self, sd, n: int) -> list[dict]:
        """This sample_data and its previous ones, n in all (fewer at the scene start), newest first."""
        sd = self._rec("sample_data", sd)
        out = [sd]
        while len(out) < n and sd["prev"]:
            sd = self._index["sample_data"][sd["prev"]]
            out.append(sd)
        return out

    # -- geometry -------------------------------------------------------------------------------
    def calibrated_sensor(self, sd) -> dict:
        return self.get("calibrated_sensor", self._rec("sample_data", sd)["calibrated_sensor_token"])

    def ego_pose(self, sd) -> dict:
        return self.get("ego_pose", self._rec("sample_data", sd)["ego_pose_token"])

    def sensor_to_ego(self, sd, inverse: bool = False) -> np.ndarray:
        """4x4 sensor -> ego frame of a sample_data (from calibrated_sensor); inverse=True: ego -> sensor."""
        key = (self._rec("sample_data", sd)["calibrated_sensor_token"], inverse)
        T = self._calib_cache.get(key)
        if T is None:
            cs = self.get("calibrated_sensor", key[0])
            T = self._calib_cache[key] = transform_matrix(cs["translation"], cs["rotation"], inverse=inverse)
        return T.copy()

    def ego_to_global(self, sd, inverse: bool = False) -> np.ndarray:
        """4x4 ego (at that sample_data's time) -> global frame; inverse=True: global -> ego."""
        pose = self.ego_pose(sd)
        return transform_matrix(pose["translation"], pose["rotation"], inverse=inverse)

    def sensor_to_sensor(self, src_sd, dst_sd) -> np.ndarray:
        """4x4 from src's sensor frame (at its time) to dst's sensor frame (at its time), through
        global with each one's ego pose: dst<-ego_dst<-global<-ego_src<-src (the devkit's order)."""
        return (self.sensor_to_ego(dst_sd, inverse=True) @ self.ego_to_global(dst_sd, inverse=True)
                @ self.ego_to_global(src_sd) @ self.sensor_to_ego(src_sd))

    def camera_intrinsic(self, sd) -> np.ndarray:
        """3x3 camera matrix of a camera sample_data."""
        cs = self.calibrated_sensor(sd)
        K = np.asarray(cs["camera_intrinsic"], dtype=np.float64)
        if K.shape != (3, 3):
            raise CRPlaceError(f"{self.table_path('calibrated_sensor')}: record {cs['token']} has no 3x3 "
                               f"camera_intrinsic (shape {K.shape})")
        return K

    def path(self, sd) -> Path:
        """dataroot / filename of a sample_data."""
        return self.dataroot / self._rec("sample_data", sd)["filename"]

    # -- scene facts ----------------------------------------------------------------------------
    def location(self, scene) -> str:
        """The log location of a scene, e.g. 'boston-seaport'."""
        return self.get("log", self._rec("scene", scene)["log_token"])["location"]

    def conditions(self, scene) -> dict:
        """{'rain': bool, 'night': bool} from the scene description (case-insensitive)."""
        desc = self._rec("scene", scene)["description"].lower()
        return {"rain": "rain" in desc, "night": "night" in desc}

    def __repr__(self) -> str:
        return (f"Dataset({str(self.dataroot)!r}, {self.version!r}: {len(self.scenes())} scenes, "
                f"{len(self._tables['sample'])} samples)")


def _shown(v) -> str:
    """A field value for an error line: JSON, cut short, escapes kept (no terminal surprises)."""
    text = json.dumps(v)
    return text if len(text) <= 40 else text[:37] + "..."


def load_table(path: Path) -> list[dict]:
    """One table file: a JSON list of records, each with a string 'token'."""
    try:
        with open(path, "rb") as f:
            recs = json.load(f)
    except FileNotFoundError:
        raise CRPlaceError(f"{path}: table file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CRPlaceError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(recs, list) or not all(isinstance(r, dict) and isinstance(r.get("token"), str) for r in recs):
        raise CRPlaceError(f"{path}: expected a JSON list of records that each have a 'token'")
    bad = next((r["token"] for r in recs if not _utf8(r["token"]) or r["token"] == ""), None)
    if bad is not None:
        raise CRPlaceError(f"{path}: token {_shown(bad)} is empty or not UTF-8")
    return recs


def check_tables(table_dir) -> None:
    """Raise (one line) unless `table_dir` holds every one of the 13 table files (none is read)."""
    table_dir = Path(table_dir)
    missing = [t for t in TABLES if not (table_dir / f"{t}.json").is_file()]
    if missing:
        raise CRPlaceError(f"{table_dir}: missing table(s) {', '.join(m + '.json' for m in missing)}")


def open_dataset(dataroot, version: str) -> Dataset:
    """Load DATAROOT/<version>/ (the 13 tables), index and check it; see the module docstring."""
    dataroot = Path(dataroot)
    if not dataroot.is_dir():
        raise CRPlaceError(f"{dataroot}: dataset folder not found")
    table_dir = dataroot / version
    if not table_dir.is_dir():
        found = sorted(p.name for p in dataroot.iterdir() if p.is_dir() and (p / "scene.json").exists())
        raise CRPlaceError(f"{table_dir}: version folder not found"
                           + (f" (versions here: {', '.join(found)})" if found else ""))
    check_tables(table_dir)
    return Dataset(dataroot, version, {t: load_table(table_dir / f"{t}.json") for t in TABLES})
