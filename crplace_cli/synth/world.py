"""The synthetic city: a street grid with buildings, landmarks and street furniture (static), parked
cars (semi-static, drawn per run) and moving traffic (per scene).

Everything solid is a vertical prism, so the renderer, the LiDAR and the radar can all ray cast in
2-D and recover heights by projection:

- `Walls`: wall segments (x0, y0, x1, y1) with a height span [zlo, zhi], a material, a texture
  coordinate `u0` at the segment start and an object id (-1 for buildings and furniture);
  polygons are counter-clockwise, so the outward normal of a wall is its direction turned right.
- `Cylinders`: thin round things (poles, trunks, canopies, pedestrians), turned into a wall facing
  the viewer for each viewpoint (`Cylinders.billboards`).

Materials are rows of a table (`Materials`): a kind (facade, glass, brick, plain, canopy, vehicle,
landmark patterns, lamp, pedestrian), two colours and a few pattern parameters. The ground is a
function of (x, y) (`City.ground_kind`): road, lane marks, crosswalks, sidewalk, lots, water.
"""
from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field

import numpy as np

# material kinds
FACADE, GLASS, BRICK, PLAIN, CANOPY, VEHICLE, STRIPES, CHECKER, LAMP, PEDESTRIAN, MURAL = range(11)

# ground kinds
G_ROAD, G_MARK_WHITE, G_MARK_YELLOW, G_SIDEWALK, G_LOT, G_GRASS, G_WATER, G_CROSSWALK = range(8)


def hash01(*ints, seed: int = 0) -> np.ndarray:
    """Deterministic pseudo-random numbers in [0, 1) from integer arrays (vectorised, no state)."""
    h = np.uint32((seed * 0x9E3779B1 + 0x85EBCA6B) & 0xFFFFFFFF)
    with np.errstate(over="ignore"):
        for a in ints:
            a = np.asarray(a).astype(np.int64).astype(np.uint32)
            h = (h ^ a) * np.uint32(0x01000193)
            h = h ^ (h >> np.uint32(15))
            h = h * np.uint32(0x2C1B3C6D)
            h = h ^ (h >> np.uint32(12))
    return (np.asarray(h, dtype=np.uint32) >> np.uint32(8)).astype(np.float32) / np.float32(1 << 24)


# ------------------------------------------------------------------------------------ materials

@dataclass
class Materials:
    """Material table; row i is material i."""

    kind: list = field(default_factory=list)
    color: list = field(default_factory=list)      # base colour, RGB in [0, 1]
    color2: list = field(default_factory=list)     # second colour (windows, glass, stripes, legs)
    params: list = field(default_factory=list)     # 4 pattern parameters, meaning per kind
    intensity: list = field(default_factory=list)  # LiDAR reflectivity 0..255
    rcs: list = field(default_factory=list)        # radar cross-section scale, dBsm

    def add(self, kind, color, color2=(0, 0, 0), params=(0, 0, 0, 0), intensity=20.0, rcs=5.0) -> int:
        self.kind.append(int(kind))
        self.color.append(tuple(float(c) for c in color))
        self.color2.append(tuple(float(c) for c in color2))
        self.params.append(tuple(float(p) for p in params) + (0.0,) * (4 - len(params)))
        self.intensity.append(float(intensity))
        self.rcs.append(float(rcs))
        return len(self.kind) - 1

    def arrays(self) -> dict:
        return {"kind": np.asarray(self.kind, np.int32), "color": np.asarray(self.color, np.float32),
                "color2": np.asarray(self.color2, np.float32), "params": np.asarray(self.params, np.float32),
                "intensity": np.asarray(self.intensity, np.float32), "rcs": np.asarray(self.rcs, np.float32)}


# ------------------------------------------------------------------------------------ geometry

@functools.cache
def _field_names(cls) -> tuple:
    return tuple(f.name for f in dataclasses.fields(cls))


class _Columns:
    """Row operations of a dataclass whose fields are equal-length arrays (one row per primitive)."""

    def __len__(self) -> int:
        return len(getattr(self, _field_names(type(self))[0]))

    def take(self, idx):
        return type(self)(*(getattr(self, name)[idx] for name in _field_names(type(self))))

    @classmethod
    def concat(cls, parts):
        parts = [p for p in parts if len(p)]
        if not parts:
            return cls.empty()
        return cls(*(np.concatenate([getattr(p, name) for p in parts]) for name in _field_names(cls)))


