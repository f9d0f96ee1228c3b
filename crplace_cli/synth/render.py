"""Camera images by 2.5-D column ray casting.

All solids are vertical prisms and the cameras are level (no pitch or roll), so every image column
is a vertical plane through the camera centre: one horizontal ray per column finds the walls it
crosses (`ray_walls`), and a wall at forward depth s with heights [zlo, zhi] covers the rows
`cy + f (cam_h - zhi) / s .. cy + f (cam_h - zlo) / s`. Walls are stacked far to near (painter's
order), the ground is what lies below the horizon in front of the nearest wall, the sky the rest.
Colours come from procedural textures in wall-local (u, height) and ground (x, y) coordinates.

`Look` holds what changes between scenes (sun, sky, exposure, rain, night); rain lowers contrast,
adds fog, streaks, droplets and blur; night darkens everything and lights windows and street lamps.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw, ImageFilter

from . import world as W


@dataclass(frozen=True)
class Look:
    """Appearance of one scene."""

    sun_azimuth: float = 0.8       # rad, global frame
    sun_elevation: float = 0.8
    exposure: float = 1.0
    cloud_phase: float = 0.0
    rain: bool = False
    night: bool = False
    seed: int = 0                  # per-scene seed for droplets / streaks / lit windows


def look_for_scene(rng: np.random.Generator, rain: bool, night: bool, hour: float) -> Look:
    """A scene's appearance from its conditions and time of day (sun moves with the hour)."""
    az = (hour - 6.0) / 12.0 * np.pi + rng.normal(0, 0.15)        # east in the morning, west at dusk
    el = max(0.15, np.sin(np.clip((hour - 6.0) / 12.0, 0.05, 0.95) * np.pi) * 1.0)
    return Look(float(az), float(el), float(rng.uniform(0.85, 1.15)), float(rng.uniform(0, 100)), bool(rain),
                bool(night), int(rng.integers(1 << 30)))


# ------------------------------------------------------------------------------------ ray casting

def ray_walls(origin, angles, walls: W.Walls, k: int = 8, max_range: float = 200.0):
    """Nearest `k` crossings of horizontal rays with walls.

    origin: (x, y); angles: [R] global headings. Returns (dist [R, k] sorted, inf where none;
    wall index [R, k]; along [R, k] metres from the wall start).

    Each ray is tested only against the walls whose angular extent (seen from the origin, with a
    margin) contains it, with the same arithmetic as testing every ray against every wall
    (`ray_walls_dense`), so the crossings found are bit-identical. Where a ray has two crossings at
    exactly the same distance among its k + 1 nearest, the order would depend on the dense
    selection's internals, so the dense version answers for that ray. (Where a ray has fewer than k
    crossings, the wall index of the padding is arbitrary; callers use only finite entries.)
    """
    o = np.asarray(origin, np.float64)
    R = len(angles)
    if len(walls) == 0 or R == 0:
        return np.full((R, k), np.inf), np.zeros((R, k), int), np.zeros((R, k))
    t, ri, wi, u = _crossings(o, angles, walls.seg, max_range)
    e = walls.seg[:, 2:] - walls.seg[:, :2]
    order = np.lexsort((t, ri))                                   # by ray, then distance
    t, ri, wi, u = t[order], ri[order], wi[order], u[order]
    rank = np.arange(len(t)) - np.searchsorted(ri, np.arange(R))[ri]
    tied = ri[1:][(t[1:] == t[:-1]) & (ri[1:] == ri[:-1]) & (rank[1:] <= k)]
    keep = rank < k
    ri, rk, wi = ri[keep], rank[keep], wi[keep]
    dist = np.full((R, k), np.inf)
    widx = np.zeros((R, k), np.intp)
    along = np.zeros((R, k))
    dist[ri, rk] = t[keep]
    widx[ri, rk] = wi
    along[ri, rk] = u[keep] * np.linalg.norm(e, axis=1)[wi]
    if len(tied):       # e.g. a tree's trunk and canopy billboards: the same line, the same distance
        rows = np.unique(tied)
        dist[rows], widx[rows], along[rows] = ray_walls_dense(o, np.asarray(angles)[rows], walls, k, max_range)
    return dist, widx, along


def ray_depth(origin, angles, seg: np.ndarray, max_range: float = 200.0) -> np.ndarray:
    """Distance [R] along each ray to its nearest crossing of a wall segment (seg [S, 4], e.g.
    `Walls.seg`; inf where none): the same numbers as `ray_walls(..., k=1)[0][:, 0]`, without
    sorting the crossings (a 1-D depth buffer; the minimum does not depend on the walls' order)."""
    o = np.asarray(origin, np.float64)
    dist = np.full(len(angles), np.inf)
    if len(seg) and len(angles):
        t, ri, _, _ = _crossings(o, angles, seg, max_range)
        np.minimum.at(dist, ri, t)
    return dist


