"""The descriptor file: round trip, atomic/resumable writes, and rejection of bad files."""
import json
import os

import h5py
import numpy as np
import pytest

from db import DBError
from db.store import DescriptorWriter, describe, is_descriptor_file, load, partial_path

ATTRS = {"model": "crplace", "config": {"variant": "crplace", "dft_crop": 4}, "checkpoint_sha256": "ab" * 32,
         "checkpoint": "/x/best.pt", "dataset": "/data/nuscenes v1.0-mini"}


def _rows(n=37, dim=16, seed=0, yaw=True):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, dim)).astype(np.float32)
    return dict(descriptors=d / np.linalg.norm(d, axis=1, keepdims=True),
                sample_tokens=[f"t{i:03d}" for i in range(n)],
                poses=rng.normal(size=(n, 7)) * 100, timestamps=np.arange(n, dtype=np.int64) * 500_000 + 10**15,
                scene_names=[f"scene-{i // 10:04d}" for i in range(n)], conditions=(np.arange(n) % 4).astype(np.uint8),
                yaw_signatures=rng.normal(size=(n, 3, 12)).astype(np.float32) if yaw else None)


def _write(path, rows, batch=10, attrs=ATTRS, stop_after=None, yaw=True):
    n = len(rows["sample_tokens"])
    with DescriptorWriter(path, rows["descriptors"].shape[1], attrs, yaw_shape=(3, 12) if yaw else None,
                          chunk_rows=8) as w:
        for s in range(0, n, batch):
            if stop_after is not None and s >= stop_after:
                raise KeyboardInterrupt  # a crash in the middle of the build
            w.append(**{k: (v[s:s + batch] if v is not None else None) for k, v in rows.items()})
        return w.finish()


def _contents(path):
    with h5py.File(path, "r") as f:
        data = {k: f[k][:] for k in f if isinstance(f[k], h5py.Dataset)}
        attrs = {k: f.attrs[k] for k in f.attrs if k != "created"}
    return data, attrs


def test_round_trip_every_dataset_and_attribute(tmp_path):
    rows = _rows()
    out = _write(tmp_path / "m.h5", rows)
    assert out == str(tmp_path / "m.h5") and not os.path.exists(partial_path(out))
    s = load(out)
    np.testing.assert_array_equal(s.descriptors, rows["descriptors"])
    np.testing.assert_array_equal(s.poses, rows["poses"])
    np.testing.assert_array_equal(s.timestamps, rows["timestamps"])
    assert s.sample_tokens.tolist() == rows["sample_tokens"]
    assert s.scene_names.tolist() == rows["scene_names"]
    np.testing.assert_array_equal(s.conditions, rows["conditions"])
    np.testing.assert_array_equal(s.yaw_signatures, rows["yaw_signatures"])
    a = s.attrs
    assert a["kind"] == "descriptors" and a["format_version"] == 1 and a["dim"] == 16 and a["metric"] == "l2"
    assert a["model"] == "crplace" and json.loads(a["config"]) == ATTRS["config"]
    assert a["checkpoint_sha256"] == "ab" * 32 and a["checkpoint"] == "/x/best.pt"
    assert a["dataset"] == ATTRS["dataset"] and a["created"] and a["crplace_version"]
    assert a["count"] == 37 and a["complete"] and len(a["descriptors_sha256"]) == 64
    d = describe(out)
    assert d["samples"] == 37 and d["complete"] and d["model"] == "crplace" and d["yaw_signatures"] == [3, 12]
    assert d["conditions"] == {"rain": int(((rows["conditions"] & 1) > 0).sum()),
                               "night": int(((rows["conditions"] & 2) > 0).sum()), "clear_day": int((rows["conditions"] == 0).sum())}
    assert d["scenes"] == 4 and d["poses_known"] == 37 and is_descriptor_file(out)


def test_short_poses_and_defaults(tmp_path):
    with DescriptorWriter(tmp_path / "p.h5", 4, {"model": "x"}) as w:
        w.append(np.eye(4, dtype=np.float32)[:3], ["a", "b", "c"], poses=np.array([[1, 2], [3, 4], [5, 6.0]]))
        w.finish()
    s = load(tmp_path / "p.h5")
    np.testing.assert_array_equal(s.xy, [[1, 2], [3, 4], [5, 6]])
    assert np.isnan(s.poses[:, 2:]).all() and (s.timestamps == -1).all() and (s.conditions == 0).all()
    assert s.yaw_signatures is None


