"""Scene sampling and labelling rules, without Blender."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml

from edgemap.geometry import invert_T, make_T, project, transform_points
from edgemap.objects import load_object
from sample_paths import SAMPLE_CHAIR
from scenegen import people
from scenegen.labels import labelled_pose, visibility
from scenegen.scene import Floor, Scene, intrinsics, look_at, sample_scene

REPO = Path(__file__).resolve().parent.parent


def scene_cfg() -> dict:
    return yaml.safe_load((REPO / "configs" / "dataset.yaml").read_text())["scene"]


def make_box_table(folder: Path, size=(1.0, 0.6, 0.7), symmetry="yaw2") -> Path:
    """A table-class object folder made of one box: keypoints on its top and bottom corners."""
    folder.mkdir(parents=True, exist_ok=True)
    sx, sy, sz = (s / 2 for s in size)
    box = trimesh.creation.box(extents=size)
    box.apply_translation([0, 0, sz])
    box.export(folder / "mesh.ply")
    quad = [(sx, sy), (sx, -sy), (-sx, -sy), (-sx, sy)]
    kps = [[x, y, 2 * sz] for x, y in quad] + [[x, y, 0.0] for x, y in quad]
    (folder / "object.json").write_text(json.dumps({
        "name": folder.name, "class": "table", "mesh": "mesh.ply", "up": [0, 0, 1], "keypoints": kps,
        "symmetry": symmetry, "source": "test box"}))
    return folder


def test_scene_is_deterministic_and_json_round_trips():
    cfg = scene_cfg()
    pool = [load_object(SAMPLE_CHAIR)]
    a = sample_scene(np.random.default_rng(7), cfg, pool, seed=7)
    b = sample_scene(np.random.default_rng(7), cfg, pool, seed=7)
    assert json.dumps(a.to_dict()) == json.dumps(b.to_dict())
    c = Scene.from_dict(json.loads(json.dumps(a.to_dict())))
    assert c.to_dict() == a.to_dict()
    assert 3 <= len(a.targets()) <= 6
    d = sample_scene(np.random.default_rng(8), cfg, pool, seed=8)
    assert json.dumps(d.to_dict()) != json.dumps(a.to_dict())


@pytest.mark.parametrize("seed", range(6))
def test_targets_stay_on_the_floor_apart_and_inside(seed):
    cfg = scene_cfg()
    model = load_object(SAMPLE_CHAIR)
    scene = sample_scene(np.random.default_rng(seed), cfg, [model], seed=seed)
    F = scene.num_frames
    floor = Floor(scene.room, F)
    for f in range(F):
        hulls = []
        for t in scene.targets():
            v = transform_points(t.pose(f), model.mesh.vertices)
            assert abs(v[:, 2].min()) < 1e-6  # resting on the floor
            assert floor.inside(v[:, :2], -0.02)  # inside the walls
            hulls.append(v[:, :2])
        # Footprints do not overlap: separated along some axis (boxes of vertex extents
        # would be too strict for rotated chairs, so test the circle rule used to place them).
        for i in range(len(hulls)):
            for j in range(i + 1, len(hulls)):
                ci, cj = hulls[i].mean(0), hulls[j].mean(0)
                ri = np.linalg.norm(hulls[i] - (hulls[i].min(0) + hulls[i].max(0)) / 2, axis=1).max()
                rj = np.linalg.norm(hulls[j] - (hulls[j].min(0) + hulls[j].max(0)) / 2, axis=1).max()
                assert np.linalg.norm(ci - cj) > 0.5 * (ri + rj)


def test_mounted_cameras_look_down_within_range():
    cfg = scene_cfg()
    pool = [load_object(SAMPLE_CHAIR)]
    for seed in range(5):
        scene = sample_scene(np.random.default_rng(seed), cfg, pool, seed=seed)
        for cam in scene.cameras[: cfg["cameras"]["mounted"]]:
            T = cam.T_np
            z = T[:3, 2]
            pitch = np.degrees(np.arcsin(-z[2]))
            assert 19.9 <= pitch <= 45.1
            assert 1.8 <= T[2, 3] <= 2.8
            assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-6)
            assert T[:3, 0][2] == pytest.approx(0, abs=1e-6)  # no roll: x axis level


def test_look_at_and_intrinsics_project_the_target_to_the_centre():
    K = intrinsics(90.0, 640, 480)
    assert K[0, 0] == pytest.approx(320.0)
    T = look_at(np.array([0.0, 0, 2.0]), np.array([3.0, 1.0, 0.5]))
    uv, z = project(K, invert_T(T), np.array([[3.0, 1.0, 0.5]]))
    assert uv[0] == pytest.approx([319.5, 239.5])
    assert z[0] > 0


@pytest.mark.parametrize("pose", people.POSES)
def test_people_parts_are_above_the_floor(pose):
    p = people.sample_person(np.random.default_rng(1))
    parts = people.parts(p, pose, 0.7)
    assert {"head", "torso", "thigh0", "forearm1"} <= {q["name"] for q in parts}
    head = next(q for q in parts if q["name"] == "head")["T"][2, 3]
    assert head > (0.9 if pose == "sit" else 1.3)
    for q in parts:
        assert q["T"][2, 3] > 0.0


def test_symmetric_table_label_faces_the_camera(tmp_path):
    model = load_object(make_box_table(tmp_path / "box_table"))
    T = make_T(np.eye(3), [2.0, 0.0, 0.0])
    behind = np.array([-5.0, 0.0, 2.0])  # camera on the object's -x side
    T_lab, kp, k = labelled_pose(model, T, behind)
    assert k == 1
    # The labelled frame's +x points at the camera, and its keypoints are the model's own
    # keypoints posed by the labelled pose (yaw permutation matches the symmetry).
    assert (T_lab[:3, 0] @ (behind - T[:3, 3])) > 0
    assert np.allclose(transform_points(T_lab, model.keypoints), kp, atol=1e-9)
    front = np.array([5.0, 0.0, 2.0])
    _, kp0, k0 = labelled_pose(model, T, front)
    assert k0 == 0 and np.allclose(kp0, transform_points(T, model.keypoints))


def test_square_table_yaw4_relabelling(tmp_path):
    model = load_object(make_box_table(tmp_path / "square", size=(0.8, 0.8, 0.7), symmetry="yaw4"))
    T = make_T(np.eye(3), [0.0, 0.0, 0.0])
    for cam, want in (([5, 0, 2], 0), ([0, 5, 2], 1), ([-5, 0, 2], 2), ([0, -5, 2], 3)):
        T_lab, kp, k = labelled_pose(model, T, np.array(cam, float))
        assert k == want
        assert np.allclose(transform_points(T_lab, model.keypoints), kp, atol=1e-9)


def test_visibility_flags_follow_depth_and_mask():
    depth = np.full((10, 10), 3.0, np.float32)
    inst = np.zeros((10, 10), np.int32)
    inst[2:6, 2:6] = 5
    depth[2:6, 2:6] = 2.0
    uv = np.array([[3.0, 3.0], [3.0, 3.0], [8.0, 8.0], [20.0, 3.0], [3.0, 3.0]])
    z = np.array([2.0, 2.5, 3.0, 2.0, -1.0])
    v = visibility(uv, z, depth, inst, 5, 0.03, 0)
    # on its own surface: 2; behind its own surface: 1; another id at the pixel: 1;
    # outside the image: 0; behind the camera: 0
    assert v.tolist() == [2, 1, 1, 0, 0]


def test_large_tables_are_tipped_as_often_as_configured(tmp_path):
    """Tipping is drawn once per item: drawn on every placement try, the still (tipped) tables
    fitted where moving ones did not, and 25-30 % of the generated tables lay on their side
    with tip_prob 0.08."""
    cfg = scene_cfg()
    model = load_object(make_box_table(tmp_path / "bigtable", size=(1.6, 0.9, 0.75)))
    tipped = total = 0
    for seed in range(80):
        scene = sample_scene(np.random.default_rng(seed), cfg, [model], seed=seed)
        for t in scene.targets():
            up = np.asarray(t.pose(0), float).reshape(4, 4)[:3, :3] @ model.up
            tipped += int(up[2] < 0.5)
            total += 1
    assert total > 150
    assert tipped / total < 0.08 + 0.06, (tipped, total)


def test_windows_carry_the_wall_id_not_a_target_id():
    """Windows are wall in the instance masks (edgemap.masks); an id in the targets' range
    would put the window into a target's ground-truth mask."""
    from edgemap import masks
    from scenegen.scene import room_items

    room = {"width": 5.0, "depth": 4.0, "height": 3.0, "wall": {"kind": "plaster"}, "floor": {"kind": "wood"},
            "ceiling": {"kind": "plaster"}}
    windows = [it for seed in range(20)
               for it in room_items(np.random.default_rng(seed), room, {"window_prob": 1.0}) if it.role == "window"]
    assert windows
    assert {it.instance_id for it in windows} == {masks.WALL}