def _crossings(o: np.ndarray, angles, seg: np.ndarray, max_range: float):
    """(distance t, ray index, wall index, fraction u along the wall) of every crossing of a ray
    with a wall segment (seg [S, 4]) within (0.05, max_range), testing each ray against its
    `_candidate_pairs` walls."""
    d = np.stack([np.cos(angles), np.sin(angles)], 1)            # [R, 2]
    a = seg[:, :2] - o                                            # [S, 2]
    e = seg[:, 2:] - seg[:, :2]
    ri, wi = _candidate_pairs(d, a, seg[:, 2:] - o)
    dx, dy = d[:, 0].take(ri), d[:, 1].take(ri)                   # per pair (take: faster than d[ri, 0])
    den = dx * e[:, 1].take(wi) - dy * e[:, 0].take(wi)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / den
        t = (a[:, 0] * e[:, 1] - a[:, 1] * e[:, 0]).take(wi) * inv
        u = (a[:, 0].take(wi) * dy - a[:, 1].take(wi) * dx) * inv
    ok = np.flatnonzero((t > 0.05) & (u >= 0) & (u <= 1) & (np.abs(den) > 1e-12) & (t < max_range))
    return t[ok], ri[ok], wi[ok], u[ok]


def _candidate_pairs(d: np.ndarray, a: np.ndarray, b: np.ndarray, margin: float = 1e-4):
    """(ray index, wall index) of every ray whose direction lies within the angle a wall's end
    points a, b (relative to the origin) subtend, widened by `margin` rad; walls nearly through
    the origin or seen edge-on are paired with every ray."""
    R = len(d)
    theta = np.arctan2(d[:, 1], d[:, 0])
    order = np.argsort(theta, kind="stable")
    ts = theta[order]
    pa, pb = np.arctan2(a[:, 1], a[:, 0]), np.arctan2(b[:, 1], b[:, 0])
    diff = (pb - pa + np.pi) % (2 * np.pi) - np.pi
    width = np.abs(diff)
    lo = np.where(diff >= 0, pa, pb) - margin
    lo = (lo + np.pi) % (2 * np.pi) - np.pi
    hi = lo + width + 2 * margin
    close = np.minimum(np.hypot(a[:, 0], a[:, 1]), np.hypot(b[:, 0], b[:, 1]))
    everything = (width > np.pi - 1e-3) | (width < 1e-6) | (close < 1e-3)
    # a sector [lo, hi] within [-pi, pi + 2 pi) -> up to two ranges of the sorted ray angles
    s0 = np.searchsorted(ts, lo, side="left")
    s1 = np.searchsorted(ts, np.minimum(hi, np.pi), side="right")
    w0 = np.zeros_like(s0)
    w1 = np.where(hi > np.pi, np.searchsorted(ts, hi - 2 * np.pi, side="right"), 0)
    s0, s1 = np.where(everything, 0, s0), np.where(everything, R, s1)
    w1 = np.where(everything, 0, w1)
    starts = np.concatenate([s0, w0])
    counts = np.maximum(np.concatenate([s1, w1]) - starts, 0)
    walls = np.arange(len(a))
    walls = np.concatenate([walls, walls])                        # (np.tile's Python overhead, per call)
    total = int(counts.sum())
    first = np.cumsum(counts) - counts
    pos = np.arange(total) - np.repeat(first - starts, counts)
    return order[pos], np.repeat(walls, counts)


def ray_walls_dense(origin, angles, walls: W.Walls, k: int = 8, max_range: float = 200.0):
    """`ray_walls` testing every ray against every wall (the reference, and the tie fallback)."""
    o = np.asarray(origin, np.float64)
    d = np.stack([np.cos(angles), np.sin(angles)], 1)            # [R, 2]
    R = len(angles)
    if len(walls) == 0:
        return np.full((R, k), np.inf), np.zeros((R, k), int), np.zeros((R, k))
    a = walls.seg[:, :2] - o                                      # [S, 2]
    e = walls.seg[:, 2:] - walls.seg[:, :2]
    den = d[:, 0:1] * e[None, :, 1] - d[:, 1:2] * e[None, :, 0]   # cross(d, e) [R, S]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / den
        t = (a[None, :, 0] * e[None, :, 1] - a[None, :, 1] * e[None, :, 0]) * inv
        u = (a[None, :, 0] * d[:, 1:2] - a[None, :, 1] * d[:, 0:1]) * inv
    ok = (t > 0.05) & (u >= 0) & (u <= 1) & (np.abs(den) > 1e-12) & (t < max_range)
    t = np.where(ok, t, np.inf)
    seglen = np.linalg.norm(e, axis=1)
    if k == 1:
        i1 = np.argmin(t, axis=1)
        t1 = t[np.arange(R), i1]
        along = np.where(np.isfinite(t1), u[np.arange(R), i1] * seglen[i1], 0.0)
        return t1[:, None], i1[:, None], along[:, None]
    kk = min(k, t.shape[1])
    if t.shape[1] > kk:
        idx = np.argpartition(t, kk - 1, axis=1)[:, :kk]
    else:
        idx = np.broadcast_to(np.arange(t.shape[1]), t.shape).copy()
    tk = np.take_along_axis(t, idx, 1)
    order = np.argsort(tk, axis=1)
    idx = np.take_along_axis(idx, order, 1)
    tk = np.take_along_axis(tk, order, 1)
    uk = np.take_along_axis(u, idx, 1)
    along = np.where(np.isfinite(tk), uk * seglen[idx], 0.0)
    if kk < k:
        pad = k - kk
        tk = np.pad(tk, ((0, 0), (0, pad)), constant_values=np.inf)
        idx = np.pad(idx, ((0, 0), (0, pad)))
        along = np.pad(along, ((0, 0), (0, pad)))
    return tk, idx, along


