"""Runs through the city: logs (dates), scenes (about 20 s, 2 Hz key frames) and ego trajectories.

Routes are walks over the street graph (intersections are nodes), driven in a lane on the correct
side of the road, with rounded turns, slowing for curves and sometimes stopping at intersections.
A few route templates are driven again and again (both directions, either lane, other start
offsets), so later runs revisit earlier places from other headings and offsets, as in nuScenes.
Traffic for a scene: cars, trucks and buses on random lane paths near the ego, pedestrians on the
sidewalks, with a density drawn per scene.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import world as W

# ------------------------------------------------------------------------------------ street graph paths

NEIGH = ((1, 0), (-1, 0), (0, 1), (0, -1))


def random_walk(city: W.City, rng: np.random.Generator, n_edges: int, start=None, first_dir=None) -> list[tuple[int, int]]:
    """A node sequence over the grid (no U-turns, straight more likely than turns)."""
    nx, ny = city.cfg.nx, city.cfg.ny
    node = start if start is not None else (int(rng.integers(nx + 1)), int(rng.integers(ny + 1)))
    nodes = [node]
    prev_dir = first_dir
    for _ in range(n_edges):
        opts = []
        for d in NEIGH:
            n2 = (node[0] + d[0], node[1] + d[1])
            if not (0 <= n2[0] <= nx and 0 <= n2[1] <= ny):
                continue
            if prev_dir is not None and d == (-prev_dir[0], -prev_dir[1]):
                continue
            opts.append(d)
        if not opts:
            break
        w = np.array([3.0 if prev_dir is not None and d == prev_dir else 1.0 for d in opts])
        d = opts[int(rng.choice(len(opts), p=w / w.sum()))]
        node = (node[0] + d[0], node[1] + d[1])
        nodes.append(node)
        prev_dir = d
    return nodes


def lane_path(city: W.City, nodes, lane: int, step: float = 0.5, turn_radius: float = 7.0) -> np.ndarray:
    """Dense polyline [K, 2] following `nodes` in lane `lane` (0 inner, 1 outer), corners rounded."""
    c = city.cfg
    pts = np.array([[city.xs[i], city.ys[j]] for i, j in nodes], float)
    off = c.lane_width * (lane + 0.5) * (1 if c.drive_right else -1)
    dirs = np.diff(pts, axis=0)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    right = np.stack([dirs[:, 1], -dirs[:, 0]], 1)
    # offset corner points: start, every interior node (intersection of the two offset lines), end
    corners = [pts[0] + off * right[0]]
    for k in range(1, len(pts) - 1):
        corners.append(pts[k] + off * (right[k - 1] + right[k]) if np.abs(dirs[k - 1] @ dirs[k]) < 0.5 else pts[k] + off * right[k])
    corners.append(pts[-1] + off * right[-1])
    out = [corners[0]]
    for k in range(1, len(corners) - 1):
        a, b, cc = corners[k - 1], corners[k], corners[k + 1]
        d1 = (b - a) / np.linalg.norm(b - a)
        d2 = (cc - b) / np.linalg.norm(cc - b)
        if d1 @ d2 > 0.99:
            out.append(b)
            continue
        r = min(turn_radius, 0.45 * np.linalg.norm(b - a), 0.45 * np.linalg.norm(cc - b))
        p0, p1 = b - d1 * r, b + d2 * r
        t = np.linspace(0, 1, 12)[:, None]
        out.extend(list((1 - t) ** 2 * p0 + 2 * (1 - t) * t * b + t ** 2 * p1))
    out.append(corners[-1])
    poly = np.array(out)
    return resample(poly, step)


def resample(poly: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    poly = poly[keep]
    cum = arclength(poly)
    s = np.arange(0, cum[-1], step)
    return np.stack([np.interp(s, cum, poly[:, 0]), np.interp(s, cum, poly[:, 1])], 1)


def arclength(path: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])


# ------------------------------------------------------------------------------------ ego trajectory

@dataclass
class Trajectory:
    """Ego motion sampled at `dt`: time (s from scene start), x, y, yaw, speed, yaw rate."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    v: np.ndarray
    omega: np.ndarray

    def at(self, t: float) -> dict:
        """Pose and velocity at time t (linear interpolation; yaw unwrapped)."""
        i = float(np.clip(t, self.t[0], self.t[-1]))
        x = np.interp(i, self.t, self.x)
        y = np.interp(i, self.t, self.y)
        yaw = np.interp(i, self.t, self.yaw)
        v = np.interp(i, self.t, self.v)
        om = np.interp(i, self.t, self.omega)
        return {"xy": np.array([x, y]), "yaw": float(yaw), "speed": float(v), "omega": float(om),
                "vel": np.array([np.cos(yaw), np.sin(yaw)]) * v}


