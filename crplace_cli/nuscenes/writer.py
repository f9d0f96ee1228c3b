"""Writing a nuScenes-format dataset that the official devkit (and `open_dataset`) loads.

Usage, e.g. in a generator::

    w = NuScenesWriter(dataroot, "v1.0-mini")
    cal = w.add_calibrated_sensor("RADAR_FRONT", translation=(3.4, 0, 0.5), rotation=(1, 0, 0, 0))
    log = w.add_log("boston-seaport", date_captured="2018-08-01")
    scene = w.add_scene(log, "scene-0001", "Night, rain, parked cars")
    s = w.add_sample(scene, timestamp=1_533_151_603_547_590)
    w.add_sample_data(s, "RADAR_FRONT", timestamp=..., ego_pose=(xyz, quat_wxyz),
                      is_key_frame=True, data=radar_points_n_by_18)
    w.close()   # writes the 13 tables (and a map record/mask for every log without one)

Tokens are deterministic (md5 of the token seed, the table and a counter), so the same calls give
the same dataset. Chains are linked in `close()` by sorting on timestamps, so records may be
added in any order: samples per scene (prev/next, and the scene's first/last/nbr_samples),
sample_data per (scene, channel) (key frames and sweeps in one chain, as in nuScenes),
sample_annotation per instance. Data files are written when added (each one under a temporary
name, then renamed); the table folder appears only when `close()` has written all 13 tables.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
from collections import defaultdict
from pathlib import Path

import numpy as np
from PIL import Image

from crplace_cli.errors import CRPlaceError
from crplace_cli.nuscenes.geometry import rot_to_quat
from crplace_cli.nuscenes.images import encode_jpeg
from crplace_cli.nuscenes.lidar import write_lidar_bin
from crplace_cli.nuscenes.pcd import write_radar_pcd
from crplace_cli.nuscenes.tables import TABLES
from crplace_cli.nuscenes._files import atomic_write_bytes, replace_dir

FILE_EXT = {"camera": "jpg", "radar": "pcd", "lidar": "pcd.bin"}
FILE_FORMAT = {"camera": "jpg", "radar": "pcd", "lidar": "pcd"}


def modality_of(channel: str) -> str:
    """'camera', 'radar' or 'lidar' from a nuScenes channel name."""
    for prefix, modality in (("CAM", "camera"), ("RADAR", "radar"), ("LIDAR", "lidar")):
        if channel.upper().startswith(prefix):
            return modality
    raise ValueError(f"cannot tell the modality of channel {channel!r} (expected CAM_*, RADAR_* or LIDAR_*)")


def _quat(rotation) -> list[float]:
    """A quaternion w, x, y, z as a list, from a quaternion or a 3x3 / 4x4 rotation matrix."""
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape in ((3, 3), (4, 4)):
        r = rot_to_quat(r[:3, :3])
    if r.shape != (4,):
        raise ValueError(f"rotation must be a quaternion (w, x, y, z) or a rotation matrix, got shape {r.shape}")
    return [float(v) for v in r / np.linalg.norm(r)]


def _vec3(t) -> list[float]:
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if t.shape != (3,):
        raise ValueError(f"translation must have 3 values, got {t.shape}")
    return [float(v) for v in t]


class NuScenesWriter:
    """Collects records and data files of one dataset version and writes them in nuScenes layout.

    dataroot: the dataset folder (created if needed); version: the table folder name, e.g.
    'v1.0-trainval'. An existing DATAROOT/<version> is an error unless overwrite=True (it is then
    replaced at close). token_seed: seeds the deterministic tokens (default: the version, so two
    versions in one dataroot never share tokens). Use as a context manager to close on success and
    abort (nothing written for the tables) on an exception.
    """

    def __init__(self, dataroot, version: str = "v1.0-mini", *, overwrite: bool = False,
                 token_seed: str | None = None, jpeg_quality: int = 90):
        self.dataroot = Path(dataroot)
        self.version = version
        self.overwrite = overwrite
        self.jpeg_quality = jpeg_quality
        if (self.dataroot / version).exists() and not overwrite:
            raise CRPlaceError(f"{self.dataroot / version}: already exists (pass overwrite=True to replace it)")
        self._seed = version if token_seed is None else token_seed
        self._count = 0
        self._tables: dict[str, list[dict]] = {t: [] for t in TABLES}
        self._index: dict[str, dict[str, dict]] = {t: {} for t in TABLES}
        self._sensor_by_channel: dict[str, str] = {}
        self._calib_by_channel: dict[str, str] = {}
        self._filenames: set[str] = set()
        self._closed = False

    # -- basics ---------------------------------------------------------------------------------
    def new_token(self, table: str) -> str:
        """A fresh deterministic 32-hex-digit token."""
        self._count += 1
        return hashlib.md5(f"{self._seed}/{table}/{self._count}".encode()).hexdigest()

    def _add(self, table: str, rec: dict) -> str:
        if self._closed:
            raise RuntimeError("NuScenesWriter is closed")
        rec = {"token": self.new_token(table), **rec}
        self._tables[table].append(rec)
        self._index[table][rec["token"]] = rec
        return rec["token"]

    def _need(self, table: str, token: str) -> dict:
        try:
            return self._index[table][token]
        except KeyError:
            raise ValueError(f"unknown {table} token {token!r}") from None

    def records(self, table: str) -> list[dict]:
        """The records added so far to a table (links are filled in by close())."""
        return self._tables[table]

    # -- static tables --------------------------------------------------------------------------
    def add_sensor(self, channel: str, modality: str | None = None) -> str:
        """The sensor record of a channel (created once per channel); returns its token."""
        if channel in self._sensor_by_channel:
            return self._sensor_by_channel[channel]
        tok = self._add("sensor", {"channel": channel, "modality": modality or modality_of(channel)})
        self._sensor_by_channel[channel] = tok
        return tok

    def add_calibrated_sensor(self, channel: str, translation, rotation, camera_intrinsic=None) -> str:
        """A calibration (sensor -> ego) for a channel: translation (3,), rotation as quaternion
        w,x,y,z or rotation matrix, camera_intrinsic 3x3 for cameras. It becomes the channel's
        default calibration for later add_sample_data calls. Returns its token."""
        sensor = self.add_sensor(channel)
        if modality_of(channel) == "camera":
            K = np.asarray(camera_intrinsic, dtype=np.float64) if camera_intrinsic is not None else None
            if K is None or K.shape != (3, 3):
                raise ValueError(f"camera {channel} needs a 3x3 camera_intrinsic")
            intrinsic = K.tolist()
        else:
            intrinsic = []
        tok = self._add("calibrated_sensor", {"sensor_token": sensor, "translation": _vec3(translation),
                                              "rotation": _quat(rotation), "camera_intrinsic": intrinsic})
        self._calib_by_channel[channel] = tok
        return tok

    def add_log(self, location: str, *, vehicle: str = "n015", date_captured: str = "2018-01-01",
                logfile: str | None = None) -> str:
        """A log (one drive): location e.g. 'boston-seaport', date 'YYYY-MM-DD'. Returns its token.
        logfile names the data files (default '<vehicle>-<date>-<n>')."""
        n = len(self._tables["log"])
        logfile = logfile or f"{vehicle}-{date_captured}-{n:04d}"
        return self._add("log", {"logfile": logfile, "vehicle": vehicle, "date_captured": date_captured,
                                 "location": location})

    def add_map(self, log_tokens, *, category: str = "semantic_prior", mask=None) -> str:
        """A map record covering these logs; writes its mask PNG (mask: uint8 HxW array, default a
        small blank one) to maps/<token>.png. Logs left without a map get one at close()."""
        for t in log_tokens:
            self._need("log", t)
        tok = self.new_token("map")
        filename = f"maps/{tok}.png"
        img = Image.fromarray(np.asarray(mask if mask is not None else np.full((8, 8), 255), dtype=np.uint8))
        buf = io.BytesIO()
        img.save(buf, format="PNG")
        atomic_write_bytes(self.dataroot / filename, buf.getvalue())
        rec = {"token": tok, "log_tokens": list(log_tokens), "category": category, "filename": filename}
        self._tables["map"].append(rec)
        self._index["map"][tok] = rec
        return tok

    def add_category(self, name: str, description: str = "") -> str:
        return self._add("category", {"name": name, "description": description})

    def add_attribute(self, name: str, description: str = "") -> str:
        return self._add("attribute", {"name": name, "description": description})

    def add_visibility(self, level: str, description: str = "") -> str:
        return self._add("visibility", {"level": level, "description": description})

    def add_instance(self, category_token: str) -> str:
        """An object instance; its annotation count and first/last are filled in at close()."""
        self._need("category", category_token)
        return self._add("instance", {"category_token": category_token, "nbr_annotations": 0,
                                      "first_annotation_token": "", "last_annotation_token": ""})

    # -- the timeline ---------------------------------------------------------------------------
    def add_scene(self, log_token: str, name: str, description: str = "") -> str:
        """A scene of a log; description is free text ('rain', 'night' mark conditions)."""
        self._need("log", log_token)
        return self._add("scene", {"log_token": log_token, "nbr_samples": 0, "first_sample_token": "",
                                   "last_sample_token": "", "name": name, "description": description})

    def add_sample(self, scene_token: str, timestamp: int) -> str:
        """A key-frame sample of a scene at `timestamp` (integer microseconds). Returns its token."""
        self._need("scene", scene_token)
        return self._add("sample", {"timestamp": int(timestamp), "prev": "", "next": "", "scene_token": scene_token})

    def add_ego_pose(self, timestamp: int, translation, rotation) -> str:
        """An ego pose (ego -> global) at `timestamp`; rotation quaternion w,x,y,z or matrix."""
        return self._add("ego_pose", {"timestamp": int(timestamp), "rotation": _quat(rotation),
                                      "translation": _vec3(translation)})

    def add_sample_data(self, sample_token: str, channel: str, timestamp: int, *, ego_pose=None,
                        ego_pose_token: str | None = None, calib_token: str | None = None,
                        is_key_frame: bool = True, data=None, filename: str | None = None) -> str:
        """One sensor reading, and its data file. Returns the sample_data token.

        sample_token: the sample it belongs to (for sweeps, the sample they lead up to).
        ego_pose: (translation, rotation) or a 4x4 ego->global matrix at `timestamp`; a new ego_pose
            record is made. Or give ego_pose_token to reuse one.
        calib_token: default the channel's latest add_calibrated_sensor.
        is_key_frame: key frames go under samples/<CHANNEL>/, sweeps under sweeps/<CHANNEL>/.
        data: camera: uint8 HxWx3 array, PIL image or JPEG bytes; radar: (N, 18) array in PCD field
            order or a structured array; lidar: (N, 5) (or (N, 4)) array. None writes no file
            (the record then points to `filename`, or to the generated name).
        """
        sample = self._need("sample", sample_token)
        if calib_token is None:
            if channel not in self._calib_by_channel:
                raise ValueError(f"no calibrated_sensor added for {channel}")
            calib_token = self._calib_by_channel[channel]
        cs = self._need("calibrated_sensor", calib_token)
        if self._index["sensor"][cs["sensor_token"]]["channel"] != channel:
            raise ValueError(f"calibrated_sensor {calib_token} is not for channel {channel}")
        if ego_pose_token is None:
            if ego_pose is None:
                raise ValueError("add_sample_data needs ego_pose or ego_pose_token")
            if isinstance(ego_pose, np.ndarray) and ego_pose.shape == (4, 4):
                ego_pose_token = self.add_ego_pose(timestamp, ego_pose[:3, 3], ego_pose[:3, :3])
            else:
                ego_pose_token = self.add_ego_pose(timestamp, *ego_pose)
        else:
            self._need("ego_pose", ego_pose_token)
        modality = modality_of(channel)
        if filename is None:
            log = self._index["log"][self._index["scene"][sample["scene_token"]]["log_token"]]
            folder = "samples" if is_key_frame else "sweeps"
            filename = f"{folder}/{channel}/{log['logfile']}__{channel}__{int(timestamp)}.{FILE_EXT[modality]}"
            if filename in self._filenames:
                filename = filename.replace(f"__{int(timestamp)}.", f"__{int(timestamp)}-{self._count}.")
        self._filenames.add(filename)
        height = width = 0
        if data is not None:
            path = self.dataroot / filename
            if modality == "camera":
                if isinstance(data, (bytes, bytearray, memoryview)):
                    with Image.open(io.BytesIO(bytes(data))) as im:
                        width, height = im.size
                    atomic_write_bytes(path, bytes(data))
                else:
                    img = data if isinstance(data, Image.Image) else Image.fromarray(np.asarray(data, np.uint8))
                    width, height = img.size
                    atomic_write_bytes(path, encode_jpeg(img, self.jpeg_quality))
            elif modality == "radar":
                write_radar_pcd(path, data)
            else:
                write_lidar_bin(path, data)
        return self._add("sample_data", {
            "sample_token": sample_token, "ego_pose_token": ego_pose_token, "calibrated_sensor_token": calib_token,
            "timestamp": int(timestamp), "fileformat": FILE_FORMAT[modality], "is_key_frame": bool(is_key_frame),
            "height": height, "width": width, "filename": filename, "prev": "", "next": ""})

    def add_sample_annotation(self, sample_token: str, instance_token: str, translation, size, rotation, *,
                              visibility_token: str = "", attribute_tokens=(), num_lidar_pts: int = 0,
                              num_radar_pts: int = 0) -> str:
        """A 3-D box (global frame; size w, l, h) of an instance in a sample."""
        self._need("sample", sample_token)
        self._need("instance", instance_token)
        return self._add("sample_annotation", {
            "sample_token": sample_token, "instance_token": instance_token, "visibility_token": visibility_token,
            "attribute_tokens": list(attribute_tokens), "translation": _vec3(translation), "size": _vec3(size),
            "rotation": _quat(rotation), "prev": "", "next": "", "num_lidar_pts": int(num_lidar_pts),
            "num_radar_pts": int(num_radar_pts)})

    # -- closing --------------------------------------------------------------------------------
    @staticmethod
    def _chain(recs: list[dict], time_of) -> list[dict]:
        recs = sorted(recs, key=time_of)
        for a, b in zip(recs, recs[1:]):
            a["next"], b["prev"] = b["token"], a["token"]
        return recs

    def _link(self) -> None:
        by_scene = defaultdict(list)
        for s in self._tables["sample"]:
            by_scene[s["scene_token"]].append(s)
        for scene in self._tables["scene"]:
            samples = by_scene.get(scene["token"])
            if not samples:
                raise CRPlaceError(f"{self.dataroot / self.version}: scene {scene['name']} has no samples")
            samples = self._chain(samples, lambda r: r["timestamp"])
            scene.update(nbr_samples=len(samples), first_sample_token=samples[0]["token"],
                         last_sample_token=samples[-1]["token"])
        chains = defaultdict(list)
        key_frames = set()
        for sd in self._tables["sample_data"]:
            channel = self._index["sensor"][self._index["calibrated_sensor"][sd["calibrated_sensor_token"]]["sensor_token"]]["channel"]
            chains[self._index["sample"][sd["sample_token"]]["scene_token"], channel].append(sd)
            if sd["is_key_frame"]:
                if (sd["sample_token"], channel) in key_frames:
                    raise CRPlaceError(f"{self.dataroot / self.version}: sample {sd['sample_token']} has two "
                                       f"key-frame {channel} sample_data")
                key_frames.add((sd["sample_token"], channel))
        for recs in chains.values():
            self._chain(recs, lambda r: r["timestamp"])
        by_instance = defaultdict(list)
        for ann in self._tables["sample_annotation"]:
            by_instance[ann["instance_token"]].append(ann)
        for inst_tok, anns in by_instance.items():
            anns = self._chain(anns, lambda r: self._index["sample"][r["sample_token"]]["timestamp"])
            self._index["instance"][inst_tok].update(nbr_annotations=len(anns), first_annotation_token=anns[0]["token"],
                                                     last_annotation_token=anns[-1]["token"])
        covered = {t for m in self._tables["map"] for t in m["log_tokens"]}
        uncovered = [log["token"] for log in self._tables["log"] if log["token"] not in covered]
        if uncovered or not self._tables["map"]:
            self.add_map(uncovered)

    def close(self) -> Path:
        """Link the chains and write the 13 tables to DATAROOT/<version>/ atomically (a temporary
        folder renamed when complete). Returns that folder."""
        if self._closed:
            raise RuntimeError("NuScenesWriter is closed")
        self._link()
        final = self.dataroot / self.version
        tmp = self.dataroot / f".{self.version}.tmp-{os.getpid()}"
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        for name in TABLES:
            with open(tmp / f"{name}.json", "w") as f:
                json.dump(self._tables[name], f, indent=0)
        if final.exists():
            if not self.overwrite:
                shutil.rmtree(tmp)
                raise CRPlaceError(f"{final}: already exists (pass overwrite=True to replace it)")
        replace_dir(tmp, final)
        self._closed = True
        return final

    def abort(self) -> None:
        """Stop without writing the tables (data files already written stay)."""
        self._closed = True

    def __enter__(self) -> "NuScenesWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
