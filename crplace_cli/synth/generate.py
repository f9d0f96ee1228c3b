"""Generate a synthetic nuScenes-format dataset: plan the runs, simulate every scene (in worker
processes), write everything with `NuScenesWriter` in a fixed order (so the same seed gives the
same files), into a temporary folder that is renamed to OUT only when complete.

Per scene: the ego trajectory, the run's parked cars and the scene's traffic; per key frame (2 Hz)
six camera images, LIDAR_TOP, the key-frame radar sweeps; between key frames the radar sweeps of
each radar at ~13 Hz (each with its own phase); annotations of the vehicles and pedestrians.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import os
import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from crplace_cli.errors import CRPlaceError
from crplace_cli.nuscenes._files import replace_dir
from crplace_cli.nuscenes.geometry import yaw_to_quat
from crplace_cli.nuscenes.images import encode_jpeg

from . import render as R
from . import routes as RT
from . import sensors as S
from . import world as W

KEYFRAME_US = 500_000
CAMERA_OFFSET_US = {"CAM_FRONT": 12_000, "CAM_FRONT_RIGHT": 20_500, "CAM_FRONT_LEFT": 4_000, "CAM_BACK": 37_000,
                    "CAM_BACK_LEFT": 45_500, "CAM_BACK_RIGHT": 29_000}
# 2018-07-24 00:00 at UTC-4 (Boston) and UTC+8 (Singapore), in microseconds
EPOCH_US = {"boston-seaport": int(_dt.datetime(2018, 7, 24, 4, 0, tzinfo=_dt.timezone.utc).timestamp() * 1e6),
            "singapore-onenorth": int(_dt.datetime(2018, 7, 23, 16, 0, tzinfo=_dt.timezone.utc).timestamp() * 1e6)}
DATE0 = _dt.date(2018, 7, 24)
CATEGORIES = {"vehicle.car": "Vehicle designed primarily for personal use.",
              "vehicle.truck": "Vehicles primarily designed to haul cargo.",
              "vehicle.bus.rigid": "Rigid bus.",
              "human.pedestrian.adult": "Adult subcategory."}
ATTRIBUTES = ("vehicle.moving", "vehicle.parked", "vehicle.stopped", "pedestrian.moving")
VISIBILITY = (("v0-40", "visibility of whole object is between 0 and 40%"),
              ("v40-60", "visibility of whole object is between 40 and 60%"),
              ("v60-80", "visibility of whole object is between 60 and 80%"),
              ("v80-100", "visibility of whole object is between 80 and 100%"))


@dataclass(frozen=True)
class Preset:
    name: str
    runs: RT.RunSpec
    city: W.CityConfig
    image_size: tuple          # default (W, H)
    lidar_azimuths: int
    annotate_radius: float = 50.0


MAX_IMAGE_SIZE = (3200, 1800)   # twice nuScenes' 1600x900: beyond it one frame's buffers take GBs

PRESETS = {
    "tiny": Preset("tiny", RT.RunSpec(early_logs=2, late_logs=2, scenes_per_log=1, n_samples=10, rain_logs=(1, 3),
                                      night_logs=(2,), templates=1, p_template=1.0, singapore_scenes=1, first_wait=3.0,
                                      p_reverse=0.0, start_jitter=8.0),
                   W.CityConfig(nx=2, ny=2, landmarks=2), (320, 180), 360),
    "demo": Preset("demo", RT.RunSpec(early_logs=9, late_logs=6, scenes_per_log=2, n_samples=40, rain_logs=(1, 10, 12),
                                      night_logs=(3, 13), templates=8, p_template=0.85, singapore_scenes=1),
                   W.CityConfig(nx=4, ny=3), (400, 225), 360),
    "large": Preset("large", RT.RunSpec(early_logs=30, late_logs=12, scenes_per_log=8, n_samples=40,
                                        rain_logs=(2, 7, 13, 21, 33, 38), night_logs=(4, 11, 18, 26, 35, 40),
                                        templates=24, p_template=0.8, singapore_scenes=4),
                    W.CityConfig(nx=8, ny=6), (800, 450), 1080),
}


@dataclass
class SynthOptions:
    preset: str = "tiny"
    seed: int = 0
    version: str = "v1.0-mini"
    image_size: tuple | None = None
    workers: int = 1
    overwrite: bool = False


# ------------------------------------------------------------------------------------ per-process city cache

_CITIES: dict = {}


def get_city(cfg: W.CityConfig) -> W.City:
    if cfg not in _CITIES:
        _CITIES[cfg] = W.build_city(cfg)
    return _CITIES[cfg]


def city_configs(preset: Preset, seed: int) -> dict[str, W.CityConfig]:
    boston = replace(preset.city, seed=seed)
    sg = W.CityConfig(location="singapore-onenorth", nx=2, ny=2, origin=(420.0, 1650.0), drive_right=False,
                      landmarks=2, seed=seed + 1000)
    return {"boston-seaport": boston, "singapore-onenorth": sg}


# ------------------------------------------------------------------------------------ one scene

@dataclass
class SceneJob:
    plan: RT.ScenePlan
    city_cfg: W.CityConfig
    log_index: int
    start_us: int
    width: int
    height: int
    lidar_azimuths: int
    annotate_radius: float


@dataclass
class SampleOut:
    timestamp: int
    data: list = field(default_factory=list)          # (channel, timestamp, (t, q), is_key, payload)
    annotations: list = field(default_factory=list)   # dicts


def _ego_pose(state) -> tuple:
    return ((float(state["xy"][0]), float(state["xy"][1]), 0.0), tuple(float(v) for v in yaw_to_quat(state["yaw"])))


def _near_objects(parked: W.Objects, traffic: W.Traffic, t: float, ego_xy, radius: float = 110.0):
    """(indices of the parked cars near the ego at time t, the moving traffic near it), without agents
    that would overlap the ego."""
    mov = traffic.at(t)
    idx, near = _near_agents(parked.center, mov.center, ego_xy, radius)
    return idx, mov.take(near) if len(mov) else mov


def _near_agents(parked_xy: np.ndarray, moving_xy: np.ndarray, ego_xy, radius: float = 110.0):
    """(indices of the parked cars, indices of the moving agents) near the ego, without moving agents
    that would overlap it."""
    near = np.zeros(0, np.intp)
    if len(moving_xy):
        d = np.linalg.norm(moving_xy - ego_xy, axis=1)
        near = np.flatnonzero((d > 7.0) & (d < radius))
    d = np.linalg.norm(parked_xy - ego_xy, axis=1) if len(parked_xy) else np.zeros(0)
    return np.flatnonzero(d < radius), near


def _objects_at(parked: W.Objects, traffic: W.Traffic, t: float, ego_xy, radius: float = 110.0) -> W.Objects:
    """Parked cars and moving traffic near the ego at time t, without agents that would overlap the ego."""
    idx, mov = _near_objects(parked, traffic, t, ego_xy, radius)
    return W.Objects.concat(parked.take(idx), mov)


class _Around:
    """A scene's static walls and cylinders and its parked cars' walls and cylinders within MARGIN m
    more than `R.scene_geometry`'s radii of a centre (a key frame's ego position), so that the
    geometry of a viewpoint near the centre is searched for in them instead of in the whole city.

    `geometry(t, xy)` gives the same rows in the same order as
    `R.scene_geometry(city, _objects_at(parked, traffic, t, xy), xy)`: every test is per wall or
    per cylinder, and a parked car with a wall within 70 m of xy lies within _objects_at's 110 m."""

    MARGIN = 10.0

    def __init__(self, city: W.City, parked: W.Objects, parked_geometry, traffic: W.Traffic, centre):
        self.city, self.parked, self.traffic, self.centre = city, parked, traffic, np.asarray(centre)
        m = self.MARGIN
        self.walls = [city.walls.near(centre, 120 + m), parked_geometry[0].near(centre, 70 + m)]
        self.cyl = [city.cylinders.near(centre, 70 + m), parked_geometry[1].near(centre, 70 + m)]

    def geometry(self, t: float, xy) -> tuple[W.Walls, W.Cylinders]:
        if np.hypot(*(np.asarray(xy) - self.centre)) > self.MARGIN - 1:
            return R.scene_geometry(self.city, _objects_at(self.parked, self.traffic, t, xy), xy)
        _, mov = _near_objects(self.parked, self.traffic, t, xy)
        mw, mc = mov.geometry()
        (cw, pw), (cc, pc) = self.walls, self.cyl
        return (W.Walls.concat([cw.near(xy, 120), pw.near(xy, 70), mw.near(xy, 70)]),
                W.Cylinders.concat([cc.near(xy, 70), pc.near(xy, 70), mc.near(xy, 70)]))


