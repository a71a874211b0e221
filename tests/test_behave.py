"""BEHAVE layout: reading the independent fixture, the restricted unpickler, the writer's round trip."""
from __future__ import annotations

import json
import os
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

import behave_loader_files
from edgemap import behave, geometry
from edgemap.config import REPO_ROOT
from edgemap.objects import load_object
from runtime.sources import BehaveSource
from sample_paths import BEHAVE_SAMPLE as FIXTURE, BEHAVE_SEQ as SEQ


def test_fixture_reads():
    seq = behave.load_sequence(SEQ)
    assert sorted(seq.cameras) == [0, 1, 2, 3]
    assert [f.name for f in seq.frames] == ["t0001.000", "t0002.000", "t0003.000"]
    cam = seq.cameras[1]
    assert (cam.width, cam.height) == (640, 480) and cam.pointcloud_table.shape == (480, 640, 2)
    assert np.allclose(cam.T_world_cam, np.eye(4), atol=1e-9)  # world = camera 1's colour frame
    assert seq.floor_world is None and seq.object_name == "samplechair"
    fp = seq.frames[0]
    assert fp.object_mask[0].name == "k0.obj_rend_mask.png" and fp.person_mask[0] is not None
    assert fp.fit is not None and fp.fit.parent.parent.name == "samplechair"
    depth = behave.load_depth(fp.depth[0])
    assert depth.dtype == np.float32 and depth.max() < 10 and (depth == 0).any()


def test_fixture_fit_matches_ground_truth():
    gt = json.loads((FIXTURE / "ground_truth.json").read_text())["frames"]
    model = load_object(FIXTURE / "object" / "samplechair")
    src = BehaveSource(SEQ, 2, [model])
    for frame, g in zip(src, gt):
        assert frame.name == g["frame"]
        T = frame.gt_objects[0].T_world_object
        assert np.allclose(T, np.array(g["T_world_object"]).reshape(4, 4), atol=1e-6)
        kp = frame.gt_objects[0].keypoints_2d
        assert kp.shape == (6, 3) and set(np.unique(kp[:, 2])) <= {0.0, 2.0}
    # the table's rays equal the pinhole model here (no distortion in the fixture)
    table = src.camera.pointcloud_table
    assert np.allclose(table, behave.pointcloud_table_from_K(src.camera.K, 640, 480), atol=1e-5)


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_restricted_unpickler_refuses_code(tmp_path):
    p = tmp_path / "x_fit.pkl"
    p.write_bytes(pickle.dumps({"angle": _Evil(), "trans": np.zeros(3)}))
    with pytest.raises(behave.BehaveError, match="not allowed"):
        behave.load_fit_pkl(p)
    behave.save_fit_pkl(p, [0.1, 0.2, 0.3], [1, 2, 3])
    angle, trans = behave.load_fit_pkl(p)
    assert np.allclose(angle, [0.1, 0.2, 0.3]) and np.allclose(trans, [1, 2, 3])


@pytest.mark.parametrize("protocol", range(pickle.HIGHEST_PROTOCOL + 1))
def test_data_only_fit_pickles_load_with_every_protocol(tmp_path, protocol):
    """Real-world fit pickles: plain numpy arrays (float64 and float32, C and Fortran order)
    load whatever protocol wrote them; the same with a code-carrying object is refused."""
    p = tmp_path / "x_fit.pkl"
    angle, trans = np.asfortranarray(np.array([[0.1, 0.2, 0.3]])), np.array([1, 2, 3], np.float32)
    p.write_bytes(pickle.dumps({"angle": angle, "trans": trans}, protocol=protocol))
    a, t = behave.load_fit_pkl(p)
    assert np.allclose(a, [0.1, 0.2, 0.3]) and np.allclose(t, [1, 2, 3])
    p.write_bytes(pickle.dumps({"angle": _Evil(), "trans": trans}, protocol=protocol))
    with pytest.raises(behave.BehaveError, match="not allowed"):
        behave.load_fit_pkl(p)