def scene_geometry(city: W.City, objects: W.Objects, origin, radius: float = 120.0, small_radius: float = 70.0) -> tuple[W.Walls, W.Cylinders]:
    """Walls and cylinders near a viewpoint: static city + the given objects (parked and moving)."""
    ow, oc = objects.geometry()
    walls = W.Walls.concat([city.walls.near(origin, radius), ow.near(origin, small_radius)])
    cyl = W.Cylinders.concat([city.cylinders.near(origin, small_radius), oc.near(origin, small_radius)])
    return walls, cyl


# ------------------------------------------------------------------------------------ textures

def _frac(x):
    return x - np.floor(x)


def surface_color(mat_arrays: dict, mat: np.ndarray, u: np.ndarray, h: np.ndarray, zhi: np.ndarray,
                  zlo: np.ndarray, look: Look) -> tuple[np.ndarray, np.ndarray]:
    """(RGB [N, 3], emission [N, 3]) of wall points: material ids, wall coordinate u, height h."""
    kind = mat_arrays["kind"][mat]
    base = mat_arrays["color"][mat].copy()
    c2 = mat_arrays["color2"][mat]
    p = mat_arrays["params"][mat]
    col = base
    emit = np.zeros_like(base)
    night = look.night

    sel = np.flatnonzero((kind == W.FACADE) | (kind == W.BRICK))
    if len(sel):
        uu, hh, pp = u[sel], h[sel], p[sel]
        sp, fl, wf, sign = pp[:, 0], pp[:, 1], pp[:, 2], pp[:, 3]
        gf = fl * 1.25
        fu = _frac(uu / sp)
        fh = _frac((hh - gf) / fl)
        win = (np.abs(fu - 0.5) < wf / 2) & (fh > 0.3) & (fh < 0.82) & (hh > gf) & (hh < zhi[sel] - 0.8)
        c = col[sel]
        brick = kind[sel] == W.BRICK
        if brick.any():
            noise = hash_noise(np.floor(uu * 4 + np.floor(hh * 12) * 0.5), np.floor(hh * 12), mat[sel])
            c = c * (1 + (0.12 * (noise - 0.5) * brick))[:, None]
        shop = (hh > 0.3) & (hh < gf - 0.9) & (_frac(uu / (2 * sp)) > 0.12) & (_frac(uu / (2 * sp)) < 0.88)
        band = (sign >= 0) & (hh > gf - 0.75) & (hh < gf - 0.1)
        cornice = hh > zhi[sel] - 0.5
        wc = c2[sel]
        c = np.where(win[:, None] | shop[:, None], wc, c)
        c = np.where(band[:, None], W.SIGN_COLORS[np.clip(sign, 0, 5).astype(int)], c)
        c = np.where(cornice[:, None], c * 0.7, c)
        col[sel] = c
        if night:
            wi = hash_noise(np.floor(uu / sp), np.floor((hh - gf) / fl), mat[sel], seed=look.seed)
            lit = (win & (wi < 0.35)) | (shop & (hash_noise(np.floor(uu / (2 * sp)), mat[sel], seed=look.seed) < 0.6))
            e = np.where(lit[:, None], np.array([1.0, 0.82, 0.5], np.float32) * (0.6 + 0.5 * wi[:, None]), 0.0)
            e = np.where(band[:, None], W.SIGN_COLORS[np.clip(sign, 0, 5).astype(int)] * 0.8, e)
            emit[sel] = e

    sel = np.flatnonzero(kind == W.GLASS)
    if len(sel):
        uu, hh, pp = u[sel], h[sel], p[sel]
        fl, ms = pp[:, 0], pp[:, 1]
        spandrel = _frac(hh / fl) < 0.22
        mull = _frac(uu / ms) < 0.07
        refl = np.clip(0.85 + 0.25 * (hh / np.maximum(zhi[sel], 1)), 0, 1.3)
        c = np.where((spandrel | mull)[:, None], col[sel] * 0.85, c2[sel] * refl[:, None])
        col[sel] = c
        if night:
            wi = hash_noise(np.floor(uu / (2 * ms)), np.floor(hh / fl), mat[sel], seed=look.seed)
            emit[sel] = np.where(((wi < 0.3) & ~spandrel)[:, None], np.array([0.9, 0.9, 0.8], np.float32) * 0.7, 0.0)

    sel = np.flatnonzero(kind == W.PLAIN)
    if len(sel):
        col[sel] = col[sel] * (0.95 + 0.1 * hash_noise(np.floor(u[sel] * 2), np.floor(h[sel] * 2), mat[sel]))[:, None]

    sel = np.flatnonzero(kind == W.CANOPY)
    if len(sel):
        n = hash_noise(np.floor(u[sel] * 1.5), np.floor(h[sel] * 1.5), mat[sel])
        col[sel] = np.where((n < 0.4)[:, None], c2[sel], col[sel]) * (0.85 + 0.3 * n)[:, None]

    sel = np.flatnonzero(kind == W.VEHICLE)
    if len(sel):
        hh, top, uu = h[sel], zhi[sel], u[sel]
        big = p[sel, 0] > 1.2
        wlo = np.where(big, 0.55, 0.6) * top
        whi = np.where(big, 0.82, 0.92) * top
        winb = (hh > wlo) & (hh < whi) & (~big | (_frac(uu / 1.6) < 0.8))
        low = hh < 0.35
        c = np.where(winb[:, None], c2[sel], col[sel])
        c = np.where(low[:, None], np.float32(0.06), c)
        col[sel] = c
        if night:
            lights = (hh > 0.5) & (hh < 0.8) & (_frac(uu / 2.3) < 0.12)
            emit[sel] = np.where(lights[:, None], np.array([1.0, 0.3, 0.2], np.float32), 0.0)

    sel = np.flatnonzero(kind == W.STRIPES)
    if len(sel):
        s = _frac(u[sel] / p[sel, 0]) < 0.5
        band = _frac(h[sel] / (p[sel, 1] * 3)) < 0.15
        col[sel] = np.where((s ^ band)[:, None], col[sel], c2[sel])
    sel = np.flatnonzero(kind == W.CHECKER)
    if len(sel):
        s = (np.floor(u[sel] / p[sel, 0]) + np.floor(h[sel] / p[sel, 1])) % 2 == 0
        col[sel] = np.where(s[:, None], col[sel], c2[sel])
    sel = np.flatnonzero(kind == W.MURAL)
    if len(sel):
        r = np.sqrt((_frac(u[sel] / 40.0) * 40.0 - 20.0) ** 2 + (h[sel] - 18.0) ** 2)
        s = _frac(r / p[sel, 1] + p[sel, 2]) < 0.5
        col[sel] = np.where(s[:, None], col[sel], c2[sel])
    if night:
        for kk in (W.STRIPES, W.CHECKER, W.MURAL):   # landmarks are floodlit
            sel = np.flatnonzero(kind == kk)
            if len(sel):
                emit[sel] = col[sel] * 0.35 * (h[sel] < 25)[:, None]

    sel = np.flatnonzero(kind == W.LAMP)
    if len(sel) and night:
        emit[sel] = c2[sel] * 2.0

    sel = np.flatnonzero(kind == W.PEDESTRIAN)
    if len(sel):
        hh = h[sel]
        c = np.where((hh < 0.85)[:, None], c2[sel], col[sel])
        c = np.where((hh > 1.5)[:, None], np.array([0.8, 0.62, 0.5], np.float32), c)
        col[sel] = c
    return col, emit