def simulate_scene(job: SceneJob) -> list[SampleOut]:
    """All samples of one scene with their sensor data and annotations (no file I/O)."""
    plan = job.plan
    city = get_city(job.city_cfg)
    rng = np.random.default_rng(plan.seed)
    cal = S.rig(job.width, job.height)
    duration = (plan.n_samples - 1) * KEYFRAME_US / 1e6 + 0.2
    path = RT.lane_path(city, plan.nodes, plan.lane)
    stops = RT.intersection_stops(city, plan.nodes, path, rng, p_stop=0.35)
    start_s = min(plan.start_s, max(RT.arclength(path)[-1] - 200.0, 0.0))
    traj = RT.drive(path, duration + 0.2, rng, plan.cruise, stops, start_s=start_s, initial_wait=plan.wait)
    parked = W.parked_cars(city, run_seed=job.log_index * 7919 + 17)
    traffic = RT.make_traffic(city, rng, traj.at(duration / 2)["xy"], plan.density, duration + 1)
    look = R.look_for_scene(rng, plan.rain, plan.night, plan.hour)
    key_t = np.arange(plan.n_samples) * KEYFRAME_US + rng.integers(-1500, 1500, plan.n_samples)
    key_t[0] = 0
    samples = [SampleOut(job.start_us + int(t)) for t in key_t]

    def state_at(t_us):
        return traj.at(t_us / 1e6)

    # key frames: cameras and LiDAR
    parked_geometry = parked.geometry()
    for i, t_us in enumerate(key_t):
        st = state_at(t_us)
        objs = _objects_at(parked, traffic, t_us / 1e6, st["xy"])
        around = _Around(city, parked, parked_geometry, traffic, st["xy"])
        walls, cyl = around.geometry(t_us / 1e6, st["xy"])          # = R.scene_geometry(city, objs, st["xy"])
        lc = cal["LIDAR_TOP"]
        lxy, lh, lyaw = S.sensor_pose(st["xy"], st["yaw"], lc)
        pts, pobj = S.simulate_lidar(city, walls, cyl, lxy, lh, lyaw, job.lidar_azimuths, rng)
        samples[i].data.append(("LIDAR_TOP", job.start_us + int(t_us), _ego_pose(st), True, pts))
        for ch in S.CAMERAS:
            tc = int(t_us) + CAMERA_OFFSET_US[ch]
            sc = state_at(tc)
            w2, c2 = (walls, cyl) if tc == t_us else around.geometry(tc / 1e6, sc["xy"])
            c = cal[ch]
            cxy, ch_h, cyaw = S.sensor_pose(sc["xy"], sc["yaw"], c)
            img = R.render_camera(city, w2, c2, cxy, ch_h, cyaw, c.intrinsic, job.width, job.height, look,
                                  frame_seed=plan.seed * 31 + i * 7 + S.CAMERAS.index(ch))
            samples[i].data.append((ch, job.start_us + tc, _ego_pose(sc), True, encode_jpeg(img, 88)))
        samples[i].annotations = _annotations(objs, st, pobj, job.annotate_radius)

    # radar sweeps (~13 Hz, each radar with its own phase); key frame = the sweep nearest the sample
    radar_counts = [dict() for _ in samples]
    end_us = int(key_t[-1])
    parked_parts = S.ObjectParts.of(parked)     # the parked cars' reflectors and walls, once per scene
    local = {}
    for r_i, ch in enumerate(S.RADARS):
        phase = int(rng.integers(0, S.RADAR_PERIOD_US))
        times = np.arange(phase - S.RADAR_PERIOD_US, end_us + S.RADAR_PERIOD_US, S.RADAR_PERIOD_US)
        times = times + rng.integers(-800, 800, len(times))
        times = times[(times >= 0) & (times <= end_us + S.RADAR_PERIOD_US // 2)]
        nearest = {int(np.argmin(np.abs(times - kt))): i for i, kt in enumerate(key_t)}
        c = cal[ch]
        moving = traffic.at_times(times / 1e6)      # the traffic at every sweep, and its parts, at once
        n_mov = len(traffic.ids)      # parked cars first, then the traffic at every sweep: one take per sweep
        all_parts = S.ObjectParts.concat(parked_parts, S.ObjectParts.of(moving))
        for j, tr in enumerate(times):
            if j in nearest:
                si, is_key = nearest[j], True
            else:
                si = int(np.searchsorted(key_t, tr))       # the sample this sweep leads up to
                if si >= len(key_t):
                    continue
                is_key = False
            st = state_at(int(tr))
            if si not in local:     # structure near the ego, shared by the sweeps leading up to a sample
                ref = state_at(int(key_t[si]))["xy"]
                d = city.reflectors[:, :2] - ref
                local[si] = (city.walls.near(ref, S.RADAR_RANGE + 15),
                             city.reflectors[(d * d).sum(1) < (S.RADAR_RANGE + 15) ** 2])
            walls, refl = local[si]
            idx, mov = _near_agents(parked.center, moving.center[j * n_mov:(j + 1) * n_mov], st["xy"])
            parts = all_parts.take(np.concatenate([idx, len(parked) + j * n_mov + mov]))
            rxy, _, ryaw = S.sensor_pose(st["xy"], st["yaw"], c)
            lever = rxy - st["xy"]
            vel = st["vel"] + st["omega"] * np.array([-lever[1], lever[0]])
            pts, pid = S.simulate_radar(city, walls, None, rxy, ryaw, vel, rng, rain=plan.rain, reflectors=refl,
                                        parts=parts)
            samples[si].data.append((ch, job.start_us + int(tr), _ego_pose(st), is_key, pts))
            if is_key:
                for oid in pid[pid >= 0]:
                    radar_counts[si][int(oid)] = radar_counts[si].get(int(oid), 0) + 1
    for i, smp in enumerate(samples):
        for a in smp.annotations:
            a["num_radar_pts"] = radar_counts[i].get(a["object_id"], 0)
    return samples


def _annotations(objs: W.Objects, st, lidar_obj: np.ndarray, radius: float) -> list[dict]:
    """Boxes of the objects near the ego that the LiDAR sees (as nuScenes annotates)."""
    ids, counts = np.unique(lidar_obj[lidar_obj >= 0], return_counts=True)
    n_pts = dict(zip(ids.tolist(), counts.tolist()))
    out = []
    for k in range(len(objs)):
        oid = int(objs.ids[k])
        if np.linalg.norm(objs.center[k] - st["xy"]) > radius or n_pts.get(oid, 0) == 0:
            continue
        cat = objs.category[k]
        speed = float(np.linalg.norm(objs.velocity[k]))
        if cat.startswith("human"):
            attr = "pedestrian.moving"
        else:
            attr = "vehicle.moving" if speed > 0.3 else ("vehicle.parked" if not objs.moving[k] else "vehicle.stopped")
        n = n_pts[oid]
        out.append({"object_id": oid, "category": cat, "attribute": attr,
                    "translation": (float(objs.center[k, 0]), float(objs.center[k, 1]), float(objs.size[k, 2] / 2)),
                    "size": tuple(float(v) for v in objs.size[k]), "rotation": tuple(float(v) for v in yaw_to_quat(objs.yaw[k])),
                    "num_lidar_pts": int(n), "visibility": 4 if n >= 40 else 3 if n >= 15 else 2 if n >= 5 else 1})
    return out


# ------------------------------------------------------------------------------------ the whole dataset

def plan_jobs(preset: Preset, seed: int, width: int, height: int) -> tuple[list, list[SceneJob]]:
    """(logs with their location, scene jobs in writing order)."""
    cfgs = city_configs(preset, seed)
    boston = get_city(cfgs["boston-seaport"])
    logs = [(cfgs["boston-seaport"], lp) for lp in RT.plan_runs(boston, preset.runs, seed)]
    n_scenes = sum(len(lp.scenes) for _, lp in logs)
    if preset.runs.singapore_scenes:
        sg = get_city(cfgs["singapore-onenorth"])
        logs += [(cfgs["singapore-onenorth"], lp) for lp in
                 RT.plan_singapore(sg, preset.runs.singapore_scenes, preset.runs.n_samples, seed, n_scenes + 1)]
    jobs = []
    for li, (cfg, lp) in enumerate(logs):
        for k, sp in enumerate(lp.scenes):
            day = int(np.floor(sp.day))
            start = EPOCH_US[cfg.location] + day * 86_400_000_000 + int(sp.hour * 3600e6) + k * 37_000_000
            sp.description = RT.describe(sp.rain, sp.night, sp.density, int(sp.wait > 0), np.random.default_rng(sp.seed))
            jobs.append(SceneJob(sp, cfg, li, start, width, height, preset.lidar_azimuths, preset.annotate_radius))
    return logs, jobs


def generate(out, options: SynthOptions, progress=None) -> dict:
    """Write the dataset to `out` and return the summary (counts per table, split sizes, conditions).

    `progress(total, desc)` is a context-manager factory like `common.progress` (optional).

    `out` must be absent or empty unless options.overwrite. Everything is written to a temporary
    sibling folder first and renamed to `out` at the end.
    """
    from crplace_cli.nuscenes.writer import NuScenesWriter

    if options.preset not in PRESETS:
        raise CRPlaceError(f"unknown preset {options.preset!r} (choose from {', '.join(PRESETS)})")
    preset = PRESETS[options.preset]
    width, height = options.image_size or preset.image_size
    if width < 32 or height < 18:
        raise CRPlaceError(f"--image-size {width}x{height}: too small (at least 32x18)")
    if width > MAX_IMAGE_SIZE[0] or height > MAX_IMAGE_SIZE[1]:
        raise CRPlaceError(f"--image-size {width}x{height}: too large (at most {MAX_IMAGE_SIZE[0]}x{MAX_IMAGE_SIZE[1]}; "
                           "nuScenes cameras are 1600x900)")
    v = options.version
    if not v or v.strip() != v or v in (".", "..") or "/" in v or "\\" in v:
        raise CRPlaceError(f"--version {v!r}: must be a plain folder name such as v1.0-mini (it names the table "
                           "folder inside OUT)")
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not options.overwrite:
        raise CRPlaceError(f"{out}: exists and is not empty (pass --overwrite to replace it)")
    t0 = time.time()
    logs, jobs = plan_jobs(preset, options.seed, width, height)
    tmp = out.parent / f".{out.name}.synth-tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        w = NuScenesWriter(tmp, options.version, token_seed=f"crplace-synth/{options.preset}/{options.seed}")
        cal = S.rig(width, height)
        for ch in S.CAMERAS + ("LIDAR_TOP",) + S.RADARS:
            c = cal[ch]
            w.add_calibrated_sensor(ch, translation=c.translation, rotation=c.rotation,
                                    camera_intrinsic=c.intrinsic if c.modality == "camera" else None)
        cat_tok = {name: w.add_category(name, desc) for name, desc in CATEGORIES.items()}
        attr_tok = {name: w.add_attribute(name) for name in ATTRIBUTES}
        vis_tok = [w.add_visibility(level, desc) for level, desc in VISIBILITY]
        log_tok = []
        for li, (cfg, lp) in enumerate(logs):
            date = (DATE0 + _dt.timedelta(days=int(np.floor(lp.day)))).isoformat()
            log_tok.append(w.add_log(cfg.location, vehicle=lp.vehicle, date_captured=date,
                                     logfile=f"{lp.vehicle}-{date}-{int(lp.hour):02d}-{int(lp.hour * 60) % 60:02d}-00"
                                             f"{'-0400' if cfg.location == 'boston-seaport' else '+0800'}"))
        stats = {"scenes": 0, "samples": 0, "rain_scenes": 0, "night_scenes": 0, "rain_samples": 0, "night_samples": 0}
        frames = {"tokens": [], "ts": [], "x": [], "y": [], "scene": [], "rain": [], "night": []}
        bar_ctx = progress(len(jobs), f"synth {options.preset}: scenes") if progress else contextlib.nullcontext()
        with bar_ctx as bar:
            for job, samples in _run_jobs(jobs, options.workers, bar):
                sp = job.plan
                scene = w.add_scene(log_tok[job.log_index], sp.name, sp.description)
                instances = {}
                for smp in samples:
                    st = w.add_sample(scene, smp.timestamp)
                    for ch, ts, pose, is_key, payload in smp.data:
                        w.add_sample_data(st, ch, ts, ego_pose=pose, is_key_frame=is_key, data=payload)
                        if ch == "RADAR_FRONT" and is_key and job.city_cfg.location == "boston-seaport":
                            frames["tokens"].append(st); frames["ts"].append(ts); frames["x"].append(pose[0][0])
                            frames["y"].append(pose[0][1]); frames["scene"].append(sp.name)
                            frames["rain"].append(sp.rain); frames["night"].append(sp.night)
                    for a in smp.annotations:
                        if a["object_id"] not in instances:
                            instances[a["object_id"]] = w.add_instance(cat_tok[a["category"]])
                        w.add_sample_annotation(st, instances[a["object_id"]], a["translation"], a["size"], a["rotation"],
                                                visibility_token=vis_tok[a["visibility"] - 1],
                                                attribute_tokens=[attr_tok[a["attribute"]]],
                                                num_lidar_pts=a["num_lidar_pts"], num_radar_pts=a["num_radar_pts"])
                stats["scenes"] += 1
                stats["samples"] += len(samples)
                stats["rain_scenes"] += int(sp.rain); stats["night_scenes"] += int(sp.night)
                stats["rain_samples"] += len(samples) * int(sp.rain); stats["night_samples"] += len(samples) * int(sp.night)
        from crplace_cli.nuscenes.tables import TABLES
        counts = {t: len(w.records(t)) for t in TABLES}
        w.close()
        counts["map"] = len(w.records("map"))
        split = split_summary(frames)
        replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    nbytes = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    return {"out": str(out), "version": options.version, "preset": options.preset, "seed": options.seed,
            "image_size": [width, height], "tables": counts, "conditions": stats, "split": split,
            "locations": sorted({cfg.location for cfg, _ in logs}), "bytes": nbytes,
            "seconds": round(time.time() - t0, 2)}


def _run_jobs(jobs, workers: int, progress):
    """Yield (job, samples) in job order, simulating in `workers` processes."""
    if workers <= 1:
        for job in jobs:
            res = simulate_scene(job)
            if progress is not None:
                progress.advance(1)
            yield job, res
        return
    import multiprocessing as mp

    ctx = mp.get_context("fork") if hasattr(os, "fork") else mp.get_context()
    with ctx.Pool(workers) as pool:
        for job, res in zip(jobs, pool.imap(simulate_scene, jobs)):
            if progress is not None:
                progress.advance(1)
            yield job, res


def split_summary(frames: dict) -> dict:
    """Sizes of the Boston split sets these frames give, and their rain / night counts."""
    from crplace_cli.split import Frames, boston_split

    if not frames["tokens"]:
        return {}
    f = Frames(frames["tokens"], frames["ts"], frames["x"], frames["y"], frames["scene"])
    res = boston_split(f)
    rain = dict(zip(frames["tokens"], frames["rain"]))
    night = dict(zip(frames["tokens"], frames["night"]))
    out = {}
    for name, toks in res["sets"].items():
        out[name] = {"n": len(toks), "rain": int(sum(rain[t] for t in toks)), "night": int(sum(night[t] for t in toks))}
    return out
