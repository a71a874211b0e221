"""Multi-camera recordings (scenegen/recording.py): scenario scenes, a tiny real Cycles
recording read back through edgemap.behave and runtime.sources, its ground truth checked
against the geometry, and resume."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

import behave_loader_files
from edgemap import behave, geometry
from edgemap.config import CONFIG_DIR, load_config
from edgemap.objects import load_object
from runtime.sources import BehaveSource
from scenegen import recording as R
from scenegen.scenarios import SCENARIOS, check_scenario

W, H, FRAMES, CAMS = 160, 120, 2, 2


def tiny_cfg(**extra) -> dict:
    cfg = load_config(CONFIG_DIR / "recording.yaml",
                      [f"frames={FRAMES}", f"width={W}", f"height={H}", f"cameras.count={CAMS}", "render.samples=1",
                       "render.denoiser=none", "depth_noise.enabled=false", "scenario=two_chairs"])
    cfg.update(extra)
    return cfg


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    pytest.importorskip("bpy")
    root = R.record(tiny_cfg(), tmp_path_factory.mktemp("rec"), "tiny")
    seq = next((root / "sequences").iterdir())
    return root, seq


def _models(seq: Path) -> dict:
    objs = json.loads((seq / "objects.json").read_text())["objects"]
    return {o["name"]: load_object(seq / o["folder"]) for o in objs}


def test_scenarios_sample_their_actions_in_view():
    cfg = load_config(CONFIG_DIR / "recording.yaml", ["frames=4"])
    for s in SCENARIOS.values():
        check_scenario(s)
        scenes = []
        for _ in range(2):
            rng = np.random.default_rng(s.seed)
            models = R.pick_objects(rng, cfg, s)
            scenes.append(R.sample_recording_scene(rng, cfg, s, models, s.seed))
        assert json.dumps(scenes[0].to_dict()) == json.dumps(scenes[1].to_dict())  # deterministic
        scene = scenes[0]
        assert all(m.folder.name.endswith(tuple(f"_{k}" for k in range(9000, 10000))) for m in models)  # test split
        actions = sorted({it.name.split("_")[1] for it in scene.items if it.role == "person"})
        assert actions == sorted({p.action for p in s.people}), s.name
        assert len(scene.targets()) == len(s.objects) and len(scene.cameras) == 4
        for p in s.people:  # a pushed chair moves front first, the person behind its backrest
            if p.action == "push" and models[p.target].cls == "chair":
                it = scene.targets()[p.target]
                step = it.pose(3)[:2, 3] - it.pose(1)[:2, 3]
                fwd = (it.pose(2)[:3, :3] @ models[p.target].forward_mesh())[:2]
                assert step @ fwd / np.linalg.norm(step) / np.linalg.norm(fwd) > np.cos(np.radians(25)), s.name
        for p in s.people:  # a sitter dressed like the chair: clothes in its colours, skin kept
            if p.dressed_like_target:
                target = scene.targets()[p.target].material
                parts = {it.name.rsplit("_", 1)[-1]: it.material for it in scene.items if it.role == "person"}
                assert parts["torso"]["color"] == target["color"] and parts["thigh0"]["color"] == target["color"]
                assert parts["head"]["color"] != target["color"], s.name
        for cam in scene.cameras:
            pos = cam.T_np[:3, 3]
            assert 2.0 <= pos[2] <= 2.8 and cam.T_np[2, 2] < -0.2  # mounted high, looking down
            for it in scene.targets():
                for f in (0, scene.num_frames - 1):
                    centre = it.pose(f)[:3, 3] + [0, 0, 0.3]
                    uv, z = geometry.project(cam.K_np, geometry.invert_T(cam.T_np), centre[None])
                    assert z[0] > 0 and 0 <= uv[0, 0] < cam.width and 0 <= uv[0, 1] < cam.height, (s.name, cam.name)


def test_recording_reads_back(recording):
    root, seq = recording
    s = behave.load_sequence(seq)
    assert sorted(s.cameras) == list(range(CAMS)) and [f.stamp for f in s.frames] == [1.0, 2.0]
    assert [f.name for f in s.frames] == ["t0001.000", "t0002.000"]
    assert np.allclose(s.floor_world, [0, 0, 1, 0])
    assert len(s.objects) == 2 and s.object_name == s.objects[0]["name"] and "_" not in s.object_name
    assert seq.name == f"Date01_Sub01_{s.object_name}_two"
    assert (root / "objects" / s.object_name / f"{s.object_name}.obj").is_file()
    assert (root / "config.yaml").is_file() and not (seq / R.PARTIAL).exists()
    models = _models(seq)
    for cam in range(CAMS):
        frames = list(BehaveSource(seq, cam, list(models.values())))
        assert len(frames) == FRAMES
        for fr in frames:
            assert fr.color.shape == (H, W, 3) and fr.depth_m.shape == (H, W) and fr.depth_m.max() > 1.0
            assert fr.instance_mask is not None and fr.person_mask is not None and fr.object_mask is not None
            assert {g.name for g in fr.gt_objects} == set(models) and fr.floor_world is not None
            assert all(g.keypoints_2d is not None and g.keypoints_2d.shape == (6, 3) for g in fr.gt_objects)
            primary = next(g for g in fr.gt_objects if g.name == s.object_name)
            visible = fr.instance_mask == primary.instance_id
            assert visible.any() and not (visible & ~fr.object_mask).any()  # the BEHAVE mask holds the visible part


def test_pose_pickle_matches_objects_gt(recording):
    root, seq = recording
    s = behave.load_sequence(seq)
    centre = behave.template_centre(root, s.object_name)
    model = _models(seq)[s.object_name]
    assert np.allclose(centre, np.asarray(model.mesh.vertices).mean(0), atol=1e-5)
    for fp in s.frames:
        T_fit = behave.fit_to_T_world_mesh(*behave.load_fit_pkl(fp.fit), centre)
        gt = behave.load_objects_gt(fp.objects_gt)
        T_gt = next(o["T_world_object"] for o in gt["objects"] if o["name"] == s.object_name)
        assert np.abs(T_fit - T_gt).max() < 1e-6
        assert abs(T_gt[:3, :3].T @ [0, 0, 1.0] @ model.up - 1) < 1e-6  # upright in the z-up world


def test_recording_has_every_file_the_official_behave_loader_reads(recording):
    """Ray tables, JPEG masks, the fit pickle and the posed template where BEHAVE's loader and
    tools look (tests/behave_loader_files.py); the fit mesh is the object at its true pose."""
    root, seq = recording
    assert behave_loader_files.check_sequence(seq) == FRAMES
    s = behave.load_sequence(seq)
    assert (seq / "t0001.000" / "chair" / "fit01" / "chair_fit.ply").is_file()  # a chair: its category folder
    mesh = _models(seq)[s.object_name].mesh
    for fp in s.frames:
        _, _, fit_vertices = behave_loader_files.check_fit(fp.folder, root, s.object_name)
        gt = behave.load_objects_gt(fp.objects_gt)
        T_gt = next(o["T_world_object"] for o in gt["objects"] if o["name"] == s.object_name)
        assert np.abs(geometry.transform_points(T_gt, np.asarray(mesh.vertices)) - fit_vertices).max() < 1e-6


def _files_an_older_writer_lacked(root: Path) -> list[Path]:
    seqs = root / "sequences"
    return sorted([*root.glob("calibs/intrinsics/*/pointcloud_table.npy"), *seqs.glob("*/t*/k*_mask.jpg"),
                   *seqs.glob("*/t*/*/fit01/*_fit.ply"), *seqs.glob("*/t*/chair/fit01/chair_fit.pkl")])


def test_upgrade_writes_what_the_writer_writes(recording, tmp_path):
    """--upgrade on a recording without the files the official loader needs (as an older
    generator wrote them) writes them byte for byte as the renderer does, and then nothing."""
    import yaml

    root, seq = recording
    old = tmp_path / "old"
    shutil.copytree(root, old)
    made = {p.relative_to(old): p.read_bytes() for p in _files_an_older_writer_lacked(old)}
    assert len(made) == CAMS + FRAMES * (CAMS * 2 + 3)  # tables; per frame 2 JPEG masks a camera, 2 meshes, 1 pickle
    for rel in made:
        (old / rel).unlink()
    cfg = yaml.safe_load((old / "config.yaml").read_text())
    (old / "config.yaml").write_text(yaml.safe_dump({**cfg, "pointcloud_table": False}, sort_keys=False))
    info = old / "sequences" / seq.name / "info.json"
    info.write_text(info.read_text().replace(R.GENERATOR, "scenegen.recording 1.0"))
    assert R.main(["--upgrade", str(old)]) == 0
    assert {p.relative_to(old): p.read_bytes() for p in _files_an_older_writer_lacked(old)} == made
    assert (old / "config.yaml").read_bytes() == (root / "config.yaml").read_bytes()
    assert info.read_bytes() == (seq / "info.json").read_bytes()
    assert behave_loader_files.check_sequence(old / "sequences" / seq.name) == FRAMES
    assert R.upgrade(old) == []


def test_upgrade_refuses_a_ray_table_for_a_distorted_camera(recording, tmp_path):
    root, _ = recording
    old = tmp_path / "old"
    shutil.copytree(root, old)
    intr = old / "calibs" / "intrinsics" / "1"
    (intr / "pointcloud_table.npy").unlink()
    calib = json.loads((intr / "calibration.json").read_text())
    calib["color"]["opencv"][4] = 0.1  # k1
    (intr / "calibration.json").write_text(json.dumps(calib))
    with pytest.raises(SystemExit, match=r"intrinsics/1/calibration.json: field 'color.opencv': has distortion"):
        R.upgrade(old)
    assert not (intr / "pointcloud_table.npy").exists()


def test_visible_keypoints_on_own_mask_and_depth_matches_geometry(recording):
    root, seq = recording
    s = behave.load_sequence(seq)
    models = _models(seq)
    n_visible, errors = 0, []
    for fp in s.frames:
        gt = behave.load_objects_gt(fp.objects_gt)
        for cam_id, cam in s.cameras.items():
            inst = behave.load_instance_mask(fp.instance_mask[cam_id])
            depth = behave.load_depth(fp.depth[cam_id])
            T_cam_world = geometry.invert_T(cam.T_world_cam)
            for o in gt["objects"]:
                for u, v, vis in o["keypoints_2d"][cam_id]:
                    if vis == 2:
                        n_visible += 1
                        r, c = int(round(v)), int(round(u))
                        assert (inst[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2] == o["instance_id"]).any()
                # Depth (noise off) against a ray cast of the posed mesh, at interior pixels.
                mesh = models[o["name"]].mesh.copy()
                mesh.apply_transform(T_cam_world @ o["T_world_object"])
                own = inst == o["instance_id"]
                inner = own.copy()
                for dr in (-1, 0, 1):
                    for dc in (-1, 0, 1):
                        inner &= np.roll(own, (dr, dc), (0, 1))
                vs, us = np.nonzero(inner & (depth > 0))
                if len(us) == 0:
                    continue
                rays = np.stack([(us - cam.K[0, 2]) / cam.K[0, 0], (vs - cam.K[1, 2]) / cam.K[1, 1], np.ones(len(us))], 1)
                hit, idx, _ = trimesh.ray.ray_triangle.RayMeshIntersector(mesh).intersects_location(
                    np.zeros_like(rays), rays, multiple_hits=False)
                errors += list(np.abs(hit[:, 2] - depth[vs[idx], us[idx]]))
    print(f"v=2 keypoints {n_visible}, depth checks {len(errors)}: median {np.median(errors) * 1000:.2f} mm, "
          f"90th percentile {np.percentile(errors, 90) * 1000:.1f} mm")
    assert n_visible > 0 and len(errors) > 20
    # Planar depth at the pixel centres, stored in whole millimetres (measured: median 0.3 mm).
    assert np.median(errors) < 0.002 and np.percentile(errors, 90) < 0.01


def test_resume_skips_done_frame_sets(recording, tmp_path):
    root, seq = recording
    copy = tmp_path / "tiny"
    shutil.copytree(root, copy)
    cseq = copy / "sequences" / seq.name
    kept = {p.name: p.stat().st_mtime_ns for p in (cseq / "t0001.000").iterdir()}
    shutil.rmtree(cseq / "t0002.000")
    (cseq / R.PARTIAL / "t0002.000").mkdir(parents=True)  # the rest of a run that was cut off
    (cseq / R.PARTIAL / "t0002.000" / "k0.color.jpg").write_bytes(b"truncated")
    R.record(tiny_cfg(), tmp_path, "tiny")
    assert {p.name: p.stat().st_mtime_ns for p in (cseq / "t0001.000").iterdir()} == kept
    assert not (cseq / R.PARTIAL).exists()
    # Deterministic: the re-rendered frame-set equals the first run's.
    for name in ("objects_gt.json", "k0.depth.png", "k1.instance_mask.png", "k0.obj_rend_mask.png"):
        assert (cseq / "t0002.000" / name).read_bytes() == (seq / "t0002.000" / name).read_bytes(), name
    with pytest.raises(SystemExit, match="other values of frames"):  # another config would mix two scenes
        R.record(tiny_cfg(frames=3), tmp_path, "tiny")


def test_silhouette_covers_projected_vertices(tmp_path):
    box = trimesh.creation.box([0.4, 0.4, 0.4])
    K = np.array([[100.0, 0, 79.5], [0, 100, 59.5], [0, 0, 1]])
    T = geometry.make_T(np.eye(3), [0.1, 0.0, 3.0])
    sil = R.silhouette(box, T, K, 160, 120)
    uv, _ = geometry.project(K, T, np.asarray(box.vertices))
    lo, hi = np.floor(uv.min(0)).astype(int), np.ceil(uv.max(0)).astype(int)
    ys, xs = np.nonzero(sil)
    assert abs(xs.min() - lo[0]) <= 1 and abs(xs.max() - hi[0]) <= 1 and abs(ys.min() - lo[1]) <= 1
    assert sil[60, 83] and not sil[5, 5]
    assert R.behave_name("chair_office_9000") == "chairoffice9000"


def test_recordings_train_the_segmentation(recording, tmp_path):
    """training.segmentation reads recordings (format behave): every camera frame, the classes
    from objects_gt.json's instances, persons from the person mask; a short run on them."""
    from training import segmentation as seg

    root, seq = recording
    mc = seg.SegModelConfig(input_width=64, input_height=48, inter_channels=16)
    ds = seg.RecordingSegDataset(root.parent, mc)  # a folder of recordings, as --out fills
    assert len(ds) == FRAMES * CAMS
    rgb, labels = ds.read(0)
    fr = next(iter(BehaveSource(seq, 0)))
    assert rgb.shape == (H, W, 3) and np.array_equal(labels == seg.SEG_CLASSES.index("person"), fr.person_mask)
    chairs = np.isin(fr.instance_mask, [g.instance_id for g in fr.gt_objects]) & ~fr.person_mask
    assert np.array_equal(labels == seg.SEG_CLASSES.index("chair"), chairs) and chairs.any()
    assert seg.prepare(ds, 0)["labels"].shape == (48, 64)
    sets = f"[{{root: {root}, format: behave, train_split: all, val_split: all}}]"
    metrics = seg.main(seg.get_args_parser().parse_args(
        ["train", "--set", f"data.sets={sets}", "--set", f"output.dir={tmp_path}", "--set", "name=seg",
         "--set", "data.workers=0", "--set", "model.input_width=64", "--set", "model.input_height=48",
         "--set", "optim.batch_size=2", "--set", "schedule.max_steps=2", "--set", "loss.class_weights={chair: 4, table: 3, person: 2}"]))
    assert 0.0 <= metrics["mIoU"] <= 1.0 and metrics["IoU"]["chair"] is not None
    assert metrics["IoU"]["floor"] is not None  # the recordings' static labels give the static classes


