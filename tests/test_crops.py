"""The crop mode: zoomed views of the scene cameras (scenegen/crops.py), their renders and the
dataset they make, against whole frames of the same scenes."""
from __future__ import annotations

import json

import numpy as np
import pytest

from edgemap.geometry import invert_T, make_T, project
from scenegen import coco
from scenegen.crops import capped, crop_views, region, zoom_intrinsics
from scenegen.scene import intrinsics, look_at
from test_scene import make_box_table

CROPS = {"width": 48, "height": 64, "margin": 1.3, "min_frame_px": 4}


def test_zoomed_intrinsics_show_the_region_on_the_crop():
    K = intrinsics(70.0, 160, 120)
    reg = np.array([40.0, 20.0, 70.0, 60.0])
    Kz = zoom_intrinsics(K, reg, 48, 64)
    s = 48 / 30
    pts = np.array([[0.1, -0.2, 2.0], [-0.3, 0.05, 3.5]])
    uv, _ = project(K, np.eye(4), pts)
    uvz, _ = project(Kz, np.eye(4), pts)
    assert np.allclose(uvz, (uv + 0.5 - reg[:2]) * s - 0.5)
    # The region's outer pixel edges land on the crop's: -0.5 and W - 0.5.
    assert np.allclose((reg[2:] - reg[:2]) * s, [48, 64])


def test_region_takes_the_crop_aspect_and_the_margin():
    r = region(np.array([10.0, 10.0, 30.0, 20.0]), 48, 64, 1.5)
    w, h = r[2] - r[0], r[3] - r[1]
    assert np.isclose(w / h, 48 / 64) and np.isclose(w, 30.0)
    assert np.allclose((r[:2] + r[2:]) / 2, [20.0, 15.0])


@pytest.fixture(scope="module")
def box_world(tmp_path_factory):
    from edgemap.objects import load_object
    from test_render import box_scene

    folder = make_box_table(tmp_path_factory.mktemp("obj") / "box_table")
    scene = box_scene(folder, [(-3.0, 0.8, 0.9), (3.0, 0.0, 0.9)])
    return scene, {str(folder): load_object(folder)}


def test_views_only_for_objects_the_camera_sees(box_world):
    scene, models = box_world
    (view,) = crop_views(scene, 0, 0, models, CROPS)
    assert view["instance_id"] == 1 and (view["width"], view["height"]) == (48, 64)
    # A camera looking away from the table gets no view.
    cam = scene.cameras[1]
    away = look_at(np.array([3.0, 0.0, 0.9]), np.array([6.0, 0.0, 0.9]))
    scene.cameras[1] = type(cam)(cam.name, cam.sensor, cam.K, cam.width, cam.height, away.tolist())
    try:
        assert crop_views(scene, 0, 1, models, CROPS) == []
    finally:
        scene.cameras[1] = cam


@pytest.mark.slow
def test_a_view_renders_the_same_rays_as_the_whole_frame(box_world):
    pytest.importorskip("bpy")
    from scenegen.blender import BlenderRenderer, RenderSettings

    scene, models = box_world
    r = BlenderRenderer(RenderSettings(samples=1, denoiser="none", max_bounces=1, persistent_data=True))
    full = r.render(scene, 0, 0)
    (view,) = crop_views(scene, 0, 0, models, CROPS)
    crop = r.render_view(scene, 0, 0, view["K"], view["width"], view["height"])
    assert crop["rgb"].shape == (64, 48, 3) and np.allclose(crop["T_world_cam"], full["T_world_cam"])
    m, mc = full["instance"] == 1, crop["instance"] == 1
    x0, y0, w, _ = view["frame_box"]
    s = w / 48
    ys, xs = np.nonzero(m)
    ysc, xsc = np.nonzero(mc)
    # The table's mask in the crop, mapped back into the frame, sits where the frame has it
    # and covers the same area; planar depth is the same, since the camera did not move.
    assert abs(x0 + (xsc.mean() + 0.5) * s - 0.5 - xs.mean()) < 0.5
    assert abs(y0 + (ysc.mean() + 0.5) * s - 0.5 - ys.mean()) < 0.5
    assert abs(mc.sum() * s * s / m.sum() - 1) < 0.1
    assert abs(np.median(crop["depth"][mc]) - np.median(full["depth"][m])) < 0.02
    # Another whole frame after the view is unchanged (the view camera leaves the scene as it was).
    assert (r.render(scene, 0, 0)["instance"] == full["instance"]).all()


TINY = ["--set", "render.samples=1", "--set", "render.denoiser=none", "--set", "render.max_bounces=1",
        "--set", "scene.frames=2", "--set", "scene.cameras.mounted=1", "--set", "scene.cameras.free=0",
        "--set", "scene.people=[1,1]"]
CROP_MODE = ["--set", "render.mode=crops", "--set", "scene.width=160", "--set", "scene.height=120",
             "--set", "crops.width=48", "--set", "crops.height=64", "--set", "labels.min_pixels=300"]
