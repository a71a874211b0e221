"""evaluation.staticmap's label figures: the map's labels against the static scene's mask ids
of a recording written here (a floor, a wall and a cabinet ray-cast, the masks
carrying the generator's static ids), and the report's rows of them."""
import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from edgemap import behave, masks
from edgemap.geometry import invert_T, make_T
from evaluation.report import static_label_rows, static_map_rows
from evaluation.staticmap import majority_voxels
from runtime.backend.staticmap import write_map
from runtime.transport import STATIC_LABELS

W, H = 160, 120
K = np.array([[90.0, 0, 79.5], [0, 90.0, 59.5], [0, 0, 1]])
VOXEL = 0.05


def _scene():
    """(mesh, mask id, map label) of the floor (z = 0), a wall (x = -2) and a cabinet."""
    floor = trimesh.creation.box(extents=(6.0, 6.0, 0.1))
    floor.apply_translation([0, 0, -0.05])
    wall = trimesh.creation.box(extents=(0.1, 6.0, 2.5))
    wall.apply_translation([-2.05, 0, 1.25])
    cabinet = trimesh.creation.box(extents=(0.6, 0.8, 1.0))
    cabinet.apply_translation([-0.5, 0.6, 0.5])
    return [(floor, masks.FLOOR, "floor"), (wall, masks.WALL, "wall"), (cabinet, masks.furniture_id(0), "other")]


def _cameras():
    cams = []
    for k, (x, y) in enumerate([(2.5, 1.5), (2.5, -1.5)]):
        c = np.array([x, y, 2.2])
        z = np.array([-1.0, 0.0, 0.6]) - c
        z /= np.linalg.norm(z)
        xa = np.cross(z, [0, 0, 1.0])
        xa /= np.linalg.norm(xa)
        cams.append(behave.Camera(k, K, make_T(np.stack([xa, np.cross(z, xa), z], 1), c), W, H, np.zeros(8),
                                  behave.pointcloud_table_from_K(K, W, H)))
    return cams


def _render(scene, cam):
    """Planar depth and the mask id of the mesh each pixel sees (0: none), ray-cast with
    trimesh's own intersector (as tests/edge_helpers.render)."""
    owner = np.concatenate([np.full(len(m.faces), mid) for m, mid, _ in scene])
    merged = trimesh.util.concatenate([m for m, _, _ in scene])
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1).reshape(-1, 3)
    R, c = cam.T_world_cam[:3, :3], cam.T_world_cam[:3, 3]
    locs, ray, tri = trimesh.ray.ray_triangle.RayMeshIntersector(merged).intersects_location(
        np.repeat(c[None], len(rays_c), 0), rays_c @ R.T, multiple_hits=False)
    depth, inst = np.zeros(W * H, np.float32), np.zeros(W * H, np.uint16)
    depth[ray] = (locs - c) @ R[:, 2]
    inst[ray] = owner[tri]
    return depth.reshape(H, W), inst.reshape(H, W)


def _recording(root, static_labels=True):
    scene, cams = _scene(), _cameras()
    behave.save_calibration(root, "Date09", cams)
    behave.save_floor(root, "Date09", np.array([0, 0, 1.0, 0]))
    seq = root / "sequences" / "Date09_Sub01_room"
    behave.save_info(seq, "Date09", "room", [c.sensor_id for c in cams])
    behave.save_objects(seq, [])
    for stamp in (1.0, 2.0):
        for cam in cams:
            depth, inst = _render(scene, cam)
            behave.save_frame(seq, stamp, cam.sensor_id, np.zeros((H, W, 3), np.uint8), depth, instance_mask=inst)
        behave.save_objects_gt(seq, stamp, [], static_labels=static_labels)
    return seq, scene


