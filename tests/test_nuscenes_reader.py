"""open_dataset and its helpers on a writer-made dataset; bad inputs give one-line CRPlaceErrors."""
from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest
from PIL import Image

from crplace_cli.errors import CRPlaceError
from crplace_cli.nuscenes import img_aug_matrix, load_camera_image, open_dataset, read_lidar_bin, read_radar_pcd
from crplace_cli.nuscenes.geometry import quat_to_rot, rot_to_quat, transform_matrix
from conftest import CAMERAS, K, LIDAR_CALIB, RADAR_CALIB, RADARS, SCENES, cam_rotation, CAM_YAW, ego_at, rot_z


@pytest.fixture(scope="module")
def ds(nusc_tiny):
    return open_dataset(nusc_tiny.root, nusc_tiny.version)


def test_scenes_samples_and_facts(ds, nusc_tiny):
    assert ds.dataroot == nusc_tiny.root and ds.version == "v1.0-mini"
    assert [s["name"] for s in ds.scenes()] == ["scene-0001", "scene-0002"]
    for scene in ds.scenes():
        assert [s["token"] for s in ds.scene_samples(scene)] == nusc_tiny.sample_tokens[scene["name"]]
        assert [s["token"] for s in ds.scene_samples(scene["token"])] == nusc_tiny.sample_tokens[scene["name"]]
    a, b = ds.scenes()
    assert ds.location(a) == "boston-seaport" and ds.location(b["token"]) == "singapore-onenorth"
    assert ds.conditions(a) == {"rain": True, "night": True}
    assert ds.conditions(b) == {"rain": False, "night": False}
    assert len(ds.table("sample")) == 6 and ds.get("scene", a["token"]) is a


def test_sample_data_sweeps_and_files(ds, nusc_tiny):
    first, second, third = nusc_tiny.sample_tokens["scene-0001"]
    for ch in RADARS:
        sd = ds.sample_data(first, ch)
        assert sd["is_key_frame"] and sd["channel"] == ch and sd["sample_token"] == first
        assert len(ds.sweeps(sd, 6)) == 3                # scene start: only 3 exist
        sweeps = ds.sweeps(ds.sample_data(third, ch), 6)
        assert len(sweeps) == 6 and sweeps[0]["is_key_frame"] and not sweeps[1]["is_key_frame"]
        assert all(x["timestamp"] > y["timestamp"] for x, y in zip(sweeps, sweeps[1:]))
        assert [s["timestamp"] for s in sweeps] == [sweeps[0]["timestamp"] - 100_000 * i for i in range(6)]
        for s in sweeps:
            np.testing.assert_array_equal(read_radar_pcd(ds.path(s), filtered=False), nusc_tiny.radar_points[s["token"]])
    lidar = ds.sample_data(second, "LIDAR_TOP")
    np.testing.assert_array_equal(read_lidar_bin(ds.path(lidar)), nusc_tiny.lidar_points[lidar["token"]])
    assert ds.path(lidar) == nusc_tiny.root / lidar["filename"]
    with pytest.raises(CRPlaceError, match="no key-frame RADAR_SIDE"):
        ds.sample_data(first, "RADAR_SIDE")