@dataclass
class Walls(_Columns):
    seg: np.ndarray   # [S, 4] x0, y0, x1, y1
    zlo: np.ndarray   # [S]
    zhi: np.ndarray   # [S]
    mat: np.ndarray   # [S] int
    u0: np.ndarray    # [S] texture coordinate at the segment start (m)
    obj: np.ndarray   # [S] int object id, -1 = static structure

    @staticmethod
    def empty() -> "Walls":
        return Walls(np.zeros((0, 4)), np.zeros(0), np.zeros(0), np.zeros(0, np.int32), np.zeros(0), np.zeros(0, np.int32))

    def near(self, xy, radius: float) -> "Walls":
        """The walls whose closest point lies within `radius` of `xy`."""
        if not len(self):
            return self
        return self.take(np.flatnonzero(near_mask(self.seg, xy, radius)))


def near_mask(seg: np.ndarray, xy, radius: float) -> np.ndarray:
    """[S] bool: does segment seg[i] (x0, y0, x1, y1) pass within `radius` of `xy`?"""
    a, b = seg[:, :2], seg[:, 2:]
    e = b - a
    t = np.clip(((np.asarray(xy) - a) * e).sum(1) / np.maximum((e * e).sum(1), 1e-12), 0, 1)
    d = a + t[:, None] * e - xy
    return (d * d).sum(1) < radius * radius


def polygon_walls(poly, zlo, zhi, mat, obj=-1) -> Walls:
    """Walls of a prism with a counter-clockwise footprint `poly` [N, 2]."""
    poly = np.asarray(poly, np.float64)
    a, b = poly, np.roll(poly, -1, axis=0)
    lengths = np.linalg.norm(b - a, axis=1)
    u0 = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    n = len(poly)
    return Walls(np.concatenate([a, b], 1), np.full(n, float(zlo)), np.full(n, float(zhi)),
                 np.full(n, mat, np.int32), u0, np.full(n, obj, np.int32))


def box_polygon(cx, cy, yaw, length, width) -> np.ndarray:
    """Counter-clockwise footprint [4, 2] of a box centred at (cx, cy), length along `yaw`."""
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = length / 2, width / 2
    local = np.array([[hl, -hw], [hl, hw], [-hl, hw], [-hl, -hw]])
    return np.stack([cx + c * local[:, 0] - s * local[:, 1], cy + s * local[:, 0] + c * local[:, 1]], 1)


def boxes_walls(centers, yaws, sizes, zlo, mats, objs) -> Walls:
    """Walls of many boxes at once. centers [N, 2], yaws [N], sizes [N, 3] (w, l, h)."""
    n = len(centers)
    if n == 0:
        return Walls.empty()
    c, s = np.cos(yaws), np.sin(yaws)
    hl, hw = sizes[:, 1] / 2, sizes[:, 0] / 2
    lx = np.stack([hl, hl, -hl, -hl], 1)
    ly = np.stack([-hw, hw, hw, -hw], 1)
    px = centers[:, 0:1] + c[:, None] * lx - s[:, None] * ly
    py = centers[:, 1:2] + s[:, None] * lx + c[:, None] * ly
    p0 = np.stack([px, py], 2)                      # [N, 4, 2]
    p1 = np.roll(p0, -1, axis=1)
    seg = np.concatenate([p0, p1], 2).reshape(-1, 4)
    u0 = np.stack([np.zeros(n), sizes[:, 1], sizes[:, 1] + sizes[:, 0], 2 * sizes[:, 1] + sizes[:, 0]], 1).reshape(-1)
    rep = lambda v: np.repeat(np.asarray(v), 4)
    return Walls(seg, rep(np.broadcast_to(zlo, (n,))).astype(float), rep(zlo + sizes[:, 2]).astype(float),
                 rep(mats).astype(np.int32), u0, rep(objs).astype(np.int32))