def _write_recording(root: Path, rng: np.random.Generator):
    K = np.array([[300.0, 0, 79.5], [0, 300.0, 59.5], [0, 0, 1]])
    cams = [behave.Camera(k, K, geometry.make_T(geometry.rotation_about_axis([0, 1, 0], 0.3 * k)[:3, :3], [k, 0, 0]),
                          160, 120, np.zeros(8), behave.pointcloud_table_from_K(K, 160, 120)) for k in range(2)]
    behave.save_calibration(root, "Date09", cams)
    behave.save_floor(root, "Date09", np.array([0, -2.0, 0, 2.0]))
    seq = root / "sequences" / "Date09_Sub01_boxchair"
    behave.save_info(seq, "Date09", "boxchair", [0, 1])
    behave.save_objects(seq, [{"name": "boxchair", "class": "chair", "folder": "../../objects/boxchair"},
                              {"name": "boxtable", "class": "table", "folder": "../../objects/boxtable"}])
    data = {}
    for stamp in (2.0, 1.0):  # written out of order: the reader sorts by time
        for k in range(2):
            yy, xx = np.mgrid[0:120, 0:160]
            color = np.dstack([xx, yy, xx + yy + rng.integers(0, 50)]).astype(np.uint8)  # smooth: JPEG keeps it
            depth = np.round(rng.uniform(0.5, 4.0, (120, 160)), 3).astype(np.float32)
            depth[:10] = 0
            inst = np.zeros((120, 160), np.uint16)
            inst[20:50, 30:60], inst[60:90, 90:140] = 1, 2
            behave.save_frame(seq, stamp, k, color, depth, inst > 0, inst == 2, inst)
            data[stamp, k] = (color, depth, inst)
        T = geometry.make_T(geometry.rotation_about_axis([0, 0, 1], stamp)[:3, :3], [stamp, 0.5, 3])
        behave.save_fit_pkl(seq / behave.frame_name(stamp) / "boxchair" / "fit01" / "boxchair_fit.pkl",
                            *behave.T_world_mesh_to_fit(T, np.zeros(3)))
        behave.save_objects_gt(seq, stamp, [
            {"name": "boxchair", "class": "chair", "instance_id": 1, "T_world_object": T,
             "keypoints_2d": {0: np.arange(18.0).reshape(6, 3), 1: np.ones((6, 3))}},
            {"name": "boxtable", "class": "table", "instance_id": 2, "T_world_object": np.eye(4)}])
        data[stamp, "T"] = T
    return seq, cams, data


def test_writer_round_trip(tmp_path):
    seq_dir, cams, data = _write_recording(tmp_path, np.random.default_rng(3))
    seq = behave.load_sequence(seq_dir)
    assert [f.name for f in seq.frames] == ["t0001.000", "t0002.000"]
    assert [o["name"] for o in seq.objects] == ["boxchair", "boxtable"]
    assert np.allclose(seq.floor_world, [0, -1, 0, 1])
    for cam in cams:
        got = seq.cameras[cam.sensor_id]
        assert np.allclose(got.K, cam.K) and np.allclose(got.T_world_cam, cam.T_world_cam)
        assert np.allclose(got.pointcloud_table, cam.pointcloud_table)
    for k in range(2):
        for frame in BehaveSource(seq_dir, k):
            color, depth, inst = data[frame.stamp, k]
            assert np.abs(frame.color.astype(int) - color).mean() < 3  # JPEG
            assert np.allclose(frame.depth_m, depth, atol=5e-4)
            assert np.array_equal(frame.instance_mask, inst)
            assert np.array_equal(frame.object_mask, inst > 0) and np.array_equal(frame.person_mask, inst == 2)
            assert np.allclose(frame.floor_world, [0, -1, 0, 1])
            chair, table = frame.gt_objects
            assert chair.name == "boxchair" and table.instance_id == 2 and table.keypoints_2d is None
            assert np.allclose(chair.T_world_object, data[frame.stamp, "T"])
            assert np.allclose(chair.keypoints_2d, np.arange(18.0).reshape(6, 3) if k == 0 else 1)
    fit = seq.frames[1].fit
    T = behave.fit_to_T_world_mesh(*behave.load_fit_pkl(fit), np.zeros(3))
    assert np.allclose(T, data[2.0, "T"])


def test_fit_centring_convention():
    # BEHAVE poses the template after subtracting its mean vertex.
    c = np.array([0.1, 0.4, -0.2])
    angle, trans = np.array([0.2, -0.5, 1.0]), np.array([1.0, 2.0, 3.0])
    T = behave.fit_to_T_world_mesh(angle, trans, c)
    v = np.array([[0.3, 0.1, 0.0], [0.0, 0.9, 0.2]])
    from scipy.spatial.transform import Rotation
    expect = (v - c) @ Rotation.from_rotvec(angle).as_matrix().T + trans
    assert np.allclose(geometry.transform_points(T, v), expect)
    a2, t2 = behave.T_world_mesh_to_fit(T, c)
    assert np.allclose(a2, angle) and np.allclose(t2, trans)