def test_transforms_match_the_generating_poses(ds, nusc_tiny):
    spec = SCENES[0]
    sample = nusc_tiny.sample_tokens["scene-0001"][1]
    for ch in RADARS:
        sd = ds.sample_data(sample, ch)
        T = ds.sensor_to_ego(sd)
        np.testing.assert_allclose(T[:3, :3], rot_z(RADAR_CALIB[ch][1]), atol=1e-12)
        np.testing.assert_allclose(T[:3, 3], RADAR_CALIB[ch][0])
        t, R = ego_at(spec, sd["timestamp"])
        G = ds.ego_to_global(sd)
        np.testing.assert_allclose(G[:3, :3], R, atol=1e-12)
        np.testing.assert_allclose(G[:3, 3], t, atol=1e-12)
        np.testing.assert_allclose(ds.ego_to_global(sd, inverse=True) @ G, np.eye(4), atol=1e-12)
    lidar = ds.sample_data(sample, "LIDAR_TOP")
    np.testing.assert_allclose(ds.sensor_to_ego(lidar)[:3, :3], rot_z(LIDAR_CALIB[1]), atol=1e-12)
    for ch in CAMERAS:
        cam = ds.sample_data(sample, ch)
        np.testing.assert_array_equal(ds.camera_intrinsic(cam), K)
        np.testing.assert_allclose(ds.sensor_to_ego(cam)[:3, :3], cam_rotation(CAM_YAW[ch]), atol=1e-12)
        # camera -> lidar through both ego poses, hand-composed
        tc, Rc = ego_at(spec, cam["timestamp"])
        tl, Rl = ego_at(spec, lidar["timestamp"])
        p_cam = np.array([0.3, -0.2, 7.0])
        p_ego_c = cam_rotation(CAM_YAW[ch]) @ p_cam + np.array([1.0, 0.0, 1.5])
        p_ego_l = Rl.T @ (Rc @ p_ego_c + tc - tl)
        p_lidar = rot_z(LIDAR_CALIB[1]).T @ (p_ego_l - np.array(LIDAR_CALIB[0]))
        T = ds.sensor_to_sensor(cam, lidar)
        np.testing.assert_allclose(T[:3, :3] @ p_cam + T[:3, 3], p_lidar, atol=1e-9)
    with pytest.raises(CRPlaceError, match="no 3x3 camera_intrinsic"):
        ds.camera_intrinsic(ds.sample_data(sample, "RADAR_FRONT"))