FRAME_MODE = ["--set", "scene.width=48", "--set", "scene.height=36", "--set", "labels.min_pixels=300"]


@pytest.mark.slow
def test_crop_mode_writes_the_whole_frame_format(tmp_path):
    pytest.importorskip("bpy")
    from scenegen.dataset import main

    crops, frames = tmp_path / "crops", tmp_path / "frames"
    for out, mode, size in ((crops, CROP_MODE, "4"), (frames, FRAME_MODE, "2")):
        assert main(["render", "--class", "chair", "--size", size, "--split", "train", "--out", str(out), "--merge",
                     *TINY, *mode]) == 0
    # validate: keypoints_3d project with each image's own K onto the 2D keypoints, every
    # v=2 keypoint lies on its object's mask at the rendered depth, boxes in the image.
    assert main(["validate", "--class", "chair", "--out", str(crops), "--overlays", "0", *TINY, *CROP_MODE]) == 0
    doc = json.loads(coco.annotations_path(crops, "train").read_text())
    ref = json.loads(coco.annotations_path(frames, "train").read_text())
    assert doc["categories"] == ref["categories"] and doc["info"]["format_version"] == ref["info"]["format_version"]
    assert doc["images"] and doc["annotations"]
    assert {k for i in doc["images"] for k in i} == {k for i in ref["images"] for k in i} | {"crop"}
    assert {k for a in doc["annotations"] for k in a} == {k for a in ref["annotations"] for k in a}
    by_image = {}
    for a in doc["annotations"]:
        by_image.setdefault(a["image_id"], []).append(a)
    for img in doc["images"]:
        assert (img["width"], img["height"]) == (48, 64)
        assert coco.read_rgb(crops, "train", img["id"]).shape == (64, 48, 3)
        mask = coco.read_mask(crops, "train", img["id"])
        for a in by_image.get(img["id"], []):
            assert a["instance_id"] == img["crop"]["instance_id"]  # only the object the view is aimed at
            kp = np.asarray(a["keypoints"]).reshape(-1, 3)
            for u, v, flag in kp[kp[:, 2] == 2]:
                r, c = int(round(v)), int(round(u))
                assert (mask[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2] == a["instance_id"]).any()
    assert len(by_image) >= len(doc["images"]) // 2  # most views show their object


@pytest.mark.slow
def test_the_trainer_reads_a_crop_mode_dataset(tmp_path):
    pytest.importorskip("bpy")
    pytest.importorskip("torch")
    from scenegen.dataset import main
    from training.codec import HeatmapCodec
    from training.data import TopDownDataset
    from training.transforms import AugmentConfig, CropConfig

    out = tmp_path / "crops"
    assert main(["render", "--class", "chair", "--size", "4", "--split", "train", "--out", str(out), "--merge",
                 *TINY, *CROP_MODE]) == 0
    ds = TopDownDataset(coco.annotations_path(out, "train"), out / "images" / "train", "chair", CropConfig(32, 48),
                        HeatmapCodec(32, 48), augment=AugmentConfig(), min_keypoints=2, min_box_px=8)
    item = ds[0]
    assert item["image"].shape == (3, 48, 32) and float(item["weights"].sum()) >= 2


def test_a_zoom_cap_keeps_far_objects_at_the_cameras_pixel_density():
    reg = region(np.array([10.0, 10.0, 25.0, 30.0]), 48, 64, 1.3)
    same, w, h = capped(reg, 48, 64, None)
    assert (w, h) == (48, 64) and np.allclose(same, reg)
    small, w, h = capped(reg, 48, 64, 1.0)
    assert w == round(reg[2] - reg[0]) and h == round(w * 64 / 48)
    K = zoom_intrinsics(intrinsics(70.0, 160, 120), small, w, h)
    assert np.isclose(K[0, 0], intrinsics(70.0, 160, 120)[0, 0] * w / (reg[2] - reg[0]))
    assert np.isclose((small[3] - small[1]) * w / (small[2] - small[0]), h)  # square pixels
    assert np.allclose((small[:2] + small[2:]) / 2, (reg[:2] + reg[2:]) / 2)


def test_useful_crops_are_the_trainers_samples():
    from scenegen.bench import summarise

    anns = [{"num_keypoints": 6, "bbox": [0, 0, 40, 60]}, {"num_keypoints": 1, "bbox": [0, 0, 40, 60]},
            {"num_keypoints": 4, "bbox": [0, 0, 15, 60]}]
    assert [coco.useful(a, 2, 16) for a in anns] == [True, False, False]
    rule = {"min_keypoints": 2, "min_box_px": 16, "input": [128, 192], "padding": 1.25}
    images = [{"width": 144, "height": 216}] * 3
    r = summarise("crops", images, anns, cpu=36.0, total=40.0, cycles=30.0, rule=rule)
    assert r["useful"] == 1 and r["useful_per_core_hour"] == 100.0
    # The trainer crops 40x60 * 1.25 = 50x75 pixels for the 192-high input: enlarged 2.56x.
    assert r["input_px_per_image_px"] == 2.56