def drive(path: np.ndarray, duration: float, rng: np.random.Generator, cruise: float, stops: list[float],
          start_s: float = 0.0, dt: float = 0.05, a_acc: float = 1.5, a_brake: float = 2.0, a_lat: float = 2.0,
          initial_wait: float = 0.0) -> Trajectory:
    """Kinematic drive along `path`: cruise speed, slower in curves, stop (2-8 s) at arc lengths `stops`."""
    cum = arclength(path)
    heading = np.unwrap(np.arctan2(np.gradient(path[:, 1]), np.gradient(path[:, 0])))
    curv = np.abs(np.gradient(heading, cum + 1e-9 * np.arange(len(cum))))
    curv = np.convolve(curv, np.ones(9) / 9, mode="same")
    vcurve = np.sqrt(a_lat / np.maximum(curv, 1e-4))
    # look ahead: slow before the curve
    look = int(12 / max(cum[1] - cum[0], 1e-3))
    vlim = np.minimum(cruise, np.array([vcurve[i:i + look].min() for i in range(len(vcurve))]))
    pending = sorted(s for s in stops if s > start_s + 5)
    n = int(np.ceil(duration / dt)) + 1
    s, v = start_s, cruise * rng.uniform(0.6, 1.0)
    dwell = 0.0
    if initial_wait > 0:          # the scene starts at a red light
        v = 0.0
        pending.insert(0, start_s)
        dwell = initial_wait
    ts, ss, vs = [], [], []
    for i in range(n):
        ts.append(i * dt)
        ss.append(s)
        vs.append(v)
        if dwell > 0:
            dwell -= dt
            v = 0.0
            if dwell <= 0:
                pending.pop(0)
            continue
        k = int(np.clip(np.searchsorted(cum, s), 0, len(cum) - 1))
        target = vlim[k]
        if pending:
            gap = pending[0] - s
            target = min(target, np.sqrt(2 * a_brake * max(gap, 0.0)))
            if gap < 0.6:
                dwell = rng.uniform(2.0, 8.0)
                v = 0.0
                continue
        v = min(v + a_acc * dt, target) if target > v else max(v - a_brake * 1.5 * dt, target)
        s = min(s + v * dt, cum[-1] - 0.01)
    ts, ss, vs = np.array(ts), np.array(ss), np.array(vs)
    x = np.interp(ss, cum, path[:, 0])
    y = np.interp(ss, cum, path[:, 1])
    yaw = np.interp(ss, cum, heading)
    om = np.gradient(yaw, ts)
    return Trajectory(ts, x, y, yaw, vs, om)


def intersection_stops(city: W.City, nodes, path: np.ndarray, rng: np.random.Generator, p_stop: float) -> list[float]:
    """Arc lengths just before some intersections where the ego waits (red light)."""
    cum = arclength(path)
    out = []
    hw = city.cfg.half_road + 4.5
    for i, j in nodes[1:-1]:
        if rng.random() >= p_stop:
            continue
        d = np.linalg.norm(path - [city.xs[i], city.ys[j]], axis=1)
        k = int(np.argmin(d))
        before = np.flatnonzero((d[:k] > hw) & (d[:k] < hw + 3))
        if len(before):
            out.append(float(cum[before[-1]]))
    return out


# ------------------------------------------------------------------------------------ traffic

