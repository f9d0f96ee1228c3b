"""Is place recognition on the synthetic city a real task? Three non-learned baselines on the Boston split.

    python benchmarks/synth_difficulty.py [DATAROOT] [--version v1.0-mini] [--json]

Without DATAROOT it generates the `demo` preset into a temporary folder first.

The baselines (camera thumbnails, static-radar occupancy, random ResNet-18 features) are
crplace_cli/baselines.py.

Prints Recall@1 (a database frame within 9 m) on the test queries, clear / rain / night, and checks
the bands of issue 3 on the first two: each between 0.2 and 0.85 on clear queries; on rain queries
the camera baseline loses at least 10 points, the radar baseline moves by at most 5.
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

from crplace_cli.baselines import camera_descriptor, radar_descriptor, random_cnn_descriptor, top1_hits  # noqa: E402
from crplace_cli.nuscenes.tables import open_dataset  # noqa: E402
from crplace_cli.split import split_datasets  # noqa: E402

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
        rnd = np.stack([random_cnn_descriptor(ds, s) for s in samples])
        return xy, cond, cam, rad, rnd

    t0 = time.time()
    db_xy, _, db_cam, db_rad, db_rnd = load(sets["database"])
    q_xy, q_cond, q_cam, q_rad, q_rnd = load(sets["test"])
    rain = np.array([c["rain"] for c in q_cond])
    night = np.array([c["night"] for c in q_cond])
    clear = ~rain & ~night
    out = {"database": len(db_xy), "test": len(q_xy), "test_clear": int(clear.sum()), "test_rain": int(rain.sum()),
           "test_night": int(night.sum()), "seconds": round(time.time() - t0, 1)}
    for name, qd, dd in (("camera", q_cam, db_cam), ("radar", q_rad, db_rad), ("random-cnn", q_rnd, db_rnd)):
        hit = top1_hits(qd, q_xy, dd, db_xy)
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
        print(f"{'baseline':10s} {'R@1 all':>8s} {'clear':>6s} {'rain':>6s} {'night':>6s}")
        for name in ("camera", "radar", "random-cnn"):
            r = res[name]
            f = lambda v: f"{v:6.3f}" if v is not None else "   n/a"
            print(f"{name:10s} {r['all']:8.3f} {f(r['clear'])} {f(r['rain'])} {f(r['night'])}")
        for k, v in res["checks"].items():
            print(f"  {'ok  ' if v else 'FAIL'} {k}")
    return 0 if all(res["checks"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