def hash_noise(*ints, seed: int = 0) -> np.ndarray:
    return W.hash01(*ints, seed=seed)


GROUND_COLORS = np.array([
    [0.30, 0.30, 0.31],   # road
    [0.85, 0.85, 0.82],   # white mark
    [0.85, 0.68, 0.15],   # yellow mark
    [0.62, 0.60, 0.57],   # sidewalk
    [0.44, 0.43, 0.41],   # lot
    [0.30, 0.45, 0.20],   # grass
    [0.12, 0.26, 0.36],   # water
    [0.88, 0.88, 0.86],   # crosswalk
], np.float32)
GROUND_INTENSITY = np.array([8, 60, 50, 18, 12, 6, 1, 65], np.float32)


def ground_color(city: W.City, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(RGB [N, 3], ground kind [N]) at global points."""
    kind = city.ground_kind(x, y)
    col = GROUND_COLORS.take(kind, axis=0)
    n = hash_noise(np.floor(x * 0.7), np.floor(y * 0.7), seed=3)
    col *= (0.9 + 0.2 * n)[:, None]
    side = np.flatnonzero(kind == W.G_SIDEWALK)
    if len(side):
        joint = side[(_frac(x[side] / 1.5) < 0.06) | (_frac(y[side] / 1.5) < 0.06)]
        col[joint] = col[joint].astype(np.float64) * 0.8      # (in float64, as the joints always were)
    return col, kind


def sky_color(look: Look, elev: np.ndarray, azim: np.ndarray) -> np.ndarray:
    """Sky colour by elevation (rad above the horizon) and global azimuth."""
    return _sky(look, elev, _sky_columns(look, azim))


def _sky_columns(look: Look, azim: np.ndarray):
    """The azimuth-only terms of the cloud pattern (once per image column)."""
    if look.night:
        return None
    return np.sin(azim * 3 + look.cloud_phase), np.sin(azim * 7 - look.cloud_phase * 1.3) * 0.5


def _sky(look: Look, elev: np.ndarray, columns, idx=None) -> np.ndarray:
    """Sky colour at elevations `elev` with the azimuth terms `columns` (taken at `idx` if given)."""
    gradient, sine = _sky_elevation_terms(look, elev)
    return _sky_clouds(look, gradient, sine, columns if idx is None else (columns[0][idx], columns[1][idx]))


def _sky_elevation_terms(look: Look, elev: np.ndarray):
    """The elevation-only terms of the sky: (colour gradient [..., 3], cloud sine or None at night)."""
    e = np.clip(elev, 0, np.pi / 2)[..., None]
    if look.night:
        hor, zen = np.array([0.06, 0.07, 0.1]), np.array([0.01, 0.015, 0.04])
    elif look.rain:
        hor, zen = np.array([0.62, 0.63, 0.65]), np.array([0.45, 0.46, 0.5])
    else:
        hor, zen = np.array([0.78, 0.85, 0.93]), np.array([0.35, 0.55, 0.85])
    t = np.sqrt(e / (np.pi / 2))
    return hor * (1 - t) + zen * t, None if look.night else np.sin(elev * 9 + look.cloud_phase * 0.7)


_CLOUD, _CLOUD_RAIN = np.array([0.95, 0.95, 0.96]), np.array([0.4, 0.41, 0.43])


def _sky_clouds(look: Look, c: np.ndarray, sine, columns) -> np.ndarray:
    """Sky colour from the elevation terms and the azimuth terms (a3, a7) of the same points."""
    if not look.night:
        a3, a7 = columns
        cloud = a3 * sine                       # (in place, the same operations as before)
        cloud += a7
        cloud -= 0.3
        np.clip(cloud, 0, 1, out=cloud)
        cloud *= 0.6 if not look.rain else 0.3
        cloud = cloud[..., None]
        c = c * (1 - cloud)
        c += (_CLOUD_RAIN if look.rain else _CLOUD) * cloud
    return c.astype(np.float32)


_SKY_IMAGES: dict = {}
_GROUND_IMAGES: dict = {}


def _kept(cache: dict, key, make, size: int = 8):
    """cache[key], made by make() when absent; beyond `size` entries the oldest is dropped."""
    if key not in cache:
        if len(cache) >= size:
            del cache[next(iter(cache))]
        cache[key] = make()
    return cache[key]


def _sky_image(look: Look, fy: float, cy: float, cosf: np.ndarray, rows: int):
    """`_sky_elevation_terms` of every pixel of the top `rows` rows (flat, row-major) of a camera: they
    depend on the intrinsics and the scene's look only, so they are kept for the last few cameras."""
    def make():
        elev = (((cy - (np.arange(rows) + 0.5)) / fy)[:, None] * cosf[None, :]).ravel()
        return _sky_elevation_terms(look, np.arctan(elev))
    return _kept(_SKY_IMAGES, (fy, cy, cosf.tobytes(), rows, look.night, look.rain, look.cloud_phase), make)


def _ground_image(fy: float, cy: float, cam_h: float, cosf: np.ndarray, r0: int, height: int, fog_d: float,
                  fogc: np.ndarray):
    """(distance dg, fog factor f float32 [N, 1], fog colour fogc (1 - f) [N, 3]) of every pixel of
    rows r0.. (flat, row-major) of a level camera, were it ground: they depend on the intrinsics, the
    camera height and the scene's fog only, so they are kept for the last few cameras."""
    def make():
        sg = fy * cam_h / (np.arange(r0, height) + 0.5 - cy)
        dg = (sg[:, None] / cosf[None, :]).ravel()
        f = np.exp(-dg / fog_d).astype(np.float32)[:, None]
        return dg, f, fogc * (1 - f)
    return _kept(_GROUND_IMAGES, (fy, cy, cam_h, cosf.tobytes(), r0, height, fog_d, fogc.tobytes()), make)


# ------------------------------------------------------------------------------------ the camera

ATLAS_U, ATLAS_H, ATLAS_DH = 48, 96, 0.5       # texels per period along u; texels up to 48 m in height


def material_periods(mat_arrays: dict) -> np.ndarray:
    """Period (m) along u after which each material's texture repeats."""
    k, p = mat_arrays["kind"], mat_arrays["params"]
    per = np.full(len(k), 8.0, np.float32)
    fac = (k == W.FACADE) | (k == W.BRICK)
    per[fac] = 4 * p[fac, 0]
    per[k == W.GLASS] = 4 * p[k == W.GLASS, 1]
    per[k == W.STRIPES] = 2 * p[k == W.STRIPES, 0]
    per[k == W.CHECKER] = 2 * p[k == W.CHECKER, 0]
    per[k == W.MURAL] = 40.0
    per[k == W.VEHICLE] = 4.6
    return per


def texture_atlas(city: W.City, look_seed: int = 0) -> dict:
    """Albedo and night emission of every material on a (u mod period, height) grid, uint8.

    Built once per city (cached on it); `render_camera` then looks textures up instead of
    evaluating the patterns per pixel."""
    key = ("atlas", look_seed)
    cache = city.__dict__.setdefault("_cache", {})
    if key in cache:
        return cache[key]
    mats = city.materials.arrays()
    M = len(mats["kind"])
    per = material_periods(mats)
    mi, ui, hi = np.meshgrid(np.arange(M), np.arange(ATLAS_U), np.arange(ATLAS_H), indexing="ij")
    mi, ui, hi = mi.ravel(), ui.ravel(), hi.ravel()
    u = (ui + 0.5) / ATLAS_U * per[mi]
    h = (hi + 0.5) * ATLAS_DH
    nominal = np.full(M, 1000.0, np.float32)
    veh = mats["kind"] == W.VEHICLE
    nominal[veh] = np.where(mats["params"][veh, 0] > 1.2, np.where(mats["params"][veh, 1] > 1.2, W.BUS_SIZE[2], W.TRUCK_SIZE[2] * 0.85), W.CAR_SIZE[2])
    zhi = nominal[mi]
    col, _ = surface_color(mats, mi, u, h, zhi, np.zeros_like(h), Look(night=False))
    _, emit = surface_color(mats, mi, u, h, zhi, np.zeros_like(h), Look(night=True, seed=look_seed))
    to8 = lambda a: (np.clip(a, 0, 1) * 255).astype(np.uint8).reshape(M, ATLAS_U, ATLAS_H, 3)
    atlas = {"albedo": to8(col), "emit": to8(emit / 2.0), "period": per}
    atlas["albedo_flat"] = atlas["albedo"].reshape(-1, 3)
    atlas["emit_flat"] = atlas["emit"].reshape(-1, 3)
    atlas["albedo_f32"] = atlas["albedo_flat"].astype(np.float32) * np.float32(1 / 255)     # as render_camera scales
    atlas["emit_f32"] = atlas["emit_flat"].astype(np.float32) * np.float32(2 / 255)
    cache[key] = atlas
    return atlas


def light_map(city: W.City, cell: float = 1.0) -> tuple[np.ndarray, float, float, float]:
    """Street-lamp illumination on a 2-D grid (for night): (grid, x0, y0, cell)."""
    cache = city.__dict__.setdefault("_cache", {})
    if "light" in cache:
        return cache["light"]
    x0, y0 = city.xs[0] - 60, city.ys[0] - 60
    nx = int((city.xs[-1] - city.xs[0] + 120) / cell) + 1
    ny = int((city.ys[-1] - city.ys[0] + 120) / cell) + 1
    grid = np.zeros((nx, ny), np.float32)
    r = int(16 / cell)
    off = np.arange(-r, r + 1) * cell
    for lx, ly, _ in city.lamps:
        ix, iy = int((lx - x0) / cell), int((ly - y0) / cell)
        dx = (x0 + (ix + np.arange(-r, r + 1) + 0.5) * cell) - lx
        dy = (y0 + (iy + np.arange(-r, r + 1) + 0.5) * cell) - ly
        k = np.exp(-(dx[:, None] ** 2 + dy[None, :] ** 2 + 30.0) / 60.0)
        a0, a1 = max(ix - r, 0), min(ix + r + 1, nx)
        b0, b1 = max(iy - r, 0), min(iy + r + 1, ny)
        grid[a0:a1, b0:b1] += k[a0 - (ix - r):a1 - (ix - r), b0 - (iy - r):b1 - (iy - r)]
    del off
    out = (np.clip(grid, 0, 1.3), x0, y0, cell)
    cache["light"] = out
    return out


def _lamp_light(city: W.City, xy: np.ndarray) -> np.ndarray:
    grid, x0, y0, cell = light_map(city)
    ix = np.clip(((xy[:, 0] - x0) / cell).astype(int), 0, grid.shape[0] - 1)
    iy = np.clip(((xy[:, 1] - y0) / cell).astype(int), 0, grid.shape[1] - 1)
    return grid[ix, iy]


LAMP_TINT = np.array([1.0, 0.85, 0.6], np.float32)


def render_camera(city: W.City, walls: W.Walls, cyl: W.Cylinders, cam_xy, cam_h: float, cam_yaw: float,
                  K: np.ndarray, width: int, height: int, look: Look, frame_seed: int = 0, layers: int = 6) -> np.ndarray:
    """One camera image (uint8 [H, W, 3]) of a level pinhole camera at global (x, y, h) facing `cam_yaw`.

    What depends only on the image column (ray direction) or on the (column, wall layer) pair is
    computed once per column or pair and gathered per pixel; the per-pixel arithmetic is the same
    sequence of operations as when everything was evaluated per pixel, so the images are unchanged."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    cam_xy = np.asarray(cam_xy, np.float64)
    cols = np.arange(width) + 0.5
    xc = (cols - cx) / fx                                      # tan of the angle to the right
    ang = cam_yaw - np.arctan(xc)
    cosf = 1.0 / np.sqrt(1 + xc * xc)                          # forward depth per unit ray length
    atlas = texture_atlas(city)

    # walls in front of the camera (half-plane cull) plus cylinders as billboards
    ww = W.Walls.concat([walls, cyl.billboards(cam_xy)])
    fwd = np.array([np.cos(cam_yaw), np.sin(cam_yaw)])
    rel0 = (ww.seg[:, :2] - cam_xy) @ fwd
    rel1 = (ww.seg[:, 2:] - cam_xy) @ fwd
    ww = ww.take(np.flatnonzero((rel0 > 0.05) | (rel1 > 0.05)))
    dist, widx, along = ray_walls(cam_xy, ang, ww, k=layers)
    n_layers = dist.shape[1]
    s = (dist * cosf[:, None]).astype(np.float32)               # forward depth [W, k]
    finite = np.isfinite(s)
    layer = _wall_layers(s, finite, ww, widx, cam_h, fy, cy, height)
    out = np.empty((height * width, 3), np.float32)
    fog_d = 45.0 if look.rain else (160.0 if not look.night else 90.0)
    fogc = sky_color(look, np.zeros(1), np.zeros(1))[0]
    horizon_row = int(np.floor(cy))
    cos_a, sin_a = np.cos(ang), np.sin(ang)

    # walls: per (column, layer) pair c = column * n_layers + layer, then per pixel
    flat = layer.ravel()
    p = np.flatnonzero(flat >= 0)
    if len(p):
        vi, ui = np.divmod(p, width)
        c = ui * n_layers + flat.take(p)
        fin = np.flatnonzero(finite.ravel())
        wi_c = widx.ravel()
        mat_c = ww.mat[wi_c]
        per_c = atlas["period"][mat_c]
        u_c = along.ravel().astype(np.float32)
        with np.errstate(invalid="ignore"):
            iu_c = ((u_c / per_c) % 1.0 * ATLAS_U).astype(np.intp) % ATLAS_U
        base_c = (mat_c.astype(np.intp) * ATLAS_U + iu_c) * ATLAS_H
        d_c = dist.ravel().astype(np.float32)
        f_c = np.exp(d_c * np.float32(-1 / fog_d))[:, None]
        fog_c = fogc * (1 - f_c)
        row_term = np.arange(height).astype(np.float32) + np.float32(0.5 - cy)
        h = np.float32(cam_h) - row_term.take(vi) * s.ravel().take(c) * np.float32(1 / fy)
        ih = np.clip((h * (1 / ATLAS_DH)).astype(np.intp), 0, ATLAS_H - 1)
        lin = base_c.take(c) + ih
        col = atlas["albedo_f32"].take(lin, axis=0)
        cornice = np.flatnonzero(h > (ww.zhi[wi_c] - 0.5).take(c))
        _put_rows(col, cornice, col.take(cornice, axis=0) * np.float32(0.7))
        if look.night:
            light_c = np.zeros(len(d_c), np.float32)
            cs = np.stack([cos_a, sin_a], 1)[fin // n_layers]
            light_c[fin] = 0.9 * _lamp_light(city, cam_xy + d_c[fin, None] * cs)
            col = col * (0.10 + light_c.take(c) * np.exp(-np.maximum(h - 6, 0) / 6))[:, None] * LAMP_TINT
            col += atlas["emit_f32"].take(lin, axis=0)
        else:
            e = ww.seg[wi_c[fin], 2:] - ww.seg[wi_c[fin], :2]
            nrm = np.stack([e[:, 1], -e[:, 0]], 1) / np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-9)
            sun_c = np.zeros(len(d_c), np.float32)
            sun_c[fin] = _sun(look, nrm)
            col *= sun_c.take(c)[:, None]
        col *= f_c.take(c, axis=0)
        col += fog_c.take(c, axis=0)
        _put_rows(out, p, col)

    # ground (below the horizon, not covered by a wall), on the rows below the horizon
    r0 = horizon_row + 1
    if r0 < height:
        below = layer[r0:] < 0
        gmask = np.flatnonzero(below.ravel())
        if len(gmask):
            dg_all, f_all, fog_all = _ground_image(fy, cy, cam_h, cosf, r0, height, fog_d, fogc)
            dg = dg_all.take(gmask)
            gu = gmask % width
            gx = cam_xy[0] + dg * cos_a[gu]
            gy = cam_xy[1] + dg * sin_a[gu]
            col, kind = ground_color(city, gx, gy)
            if look.rain:       # wet: darker, with a sheen of the sky
                col = col * 0.7 + 0.12
            if look.night:
                col = col * (0.08 + 0.9 * _lamp_light(city, np.stack([gx, gy], 1)))[:, None] * LAMP_TINT
            else:
                col = col * np.float32(_sun(look, None))
            col *= f_all.take(gmask, axis=0)
            col += fog_all.take(gmask, axis=0)
            _put_rows(out, r0 * width + gmask, col)
    # sky: above the horizon (rows 0..horizon_row), not covered by a wall
    r1 = min(max(r0, 0), height)
    if r1 > 0:
        smask = np.flatnonzero((layer[:r1] < 0).ravel())
        if len(smask):
            su = smask % width
            gradient, sine = _sky_image(look, fy, cy, cosf, r1)
            a3, a7 = _sky_columns(look, ang) or (None, None)
            _put_rows(out, smask, _sky_clouds(look, gradient.take(smask, axis=0), None if sine is None else sine.take(smask),
                                              None if a3 is None else (a3.take(su), a7.take(su))))

    img = out.reshape(height, width, 3)
    img *= look.exposure
    if look.rain:
        img = img * 0.8 + 0.08
    np.clip(img, 0, 1, out=img)
    img *= 255
    img8 = img.astype(np.uint8)
    if look.rain:
        img8 = rain_effects(img8, look, frame_seed)
    rng = np.random.default_rng(frame_seed)
    amp = 4 if not look.night else 7
    noisy = img8.astype(np.int16)
    noisy += rng.integers(-amp, amp + 1, size=(height, width, 1), dtype=np.int16)
    return np.clip(noisy, 0, 255, out=noisy).astype(np.uint8)


def _put_rows(out: np.ndarray, idx: np.ndarray, rows: np.ndarray) -> None:
    """out[idx] = rows for C-contiguous 2-D arrays of one dtype, moving each row as one item
    (several times faster than numpy's 2-D fancy assignment; the same bytes land in the same places)."""
    item = np.dtype((np.void, out.itemsize * out.shape[1]))
    np.put(out.view(item).reshape(-1), idx, np.ascontiguousarray(rows, out.dtype).view(item).reshape(-1))


def _wall_layers(s, finite, ww: W.Walls, widx, cam_h: float, fy: float, cy: float, height: int) -> np.ndarray:
    """[H, W] index of the nearest wall layer covering each pixel (-1: none), walls painted far to near.

    Layer k of a column covers the rows r with top <= r + 0.5 < bot (float32 top, bot), i.e.
    ceil(top - 0.5) <= r < ceil(bot - 0.5); the coverage bits 2^k of every layer are summed down each
    column (a difference array) and the nearest layer is the lowest set bit: the same answer as
    painting the layers' masks far to near."""
    width, n_layers = s.shape
    zlo = ww.zlo[widx] if len(ww) else np.zeros_like(s)
    zhi = ww.zhi[widx] if len(ww) else np.zeros_like(s)
    with np.errstate(invalid="ignore", divide="ignore"):
        top = np.where(finite, cy + fy * (cam_h - zhi) / s, np.inf).astype(np.float32)
        bot = np.where(finite, cy + fy * (cam_h - zlo) / s, -np.inf).astype(np.float32)
    first = np.clip(np.ceil(top.astype(np.float64) - 0.5), 0, height).astype(np.intp)
    end = np.clip(np.ceil(bot.astype(np.float64) - 0.5), 0, height).astype(np.intp)
    col, k = np.nonzero((first < end) & ~np.isnan(top) & ~np.isnan(bot))     # (NaN covers nothing, as before)
    bits = (1 << k).astype(np.int32)
    diff = np.zeros((height + 1, width), np.int32)
    np.add.at(diff, (first[col, k], col), bits)
    np.add.at(diff, (end[col, k], col), -bits)
    covered = np.cumsum(diff[:height], axis=0, dtype=np.int32)
    return _lowest_bit(n_layers).take(covered)


@functools.cache
def _lowest_bit(n: int) -> np.ndarray:
    """int8 table: index of the lowest set bit of each n-bit number, -1 for 0."""
    m = np.arange(1 << n)
    out = np.full(1 << n, -1, np.int8)
    for k in range(n - 1, -1, -1):
        out[(m >> k) & 1 == 1] = k
    return out


def _sun(look: Look, nrm):
    """Daylight factor: ambient plus diffuse sun on walls with normal `nrm` (None: the ground)."""
    amb = 0.55 if not look.rain else 0.7
    if nrm is None:
        return amb + (1 - amb) * np.sin(look.sun_elevation) * (0.3 if look.rain else 1.0)
    sun = np.array([np.cos(look.sun_azimuth), np.sin(look.sun_azimuth)]) * np.cos(look.sun_elevation)
    lam = np.clip(nrm @ sun, 0, 1) * (0.25 if look.rain else 1.0)
    return (amb + (1 - amb) * 1.2 * lam).astype(np.float32)


def rain_effects(img: np.ndarray, look: Look, frame_seed: int) -> np.ndarray:
    """Streaks, lens droplets and blur on a rendered image (uint8 [H, W, 3])."""
    H, Wd = img.shape[:2]
    sc = Wd / 800.0
    rng = np.random.default_rng([look.seed, frame_seed, 5])
    im = Image.fromarray(img)
    blurred = im.filter(ImageFilter.GaussianBlur(radius=4.0 * sc))
    # droplets: refracting blobs showing a blurred, shifted view
    mask = Image.new("L", (Wd, H), 0)
    dm = ImageDraw.Draw(mask)
    for _ in range(int(rng.integers(12, 30))):
        x, y = rng.uniform(0, Wd), rng.uniform(0, H)
        r = rng.uniform(6, 28) * sc
        dm.ellipse([x - r, y - r * 1.15, x + r, y + r * 1.15], fill=int(rng.integers(150, 255)))
    mask = mask.filter(ImageFilter.GaussianBlur(radius=2.0 * sc))
    shifted = blurred.transform(blurred.size, Image.AFFINE, (1, 0, float(rng.uniform(-8, 8) * sc), 0, 1, float(rng.uniform(-12, -4) * sc)))
    im = Image.composite(shifted, im.filter(ImageFilter.GaussianBlur(radius=1.1 * sc)), mask)
    # streaks
    over = Image.new("L", (Wd, H), 0)
    do = ImageDraw.Draw(over)
    slant = rng.uniform(-0.25, 0.25)
    for _ in range(int(180 * sc * sc) + 40):
        x, y = rng.uniform(-20, Wd), rng.uniform(-20, H)
        L = rng.uniform(10, 35) * sc
        do.line([x, y, x + slant * L, y + L], fill=int(rng.integers(40, 110)), width=max(1, int(round(sc))))
    over = over.filter(ImageFilter.GaussianBlur(radius=0.6 * sc))
    arr = np.asarray(im).astype(np.float32)
    a = np.asarray(over).astype(np.float32)[..., None] / 255.0
    arr = arr * (1 - a) + 215.0 * a
    return np.clip(arr, 0, 255).astype(np.uint8)