def make_traffic(city: W.City, rng: np.random.Generator, center, density: float, duration: float,
                 first_id: int = 1) -> W.Traffic:
    """Moving cars, trucks, buses and pedestrians around `center` for a scene."""
    nx, ny = city.cfg.nx, city.cfg.ny
    ids, cats, sizes, mats, speeds, paths, cums, starts = [], [], [], [], [], [], [], []
    n_veh = int(rng.poisson(4 + 22 * density))
    n_ped = int(rng.poisson(3 + 25 * density))
    ci = int(np.argmin(np.abs(city.xs - center[0])))
    cj = int(np.argmin(np.abs(city.ys - center[1])))
    for _ in range(n_veh):
        start = (int(np.clip(ci + rng.integers(-1, 2), 0, nx)), int(np.clip(cj + rng.integers(-1, 2), 0, ny)))
        nodes = random_walk(city, rng, 4, start=start)
        if len(nodes) < 2:
            continue
        # begin well before the start node so agents are spread along the street at t = 0
        path = lane_path(city, nodes, int(rng.integers(2)))
        r = rng.random()
        if r < 0.06:
            cat, size, mat = "vehicle.bus.rigid", np.array(W.BUS_SIZE), city.bus_mat
        elif r < 0.16:
            cat, size, mat = "vehicle.truck", np.array(W.TRUCK_SIZE) * rng.uniform(0.85, 1.05, 3), int(rng.choice(city.truck_mats))
        else:
            cat, size, mat = "vehicle.car", np.array(W.CAR_SIZE) * rng.uniform(0.92, 1.08, 3), int(rng.choice(city.car_mats))
        ids.append(first_id + len(ids)); cats.append(cat); sizes.append(size); mats.append(mat)
        speeds.append(rng.uniform(4.0, 10.0)); paths.append(path); cums.append(arclength(path))
        starts.append(rng.uniform(0, max(cums[-1][-1] - speeds[-1] * duration, 1.0)))
    hw, sw = city.cfg.half_road, city.cfg.sidewalk
    for _ in range(n_ped):
        vertical = rng.random() < 0.5
        if vertical:
            i = int(np.clip(ci + rng.integers(-1, 2), 0, nx)); j = int(np.clip(cj + rng.integers(-1, 1), 0, ny - 1))
            xo = city.xs[i] + rng.choice([-1, 1]) * (hw + rng.uniform(1.0, sw - 0.5))
            a, b = np.array([xo, city.ys[j]]), np.array([xo, city.ys[j + 1]])
        else:
            j = int(np.clip(cj + rng.integers(-1, 2), 0, ny)); i = int(np.clip(ci + rng.integers(-1, 1), 0, nx - 1))
            yo = city.ys[j] + rng.choice([-1, 1]) * (hw + rng.uniform(1.0, sw - 0.5))
            a, b = np.array([city.xs[i], yo]), np.array([city.xs[i + 1], yo])
        if rng.random() < 0.5:
            a, b = b, a
        path = resample(np.stack([a, b]), 1.0)
        ids.append(first_id + len(ids)); cats.append("human.pedestrian.adult")
        sizes.append(np.array([0.6, 0.6, W.PED_HEIGHT * rng.uniform(0.9, 1.08)])); mats.append(int(rng.choice(city.ped_mats)))
        speeds.append(rng.uniform(0.9, 1.7)); paths.append(path); cums.append(arclength(path))
        starts.append(rng.uniform(0, max(cums[-1][-1] - speeds[-1] * duration, 1.0)))
    return W.Traffic(np.asarray(ids, int), cats, np.asarray(sizes, float).reshape(-1, 3), np.asarray(mats, np.int32),
                     np.asarray(speeds, float), paths, cums, np.asarray(starts, float))


# ------------------------------------------------------------------------------------ logs and scenes

@dataclass
class ScenePlan:
    name: str
    location: str
    day: float                 # days after the first log
    hour: float                # local time of the scene start
    rain: bool
    night: bool
    density: float             # traffic density 0..1
    nodes: list
    lane: int
    start_s: float
    cruise: float
    n_samples: int
    seed: int
    wait: float = 0.0          # seconds standing at the start (a red light)
    description: str = ""


@dataclass
class LogPlan:
    location: str
    day: float
    hour: float
    rain: bool
    night: bool
    vehicle: str
    scenes: list = field(default_factory=list)


@dataclass(frozen=True)
class RunSpec:
    """How many runs, when, in which conditions (a preset)."""

    early_logs: int = 6
    late_logs: int = 6
    scenes_per_log: int = 2
    n_samples: int = 40
    rain_logs: tuple = (1, 8)          # log indices (early ones first, then late ones) in rain
    night_logs: tuple = (3, 10)
    templates: int = 8
    p_template: float = 0.8            # share of scenes that drive a template route
    singapore_scenes: int = 1
    span_days: float = 180.0
    p_reverse: float = 0.5             # share of template drives in the opposite direction
    start_jitter: float = 40.0         # m; how far along its route a scene may start
    pair_late_rain: bool = True        # late rain scenes re-drive late clear scenes' routes
    p_wait: float = 0.15               # share of scenes that start waiting at a red light
    first_wait: float = 0.0            # the first scene waits this long (tiny: so the split has training queries)