def test_quaternion_helpers():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        R = quat_to_rot(q)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(rot_to_quat(R), q, atol=1e-12)
    # 90 deg about z maps x to y
    np.testing.assert_allclose(quat_to_rot([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    T = transform_matrix([1, 2, 3], [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(T @ [1, 0, 0, 1], [1, 3, 3, 1], atol=1e-12)
    q = [0.9, 0.1, -0.3, 0.2]
    np.testing.assert_allclose(transform_matrix([1, 2, 3], q, inverse=True) @ transform_matrix([1, 2, 3], q), np.eye(4), atol=1e-12)


def test_image_resize_crop_and_aug_matrix(tmp_path):
    A = img_aug_matrix((900, 1600), (256, 704))
    np.testing.assert_allclose(A, [[0.48, 0, -32], [0, 0.48, -176], [0, 0, 1]])
    # a bright block in a 180x320 image lands where the matrix says at model size 64x176
    src = np.zeros((180, 320, 3), np.uint8)
    src[120:140, 200:240] = 255
    Image.fromarray(src).save(tmp_path / "c.jpg", quality=95)
    img, aug = load_camera_image(tmp_path / "c.jpg", out_hw=(64, 176))
    assert img.shape == (64, 176, 3) and img.dtype == np.uint8
    np.testing.assert_allclose(aug, [[0.6, 0, -8], [0, 0.6, -44], [0, 0, 1]])
    u0, v0, _ = aug @ [200, 120, 1]
    u1, v1, _ = aug @ [240, 140, 1]
    rows, cols = np.nonzero(img[..., 0] > 128)
    assert abs(rows.min() - v0) <= 1 and abs(rows.max() + 1 - v1) <= 1
    assert abs(cols.min() - u0) <= 1 and abs(cols.max() + 1 - u1) <= 1
    (tmp_path / "bad.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(CRPlaceError, match="bad.jpg: not a readable image"):
        load_camera_image(tmp_path / "bad.jpg")


def test_image_full_fit_keeps_the_whole_frame(tmp_path):
    """fit="full": x and y scaled apart, no crop; a block in the top rows (cut by the crop) stays
    where the matrix puts it."""
    np.testing.assert_allclose(img_aug_matrix((900, 1600), (64, 192), "full"), [[0.12, 0, 0], [0, 64 / 900, 0], [0, 0, 1]])
    src = np.zeros((180, 320, 3), np.uint8)
    src[10:50, 40:120] = 255                        # top rows: outside the bottom crop
    Image.fromarray(src).save(tmp_path / "c.jpg", quality=95)
    crop, _ = load_camera_image(tmp_path / "c.jpg", out_hw=(64, 192))
    assert crop[..., 0].max() < 128                 # the crop loses the block
    img, aug = load_camera_image(tmp_path / "c.jpg", out_hw=(64, 192), fit="full")
    assert img.shape == (64, 192, 3)
    np.testing.assert_allclose(aug @ [320, 180, 1], [192, 64, 1])   # the far corner maps to the far corner
    u0, v0, _ = aug @ [40, 10, 1]
    u1, v1, _ = aug @ [120, 50, 1]
    rows, cols = np.nonzero(img[..., 0] > 128)
    assert abs(rows.min() - v0) <= 1 and abs(rows.max() + 1 - v1) <= 1
    assert abs(cols.min() - u0) <= 1 and abs(cols.max() + 1 - u1) <= 1
    with pytest.raises(CRPlaceError, match="image fit 'pad'"):
        img_aug_matrix((900, 1600), (64, 192), "pad")


def test_camera_images_of_the_dataset_load(ds, nusc_tiny):
    cam = ds.sample_data(nusc_tiny.sample_tokens["scene-0002"][0], "CAM_BACK")
    img, aug = load_camera_image(ds.path(cam), out_hw=(32, 88))
    assert img.shape == (32, 88, 3)
    assert abs(img.astype(float).mean() - nusc_tiny.images[cam["token"]].astype(float).mean()) < 10


@pytest.fixture
def copy_root(nusc_tiny, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(nusc_tiny.root / nusc_tiny.version, dst / nusc_tiny.version)
    return dst


def edit_table(root, table, fn):
    path = root / "v1.0-mini" / f"{table}.json"
    recs = json.loads(path.read_text())
    fn(recs)
    path.write_text(json.dumps(recs))


def one_line_error(fn, match):
    with pytest.raises(CRPlaceError, match=match) as e:
        fn()
    assert "\n" not in str(e.value)


def test_bad_datasets(copy_root, tmp_path):
    one_line_error(lambda: open_dataset(tmp_path / "nowhere", "v1.0-mini"), "nowhere: dataset folder not found")
    one_line_error(lambda: open_dataset(copy_root, "v1.0-trainval"), r"v1.0-trainval: version folder not found \(versions here: v1.0-mini\)")
    (copy_root / "v1.0-mini" / "attribute.json").unlink()
    one_line_error(lambda: open_dataset(copy_root, "v1.0-mini"), r"missing table\(s\) attribute.json")
    (copy_root / "v1.0-mini" / "attribute.json").write_text("[{\"token\": ")
    one_line_error(lambda: open_dataset(copy_root, "v1.0-mini"), "attribute.json: not valid JSON")
    (copy_root / "v1.0-mini" / "attribute.json").write_text("{}")
    one_line_error(lambda: open_dataset(copy_root, "v1.0-mini"), "attribute.json: expected a JSON list")
    (copy_root / "v1.0-mini" / "attribute.json").write_text("[]")
    assert open_dataset(copy_root, "v1.0-mini").table("attribute") == []


def test_dangling_tokens_and_missing_fields(copy_root):
    def drop_first_pose(recs):
        recs.pop(0)
    edit_table(copy_root, "ego_pose", drop_first_pose)
    one_line_error(lambda: open_dataset(copy_root, "v1.0-mini"),
                   r"sample_data.json: record \w+ field 'ego_pose_token' refers to ego_pose '\w+', which is not in ego_pose.json")


def test_dangling_chain_and_missing_field(copy_root):
    edit_table(copy_root, "sample", lambda recs: recs[0].update(next="deadbeef"))
    one_line_error(lambda: open_dataset(copy_root, "v1.0-mini"), r"sample.json: record \w+ field 'next' refers to sample 'deadbeef'")
    edit_table(copy_root, "sample", lambda recs: recs[0].update(next=recs[1]["token"]) or recs[1].pop("timestamp"))
    one_line_error(lambda: open_dataset(copy_root, "v1.0-mini"), r"sample.json: record \w+ lacks field 'timestamp'")


def test_missing_data_file_and_unknown_token(copy_root, ds):
    ds2 = open_dataset(copy_root, "v1.0-mini")       # tables only: no data files copied
    sd = ds2.sample_data(ds2.scene_samples(ds2.scenes()[0])[0], "RADAR_FRONT")
    one_line_error(lambda: read_radar_pcd(ds2.path(sd)), r"RADAR_FRONT__\d+\.pcd: file not found")
    one_line_error(lambda: ds.get("sample", "0" * 32), "sample.json: no record with token")
    one_line_error(lambda: ds.get("nosuchtable", "x"), "no table named 'nosuchtable'")


def test_full_size_jpeg_decoded_in_draft_mode_keeps_geometry(tmp_path):
    """1600x900 -> 256x704 decodes at half size (JPEG draft); a block still lands where img_aug says."""
    src = np.zeros((900, 1600, 3), np.uint8)
    src[600:700, 500:900] = 255
    Image.fromarray(src).save(tmp_path / "big.jpg", quality=95)
    img, aug = load_camera_image(tmp_path / "big.jpg", out_hw=(256, 704))
    np.testing.assert_allclose(aug, img_aug_matrix((900, 1600), (256, 704)))
    u0, v0, _ = aug @ [500, 600, 1]
    u1, v1, _ = aug @ [900, 700, 1]
    rows, cols = np.nonzero(img[..., 0] > 128)
    assert abs(rows.min() - v0) <= 1 and abs(rows.max() + 1 - v1) <= 1
    assert abs(cols.min() - u0) <= 1 and abs(cols.max() + 1 - u1) <= 1


BAD_FIELDS = [  # (table, field, value, words of the error after "field 'F' is ...; expected")
    ("sample", "timestamp", "1532402927647951", "an integer"),
    ("ego_pose", "rotation", [1.0, 0.0, 0.0], "a list of 4 numbers"),
    ("ego_pose", "translation", [0.0, "x", 0.0], "a list of 3 numbers"),
    ("calibrated_sensor", "camera_intrinsic", "K", "a 3x3 list of numbers or []"),
    ("scene", "description", None, "a string"),
    ("sample_data", "filename", 7, "a non-empty UTF-8 file name"),
    ("sample_data", "filename", "samples/RADAR_FRONT/\udcff.pcd", "a non-empty UTF-8 file name"),
    ("sample_data", "is_key_frame", 1, "true or false"),
    ("sample_data", "ego_pose_token", 5, "a token"),
]


@pytest.mark.parametrize("table,field,value,what", BAD_FIELDS)
def test_field_of_the_wrong_kind_names_table_record_and_field(copy_root, table, field, value, what):
    edit_table(copy_root, table, lambda recs: recs[-1].update({field: value}))
    one_line_error(lambda: open_dataset(copy_root, "v1.0-mini"),
                   rf"{table}.json: record \w+ field '{field}' is .*; expected {re.escape(what)}")


def test_non_utf8_file_name_through_preprocess_leaves_nothing(copy_root, tmp_path):
    from click.testing import CliRunner

    from crplace_cli.cli import cli

    edit_table(copy_root, "sample_data", lambda recs: recs[0].update(filename="samples/\udcff.jpg"))
    r = CliRunner().invoke(cli, ["preprocess", str(copy_root), "--version", "v1.0-mini", "-o", str(tmp_path / "c")])
    assert r.exit_code == 1 and "sample_data.json" in r.stderr and "filename" in r.stderr, r.output
    assert not (tmp_path / "c" / "samples.h5.partial").exists() and not (tmp_path / "c" / "split.json").exists()
