"""Run inside the nuscenes-devkit venv (see crplace_cli/nuscenes/devkit.py), not by pytest.

Loads DATAROOT/VERSION with the official devkit and dumps to an .npz what test_devkit compares:
from_file of every radar file (default filters and all states kept), from_file_multisweep of every
sample and radar into LIDAR_TOP (nsweeps=6, min_distance=0), every sample_data's sensor->ego and
ego->global matrices, the key-frame index of every sample, and from_file of extra PCD files.
usage: python devkit_dump.py DATAROOT VERSION OUT.npz [EXTRA.pcd ...]
"""
import json
import os.path as osp
import sys

import numpy as np
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.data_classes import RadarPointCloud
from nuscenes.utils.geometry_utils import transform_matrix
from pyquaternion import Quaternion

RADARS = ("RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT", "RADAR_BACK_RIGHT")
ALL_STATES = dict(invalid_states=list(range(18)), dynprop_states=list(range(8)), ambig_states=list(range(5)))

dataroot, version, out, *extra = sys.argv[1:]
nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
res = {}
meta = {"scenes": [], "sample_data_index": {}}
for scene in nusc.scene:
    log = nusc.get("log", scene["log_token"])
    tokens, tok = [], scene["first_sample_token"]
    while tok:
        tokens.append(tok)
        tok = nusc.get("sample", tok)["next"]
    meta["scenes"].append({"name": scene["name"], "location": log["location"], "samples": tokens})
for sample in nusc.sample:
    meta["sample_data_index"][sample["token"]] = sample["data"]
    meta.setdefault("anns", {})[sample["token"]] = [
        (nusc.get("sample_annotation", a)["category_name"], nusc.get("sample_annotation", a)["instance_token"])
        for a in sample["anns"]]
    for ch in RADARS:
        pc, times = RadarPointCloud.from_file_multisweep(nusc, sample, ch, "LIDAR_TOP", nsweeps=6, min_distance=0)
        res[f"multi/{sample['token']}/{ch}"] = pc.points
        res[f"times/{sample['token']}/{ch}"] = times[0]
for sd in nusc.sample_data:
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pose = nusc.get("ego_pose", sd["ego_pose_token"])
    res[f"calib/{sd['token']}"] = transform_matrix(cs["translation"], Quaternion(cs["rotation"]))
    res[f"pose/{sd['token']}"] = transform_matrix(pose["translation"], Quaternion(pose["rotation"]))
    if sd["sensor_modality"] == "radar":
        path = osp.join(dataroot, sd["filename"])
        res[f"file/{sd['token']}"] = RadarPointCloud.from_file(path).points
        res[f"fileall/{sd['token']}"] = RadarPointCloud.from_file(path, **ALL_STATES).points
for i, path in enumerate(extra):
    res[f"extra/{i}"] = RadarPointCloud.from_file(path).points
    res[f"extraall/{i}"] = RadarPointCloud.from_file(path, **ALL_STATES).points
res["meta"] = np.array(json.dumps(meta))
np.savez(out, **res)
