"""The nuScenes-like sensor rig and the LiDAR / radar simulation.

Rig: six level cameras (nuScenes mounting, focal lengths of the 1600-px originals scaled to the
chosen width; the back camera is wider), five radars (ARS-408-like: +-60 deg, 13 Hz), LIDAR_TOP
(HDL-32E-like: 32 beams from +10.67 to -30.67 deg, mounted like nuScenes' with its x axis to the
right of the car). Frames are nuScenes': sensor -> ego by `calibrated_sensor`, ego -> global by
`ego_pose`; ego x forward, y left, z up; camera x right, y down, z forward.

The LiDAR ray casts the same prisms as the cameras (`render.ray_walls`) with one horizontal ray per
azimuth and solves each beam's height on the walls it crosses. The radar draws returns from point
reflectors (building corners, poles, facade points, parked and moving vehicles, pedestrians) that
are not hidden behind a nearer wall, plus clutter and multipath ghosts, and fills the 18 PCD fields:
measured `vx, vy` are the radial velocity relative to the moving sensor, `vx_comp, vy_comp` the
ego-compensated radial velocity, both in the radar frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import world as W
from .render import GROUND_INTENSITY, ray_depth, ray_walls

DEG = np.pi / 180.0
# channel: (translation in the ego frame, yaw, focal length at 1600 px width)
CAMERA_RIG = {
    "CAM_FRONT": ((1.70, 0.016, 1.51), 0.0, 1266.4),
    "CAM_FRONT_RIGHT": ((1.55, -0.49, 1.50), -55.0 * DEG, 1260.5),
    "CAM_FRONT_LEFT": ((1.52, 0.49, 1.51), 55.0 * DEG, 1272.6),
    "CAM_BACK": ((0.03, 0.0, 1.57), np.pi, 809.2),
    "CAM_BACK_LEFT": ((1.04, 0.48, 1.56), 110.0 * DEG, 1256.7),
    "CAM_BACK_RIGHT": ((1.02, -0.48, 1.56), -110.0 * DEG, 1259.5),
}
RADAR_RIG = {
    "RADAR_FRONT": ((3.41, 0.0, 0.50), 0.0),
    "RADAR_FRONT_LEFT": ((2.42, 0.80, 0.78), 90.0 * DEG),
    "RADAR_FRONT_RIGHT": ((2.42, -0.80, 0.77), -90.0 * DEG),
    "RADAR_BACK_LEFT": ((-0.56, 0.62, 0.53), 175.0 * DEG),
    "RADAR_BACK_RIGHT": ((-0.56, -0.62, 0.53), -175.0 * DEG),
}
LIDAR_RIG = ((0.943, 0.0, 1.84), -90.0 * DEG)
CAMERAS = tuple(CAMERA_RIG)
RADARS = tuple(RADAR_RIG)

RADAR_FOV = 60.0 * DEG          # half angle
RADAR_RANGE = 100.0
RADAR_PERIOD_US = 76_923        # ~13 Hz
RADAR_MAX_POINTS = 125
RADAR_BINS = np.linspace(-RADAR_FOV, RADAR_FOV, 121)    # azimuths of the radar's occlusion depth buffer
LIDAR_BEAMS = np.linspace(10.67, -30.67, 32) * DEG
LIDAR_RANGE = 70.0

# camera axes (x right, y down, z forward) in the ego frame for a camera looking along ego +x
_CAM_BASE = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def camera_intrinsic(channel: str, width: int, height: int) -> np.ndarray:
    """3x3 K of a camera at width x height: the nuScenes focal length scaled by width/1600, square
    pixels, principal point where the originals have it (about 0.51 W, 0.546 H)."""
    f = CAMERA_RIG[channel][2] * width / 1600.0
    return np.array([[f, 0.0, 0.51 * width], [0.0, f, 0.546 * height], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Calibration:
    channel: str
    modality: str
    translation: tuple
    rotation: np.ndarray        # 3x3 sensor -> ego
    yaw: float                  # heading of the sensor's viewing direction in the ego frame
    intrinsic: np.ndarray | None = None


def rig(width: int, height: int) -> dict[str, Calibration]:
    """Calibration of every channel: camera, radar, LiDAR."""
    out = {}
    for ch, (t, yaw, _) in CAMERA_RIG.items():
        out[ch] = Calibration(ch, "camera", t, rot_z(yaw) @ _CAM_BASE, yaw, camera_intrinsic(ch, width, height))
    for ch, (t, yaw) in RADAR_RIG.items():
        out[ch] = Calibration(ch, "radar", t, rot_z(yaw), yaw)
    t, yaw = LIDAR_RIG
    out["LIDAR_TOP"] = Calibration("LIDAR_TOP", "lidar", t, rot_z(yaw), yaw)
    return out


def sensor_pose(ego_xy, ego_yaw: float, cal: Calibration) -> tuple[np.ndarray, float, float]:
    """Global (x, y), height and viewing yaw of a sensor on the ego at (ego_xy, ego_yaw)."""
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    tx, ty, tz = cal.translation
    xy = np.array([ego_xy[0] + c * tx - s * ty, ego_xy[1] + s * tx + c * ty])
    return xy, float(tz), float(ego_yaw + cal.yaw)


# ------------------------------------------------------------------------------------ LiDAR

def simulate_lidar(city: W.City, walls: W.Walls, cyl: W.Cylinders, lidar_xy, lidar_h: float, lidar_yaw: float,
                   n_azimuth: int, rng: np.random.Generator, dropout: float = 0.08):
    """One LIDAR_TOP sweep: (points [N, 5] x, y, z, intensity, ring in the LiDAR frame, object id [N])."""
    az = (np.arange(n_azimuth) + 0.5) / n_azimuth * 2 * np.pi - np.pi     # LiDAR-frame azimuth
    ang = lidar_yaw + az
    ww = W.Walls.concat([walls, cyl.billboards(lidar_xy)]).near(lidar_xy, LIDAR_RANGE + 5)
    dist, widx, along = ray_walls(lidar_xy, ang, ww, k=6, max_range=LIDAR_RANGE)
    tan_e = np.tan(LIDAR_BEAMS)                                           # [B]
    zhit = lidar_h + dist[:, None, :] * tan_e[None, :, None]              # [A, B, K] height where the beam meets wall k
    if len(ww):
        zlo, zhi = ww.zlo[widx], ww.zhi[widx]
    else:
        zlo = zhi = np.zeros_like(dist)
    hit = np.isfinite(dist)[:, None, :] & (zhit >= zlo[:, None, :]) & (zhit <= zhi[:, None, :])
    first = np.argmax(hit, axis=2)                                        # nearest wall hit per beam
    any_hit = hit.any(axis=2)
    r_wall = np.where(any_hit, np.take_along_axis(np.broadcast_to(dist[:, None, :], hit.shape), first[..., None], 2)[..., 0], np.inf)
    with np.errstate(divide="ignore"):
        r_ground = np.where(tan_e < 0, lidar_h / -tan_e, np.inf)[None, :].repeat(n_azimuth, 0)
    use_ground = r_ground < r_wall
    r = np.where(use_ground, r_ground, r_wall)
    valid = np.isfinite(r) & (r < LIDAR_RANGE) & (r > 1.0)
    valid &= rng.random(valid.shape) > dropout
    ai, bi = np.nonzero(valid)
    rr = r[ai, bi] + rng.normal(0, 0.02, len(ai))
    x = rr * np.cos(az[ai])
    y = rr * np.sin(az[ai])
    z = rr * tan_e[bi]
    wk = first[ai, bi]
    ground = use_ground[ai, bi]
    wsel = widx[ai, wk] if len(ww) else np.zeros(len(ai), int)
    mats = city.materials.arrays()
    inten = np.where(ground, 0.0, mats["intensity"][ww.mat[wsel]] if len(ww) else 0.0)
    if ground.any():
        gx = lidar_xy[0] + rr[ground] * np.cos(ang[ai[ground]])
        gy = lidar_xy[1] + rr[ground] * np.sin(ang[ai[ground]])
        inten[ground] = GROUND_INTENSITY[city.ground_kind(gx, gy)]
    inten = np.clip(inten * rng.uniform(0.8, 1.2, len(inten)), 0, 255)
    obj = np.where(ground, -1, ww.obj[wsel] if len(ww) else -1)
    pts = np.stack([x, y, z, inten, bi.astype(np.float64)], 1).astype(np.float32)
    return pts, obj.astype(np.int64)


# ------------------------------------------------------------------------------------ radar

def object_reflectors(objects: W.Objects) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Radar point reflectors of boxes: (xy [N, 2], rcs [N], velocity [N, 2], object id [N]).

    Vehicles give their four corners and the middle of each side; pedestrians one point.
    """
    if len(objects) == 0:
        return np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)), np.zeros(0, int)
    ped = objects.is_ped()
    c, s = np.cos(objects.yaw), np.sin(objects.yaw)
    hl, hw = objects.size[:, 1] / 2, objects.size[:, 0] / 2
    lx = np.stack([hl, hl, -hl, -hl, hl, -hl, 0 * hl, 0 * hl], 1) * 0.95
    ly = np.stack([-hw, hw, hw, -hw, 0 * hw, 0 * hw, hw, -hw], 1) * 0.95
    px = objects.center[:, 0:1] + c[:, None] * lx - s[:, None] * ly
    py = objects.center[:, 1:2] + s[:, None] * lx + c[:, None] * ly
    big = objects.size[:, 1] > 6
    base = np.where(ped, -6.0, np.where(big, 14.0, 8.0))
    rcs = np.repeat(base, 8).reshape(-1, 8) + np.array([3, 3, 3, 3, 0, 0, -1, -1])
    keep = np.ones_like(px, bool)
    keep[ped, 1:] = False
    xy = np.stack([px, py], 2)[keep]
    xy[np.repeat(ped, 8).reshape(-1, 8)[keep]] = objects.center[ped]
    vel = np.repeat(objects.velocity[:, None, :], 8, 1)[keep]
    ids = np.repeat(objects.ids[:, None], 8, 1)[keep]
    return xy, rcs[keep], vel, ids


