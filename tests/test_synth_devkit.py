"""The official nuscenes-devkit loads the synthetic `tiny` dataset, reads every radar file as we do,
and its from_file_multisweep agrees with our radar accumulation (uses H1's devkit venv and dump)."""
from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from crplace_cli.nuscenes import open_dataset, read_radar_pcd
from crplace_cli.nuscenes.devkit import devkit_python
from conftest import assert_multisweep_matches_devkit
from crplace_cli.synth.generate import SynthOptions, generate

pytestmark = pytest.mark.devkit
HERE = Path(__file__).parent


@pytest.fixture(scope="module")
def synth_dump(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("synth_devkit")
    root = tmp / "city"
    generate(root, SynthOptions(preset="tiny", seed=1, image_size=(64, 36), workers=2))
    out = tmp / "dump.npz"
    proc = subprocess.run([str(devkit_python()), str(HERE / "devkit_dump.py"), str(root), "v1.0-mini", str(out)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"devkit failed on the synthetic dataset:\n{proc.stdout}\n{proc.stderr}"
    dump = dict(np.load(out))
    return root, dump, json.loads(str(dump.pop("meta")))


def test_devkit_sees_the_same_scenes_and_annotations(synth_dump):
    root, _, meta = synth_dump
    ds = open_dataset(root, "v1.0-mini")
    ours = [{"name": s["name"], "location": ds.location(s), "samples": [x["token"] for x in ds.scene_samples(s)]}
            for s in ds.scenes()]
    assert meta["scenes"] == ours
    assert meta["sample_data_index"] == {s["token"]: s["data"] for s in ds.table("sample")}
    n_anns = sum(len(v) for v in meta["anns"].values())
    assert n_anns == len(ds.table("sample_annotation")) > 50


def test_devkit_reads_every_radar_file_like_us(synth_dump):
    root, dump, _ = synth_dump
    ds = open_dataset(root, "v1.0-mini")
    n = kept = total = 0
    for sd in ds.table("sample_data"):
        if sd["sensor_modality"] != "radar":
            continue
        tok = sd["token"]
        ours, ours_all = read_radar_pcd(ds.path(sd)), read_radar_pcd(ds.path(sd), filtered=False)
        np.testing.assert_array_equal(ours, dump[f"file/{tok}"].T)
        np.testing.assert_array_equal(ours_all, dump[f"fileall/{tok}"].T)
        n += 1
        kept += len(ours)
        total += len(ours_all)
    assert n > 1000
    assert 0.6 < kept / total < 0.98        # some invalid / ambiguous returns, dropped by the default filters


def test_multisweep_equals_our_accumulation(synth_dump):
    root, dump, _ = synth_dump
    ds = open_dataset(root, "v1.0-mini")
    total = assert_multisweep_matches_devkit(ds, ds.table("sample")[::3], dump, atol=1e-6)
    assert total > 500