def test_interrupted_build_resumes_to_the_same_file(tmp_path):
    rows = _rows(yaw=True)
    ref = _write(tmp_path / "ref.h5", rows)
    out = tmp_path / "run.h5"
    with pytest.raises(KeyboardInterrupt):
        _write(out, rows, stop_after=20)
    assert not out.exists() and os.path.exists(partial_path(out))
    with pytest.raises(DBError, match="run.h5.*(incomplete|not complete)"):
        load(out)
    with pytest.raises(DBError, match="incomplete"):
        load(partial_path(out))
    assert describe(partial_path(out))["complete"] is False
    # half-written rows past the committed count (a crash inside append) are dropped on resume
    with h5py.File(partial_path(out), "r+") as f:
        assert f.attrs["count"] == 20
        f["descriptors"].resize(25, axis=0)
        f["descriptors"][20:25] = 7.0
    with DescriptorWriter(out, 16, ATTRS, yaw_shape=(3, 12)) as w:
        assert w.resumed == 20 and len(w.written) == 20
        # the rerun feeds everything again; written tokens are skipped
        for s in range(0, 37, 10):
            w.append(**{k: v[s:s + 10] for k, v in rows.items()})
        w.finish()
    d_ref, a_ref = _contents(ref)
    d_run, a_run = _contents(out)
    assert a_ref.keys() == a_run.keys()
    for k in a_ref:
        assert str(a_ref[k]) == str(a_run[k]), k
    assert d_ref.keys() == d_run.keys()
    for k in d_ref:
        np.testing.assert_array_equal(d_ref[k], d_run[k])


def test_partial_of_another_model_is_not_resumed(tmp_path):
    rows = _rows(yaw=False)
    with pytest.raises(KeyboardInterrupt):
        _write(tmp_path / "m.h5", rows, stop_after=10, yaw=False)
    with DescriptorWriter(tmp_path / "m.h5", 16, {**ATTRS, "checkpoint_sha256": "cd" * 32}) as w:
        assert w.resumed == 0


def test_partial_locked_by_another_process_is_refused_not_clobbered(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "m.h5"
    holder = subprocess.Popen([sys.executable, "-c", "import h5py, sys; f = h5py.File(sys.argv[1], 'w'); "
                               "f.attrs['mine'] = 1; f.flush(); print('open', flush=True); sys.stdin.read()",
                               partial_path(out)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "open"
        with pytest.raises(DBError, match=r"m.h5.partial: in use by another process"):
            DescriptorWriter(out, 16, ATTRS)
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)
    with h5py.File(partial_path(out), "r") as f:  # the other process's file survived
        assert f.attrs["mine"] == 1


def test_bad_input_to_writer(tmp_path):
    with DescriptorWriter(tmp_path / "e.h5", 4) as w:
        with pytest.raises(DBError, match="NaN"):
            w.append(np.full((1, 4), np.nan, np.float32), ["a"])
        with pytest.raises(DBError, match="dimension"):
            w.append(np.zeros((1, 5), np.float32), ["a"])
        with pytest.raises(DBError, match="duplicate"):
            w.append(np.zeros((2, 4), np.float32), ["a", "a"])
        with pytest.raises(DBError, match="empty"):
            w.finish()
    assert not (tmp_path / "e.h5").exists() and not os.path.exists(partial_path(tmp_path / "e.h5"))


def test_truncated_corrupted_nan_and_foreign_files_are_rejected_with_their_name(tmp_path):
    rows = _rows(n=200, yaw=False)
    good = _write(tmp_path / "good.h5", rows, batch=50, yaw=False)
    raw = open(good, "rb").read()
    # truncated file
    (tmp_path / "trunc.h5").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DBError, match="trunc.h5.*truncated or corrupted"):
        load(tmp_path / "trunc.h5")
    # garbage
    (tmp_path / "junk.h5").write_bytes(b"not hdf5 at all" * 100)
    with pytest.raises(DBError, match="junk.h5"):
        load(tmp_path / "junk.h5")
    # NaN inside a complete file
    nan = tmp_path / "nan.h5"
    nan.write_bytes(raw)
    with h5py.File(nan, "r+") as f:
        f["descriptors"][123, 4] = np.nan
    with pytest.raises(DBError, match="nan.h5.*row 123.*NaN"):
        load(nan)
    with pytest.raises(DBError, match="nan.h5.*NaN"):
        describe(nan)
    # descriptors edited without updating the hash
    ed = tmp_path / "edited.h5"
    ed.write_bytes(raw)
    with h5py.File(ed, "r+") as f:
        f["descriptors"][5] = f["descriptors"][6]
    with pytest.raises(DBError, match="edited.h5.*sha256"):
        load(ed)
    # a dataset shorter than the others
    short = tmp_path / "short.h5"
    short.write_bytes(raw)
    with h5py.File(short, "r+") as f:
        f["poses"].resize(150, axis=0)
    with pytest.raises(DBError, match="short.h5.*poses"):
        load(short)
    # an HDF5 file that is not a descriptor file
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f.attrs["kind"] = "sample_cache"
    with pytest.raises(DBError, match="other.h5.*not a crplace descriptor file"):
        load(tmp_path / "other.h5")
    assert not is_descriptor_file(tmp_path / "other.h5")
    with pytest.raises(FileNotFoundError):
        load(tmp_path / "missing.h5")
    load(good)  # the original is still fine


def test_db_does_not_import_torch():
    import subprocess
    import sys

    code = ("import sys, db.store, db.index, db.metrics, db.retrieval, db.plots; "
            "sys.exit(1 if 'torch' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
