"""Blender renders of tiny hand-made scenes, checked against known geometry."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("bpy")

from edgemap.geometry import invert_T, make_T, project, transform_points  # noqa: E402
from edgemap.objects import load_object  # noqa: E402
from scenegen.blender import BlenderRenderer, RenderSettings  # noqa: E402
from scenegen.dataset import check_annotation  # noqa: E402
from scenegen.labels import label_image  # noqa: E402
from scenegen.materials import sample_material  # noqa: E402
from scenegen.scene import CameraSpec, Item, Scene, intrinsics, look_at  # noqa: E402
from test_scene import make_box_table  # noqa: E402

pytestmark = pytest.mark.slow
W, H = 64, 48
LABELS = {"min_pixels": 400, "min_keypoints": 2, "depth_tolerance_m": 0.02, "depth_tolerance_px": 3, "mask_radius_px": 1}


def box_scene(folder, cam_positions, target_xy=((0.0, 0.0),)) -> Scene:
    """Floor, one light, a 1.0 x 0.6 x 0.7 m box table at the origin (one pose per frame)."""
    rng = np.random.default_rng(0)
    floor = Item("floor", "structure", {"kind": "box", "size": [20, 20, 0.1]}, sample_material(rng, "concrete"), 0,
                 [make_T(np.eye(3), [0, 0, -0.05]).tolist()])
    poses = [make_T(np.eye(3), [x, y, 0]).tolist() for x, y in target_xy]
    table = Item("target0_box", "target", {"kind": "object", "folder": str(folder)}, sample_material(rng, "wood"), 1,
                 poses)
    K = intrinsics(60.0, W, H)
    cams = [CameraSpec(f"cam{i}", "narrow", K.tolist(), W, H, look_at(np.array(p, float), np.array([0, 0, 0.35])).tolist())
            for i, p in enumerate(cam_positions)]
    light = {"kind": "area", "position": [-1.0, 0, 3.0], "size": 1.0, "color": [1, 1, 1], "power": 500.0}
    room = {"width": 20, "depth": 20, "height": 3, "block": None}
    return Scene(0, "table", len(poses), room, [floor, table], [light], cams, {"color": [1, 1, 1], "strength": 0.5})


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    folder = make_box_table(tmp_path_factory.mktemp("obj") / "box_table")
    scene = box_scene(folder, [(-3.0, 0.0, 0.35), (-2.5, 1.5, 1.8)], target_xy=((0.0, 0.0), (0.0, 0.3)))
    r = BlenderRenderer(RenderSettings(samples=1, denoiser="none", max_bounces=1))
    out = {(f, c): r.render(scene, f, c) for f in range(2) for c in range(2)}
    return scene, {str(folder): load_object(folder)}, out


def test_layers_have_documented_shapes(rendered):
    _, _, out = rendered
    o = out[0, 0]
    assert o["rgb"].shape == (H, W, 3) and o["rgb"].dtype == np.uint8
    assert o["depth"].shape == (H, W) and o["depth"].dtype == np.float32
    assert o["instance"].shape == (H, W) and o["instance"].dtype == np.int32
    assert set(np.unique(o["instance"])) <= {0, 1}
    assert o["rgb"].mean() > 5  # lit, not black


def test_depth_is_planar_distance_to_a_box_at_known_distance(rendered):
    _, _, out = rendered
    o = out[0, 0]
    face = o["instance"] == 1
    assert face.sum() > 50
    # The camera at x=-3 looks along +x at the face x=-0.5: planar depth 2.5 m on every pixel
    # of the face (Euclidean distance would grow toward the face's edges).
    assert np.allclose(o["depth"][face], 2.5, atol=2e-3)
    ys, xs = np.nonzero(face)
    uv, _ = project(o["K"], invert_T(o["T_world_cam"]), np.array([[-0.5, 0.0, 0.35]]))
    assert abs(xs.mean() - uv[0, 0]) < 0.6 and abs(ys.mean() - uv[0, 1]) < 0.6
    assert ((o["depth"] > 0) | (o["instance"] == 0)).all()


def test_keypoint_flags_follow_the_geometry(rendered):
    scene, models, out = rendered
    anns = label_image(scene, 0, 0, out[0, 0], models, LABELS)
    assert len(anns) == 1
    a = anns[0]
    kps = np.asarray(a["keypoints"]).reshape(-1, 3)
    kp3 = np.asarray(a["keypoints_3d"]).reshape(-1, 3)
    world = transform_points(out[0, 0]["T_world_cam"], kp3)
    # Corners on the face toward the camera are seen; the far ones hide behind the box.
    near = np.isclose(world[:, 0], -0.5)
    assert (kps[near, 2] == 2).all() and (kps[~near, 2] == 1).all()
    # Labels follow the symmetry rule: the labelled front (+x) points at the camera.
    assert a["symmetry_index"] == 1 and near[:2].all()
    img = {"K": out[0, 0]["K"].tolist(), "width": W, "height": H}
    assert check_annotation(a, img, out[0, 0]["instance"], out[0, 0]["depth"], next(iter(models.values())), LABELS) == []


def test_objects_move_between_frames_and_views_differ(rendered):
    scene, models, out = rendered
    m0, m1 = out[0, 0]["instance"] == 1, out[1, 0]["instance"] == 1
    assert np.nonzero(m1)[1].mean() < np.nonzero(m0)[1].mean()  # moved to +y: left in this view
    top = label_image(scene, 0, 1, out[0, 1], models, LABELS)[0]
    v = np.asarray(top["keypoints"]).reshape(-1, 3)[:, 2]
    assert (v[:4] == 2).sum() >= 3  # seen from above, most of the top corners are visible


def test_a_gpu_device_cycles_cannot_find_is_a_clear_error():
    import shutil

    if shutil.which("nvidia-smi"):
        pytest.skip("this machine may have the GPU")
    from scenegen.blender import _compute_device

    assert _compute_device("cpu") == "CPU"
    with pytest.raises(RuntimeError, match="render.device: OPTIX: Cycles finds no OPTIX device"):
        _compute_device("OPTIX")
    with pytest.raises(ValueError, match="render.device: 'METAL' is not CPU, CUDA or OPTIX"):
        _compute_device("metal")
