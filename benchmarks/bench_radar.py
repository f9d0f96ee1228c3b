"""Radar speed: our PCD parse and accumulation vs the official devkit's, on the same files.

Writes a synthetic dataset (NuScenesWriter) with nuScenes-like radar: 5 radars at ~13 Hz, about
100 points per sweep, samples 0.5 s apart. Times, best of REPEATS interleaved rounds (ours, then the devkit's, in turn):
- parse: read_radar_pcd (filtered) vs RadarPointCloud.from_file, per file;
- accumulation: accumulate_radar (5 radars x 6 sweeps into LIDAR_TOP, with the dynamic flag) vs
  5 x from_file_multisweep(..., 'LIDAR_TOP', nsweeps=6, min_distance=0), per sample.
The devkit runs in its own venv (crplace_cli/nuscenes/devkit.py), timed inside that process.
Goal: >= 20x parsing, >= 5x accumulation.

Also prints whole-sample preprocess samples/s (synthetic tiny city with 1600x900 cameras).

usage: .venv/bin/python benchmarks/bench_radar.py [--samples 20] [--points 100] [--repeats 4] [--no-preprocess]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from crplace_cli.nuscenes import NuScenesWriter, open_dataset, read_radar_pcd  # noqa: E402
from crplace_cli.nuscenes.devkit import devkit_python  # noqa: E402
from crplace_cli.nuscenes.geometry import yaw_to_quat  # noqa: E402
from crplace_cli.radar import RADARS, accumulate_radar  # noqa: E402


def make_dataset(root: Path, n_samples: int, n_points: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    w = NuScenesWriter(root, "v1.0-mini")
    w.add_calibrated_sensor("LIDAR_TOP", (0.94, 0, 1.84), yaw_to_quat(-np.pi / 2))
    for i, ch in enumerate(RADARS):
        w.add_calibrated_sensor(ch, (2.0 * np.cos(i), 0.8 * np.sin(i), 0.5), yaw_to_quat(1.3 * i))
    scene = w.add_scene(w.add_log("boston-seaport"), "bench", "")
    t0 = 1_533_151_603_000_000

    def pose(t):
        dt = (t - t0) / 1e6
        return (8.0 * dt, 0.3 * dt * dt, 0.0), yaw_to_quat(0.05 * dt)

    samples = [w.add_sample(scene, t0 + k * 500_000) for k in range(n_samples)]
    for k, s in enumerate(samples):
        w.add_sample_data(s, "LIDAR_TOP", t0 + k * 500_000, ego_pose=pose(t0 + k * 500_000), data=np.zeros((1, 5)))
    for ci, ch in enumerate(RADARS):
        keys = [t0 + k * 500_000 + 5000 * ci for k in range(n_samples)]
        times = sorted(set(range(keys[0] - 6 * 77_000, keys[-1], 77_000)) | set(keys))
        for t in times:
            k = int(np.searchsorted(keys, t))          # the sample this sweep leads up to
            p = np.zeros((n_points, 18))
            p[:, 0], p[:, 1], p[:, 2] = rng.uniform(1, 80, n_points), rng.uniform(-30, 30, n_points), 0.5
            p[:, 3] = rng.integers(0, 8, n_points)
            p[:, 4] = np.arange(n_points)
            p[:, 5:10] = rng.normal(0, 3, (n_points, 5))
            p[:, 11] = rng.choice([3, 3, 3, 3, 1], n_points)
            p[:, 14] = rng.choice([0, 0, 0, 0, 1], n_points)
            w.add_sample_data(samples[k], ch, t, ego_pose=pose(t), is_key_frame=(t == keys[k]), data=p)
    w.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=20)
    ap.add_argument("--points", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=4)
    ap.add_argument("--no-preprocess", action="store_true", help="skip the preprocess samples/s measurement")
    ap.add_argument("--preprocess-size", type=lambda v: tuple(int(x) for x in v.split("x")), default=(1600, 900),
                    metavar="WxH", help="camera size of the city preprocessed (default 1600x900, as nuScenes)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_radar_") as tmp:
        root = Path(tmp) / "nuscenes"
        make_dataset(root, args.samples, args.points)
        ds = open_dataset(root, "v1.0-mini")
        files = [ds.path(sd) for sd in ds.table("sample_data") if sd["sensor_modality"] == "radar"]
        samples = [s["token"] for s in ds.table("sample")]
        ours_parse = ours_acc = dk_parse = dk_acc = float("inf")
        py = str(devkit_python())
        for _ in range(args.repeats):                # interleaved rounds, best of each: fair under load
            t = time.perf_counter()
            points = sum(len(read_radar_pcd(f)) for f in files)
            ours_parse = min(ours_parse, (time.perf_counter() - t) / len(files))
            t = time.perf_counter()
            for s in samples:
                accumulate_radar(ds, s, nsweeps=6)
            ours_acc = min(ours_acc, (time.perf_counter() - t) / len(samples))
            proc = subprocess.run([py, str(Path(__file__).with_name("devkit_radar_timing.py")), str(root),
                                   "v1.0-mini", "1"], capture_output=True, text=True)
            if proc.returncode != 0:
                raise SystemExit(f"devkit timing failed:\n{proc.stderr}")
            dk = json.loads(proc.stdout.strip().splitlines()[-1])
            assert dk["files"] == len(files) and dk["points"] == points, (dk, len(files), points)
            dk_parse, dk_acc = min(dk_parse, dk["parse_s"]), min(dk_acc, dk["accumulate_s"])
        dk = {"parse_s": dk_parse, "accumulate_s": dk_acc}
    print(f"radar files: {len(files)} ({points / len(files):.0f} points each after filtering), samples: {len(samples)}")
    print(f"parse        ours {ours_parse * 1e6:9.1f} us/file   devkit {dk['parse_s'] * 1e6:9.1f} us/file   "
          f"ratio {dk['parse_s'] / ours_parse:6.1f}x  (goal >= 20x)")
    print(f"accumulation ours {ours_acc * 1e3:9.2f} ms/sample devkit {dk['accumulate_s'] * 1e3:9.2f} ms/sample "
          f"ratio {dk['accumulate_s'] / ours_acc:6.1f}x  (goal >= 5x)")
    if not args.no_preprocess:
        bench_preprocess(args.preprocess_size)


def bench_preprocess(image_wh=(1600, 900)) -> None:
    """Whole-sample preprocess speed (6 JPEGs resized to 256x704, 5 radars x 6 sweeps, LiDAR depth)
    on the synthetic `tiny` city rendered at `image_wh`, with 1 and 2 workers."""
    from crplace_cli.preprocess import PreprocessConfig, preprocess
    from crplace_cli.synth.generate import SynthOptions, generate

    with tempfile.TemporaryDirectory(prefix="bench_pre_") as tmp:
        city = Path(tmp) / "city"
        generate(city, SynthOptions(preset="tiny", image_size=tuple(image_wh), workers=2))
        for workers in (0, 2):
            res = preprocess(city, ["v1.0-mini"], Path(tmp) / f"cache{workers}", PreprocessConfig(), workers=workers)
            print(f"preprocess   {res['processed']} samples, {image_wh[0]}x{image_wh[1]} JPEGs -> 256x704, "
                  f"workers {workers or 1}: {res['samples_per_s']:.1f} samples/s")


if __name__ == "__main__":
    main()