def test_count_renders_consecutive_seeds_and_guards_the_held_out_ones(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(R, "record", lambda cfg, out, name=None: calls.append((cfg["scenario"], cfg["seed"], cfg["frames"])))
    base = ["--out", str(tmp_path), "--count", "3", "--frames", "2", "--set", "objects.split=train"]
    assert R.main([*base, "--seed", "2000", "--scenario", "lab,chair_sit"]) == 0
    assert calls == [("lab", 2000, 2), ("chair_sit", 2001, 2), ("lab", 2002, 2)]
    with pytest.raises(SystemExit, match="held out"):
        R.main([*base, "--seed", "998"])


def test_recordings_as_a_keypoint_dataset(recording, tmp_path):
    """scenegen.dataset from-recordings writes the keypoint dataset format: validate finds no
    problem, every annotation's keypoints are the recording's, masks follow the convention."""
    from pycocotools.coco import COCO

    from scenegen import coco
    from scenegen import dataset as D

    root, seq = recording
    out = tmp_path / "chair_rec"
    assert D.main(["from-recordings", "--class", "chair", "--recordings", str(root), "--out", str(out),
                   "--set", "labels.min_pixels=50"]) == 0
    assert D.main(["validate", "--class", "chair", "--out", str(out), "--overlays", "1"]) == 0
    api = COCO(str(coco.annotations_path(out, "train")))
    assert len(api.getImgIds()) > 0 and len(api.getAnnIds()) > 0
    s = behave.load_sequence(seq)
    for img in api.loadImgs(api.getImgIds()):
        k, src = img["camera"], Path(img["source"])
        fp = next(f for f in s.frames if f.color[k] == src)
        gt = {o["instance_id"]: o for o in behave.load_objects_gt(fp.objects_gt)["objects"]}
        for a in api.loadAnns(api.getAnnIds(imgIds=[img["id"]])):
            kp = np.asarray(gt[a["instance_id"]]["keypoints_2d"][k])
            assert np.allclose(np.asarray(a["keypoints"]).reshape(-1, 3)[kp[:, 2] > 0], kp[kp[:, 2] > 0], atol=1e-3)
        mask = coco.read_mask(out, "train", img["id"])
        person = behave.load_mask(fp.person_mask[k])
        assert np.all(mask[person & (behave.load_instance_mask(fp.instance_mask[k]) == 0)] == 1000)
        assert (coco.read_rgb(out, "train", img["id"]) == behave.load_color(src)).all()


def test_recording_masks_label_the_static_scene(recording, tmp_path):
    """Instance masks carry the targets' ids and the room's (edgemap.masks), persons stay in
    their own mask, objects_gt.json says so; a keypoint dataset made from the recording keeps
    the static ids and the flag."""
    from edgemap import masks
    from scenegen import coco
    from scenegen import dataset as D

    root, seq = recording
    s = behave.load_sequence(seq)
    fp = s.frames[0]
    assert behave.load_objects_gt(fp.objects_gt)[masks.STATIC_LABELS_KEY] is True
    inst = np.stack([behave.load_instance_mask(fp.instance_mask[k]) for k in sorted(s.cameras)])
    person = np.stack([behave.load_mask(fp.person_mask[k]) for k in sorted(s.cameras)])
    assert (inst == masks.FLOOR).any() and masks.is_target(inst).any()
    assert not masks.is_person(inst).any() and np.all(inst[person] == 0)
    out = tmp_path / "chair_rec"
    assert D.main(["from-recordings", "--class", "chair", "--recordings", str(root), "--out", str(out),
                   "--set", "labels.min_pixels=50"]) == 0
    doc = json.loads(coco.annotations_path(out, "train").read_text())
    assert all(img[masks.STATIC_LABELS_KEY] for img in doc["images"])
    mask = coco.read_mask(out, "train", doc["images"][0]["id"])
    assert (mask == masks.FLOOR).any() and not masks.in_range(mask, (5000, 65536)).any()
