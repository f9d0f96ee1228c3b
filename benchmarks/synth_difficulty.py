"""Is place recognition on the synthetic city a real task? Two non-learned baselines on the Boston split.

    python benchmarks/synth_difficulty.py [DATAROOT] [--version v1.0-mini] [--json]

Without DATAROOT it generates the `demo` preset into a temporary folder first.

- camera: nearest neighbour on small grayscale thumbnails (32x18) of the six cameras, each
  thumbnail normalised to zero mean and unit variance, concatenated, L2 distance;
- radar: nearest neighbour on a static-radar occupancy grid: 5 radars x 6 sweeps moved into the key
  frame's ego frame with the ego poses (DESIGN §4), the devkit's default filters, points whose
  compensated speed is below 1 m/s, 2 m cells over +-50 m, blurred, L2-normalised, L2 distance.

Prints Recall@1 (a database frame within 9 m) on the test queries, clear / rain / night, and checks
the bands of issue 3: each baseline between 0.2 and 0.85 on clear queries; on rain queries the
camera baseline loses at least 10 points, the radar baseline moves by at most 5.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from crplace_cli.nuscenes.geometry import apply  # noqa: E402
from crplace_cli.nuscenes.pcd import COL, read_radar_pcd  # noqa: E402
from crplace_cli.nuscenes.tables import open_dataset  # noqa: E402
from crplace_cli.split import split_datasets  # noqa: E402

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
RADARS = ("RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT", "RADAR_BACK_RIGHT")
THUMB = (32, 18)


def camera_descriptor(ds, sample) -> np.ndarray:
    from PIL import Image

    parts = []
    for ch in CAMERAS:
        with Image.open(ds.path(ds.sample_data(sample, ch))) as im:
            im.draft("L", (THUMB[0] * 2, THUMB[1] * 2))
            a = np.asarray(im.convert("L").resize(THUMB, Image.BILINEAR), np.float32).ravel()
        parts.append((a - a.mean()) / (a.std() + 1e-6))
    return np.concatenate(parts)


def radar_descriptor(ds, sample, cell: float = 2.0, half: float = 50.0, n_sweeps: int = 6) -> np.ndarray:
    n = int(2 * half / cell)
    grid = np.zeros((n, n), np.float32)
    key = ds.sample_data(sample, "RADAR_FRONT")
    to_ego = ds.ego_to_global(key, inverse=True)
    for ch in RADARS:
        for sd in ds.sweeps(ds.sample_data(sample, ch), n_sweeps):
            pts = read_radar_pcd(ds.path(sd))
            if not len(pts):
                continue
            static = np.hypot(pts[:, COL["vx_comp"]], pts[:, COL["vy_comp"]]) < 1.0
            xyz = apply(to_ego @ ds.ego_to_global(sd) @ ds.sensor_to_ego(sd), pts[static, :3])
            ij = np.floor((xyz[:, :2] + half) / cell).astype(int)
            ok = (ij >= 0).all(1) & (ij < n).all(1)
            grid[ij[ok, 0], ij[ok, 1]] = 1.0
    # 3x3 box blur (tolerates small offsets), then unit norm
    p = np.pad(grid, 1)
    g = sum(p[i:i + n, j:j + n] for i in range(3) for j in range(3))
    v = g.ravel()
    return v / (np.linalg.norm(v) + 1e-6)


def recall_at_1(q_desc, q_xy, db_desc, db_xy, radius: float = 9.0) -> np.ndarray:
    d = (q_desc ** 2).sum(1)[:, None] - 2 * q_desc @ db_desc.T + (db_desc ** 2).sum(1)[None]
    top = np.argmin(d, axis=1)
    return np.linalg.norm(q_xy - db_xy[top], axis=1) <= radius


def evaluate(dataroot, version: str) -> dict:
    ds = open_dataset(dataroot, version)
    split, _ = split_datasets([ds])
    sets = split["sets"]
    scene_of = {s["token"]: ds.get("scene", s["scene_token"]) for s in ds._tables["sample"]}

    def load(tokens):
        samples = [ds.get("sample", t) for t in tokens]
        xy = np.array([ds.ego_pose(ds.sample_data(s, "RADAR_FRONT"))["translation"][:2] for s in samples])
        cond = [ds.conditions(scene_of[t]) for t in tokens]
        cam = np.stack([camera_descriptor(ds, s) for s in samples])
        rad = np.stack([radar_descriptor(ds, s) for s in samples])
        return xy, cond, cam, rad

    t0 = time.time()
    db_xy, _, db_cam, db_rad = load(sets["database"])
    q_xy, q_cond, q_cam, q_rad = load(sets["test"])
    rain = np.array([c["rain"] for c in q_cond])
    night = np.array([c["night"] for c in q_cond])
    clear = ~rain & ~night
    out = {"database": len(db_xy), "test": len(q_xy), "test_clear": int(clear.sum()), "test_rain": int(rain.sum()),
           "test_night": int(night.sum()), "seconds": round(time.time() - t0, 1)}
    for name, qd, dd in (("camera", q_cam, db_cam), ("radar", q_rad, db_rad)):
        hit = recall_at_1(qd, q_xy, dd, db_xy)
        out[name] = {"all": float(hit.mean()), "clear": float(hit[clear].mean()) if clear.any() else None,
                     "rain": float(hit[rain].mean()) if rain.any() else None,
                     "night": float(hit[night].mean()) if night.any() else None}
    cam, rad = out["camera"], out["radar"]
    out["checks"] = {
        "camera_clear_in_band": bool(cam["clear"] is not None and 0.2 <= cam["clear"] <= 0.85),
        "radar_clear_in_band": bool(rad["clear"] is not None and 0.2 <= rad["clear"] <= 0.85),
        "camera_rain_drop_ge_10pt": bool(None not in (cam["rain"], cam["clear"]) and cam["clear"] - cam["rain"] >= 0.10),
        "radar_rain_change_le_5pt": bool(None not in (rad["rain"], rad["clear"]) and abs(rad["clear"] - rad["rain"]) <= 0.05),
    }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataroot", nargs="?")
    ap.add_argument("--version", default="v1.0-mini")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.dataroot:
        res = evaluate(args.dataroot, args.version)
    else:
        from crplace_cli.synth.generate import SynthOptions, generate
        with tempfile.TemporaryDirectory() as tmp:
            generate(Path(tmp) / "city", SynthOptions(preset="demo", seed=args.seed, version=args.version, workers=2))
            res = evaluate(Path(tmp) / "city", args.version)
    if args.json:
        print(json.dumps(res))
    else:
        print(f"database {res['database']}, test {res['test']} (clear {res['test_clear']}, rain {res['test_rain']}, "
              f"night {res['test_night']})")
        print(f"{'baseline':8s} {'R@1 all':>8s} {'clear':>6s} {'rain':>6s} {'night':>6s}")
        for name in ("camera", "radar"):
            r = res[name]
            f = lambda v: f"{v:6.3f}" if v is not None else "   n/a"
            print(f"{name:8s} {r['all']:8.3f} {f(r['clear'])} {f(r['rain'])} {f(r['night'])}")
        for k, v in res["checks"].items():
            print(f"  {'ok  ' if v else 'FAIL'} {k}")
    return 0 if all(res["checks"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