def _map(path, scene, labels_of):
    """MAP.ply of the meshes' surfaces, voxelised, each mesh's voxels with labels_of[map label]."""
    centres, labels = [], []
    for mesh, _, name in scene:
        pts, _ = trimesh.sample.sample_surface(mesh, 200000, seed=1)  # not _even: its remove_close crashed in the full suite
        idx = np.unique(np.round(pts / VOXEL).astype(np.int64), axis=0)
        centres.append(idx * VOXEL)
        labels.append(np.full(len(idx), STATIC_LABELS.index(labels_of[name]), np.uint8))
    write_map(path, np.concatenate(centres), np.concatenate(labels), VOXEL)
    return path


def evaluate(map_path, seq, objects):
    """The figures of `python -m evaluation.staticmap`, the command a user runs (its own process:
    in the suite's process, after the torch trainings of other tests, scipy's KD-tree crashed)."""
    out = map_path.with_suffix(".figures.json")
    from sample_paths import SAMPLE_CHAIR  # an object the room does not hold: the command needs one

    cmd = [sys.executable, "-m", "evaluation.staticmap", "--map", str(map_path), "--source", str(seq), "--out", str(out)]
    for o in objects or [SAMPLE_CHAIR]:
        cmd += ["--object", str(o)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    return json.loads(out.read_text())


def test_majority_voxel_class():
    keys = np.array([[0, 0, 0]] * 3 + [[1, 0, 0]] * 4 + [[2, 0, 0]])
    idx, cls = majority_voxels(keys, np.array([1, 1, 0, 2, 3, 3, 2, 0]), min_points=2)
    assert idx.tolist() == [[0, 0, 0], [1, 0, 0]] and cls.tolist() == [1, 2]  # a tie takes the lower class


def test_the_maps_labels_are_scored_per_class_against_the_masks(tmp_path):
    seq, scene = _recording(tmp_path / "rec")
    right = evaluate(_map(tmp_path / "right.ply", scene, {"floor": "floor", "wall": "wall", "other": "other"}), seq, [])
    assert right["label_accuracy"] > 0.97 and right["labelled_gt_voxels"] > 500
    for cls in ("floor", "wall", "furniture"):
        c = right["class_figures"][cls]
        assert c["gt_voxels"] > 30 and c["precision"] > 0.9 and c["recall"] > 0.9 and c["coverage"] > 0.9, (cls, c)
    assert right["class_figures"]["furniture"]["map_label"] == "other"
    assert right["class_figures"]["ceiling"]["gt_voxels"] == 0  # the cameras see no ceiling
    # The cabinet labelled wall: furniture loses its recall, wall its precision, floor keeps both.
    wrong = evaluate(_map(tmp_path / "wrong.ply", scene, {"floor": "floor", "wall": "wall", "other": "wall"}), seq, [])
    f = wrong["class_figures"]
    assert f["furniture"]["recall"] < 0.1 and f["furniture"]["coverage"] > 0.9
    assert f["wall"]["precision"] < right["class_figures"]["wall"]["precision"] - 0.05 and f["wall"]["recall"] > 0.9
    assert f["floor"] == right["class_figures"]["floor"] and f["furniture"]["precision"] is None  # nothing labelled other
    conf = wrong["label_confusion"]["furniture"]
    assert max(conf, key=conf.get) == "wall" and wrong["label_accuracy"] < right["label_accuracy"]
    # The report: the label column of the static-map table and one row per class seen.
    results = {"static_map": {"room|gt-masks": wrong}}
    assert static_map_rows(results)[0][9] == f"{wrong['label_accuracy']:.3f}"
    rows = {r[2]: r for r in static_label_rows(results)}
    assert set(rows) == {"floor", "wall", "furniture"} and rows["furniture"][3] == "other"
    assert rows["furniture"][-1].startswith("wall ")


def test_no_label_figures_without_static_labels(tmp_path):
    seq, scene = _recording(tmp_path / "rec", static_labels=False)
    figures = evaluate(_map(tmp_path / "m.ply", scene, {"floor": "floor", "wall": "wall", "other": "other"}), seq, [])
    assert "class_figures" not in figures and figures["recall"] > 0.9
    assert static_label_rows({"static_map": {"room|x": figures}}) == []
    assert static_map_rows({"static_map": {"room|x": figures}})[0][9] == "n/a"
