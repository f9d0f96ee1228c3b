"""The official nuscenes-devkit loads what NuScenesWriter writes, and agrees with our reader.

The devkit pins numpy < 2, so it runs in its own cached venv (crplace_cli/nuscenes/devkit.py;
the first run installs it, ~30 s). A failed install fails this test: it is never skipped.
"""
from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from crplace_cli.nuscenes import open_dataset, read_radar_pcd, write_radar_pcd
from crplace_cli.nuscenes.devkit import devkit_python
from conftest import assert_multisweep_matches_devkit
from conftest import radar_sweep_points

pytestmark = pytest.mark.devkit
HERE = Path(__file__).parent


def crafted_pcds(tmp_path):
    rng = np.random.default_rng(7)
    pts = radar_sweep_points(rng, 300)
    pts[:8, 4] = [-32768, 32767, 0, 1, -1, 2, 3, 4]      # int16 extremes in id
    pts[:8, 12] = [-128, 127, 0, 0, 0, 0, 0, 0]          # int8 extremes
    pts[8:20, 3] = 7                                      # filtered dyn_prop
    nan_first = radar_sweep_points(rng, 4)
    nan_first[0, 1] = np.nan
    paths = [write_radar_pcd(tmp_path / "many.pcd", pts), write_radar_pcd(tmp_path / "nan.pcd", nan_first),
             write_radar_pcd(tmp_path / "empty.pcd", np.zeros((0, 18)))]
    return [str(p) for p in paths]


@pytest.fixture(scope="module")
def devkit_dump(nusc_tiny, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("devkit")
    extra = crafted_pcds(tmp)
    out = tmp / "dump.npz"
    proc = subprocess.run([str(devkit_python()), str(HERE / "devkit_dump.py"), str(nusc_tiny.root),
                           nusc_tiny.version, str(out), *extra], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"devkit failed on the writer's dataset:\n{proc.stdout}\n{proc.stderr}"
    dump = dict(np.load(out))
    return dump, json.loads(str(dump.pop("meta"))), extra


def test_devkit_loads_the_same_structure(nusc_tiny, devkit_dump):
    _, meta, _ = devkit_dump
    ds = open_dataset(nusc_tiny.root, nusc_tiny.version)
    ours = [{"name": s["name"], "location": ds.location(s), "samples": [x["token"] for x in ds.scene_samples(s)]}
            for s in ds.scenes()]
    assert meta["scenes"] == ours
    assert meta["sample_data_index"] == {s["token"]: s["data"] for s in ds.table("sample")}
    anns = {s["token"]: [["vehicle.car", ds.get("sample_annotation", a)["instance_token"]] for a in s["anns"]]
            for s in ds.table("sample")}
    assert meta["anns"] == anns and all(len(v) == 1 for v in anns.values())


def test_radar_files_parse_equal_to_devkit(nusc_tiny, devkit_dump):
    dump, _, extra = devkit_dump
    ds = open_dataset(nusc_tiny.root, nusc_tiny.version)
    n_radar = 0
    for sd in ds.table("sample_data"):
        tok = sd["token"]
        np.testing.assert_allclose(ds.sensor_to_ego(sd), dump[f"calib/{tok}"], atol=1e-12)
        np.testing.assert_allclose(ds.ego_to_global(sd), dump[f"pose/{tok}"], atol=1e-12)
        if sd["sensor_modality"] == "radar":
            n_radar += 1
            np.testing.assert_array_equal(read_radar_pcd(ds.path(sd)), dump[f"file/{tok}"].T)
            np.testing.assert_array_equal(read_radar_pcd(ds.path(sd), filtered=False), dump[f"fileall/{tok}"].T)
    assert n_radar == len(nusc_tiny.radar_points)
    sizes = []
    for i, path in enumerate(extra):
        np.testing.assert_array_equal(read_radar_pcd(path), dump[f"extra/{i}"].T)
        np.testing.assert_array_equal(read_radar_pcd(path, filtered=False), dump[f"extraall/{i}"].T)
        sizes.append(len(read_radar_pcd(path, filtered=False)))
    assert sizes == [300, 0, 0]


def test_accumulation_positions_equal_devkit_multisweep(nusc_tiny, devkit_dump):
    dump, _, _ = devkit_dump
    ds = open_dataset(nusc_tiny.root, nusc_tiny.version)
    total = assert_multisweep_matches_devkit(ds, ds.table("sample"), dump, atol=1e-9)
    assert total > 100