def test_bad_files_name_file_and_field(tmp_path):
    seq_dir, _, _ = _write_recording(tmp_path, np.random.default_rng(0))
    calib = tmp_path / "calibs" / "intrinsics" / "1" / "calibration.json"
    good = json.loads(calib.read_text())
    bad = json.loads(calib.read_text())
    del bad["color"]["fx"]
    calib.write_text(json.dumps(bad))
    with pytest.raises(behave.BehaveError, match=r"calibration.json: field 'color.fx'"):
        behave.load_sequence(seq_dir)
    calib.write_text(json.dumps(good))
    config = tmp_path / "calibs" / "Date09" / "config" / "0" / "config.json"
    config.write_text(json.dumps({"rotation": [1, 0, 0, 0, 2, 0, 0, 0, 1], "translation": [0, 0, 0]}))
    with pytest.raises(behave.BehaveError, match=r"config.json: field 'rotation'"):
        behave.load_sequence(seq_dir)
    config.write_text(json.dumps({"rotation": [1, 0, 0, 0, 1, 0, 0, 0, 1]}))
    with pytest.raises(behave.BehaveError, match=r"config.json: field 'translation'"):
        behave.load_sequence(seq_dir)
    info = seq_dir / "info.json"
    info.write_text(json.dumps({"config": "../../calibs/Date09/config", "intrinsic": "../../calibs/intrinsics",
                                "cat": "boxchair", "kinects": "all"}))
    with pytest.raises(behave.BehaveError, match=r"info.json: field 'kinects'"):
        behave.load_sequence(seq_dir)
    info.write_text("{not json")
    with pytest.raises(behave.BehaveError, match=r"info.json: field '-': not valid JSON"):
        behave.load_sequence(seq_dir)


def test_fixture_category_folder_and_jpg_masks(tmp_path):
    """A frame's object folder may be the category, masks may be JPEG named obj_mask."""
    root = tmp_path / "behave"
    shutil.copytree(FIXTURE / "calibs", root / "calibs")
    seq = root / "sequences" / "Date05_Sub02_chairwood_hand"
    src = SEQ / "t0001.000"
    dst = seq / "t0001.000"
    dst.mkdir(parents=True)
    info = json.loads((SEQ / "info.json").read_text())
    info["cat"] = "chairwood"
    (seq / "info.json").write_text(json.dumps(info))
    import cv2
    for k in range(4):
        shutil.copy(src / f"k{k}.color.jpg", dst / f"k{k}.color.jpg")
        shutil.copy(src / f"k{k}.depth.png", dst / f"k{k}.depth.png")
        cv2.imwrite(str(dst / f"k{k}.obj_mask.jpg"), cv2.imread(str(src / f"k{k}.obj_rend_mask.png")))
    (dst / "chair" / "fit01").mkdir(parents=True)
    shutil.copy(src / "samplechair" / "fit01" / "samplechair_fit.pkl", dst / "chair" / "fit01" / "chair_fit.pkl")
    s = behave.load_sequence(seq)
    fp = s.frames[0]
    assert fp.fit.name == "chair_fit.pkl" and fp.object_mask[2].name == "k2.obj_mask.jpg"
    assert behave.load_mask(fp.object_mask[2]).sum() > 1000


@pytest.mark.parametrize("name, category", [("chairarmchair9000", "chair"), ("chairwood", "chair"),
                                            ("yogaball", "sports ball"), ("tabletapered9000", "tabletapered9000")])
def test_fit_in_the_category_folder_alone_is_found(tmp_path, name, category):
    """BEHAVE's tools keep a chair's fit under chair/fit01/: the reader finds it there for any
    chair name, and under the name itself for other objects (BEHAVE's rule)."""
    assert behave.fit_category(name) == category
    frame = tmp_path / "t0001.000"
    behave.save_fit_pkl(frame / category / "fit01" / f"{category}_fit.pkl", [0, 0, 0.5], [1, 2, 0])
    assert behave._find_fit(frame, name) == frame / category / "fit01" / f"{category}_fit.pkl"


def test_committed_demo_has_every_file_the_official_behave_loader_reads():
    seq = REPO_ROOT / "assets" / "recordings" / "demo" / "sequences" / "Date01_Sub01_chairarmchair9000_two"
    assert behave_loader_files.check_sequence(seq) == 5