@dataclass
class ObjectParts:
    """What the radar derives from objects: their point reflectors (`object_reflectors`) and the
    segments of their vehicle walls (`Objects.geometry`; the occlusion buffer needs no other wall
    field), with each object's first row, so that the parts of a subset of the objects are a cheap
    `take` (they are computed object by object, so equal to computing anew)."""

    reflectors: tuple          # xy [N, 2], rcs [N], velocity [N, 2], object id [N]
    wall_seg: np.ndarray       # [S, 4] x0, y0, x1, y1
    refl_start: np.ndarray     # [objects + 1]
    wall_start: np.ndarray

    @classmethod
    def of(cls, objects: W.Objects) -> "ObjectParts":
        ped = objects.is_ped()
        start = lambda n: np.concatenate([[0], np.cumsum(n)]).astype(np.intp)
        return cls(object_reflectors(objects), objects.geometry()[0].seg, start(np.where(ped, 1, 8)), start(np.where(ped, 0, 4)))

    def take(self, idx) -> "ObjectParts":
        idx = np.asarray(idx, np.intp)
        r, w = _rows(self.refl_start, idx), _rows(self.wall_start, idx)
        return ObjectParts(tuple(a.take(r, axis=0) for a in self.reflectors), self.wall_seg.take(w, axis=0),
                           _starts(self.refl_start, idx), _starts(self.wall_start, idx))

    @staticmethod
    def concat(a: "ObjectParts", b: "ObjectParts") -> "ObjectParts":
        return ObjectParts(tuple(np.concatenate([x, y]) for x, y in zip(a.reflectors, b.reflectors)),
                           np.concatenate([a.wall_seg, b.wall_seg]),
                           np.concatenate([a.refl_start, b.refl_start[1:] + a.refl_start[-1]]),
                           np.concatenate([a.wall_start, b.wall_start[1:] + a.wall_start[-1]]))