@dataclass
class Cylinders(_Columns):
    xy: np.ndarray    # [C, 2]
    r: np.ndarray     # [C]
    zlo: np.ndarray
    zhi: np.ndarray
    mat: np.ndarray
    obj: np.ndarray

    @staticmethod
    def empty() -> "Cylinders":
        z = np.zeros(0)
        return Cylinders(np.zeros((0, 2)), z, z, z, np.zeros(0, np.int32), np.zeros(0, np.int32))

    def near(self, xy, radius: float) -> "Cylinders":
        d = self.xy - np.asarray(xy)
        return self.take(np.flatnonzero((d * d).sum(1) < radius * radius))

    def billboards(self, origin) -> Walls:
        """Each cylinder as one wall through its axis, facing `origin` (exact silhouette for a viewer)."""
        if not len(self):
            return Walls.empty()
        d = self.xy - np.asarray(origin)[None]
        n = np.linalg.norm(d, axis=1, keepdims=True)
        perp = np.stack([d[:, 1], -d[:, 0]], 1) / np.maximum(n, 1e-6)   # to the viewer's right
        a = self.xy - perp * self.r[:, None]
        b = self.xy + perp * self.r[:, None]
        # u0 keeps the texture fixed to the object (angle of the facing side), not the view
        ang = np.arctan2(d[:, 1], d[:, 0])
        return Walls(np.concatenate([a, b], 1), self.zlo.astype(float), self.zhi.astype(float), self.mat,
                     ang * self.r, self.obj)


# ------------------------------------------------------------------------------------ the city

@dataclass(frozen=True)
class CityConfig:
    """Layout of one city. Lengths in metres; `origin` is the global position of the grid corner."""

    location: str = "boston-seaport"
    nx: int = 5                      # blocks along x
    ny: int = 4                      # blocks along y
    block_min: float = 55.0
    block_max: float = 95.0
    half_road: float = 9.5           # centreline to kerb: 2 lanes of 3.5 m + 2.5 m parking
    lane_width: float = 3.5
    sidewalk: float = 4.0
    origin: tuple = (380.0, 1020.0)
    drive_right: bool = True
    landmarks: int = 6
    seed: int = 0