def describe(rain: bool, night: bool, density: float, stops: int, rng: np.random.Generator) -> str:
    """nuScenes-style description: conditions first ('Rain, ...', 'Night, ...')."""
    parts = []
    if night:
        parts.append("Night")
    if rain:
        parts.append("rain" if night else "Rain")
    parts.append("heavy traffic" if density > 0.6 else ("light traffic" if density < 0.25 else "traffic"))
    parts.append(["parked cars", "peds on sidewalk", "big street", "buildings", "intersection"][int(rng.integers(5))])
    if stops:
        parts.append("wait at intersection")
    return ", ".join(parts)


def plan_runs(city: W.City, spec: RunSpec, seed: int) -> list[LogPlan]:
    """Logs (dates over `span_days`, the Boston split cut at 105 days falls between early and late
    logs) with their scenes."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 21]))
    n_logs = spec.early_logs + spec.late_logs
    early_days = np.sort(rng.uniform(0, 95, spec.early_logs))
    early_days[0] = 0.0
    late_days = np.sort(rng.uniform(110, spec.span_days, spec.late_logs))
    days = np.concatenate([early_days, late_days])
    templates = [(random_walk(city, rng, 6), int(rng.integers(2))) for _ in range(spec.templates)]
    logs = []
    scene_no = 1
    for li in range(n_logs):
        night = li in spec.night_logs
        rain = li in spec.rain_logs
        hour = float(rng.uniform(19.5, 22.5) if night else rng.uniform(8.0, 17.0))
        log = LogPlan(city.cfg.location, float(days[li]), hour, rain, night, "n008" if li % 2 else "n015")
        for k in range(spec.scenes_per_log):
            if rng.random() < spec.p_template:
                nodes, lane = templates[(li * spec.scenes_per_log + k) % spec.templates]
                nodes = list(nodes)
                if rng.random() < spec.p_reverse:
                    nodes = nodes[::-1]
                if rng.random() < 0.35:
                    lane = 1 - lane
            else:
                nodes, lane = random_walk(city, rng, 6), int(rng.integers(2))
            density = float(rng.beta(1.5, 2.5))
            log.scenes.append(ScenePlan(f"scene-{scene_no:04d}", city.cfg.location, log.day, hour + k * 40 / 3600.0,
                                        rain, night, density, nodes, lane, float(rng.uniform(5, spec.start_jitter)),
                                        float(rng.uniform(6.0, 9.5)), spec.n_samples, int(rng.integers(1 << 30))))
            wait = float(rng.uniform(2.0, 6.0)) if rng.random() < spec.p_wait else 0.0
            log.scenes[-1].wait = spec.first_wait if scene_no == 1 and spec.first_wait else wait
            scene_no += 1
        logs.append(log)
    if spec.pair_late_rain:
        # each late rain scene drives the route of a late clear scene (same stretch, direction and
        # lane; its own traffic, parked cars and stops), so rain and clear queries see the same places
        late = [sp for lp in logs[spec.early_logs:] for sp in lp.scenes]
        clear = [sp for sp in late if not sp.rain and not sp.night]
        for k, sp in enumerate(sp for sp in late if sp.rain):
            if clear:
                ref = clear[k % len(clear)]
                sp.nodes, sp.lane = list(ref.nodes), ref.lane
                sp.start_s = float(max(ref.start_s + rng.uniform(-3, 3), 2.0))
                sp.cruise = float(ref.cruise + rng.uniform(-0.3, 0.3))
    return logs


def plan_singapore(city: W.City, n_scenes: int, n_samples: int, seed: int, first_scene_no: int) -> list[LogPlan]:
    """A small second location (drives on the left) to exercise the location filter."""
    if n_scenes <= 0:
        return []
    rng = np.random.default_rng(np.random.SeedSequence([seed, 23]))
    log = LogPlan(city.cfg.location, 30.0, 10.0, False, False, "n015")
    for k in range(n_scenes):
        log.scenes.append(ScenePlan(f"scene-{first_scene_no + k:04d}", city.cfg.location, 30.0, 10.0 + k * 40 / 3600, False, False,
                                    float(rng.beta(1.5, 2.5)), random_walk(city, rng, 6), int(rng.integers(2)),
                                    float(rng.uniform(5, 30)), float(rng.uniform(6.0, 9.0)), n_samples, int(rng.integers(1 << 30))))
    return [log]