def _rows(start: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Rows start[i] .. start[i + 1] - 1 of every i in idx, in order."""
    n = start[idx + 1] - start[idx]
    return np.repeat(start[idx] - (np.cumsum(n) - n), n) + np.arange(int(n.sum()))


def _starts(start: np.ndarray, idx: np.ndarray) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(start[idx + 1] - start[idx])]).astype(np.intp)


def _in_fan(seg: np.ndarray, xy, yaw: float, half_angle: float) -> np.ndarray:
    """[S] bool: is wall segment seg[i] not wholly outside the fan of directions yaw +- half_angle
    (< 90 deg) from xy? The others cannot be crossed by a ray of the fan."""
    p0, p1 = seg[:, :2] - xy, seg[:, 2:] - xy
    keep = np.ones(len(seg), bool)
    for side in (1.0, -1.0):            # the fan lies to the right of its left edge, left of its right edge
        ex, ey = np.cos(yaw + side * half_angle), np.sin(yaw + side * half_angle)
        c0 = side * (ex * p0[:, 1] - ey * p0[:, 0])
        c1 = side * (ex * p1[:, 1] - ey * p1[:, 0])
        keep &= (c0 < 1e-6) | (c1 < 1e-6)
    return keep


def simulate_radar(city: W.City, walls: W.Walls, objects: W.Objects | None, radar_xy, radar_yaw: float,
                   sensor_vel, rng: np.random.Generator, rain: bool = False, reflectors: np.ndarray | None = None,
                   parts: ObjectParts | None = None):
    """One radar sweep: (points [N, 18] in the nuScenes PCD field order, radar frame; object id [N], -1
    for structure / clutter / ghosts).

    sensor_vel: global velocity of the radar (ego velocity plus yaw rate x lever arm).
    parts: `ObjectParts.of(objects)` if already at hand (objects may then be None).
    """
    radar_xy = np.asarray(radar_xy, float)
    # candidate reflectors: static structure, then objects (parked and moving)
    st = city.reflectors if reflectors is None else reflectors
    d = st[:, :2] - radar_xy
    near = (d * d).sum(1) < RADAR_RANGE ** 2
    st = st[near]
    parts = parts if parts is not None else ObjectParts.of(objects)
    oxy, orcs, ovel, oid = parts.reflectors
    cxy = np.concatenate([st[:, :2], oxy])
    crcs = np.concatenate([st[:, 2], orcs])
    cvel = np.concatenate([np.zeros((len(st), 2)), ovel])
    cid = np.concatenate([np.full(len(st), -1), oid])
    rel = cxy - radar_xy
    rng_ = np.linalg.norm(rel, axis=1)
    az = np.arctan2(rel[:, 1], rel[:, 0]) - radar_yaw
    az = (az + np.pi) % (2 * np.pi) - np.pi
    inside = (np.abs(az) < RADAR_FOV) & (rng_ > 0.8) & (rng_ < RADAR_RANGE)
    cxy, crcs, cvel, cid, rng_, az = cxy[inside], crcs[inside], cvel[inside], cid[inside], rng_[inside], az[inside]
    # occlusion: a 1-D depth buffer over azimuth from the walls (structure and vehicles)
    nb = len(RADAR_BINS)
    occ = np.concatenate([walls.seg, parts.wall_seg])      # only the segments: the depth is their nearest crossing
    occ = occ[_in_fan(occ, radar_xy, radar_yaw, RADAR_FOV + 1e-3)]
    occ = occ[W.near_mask(occ, radar_xy, RADAR_RANGE)]
    depth = ray_depth(radar_xy, radar_yaw + RADAR_BINS, occ, max_range=RADAR_RANGE + 10)
    b = np.clip(np.rint((az + RADAR_FOV) / (2 * RADAR_FOV) * (nb - 1)).astype(int), 0, nb - 1)
    visible = rng_ <= depth[b] + 0.6
    # detection: stronger and nearer reflectors are found more often
    snr = crcs - 20 * np.log10(np.maximum(rng_, 1.0) / 10.0) + rng.normal(0, 3.0, len(crcs))
    p = 1 / (1 + np.exp(-(snr - 2.0) / 2.5)) * (0.9 - 0.25 * np.abs(az) / RADAR_FOV)
    det = visible & (rng.random(len(p)) < p)
    cxy, crcs, cvel, cid, rng_, az, snr = cxy[det], crcs[det], cvel[det], cid[det], rng_[det], az[det], snr[det]
    # clutter (ground / guardrail returns) and multipath ghosts of strong returns
    n_clutter = int(rng.poisson(3.0 if not rain else 3.5))
    cl_r = rng.uniform(3, RADAR_RANGE * 0.8, n_clutter)
    cl_a = rng.uniform(-RADAR_FOV, RADAR_FOV, n_clutter)
    n_ghost = int(min(len(cxy), rng.poisson(2)))
    g = rng.choice(len(cxy), n_ghost, replace=False) if n_ghost else np.zeros(0, int)
    g_r = rng_[g] * rng.uniform(1.4, 2.0, n_ghost)
    g_a = az[g] + rng.normal(0, 0.05, n_ghost)
    kinds = np.concatenate([np.zeros(len(cxy), int), np.ones(n_clutter, int), np.full(n_ghost, 2)])
    r_all = np.concatenate([rng_, cl_r, g_r])
    a_all = np.concatenate([az, cl_a, g_a])
    rcs_all = np.concatenate([crcs + rng.normal(0, 2.0, len(crcs)), rng.uniform(-10, 0, n_clutter), crcs[g] - rng.uniform(6, 12, n_ghost)])
    vel_all = np.concatenate([cvel, np.zeros((n_clutter, 2)), cvel[g]])
    id_all = np.concatenate([cid, np.full(n_clutter, -1), np.full(n_ghost, -1)])
    keep = r_all < RADAR_RANGE
    kinds, r_all, a_all, rcs_all, vel_all, id_all = kinds[keep], r_all[keep], a_all[keep], rcs_all[keep], vel_all[keep], id_all[keep]
    if len(r_all) > RADAR_MAX_POINTS:
        top = np.argsort(-rcs_all + rng.normal(0, 1, len(rcs_all)))[:RADAR_MAX_POINTS]
        top.sort()
        kinds, r_all, a_all, rcs_all, vel_all, id_all = kinds[top], r_all[top], a_all[top], rcs_all[top], vel_all[top], id_all[top]
    n = len(r_all)
    # measurement noise: range 0.1 m, azimuth 0.3 deg (radar 2-D: z = 0)
    r_m = r_all + rng.normal(0, 0.1, n)
    a_m = a_all + rng.normal(0, 0.3 * DEG, n)
    x, y = r_m * np.cos(a_m), r_m * np.sin(a_m)
    # velocities, radial: in the radar frame
    c, s = np.cos(radar_yaw), np.sin(radar_yaw)
    to_local = lambda v: np.stack([c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1]], 1)
    v_obj = to_local(vel_all)
    v_sen = to_local(np.asarray(sensor_vel, float)[None])         # [1, 2]: the same for every point
    rhat = np.stack([np.cos(a_m), np.sin(a_m)], 1)
    vr_noise = rng.normal(0, 0.08, n)
    vr_obj = (v_obj * rhat).sum(1)
    vr_comp = vr_obj + vr_noise
    vr_meas = vr_comp - (v_sen * rhat).sum(1)
    vcomp = vr_comp[:, None] * rhat
    vmeas = vr_meas[:, None] * rhat
    # dynamic property from the object's own motion relative to the line of sight
    speed = np.linalg.norm(v_obj, axis=1)
    cosang = np.where(speed > 1e-6, vr_obj / np.maximum(speed, 1e-6), 0.0)
    dyn = np.where(speed < 0.5, np.where(rng.random(n) < 0.8, 1, 3),
                   np.where(np.abs(cosang) < 0.5, 6, np.where(cosang < 0, 2, 0)))
    dyn = np.where(kinds == 1, np.where(rng.random(n) < 0.5, 3, 4), dyn)
    dyn = np.where((kinds == 0) & (speed < 0.5) & (id_all >= 0) & (rng.random(n) < 0.1), 7, dyn)   # parked: 'stopped'
    ambig = np.where(rng.random(n) < 0.04, np.where(rng.random(n) < 0.5, 1, 4), 3)
    invalid = np.where(rng.random(n) < (0.05 + 0.45 * (kinds == 1) + 0.3 * (kinds == 2)), rng.choice([1, 2, 5, 8, 11, 13, 16], n), 0)
    quality = np.where(kinds == 1, (rng.random(n) < 0.5).astype(int), 1)
    pdh0 = np.where(kinds == 0, 1, rng.integers(2, 6, n))
    x_rms = np.clip(np.rint(3 + r_m / 8 + rng.normal(0, 1, n)), 0, 31)
    y_rms = np.clip(np.rint(4 + r_m / 6 + rng.normal(0, 1, n)), 0, 31)
    vx_rms = np.clip(np.rint(8 + rng.normal(0, 2, n)), 0, 31)
    vy_rms = np.clip(np.rint(8 + rng.normal(0, 2, n)), 0, 31)
    pts = np.stack([x, y, np.zeros(n), dyn, np.arange(n), np.round(rcs_all * 2) / 2, vmeas[:, 0], vmeas[:, 1],
                    vcomp[:, 0], vcomp[:, 1], quality, ambig, x_rms, y_rms, invalid, pdh0, vx_rms, vy_rms], 1)
    return pts, id_all.astype(np.int64)