@dataclass
class City:
    cfg: CityConfig
    xs: np.ndarray                   # x of the north-south street centrelines
    ys: np.ndarray                   # y of the east-west street centrelines
    materials: Materials
    walls: Walls                     # static walls (buildings, kiosks, signal heads)
    cylinders: Cylinders             # static cylinders (poles, trunks, canopies)
    lamps: np.ndarray                # [L, 3] street-light heads (x, y, z), for night lighting
    reflectors: np.ndarray           # [R, 3] static radar point reflectors x, y, rcs (corners, poles)
    parking_slots: np.ndarray        # [P, 3] x, y, yaw of kerbside parking places
    block_lot: np.ndarray            # [nx, ny] ground kind of each block interior
    car_mats: list                   # vehicle material ids
    ped_mats: list
    truck_mats: list
    bus_mat: int

    # -- the ground --------------------------------------------------------------------------
    def ground_kind(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ground class at global (x, y): road, lane marks, crosswalk, sidewalk, lot, grass, water."""
        shape = np.shape(x)
        x, y = np.ravel(x), np.ravel(y)
        c = self.cfg
        hw, sw = c.half_road, c.sidewalk
        ix = np.clip(np.searchsorted(self.xs, x), 1, len(self.xs) - 1)
        iy = np.clip(np.searchsorted(self.ys, y), 1, len(self.ys) - 1)
        xl, xr = self.xs.take(ix - 1), self.xs.take(ix)         # (take: faster than indexing, same values)
        yl, yr = self.ys.take(iy - 1), self.ys.take(iy)
        dxl, dxr = x - xl, xr - x
        dyl, dyr = y - yl, yr - y
        near_x = dxl < dxr
        dx = np.where(near_x, dxl, -dxr)        # signed offset from the nearest N-S centreline
        dy = np.where(dyl < dyr, dyl, -dyr)
        ax, ay = np.abs(dx), np.abs(dy)
        on_ns = ax < hw
        on_ew = ay < hw
        kind = np.full(x.shape, G_ROAD, np.int8)
        # Each rule is evaluated on the points it can apply to only (the same tests, fewer points).
        i = np.flatnonzero(~on_ns & ~on_ew)
        lot = self.block_lot[np.clip(ix[i] - 1, 0, c.nx - 1), np.clip(iy[i] - 1, 0, c.ny - 1)]
        kind[i] = np.where((ax[i] < hw + sw) | (ay[i] < hw + sw), G_SIDEWALK, lot)
        lw = c.lane_width
        # lane marks on N-S streets (outside intersections), then on E-W streets; later rules win
        for a_across, along, on, cross_on in ((ax, y, on_ns & ~on_ew, ay), (ay, x, on_ew & ~on_ns, ax)):
            j = np.flatnonzero(on)
            a, cr = a_across[j], cross_on[j]
            far = cr > hw + 4.0
            yellow = far & (a > 0.1) & (a < 0.3)
            dash = _mod_below(far & (np.abs(a - lw) < 0.09), along, 9.0, 3.0, rows=j)
            park = far & (np.abs(a - 2 * lw) < 0.07)
            stop = (np.abs(cr - hw - 3.8) < 0.25) & (a < 2 * lw)
            zebra = _mod_below((cr > hw + 0.5) & (cr < hw + 3.3), a, 1.2, 0.6)
            k = np.where(yellow, G_MARK_YELLOW, kind[j])
            k = np.where(dash | park | stop, G_MARK_WHITE, k)
            kind[j] = np.where(zebra, G_CROSSWALK, k)
        # outside the grid: water to the west (a seaport), grass elsewhere
        west = x < self.xs[0] - hw - sw
        o = np.flatnonzero(west | (x > self.xs[-1] + hw + sw) | (y < self.ys[0] - hw - sw) | (y > self.ys[-1] + hw + sw))
        kind[o] = np.where(west[o], G_WATER, G_GRASS)
        return kind.reshape(shape)


def _mod_below(mask: np.ndarray, x: np.ndarray, period: float, limit: float, rows=None) -> np.ndarray:
    """mask & (np.mod(x[rows], period) < limit) (rows: all of x if None), with the slow np.mod
    evaluated only where mask holds (the same booleans)."""
    i = np.flatnonzero(mask)
    out = np.zeros(mask.shape, bool)
    out[i] = np.mod(x[i if rows is None else rows[i]], period) < limit
    return out


def build_city(cfg: CityConfig) -> City:
    """Lay out the grid, the buildings of every block, the landmarks and the street furniture."""
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 7]))
    m = Materials()
    hw, sw = cfg.half_road, cfg.sidewalk
    widths_x = rng.uniform(cfg.block_min, cfg.block_max, cfg.nx) + 2 * (hw + sw)
    widths_y = rng.uniform(cfg.block_min, cfg.block_max, cfg.ny) + 2 * (hw + sw)
    xs = cfg.origin[0] + np.concatenate([[0.0], np.cumsum(widths_x)])
    ys = cfg.origin[1] + np.concatenate([[0.0], np.cumsum(widths_y)])

    walls, reflectors = [], []
    # palettes: brick, sandstone, concrete, painted, dark glass
    palette = np.array([[0.55, 0.27, 0.2], [0.62, 0.34, 0.25], [0.78, 0.7, 0.55], [0.7, 0.68, 0.64],
                        [0.5, 0.5, 0.52], [0.86, 0.83, 0.76], [0.35, 0.38, 0.42], [0.66, 0.55, 0.42],
                        [0.46, 0.52, 0.58], [0.8, 0.76, 0.68], [0.58, 0.2, 0.18], [0.9, 0.88, 0.84]])
    sign_colors = np.array([[0.8, 0.1, 0.1], [0.1, 0.3, 0.75], [0.95, 0.75, 0.1], [0.1, 0.55, 0.25],
                            [0.95, 0.95, 0.95], [0.55, 0.15, 0.6]])
    block_lot = np.where(rng.random((cfg.nx, cfg.ny)) < 0.7, G_LOT, G_GRASS).astype(np.int8)
    n_landmarks = 0
    landmark_blocks = set(map(tuple, rng.permutation([(i, j) for i in range(cfg.nx) for j in range(cfg.ny)])[:cfg.landmarks].tolist()))

    def building_material(landmark: bool) -> int:
        if landmark:
            kind = [STRIPES, CHECKER, MURAL][rng.integers(3)]
            c1 = rng.uniform(0.1, 0.95, 3)
            c2 = 1.0 - c1 * rng.uniform(0.3, 0.9)
            return m.add(kind, c1, c2, (rng.uniform(1.5, 5.0), rng.uniform(2.0, 6.0), rng.uniform(0, 6.28), 0),
                         intensity=rng.uniform(20, 60), rcs=8.0)
        kind = [FACADE, FACADE, GLASS, BRICK][rng.integers(4)]
        base = np.clip(palette[rng.integers(len(palette))] * rng.uniform(0.85, 1.15) + rng.normal(0, 0.03, 3), 0, 1)
        if kind == GLASS:
            glass = np.clip(np.array([0.25, 0.35, 0.45]) + rng.normal(0, 0.06, 3), 0, 1)
            return m.add(GLASS, base, glass, (rng.uniform(3.2, 4.2), rng.uniform(1.5, 3.5), 0, 0), intensity=15, rcs=6.0)
        win = np.clip(np.array([0.18, 0.22, 0.28]) + rng.normal(0, 0.04, 3), 0, 1)
        sign = float(rng.integers(len(sign_colors))) if rng.random() < 0.5 else -1.0
        spacing = rng.uniform(2.2, 4.0) if kind == FACADE else rng.uniform(1.6, 2.6)
        return m.add(kind, base, win, (spacing, rng.uniform(2.9, 3.8), rng.uniform(0.35, 0.7), sign),
                     intensity=rng.uniform(15, 45), rcs=6.0)

    sign_table = sign_colors  # used by render via params[3]
    for i in range(cfg.nx):
        for j in range(cfg.ny):
            x0, x1 = xs[i] + hw + sw, xs[i + 1] - hw - sw
            y0, y1 = ys[j] + hw + sw, ys[j + 1] - hw - sw
            landmark_here = (i, j) in landmark_blocks
            # two rows of lots along the block's south and north edges, random widths
            depth = (y1 - y0) / 2
            for row, (ya, yb) in enumerate(((y0, y0 + depth), (y0 + depth, y1))):
                x = x0
                while x < x1 - 6:
                    w = min(rng.uniform(12, 32), x1 - x)
                    if x1 - (x + w) < 8:
                        w = x1 - x
                    if rng.random() < 0.1 and not landmark_here:       # an empty lot (parking / plaza)
                        x += w
                        continue
                    setback = rng.uniform(0, 2.5) if rng.random() < 0.6 else 0.0
                    d = rng.uniform(0.55, 1.0) * (yb - ya)
                    if row == 0:
                        poly_y = (ya + setback, ya + setback + d - setback)
                    else:
                        poly_y = (yb - d + setback, yb - setback)
                    poly = np.array([[x + 0.3, poly_y[0]], [x + w - 0.3, poly_y[0]], [x + w - 0.3, poly_y[1]], [x + 0.3, poly_y[1]]])
                    lm = landmark_here and n_landmarks < cfg.landmarks and rng.random() < 0.35
                    h = rng.uniform(25, 60) if lm else float(np.clip(rng.lognormal(np.log(16), 0.5), 6, 55))
                    mat = building_material(lm)
                    n_landmarks += int(lm)
                    walls.append(polygon_walls(poly, 0.0, h, mat))
                    reflectors.append(np.c_[poly, np.full(4, 14.0)])
                    x += w
            if landmark_here and rng.random() < 0.6:
                # a round tower: a 12-gon, distinctive in every sensor
                cx, cy = rng.uniform(x0 + 12, x1 - 12), rng.uniform(y0 + 12, y1 - 12)
                r = rng.uniform(6, 10)
                a = np.linspace(0, 2 * np.pi, 13)[:-1]
                poly = np.c_[cx + r * np.cos(a), cy + r * np.sin(a)]
                mat = building_material(True)
                walls.append(polygon_walls(poly, 0.0, rng.uniform(50, 80), mat))
                reflectors.append(np.c_[poly[::3], np.full(4, 16.0)])

    # street furniture along every kerb: street lights, trees, kiosks; signal poles at corners
    m_pole = m.add(PLAIN, (0.32, 0.33, 0.35), intensity=60, rcs=10.0)
    m_trunk = m.add(PLAIN, (0.3, 0.22, 0.15), intensity=25, rcs=2.0)
    m_lamp = m.add(LAMP, (0.85, 0.85, 0.8), (1.0, 0.9, 0.6), intensity=80, rcs=3.0)
    m_signal = m.add(PLAIN, (0.12, 0.12, 0.1), intensity=40, rcs=8.0)
    canopy_mats = [m.add(CANOPY, np.clip(np.array([0.2, 0.42, 0.15]) * rng.uniform(0.7, 1.2, 3), 0, 1),
                         (0.12, 0.3, 0.08), intensity=10, rcs=-2.0) for _ in range(4)]
    kiosk_mats = [m.add(PLAIN, sign_colors[k], intensity=30, rcs=6.0) for k in range(len(sign_colors))]
    lamps, slots = [], []
    cx_list, cy_list, cr, czl, czh, cm = [], [], [], [], [], []

    def add_cyl(x, y, r, zl, zh, mat):
        cx_list.append(x), cy_list.append(y), cr.append(r), czl.append(zl), czh.append(zh), cm.append(mat)

    kerb = hw + 0.7
    for i in range(cfg.nx + 1):
        for j in range(cfg.ny + 1):
            for sx in (-1, 1):
                for sy in (-1, 1):
                    if rng.random() < 0.8:
                        px, py = xs[i] + sx * (hw + 1.0), ys[j] + sy * (hw + 1.0)
                        add_cyl(px, py, 0.15, 0.0, 5.5, m_pole)
                        walls.append(polygon_walls(box_polygon(px - sx * 0.6, py, 0.0, 0.4, 0.4), 4.3, 5.3, m_signal))
                        reflectors.append(np.array([[px, py, 12.0]]))
    # kerbside features of every street segment between intersections
    for horizontal in (False, True):
        n_cross, n_along = (cfg.nx + 1, cfg.ny) if not horizontal else (cfg.ny + 1, cfg.nx)
        for a in range(n_cross):
            for b in range(n_along):
                if not horizontal:       # N-S street at x = xs[a], from ys[b] to ys[b+1]
                    c0, s0, s1 = xs[a], ys[b] + hw + sw, ys[b + 1] - hw - sw
                else:
                    c0, s0, s1 = ys[a], xs[b] + hw + sw, xs[b + 1] - hw - sw
                for side in (-1, 1):
                    outer = (not horizontal and ((a == 0 and side < 0) or (a == cfg.nx and side > 0))) or \
                            (horizontal and ((a == 0 and side < 0) or (a == cfg.ny and side > 0)))
                    spacing = rng.uniform(22, 32)
                    for s in np.arange(s0 + rng.uniform(2, 8), s1, spacing):
                        p = (c0 + side * kerb, s) if not horizontal else (s, c0 + side * kerb)
                        add_cyl(p[0], p[1], 0.14, 0.0, 7.5, m_pole)
                        lamps.append((p[0] - side * 1.2 * (not horizontal), p[1] - side * 1.2 * horizontal, 7.6))
                        lx, ly = lamps[-1][0], lamps[-1][1]
                        walls.append(polygon_walls(box_polygon(lx, ly, 0.0, 0.9 if not horizontal else 0.5, 0.5 if not horizontal else 0.9), 7.3, 7.7, m_lamp))
                        reflectors.append(np.array([[p[0], p[1], 10.0]]))
                    tree_p = 0.25 if outer else rng.uniform(0.0, 0.75)
                    for s in np.arange(s0 + rng.uniform(4, 10), s1 - 3, rng.uniform(8, 14)):
                        if rng.random() < tree_p:
                            p = (c0 + side * (hw + 2.2), s) if not horizontal else (s, c0 + side * (hw + 2.2))
                            r = rng.uniform(1.6, 3.0)
                            add_cyl(p[0], p[1], 0.22, 0.0, 3.0, m_trunk)
                            add_cyl(p[0], p[1], r, 2.4, 2.4 + rng.uniform(3.0, 6.5), canopy_mats[rng.integers(len(canopy_mats))])
                            reflectors.append(np.array([[p[0], p[1], 3.0]]))
                        elif rng.random() < 0.04:
                            p = (c0 + side * (hw + 2.5), s) if not horizontal else (s, c0 + side * (hw + 2.5))
                            L, W = rng.uniform(1.5, 3.5), rng.uniform(1.0, 1.8)
                            poly = box_polygon(p[0], p[1], np.pi / 2 * (not horizontal), L, W)
                            walls.append(polygon_walls(poly, 0.0, rng.uniform(1.2, 2.6), kiosk_mats[rng.integers(len(kiosk_mats))]))
                            reflectors.append(np.c_[poly, np.full(4, 8.0)])
                    # parking places in the kerbside lane
                    off = 2 * cfg.lane_width + 1.2
                    for s in np.arange(s0 + 3, s1 - 3, 6.5):
                        if not horizontal:
                            slots.append((c0 + side * off, s, np.pi / 2 if side * (1 if cfg.drive_right else -1) > 0 else -np.pi / 2))
                        else:
                            slots.append((s, c0 + side * off, np.pi if side * (1 if cfg.drive_right else -1) > 0 else 0.0))

    car_colors = [(0.85, 0.85, 0.86), (0.08, 0.08, 0.09), (0.5, 0.52, 0.55), (0.6, 0.1, 0.1), (0.12, 0.2, 0.45),
                  (0.75, 0.75, 0.7), (0.2, 0.3, 0.22), (0.9, 0.8, 0.3), (0.35, 0.22, 0.15), (0.95, 0.95, 0.95)]
    car_mats = [m.add(VEHICLE, c, (0.1, 0.12, 0.15), (0.75, 0.35, 0, 0), intensity=50, rcs=10.0) for c in car_colors]
    truck_mats = [m.add(VEHICLE, c, (0.1, 0.12, 0.15), (1.6, 0.8, 0, 0), intensity=55, rcs=18.0)
                  for c in [(0.9, 0.9, 0.88), (0.7, 0.2, 0.1), (0.2, 0.35, 0.6)]]
    bus_mat = m.add(VEHICLE, (0.95, 0.75, 0.15), (0.08, 0.1, 0.12), (1.6, 1.6, 0, 0), intensity=55, rcs=20.0)
    ped_mats = [m.add(PEDESTRIAN, c, c2, intensity=20, rcs=-5.0) for c, c2 in
                [((0.7, 0.1, 0.1), (0.1, 0.1, 0.3)), ((0.1, 0.3, 0.6), (0.2, 0.2, 0.2)), ((0.9, 0.9, 0.85), (0.3, 0.25, 0.2)),
                 ((0.15, 0.15, 0.15), (0.1, 0.1, 0.12)), ((0.9, 0.6, 0.1), (0.2, 0.25, 0.4))]]

    cyl = Cylinders(np.c_[cx_list, cy_list], np.asarray(cr, float), np.asarray(czl, float), np.asarray(czh, float),
                    np.asarray(cm, np.int32), np.full(len(cm), -1, np.int32))
    # wall-surface reflectors: a point every ~4 m along facades (weaker than corners)
    allw = Walls.concat(walls)
    surf = []
    for k in range(len(allw)):
        a, b = allw.seg[k, :2], allw.seg[k, 2:]
        L = np.linalg.norm(b - a)
        if L > 4 and allw.zhi[k] > 3:
            t = (np.arange(2.0, L - 1.0, 4.0) + rng.uniform(-0.8, 0.8)) / L
            surf.append(np.c_[a + t[:, None] * (b - a), np.full(len(t), 4.0)])
    refl = np.concatenate(reflectors + surf, 0)
    del sign_table
    return City(cfg, xs, ys, m, allw, cyl, np.asarray(lamps, float).reshape(-1, 3), refl,
                np.asarray(slots, float).reshape(-1, 3), block_lot, car_mats, ped_mats, truck_mats, bus_mat)


SIGN_COLORS = np.array([[0.8, 0.1, 0.1], [0.1, 0.3, 0.75], [0.95, 0.75, 0.1], [0.1, 0.55, 0.25],
                        [0.95, 0.95, 0.95], [0.55, 0.15, 0.6]], np.float32)


# ------------------------------------------------------------------------------------ semi-static and dynamic objects

CAR_SIZE = (1.9, 4.6, 1.6)     # w, l, h (nuScenes order)
TRUCK_SIZE = (2.5, 7.5, 3.2)
BUS_SIZE = (2.9, 12.0, 3.4)
PED_RADIUS, PED_HEIGHT = 0.3, 1.75


@dataclass
class Objects:
    """Boxes at one instant. Ids are unique within a scene (parked and moving objects)."""

    ids: np.ndarray        # [N] int
    category: list         # [N] nuScenes category name
    center: np.ndarray     # [N, 2]
    yaw: np.ndarray        # [N]
    size: np.ndarray       # [N, 3] w, l, h
    velocity: np.ndarray   # [N, 2] global m/s
    mat: np.ndarray        # [N]
    moving: np.ndarray     # [N] bool (traffic) vs parked

    @staticmethod
    def empty() -> "Objects":
        return Objects(np.zeros(0, int), [], np.zeros((0, 2)), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 2)),
                       np.zeros(0, np.int32), np.zeros(0, bool))

    def __len__(self) -> int:
        return len(self.ids)

    def take(self, idx) -> "Objects":
        idx = np.asarray(idx, int)
        return Objects(self.ids[idx], [self.category[i] for i in idx], self.center[idx], self.yaw[idx], self.size[idx],
                       self.velocity[idx], self.mat[idx], self.moving[idx])

    @staticmethod
    def concat(a: "Objects", b: "Objects") -> "Objects":
        return Objects(np.concatenate([a.ids, b.ids]), a.category + b.category, np.concatenate([a.center, b.center]),
                       np.concatenate([a.yaw, b.yaw]), np.concatenate([a.size, b.size]),
                       np.concatenate([a.velocity, b.velocity]), np.concatenate([a.mat, b.mat]),
                       np.concatenate([a.moving, b.moving]))

    def is_ped(self) -> np.ndarray:
        return np.fromiter((c[0] == "h" for c in self.category), bool, len(self.category))

    def geometry(self) -> tuple[Walls, Cylinders]:
        """Vehicles as box walls, pedestrians as cylinders."""
        ped = self.is_ped()
        v = np.flatnonzero(~ped)
        walls = boxes_walls(self.center[v], self.yaw[v], self.size[v], np.zeros(len(v)), self.mat[v], self.ids[v])
        p = np.flatnonzero(ped)
        cyl = Cylinders(self.center[p], np.full(len(p), PED_RADIUS), np.zeros(len(p)), self.size[p, 2], self.mat[p], self.ids[p])
        return walls, cyl


def parked_cars(city: City, run_seed: int, occupancy: float = 0.5, first_id: int = 100000) -> Objects:
    """The parked cars of one run (log): a fresh random draw of kerbside slots, colours, small offsets."""
    rng = np.random.default_rng(np.random.SeedSequence([city.cfg.seed, 11, run_seed]))
    slots = city.parking_slots
    take = np.flatnonzero(rng.random(len(slots)) < occupancy)
    n = len(take)
    truck = rng.random(n) < 0.08
    size = np.where(truck[:, None], np.array(TRUCK_SIZE) * [0.9, 0.85, 0.85], np.array(CAR_SIZE))
    size = size * rng.uniform(0.92, 1.08, (n, 3))
    along = np.c_[np.cos(slots[take, 2]), np.sin(slots[take, 2])]
    center = slots[take, :2] + along * rng.uniform(-0.6, 0.6, (n, 1))
    mats = np.where(truck, np.asarray(city.truck_mats)[rng.integers(len(city.truck_mats), size=n)],
                    np.asarray(city.car_mats)[rng.integers(len(city.car_mats), size=n)])
    cats = ["vehicle.truck" if t else "vehicle.car" for t in truck]
    return Objects(first_id + np.arange(n), cats, center, slots[take, 2] + rng.normal(0, 0.03, n), size,
                   np.zeros((n, 2)), mats.astype(np.int32), np.zeros(n, bool))


@dataclass
class Traffic:
    """Moving agents of one scene, each on a polyline path at constant speed."""

    ids: np.ndarray
    category: list
    size: np.ndarray       # [N, 3]
    mat: np.ndarray
    speed: np.ndarray      # [N] m/s
    paths: list            # N arrays [K, 2]
    cum: list              # N arrays [K] arc length
    start: np.ndarray      # [N] arc length at t = 0
    _flat_cache: tuple | None = None

    def _flat(self):
        """All paths in one array with arc-length offsets, for vectorised lookups."""
        if getattr(self, "_flat_cache", None) is None:
            offs, acc = [], 0.0
            for cum in self.cum:
                offs.append(acc)
                acc += cum[-1] + 10.0
            allp = np.concatenate(self.paths) if self.paths else np.zeros((0, 2))
            allc = np.concatenate([c + o for c, o in zip(self.cum, offs)]) if self.cum else np.zeros(0)
            ends = np.cumsum([len(p) for p in self.paths]) if self.paths else np.zeros(0, int)
            self._flat_cache = (allp, allc, np.asarray(offs), ends - 1, np.asarray([c[-1] for c in self.cum]))
        return self._flat_cache

    def at(self, t: float) -> Objects:
        return self.at_times(np.array([t], np.float64))

    def at_times(self, times: np.ndarray) -> Objects:
        """The agents at each of the times [T] (s), time-major: row j * N + i is agent i at times[j]
        (each row computed as `at(times[j])` computes it, so the rows are the same numbers)."""
        n, nt = len(self.ids), len(times)
        if n == 0:
            return Objects.empty()
        allp, allc, offs, last, length = self._flat()
        s = (np.clip(self.start + self.speed * times[:, None], 0, length - 1e-6) + offs).ravel()
        k = np.searchsorted(allc, s, side="right") - 1
        k = np.minimum(k, np.tile(last, nt) - 1)
        d = allp[k + 1] - allp[k]
        seg = np.maximum(allc[k + 1] - allc[k], 1e-9)
        f = ((s - allc[k]) / seg)[:, None]
        c = allp[k] + f * d
        yaw = np.arctan2(d[:, 1], d[:, 0])
        vel = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9) * np.tile(self.speed, nt)[:, None]
        return Objects(np.tile(self.ids, nt), list(self.category) * nt, c, yaw, np.tile(self.size, (nt, 1)), vel,
                       np.tile(self.mat, nt), np.ones(n * nt, bool))
