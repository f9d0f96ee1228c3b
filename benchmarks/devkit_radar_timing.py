"""Run inside the nuscenes-devkit venv by bench_radar.py: times the devkit on the same files.

usage: python devkit_radar_timing.py DATAROOT VERSION REPEATS  -> JSON on stdout:
parse_s (seconds per RadarPointCloud.from_file), accumulate_s (seconds per sample for
from_file_multisweep of the 5 radars into LIDAR_TOP, nsweeps=6, min_distance=0), and counts.
"""
import json
import os.path as osp
import sys
import time

from nuscenes.nuscenes import NuScenes
from nuscenes.utils.data_classes import RadarPointCloud

RADARS = ("RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT", "RADAR_BACK_RIGHT")
dataroot, version, repeats = sys.argv[1], sys.argv[2], int(sys.argv[3])
nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
files = [osp.join(dataroot, sd["filename"]) for sd in nusc.sample_data if sd["sensor_modality"] == "radar"]
best_parse = best_acc = float("inf")
points = 0
for _ in range(repeats):
    t = time.perf_counter()
    points = sum(RadarPointCloud.from_file(f).nbr_points() for f in files)
    best_parse = min(best_parse, (time.perf_counter() - t) / len(files))
    t = time.perf_counter()
    for sample in nusc.sample:
        for ch in RADARS:
            RadarPointCloud.from_file_multisweep(nusc, sample, ch, "LIDAR_TOP", nsweeps=6, min_distance=0)
    best_acc = min(best_acc, (time.perf_counter() - t) / len(nusc.sample))
print(json.dumps({"parse_s": best_parse, "accumulate_s": best_acc, "files": len(files), "points": points,
                  "samples": len(nusc.sample)}))
