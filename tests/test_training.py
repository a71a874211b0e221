"""Training: model, crops, flips and the symmetry rule, loss going down, resume, DDP on CPU."""
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torchvision.models import mobilenet_v3_small

from edgemap.config import REPO_ROOT
from edgemap.geometry import canonical_label_index, make_T, rotation_about_axis
from edgemap.schema import class_schema
from training import train
from training.codec import HeatmapCodec
from training.data import TopDownDataset
from training.model import HEADS, ModelConfig, SimpleBaseline, load_checkpoint_model
from training.transforms import (AugmentConfig, CropConfig, apply_affine, flip_keypoints, invert_affine,
                                 labelled_frame, relabel_after_flip, rule_labelling)

NO_AUG = dict(flip_prob=0.0, scale=0.0, rotation_deg=0.0, rotation_prob=0.0, shift=0.0, color_prob=0.0,
              blur_prob=0.0, noise_prob=0.0, jpeg_prob=0.0, occlusion_prob=0.0)


@pytest.mark.parametrize("head", HEADS)
def test_model_gives_heatmaps_at_stride_4(head):
    cfg = ModelConfig(num_keypoints=6, head=head, input_width=64, input_height=96)
    out = SimpleBaseline(cfg)(torch.zeros(2, 3, 96, 64))
    assert out.shape == (2, 6, 24, 16) and cfg.stride == 4


def test_model_config_rejects_bad_sizes():
    with pytest.raises(ValueError, match="input_width"):
        ModelConfig(num_keypoints=6, input_width=100)


def test_local_backbone_weights_load(tmp_path):
    torchvision_model = mobilenet_v3_small()
    path = tmp_path / "mnv3s.pth"
    torch.save(torchvision_model.state_dict(), path)
    model = SimpleBaseline(ModelConfig(num_keypoints=6, input_width=64, input_height=96))
    assert model.load_backbone_weights(path) == len(torchvision_model.features.state_dict())
    assert torch.equal(model.backbone[0][0].weight, torchvision_model.features[0][0].weight)


def _dataset(root, split="train", cls="chair", **aug):
    codec = HeatmapCodec(64, 96, sigma=2.0)
    augment = AugmentConfig(**(NO_AUG | aug)) if aug else None
    return TopDownDataset(root / "annotations" / f"{split}.json", root / "images" / split, cls,
                          CropConfig(64, 96, 1.25), codec, augment=augment, seed=3)


def _decoded_image_keypoints(ds, sample):
    xy, _ = ds.codec.decode(sample["heatmaps"].numpy())
    return apply_affine(invert_affine(sample["affine"].numpy()), xy)


def test_crop_targets_decode_back_to_the_annotation(tiny_coco):
    ds = _dataset(tiny_coco)
    for i in range(4):
        s = ds[i]
        assert s["image"].shape == (3, 96, 64) and s["heatmaps"].shape == (6, 24, 16)
        kp = ds.keypoints(ds.anns[i])
        vis = (kp[:, 2] > 0) & (s["weights"].numpy() > 0)
        assert vis.sum() >= 3
        assert np.abs(_decoded_image_keypoints(ds, s)[vis] - kp[vis, :2]).max() < 0.1


def test_turned_crop_targets_decode_back_to_the_annotation(tiny_coco):
    ds = _dataset(tiny_coco)
    ds.turns = np.arange(len(ds.anns)) % 4  # as a turn model (or data.turns: label) would set them
    for i in range(4):
        s = ds[i]
        kp = ds.keypoints(ds.anns[i])
        vis = (kp[:, 2] > 0) & (s["weights"].numpy() > 0)
        assert vis.sum() >= 3
        assert np.abs(_decoded_image_keypoints(ds, s)[vis] - kp[vis, :2]).max() < 0.1
    # The label turns of standing chairs are all zero.
    labelled = TopDownDataset(tiny_coco / "annotations" / "train.json", tiny_coco / "images" / "train", "chair",
                              CropConfig(64, 96), HeatmapCodec(64, 96), turns="label")
    assert labelled.turns.tolist() == [0] * len(labelled.anns)


def test_flip_swaps_pairs_and_mirrors(tiny_coco):
    plain, flipped = _dataset(tiny_coco), _dataset(tiny_coco, flip_prob=1.0)
    schema = class_schema("chair")
    for i in range(3):
        a, b = plain[i], flipped[i]
        assert torch.allclose(b["image"], a["image"].flip(-1))
        xy_a, _ = plain.codec.decode(a["heatmaps"].numpy())
        xy_b, _ = plain.codec.decode(b["heatmaps"].numpy())
        w = a["weights"].numpy() > 0
        perm = schema.flip_permutation()
        mirrored = np.stack([63 - xy_b[:, 0], xy_b[:, 1]], 1)[perm]
        assert np.abs(mirrored[w] - xy_a[w]).max() < 0.1
        assert np.array_equal(b["weights"].numpy(), a["weights"].numpy()[perm])


def test_downscale_blurs_the_crop_and_keeps_the_targets(tiny_coco):
    plain, low = _dataset(tiny_coco), _dataset(tiny_coco, downscale_prob=1.0, downscale_range=(0.25, 0.25))
    a, b = plain[0], low[0]
    assert torch.equal(a["heatmaps"], b["heatmaps"]) and torch.equal(a["weights"], b["weights"])
    # A quarter of the resolution: less fine detail (neighbouring-pixel differences), same mean.
    detail = [float((x["image"][..., 1:] - x["image"][..., :-1]).abs().mean()) for x in (a, b)]
    assert detail[1] < 0.8 * detail[0]
    assert abs(float(a["image"].mean() - b["image"].mean())) < 0.05
    with pytest.raises(ValueError, match="augment.downscale_range"):
        AugmentConfig(**{**NO_AUG, "downscale_range": (0.5, 0.2)})
    with pytest.raises(ValueError, match="augment.downscale_prob"):
        AugmentConfig(**{**NO_AUG, "downscale_prob": 1.5})


def test_flip_permutation_is_built_from_the_pairs():
    chair, table = class_schema("chair"), class_schema("table")
    assert chair.flip_permutation().tolist() == [1, 0, 3, 2, 5, 4]
    assert table.flip_permutation().tolist() == [1, 0, 3, 2, 5, 4, 7, 6]
    kp = np.array([[10.0 * i, 5.0, 2] for i in range(8)])
    twice = flip_keypoints(flip_keypoints(kp, 96, table), 96, table)
    assert np.allclose(twice, kp)


def _table_pose(yaw, cam_from):
    """T_cam_object for a table at the origin, yawed, seen from camera position `cam_from`."""
    T_world_obj = rotation_about_axis([0, 0, 1], yaw)
    z = -np.asarray(cam_from, float) / np.linalg.norm(cam_from)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    T_world_cam = make_T(np.stack([x, np.cross(z, x), z], 1), cam_from)
    return np.linalg.inv(T_world_cam) @ T_world_obj, T_world_obj


@pytest.mark.parametrize("symmetry", ["yaw2", "yaw4"])
def test_symmetry_rule_matches_geometry_and_survives_flips(symmetry):
    schema = class_schema("table")
    rng = np.random.default_rng(5)
    n = {"yaw2": 2, "yaw4": 4}[symmetry]
    for _ in range(30):
        cam = np.array([*rng.uniform(-3, 3, 2), 1.5])
        T_cam_obj, T_world_obj = _table_pose(rng.uniform(-np.pi, np.pi), cam)
        syms = [rotation_about_axis([0, 0, 1], 2 * np.pi * k / n) for k in range(n)]
        expected = canonical_label_index(T_world_obj, syms, np.array([1.0, 0, 0]), cam, np.array([0, 0, 1.0]))
        assert rule_labelling(T_cam_obj[:3, :3], T_cam_obj[:3, 3], symmetry) == expected
        # Labelled by the rule, then flipped: the flip permutation alone is still the rule's.
        T_rule = T_cam_obj @ syms[expected]
        kp = np.column_stack([rng.uniform(0, 64, (8, 2)), np.full(8, 2.0)])
        flipped = flip_keypoints(kp, 64, schema)
        frame = labelled_frame({"T_cam_object": T_rule.reshape(-1).tolist()}, schema)
        assert np.array_equal(relabel_after_flip(flipped, schema, symmetry, frame), flipped)
        # The same frame from 3D keypoints (independent of the mesh file's frame).
        corners = np.array([[0.6, 0.4, 0.7], [0.6, -0.4, 0.7], [-0.6, -0.4, 0.7], [-0.6, 0.4, 0.7]])
        kp3d = np.concatenate([corners, corners * [1, 1, 0]]) @ T_rule[:3, :3].T + T_rule[:3, 3]
        frame3d = labelled_frame({"keypoints_3d": kp3d.reshape(-1).tolist()}, schema)
        assert np.allclose(frame3d[0], frame[0], atol=1e-9)
        # Labelled the other way round: the rule re-makes the labelling after the flip.
        wrong = labelled_frame({"T_cam_object": (T_rule @ syms[1]).reshape(-1).tolist()}, schema)
        relabelled = relabel_after_flip(flipped, schema, symmetry, wrong)
        assert not np.array_equal(relabelled, flipped)
        assert sorted(map(tuple, relabelled)) == sorted(map(tuple, flipped))


def _train_args(root, out, name, **overrides):
    sets = {"data.root": str(root), "name": name, "output.dir": str(out), "model.input_width": 64,
            "model.input_height": 96, "optim.batch_size": 8, "data.workers": 0, "schedule.warmup_steps": 2,
            "output.log_every": 1, "eval.every_epochs": 100, "optim.lr": 3e-3} | overrides
    argv = ["--config", str(REPO_ROOT / "configs" / "train.yaml")]
    for k, v in sets.items():
        argv += ["--set", f"{k}={v}"]
    return argv


def _log(out, name):
    return [json.loads(line) for line in (Path(out) / name / "log.jsonl").read_text().splitlines()]


def test_a_few_steps_lower_the_loss(tiny_coco, tmp_path):
    args = train.get_args_parser().parse_args(_train_args(
        tiny_coco, tmp_path, "fit", **{"schedule.max_steps": 30, "schedule.type": "step",
                                       **{f"augment.{k}": v for k, v in NO_AUG.items()}}))
    metrics = train.main(args)
    losses = [r["loss"] for r in _log(tmp_path, "fit") if r["kind"] == "train"]
    assert len(losses) == 30
    assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:5])
    assert 0.0 <= metrics["AP"] <= 1.0
    model, ckpt = load_checkpoint_model(tmp_path / "fit" / "last.pt")
    assert ckpt["step"] == 30 and ckpt["class"] == "chair" and ckpt["keypoint_names"][0] == "seat_front_left"
    assert (tmp_path / "fit" / "config.yaml").is_file() and (tmp_path / "fit" / "best.pt").is_file()


def test_resume_continues_from_the_same_step(tiny_coco, tmp_path):
    parser = train.get_args_parser()
    train.main(parser.parse_args(_train_args(tiny_coco, tmp_path, "straight", **{"schedule.max_steps": 4})))
    train.main(parser.parse_args(_train_args(tiny_coco, tmp_path, "resumed", **{"schedule.max_steps": 2})))
    train.main(parser.parse_args(_train_args(tiny_coco, tmp_path, "resumed", **{"schedule.max_steps": 4})
                                 + ["--resume"]))
    steps = [r["step"] for r in _log(tmp_path, "resumed") if r["kind"] == "train"]
    assert steps == [1, 2, 3, 4]
    a = torch.load(tmp_path / "straight" / "last.pt", weights_only=False)
    b = torch.load(tmp_path / "resumed" / "last.pt", weights_only=False)
    assert a["step"] == b["step"] == 4
    for k, v in a["state_dict"].items():
        assert torch.allclose(v.float(), b["state_dict"][k].float(), atol=1e-5), k
    losses_a = [r["loss"] for r in _log(tmp_path, "straight") if r["kind"] == "train"]
    losses_b = [r["loss"] for r in _log(tmp_path, "resumed") if r["kind"] == "train"]
    assert np.allclose(losses_a, losses_b, rtol=1e-4)


def test_resume_after_a_kill_logs_each_step_once(tiny_coco, tmp_path):
    """A run killed after its last checkpoint had logged steps past it (and half a line): the
    resumed run drops those records and logs each step once."""
    parser = train.get_args_parser()
    train.main(parser.parse_args(_train_args(tiny_coco, tmp_path, "cut", **{"schedule.max_steps": 2})))
    log = tmp_path / "cut" / "log.jsonl"
    with open(log, "a") as f:  # what the killed process wrote after its step-2 checkpoint
        f.write(json.dumps({"kind": "train", "step": 3, "epoch": 0, "loss": 1.0}) + "\n")
        f.write('{"kind": "train", "st')
    train.main(parser.parse_args(_train_args(tiny_coco, tmp_path, "cut", **{"schedule.max_steps": 4}) + ["--resume"]))
    steps = [r["step"] for r in _log(tmp_path, "cut") if r["kind"] == "train"]
    assert steps == [1, 2, 3, 4]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_process_ddp_on_cpu(tiny_coco, tmp_path):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()),
           "-m", "training.train", *_train_args(tiny_coco, tmp_path, "ddp", **{"schedule.max_steps": 2})]
    env = os.environ | {"OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "2 process(es)" in proc.stdout
    ckpt = torch.load(tmp_path / "ddp" / "last.pt", weights_only=False)
    assert ckpt["step"] == 2
    assert not any(k.startswith("module.") for k in ckpt["state_dict"])


def test_segmentation_labels_metrics_and_a_short_run(tiny_coco, tmp_path):
    from training import segmentation as seg

    ids = np.array([[0, 1, 7], [1000, 1003, 2001]], np.uint16)
    u = seg.UNKNOWN_STATIC  # no static labels: background or a static class, not known which
    assert seg.semantic_labels(ids, target_class=2).tolist() == [[u, 2, 2], [3, 3, u]]
    labels = np.array([0, 1, 1, 3, 3, 0])
    assert seg.iou_from_confusion(seg.confusion(labels, labels, 4))["mIoU"] == 1.0
    half = seg.iou_from_confusion(seg.confusion(np.array([0, 1, 0, 3, 3, 0]), labels, 4))
    assert half["IoU"]["chair"] == 0.5 and half["IoU"]["table"] is None
    # Two sets (the same rendered set twice, the second as extra training data without a
    # validation split): 32 images, 8 steps an epoch, so the run of 10 steps crosses into a
    # second pass over the concatenated sets.
    one = f"{{root: {tiny_coco}, cls: chair, train_split: train, val_split: val}}"
    extra = f"{{root: {tiny_coco}, cls: chair, train_split: train, val_split: null}}"
    common = ["--set", f"data.sets=[{one}, {extra}]", "--set", f"output.dir={tmp_path}", "--set", "name=seg",
              "--set", "data.workers=0"]
    parser = seg.get_args_parser()
    seg.main(parser.parse_args(["train", *common, "--set", "model.input_width=128", "--set", "model.input_height=96",
                                "--set", "optim.batch_size=4", "--set", "schedule.max_steps=10",
                                "--set", "augment.scale=0.3"]))
    metrics = seg.main(parser.parse_args(["evaluate", *common]))
    assert 0.0 <= metrics["mIoU"] <= 1.0 and metrics["IoU"]["chair"] is not None
    inst = metrics["instances"]
    assert inst["images"] == 8 and inst["gt_boxes"] > 0
    assert {"depth", "components"} <= set(inst) and all(0.0 <= inst[m]["box_AP"] <= 1.0 for m in ("depth", "components"))
    _, ckpt = seg.load_seg_checkpoint(tmp_path / "seg" / "last.pt")
    assert ckpt["step"] == 10 and ckpt["classes"] == ["background", "chair", "table", "person"]
    # Warm start of a second run from the first.
    seg.main(parser.parse_args(["train", *common, "--set", "name=seg2", "--set", "model.input_width=128",
                                "--set", "model.input_height=96", "--set", "optim.batch_size=4",
                                "--set", "schedule.max_steps=1", "--set", f"model.init_from={tmp_path / 'seg' / 'last.pt'}"]))
    _, ck2 = seg.load_seg_checkpoint(tmp_path / "seg2" / "last.pt")
    assert ck2["step"] == 1 and ck2["config"]["model"]["init_from"].endswith("last.pt")


def test_random_zoom_keeps_labels_aligned():
    from training.segmentation import random_zoom

    rgb = np.zeros((60, 80, 3), np.uint8)
    labels = np.zeros((60, 80), np.uint8)
    rgb[20:40, 30:50], labels[20:40, 30:50] = 255, 1
    z_rgb, z_lab = random_zoom(rgb, labels, 1.5, np.random.default_rng(0))
    assert z_rgb.shape == rgb.shape and z_lab.shape == labels.shape
    assert set(np.unique(z_lab)) <= {0, 1} and (z_lab == 1).sum() > (labels == 1).sum()  # nearer, larger
    assert np.mean(z_rgb[z_lab == 1] > 100) > 0.95  # edges blend by the linear resize


def test_instances_split_by_depth_or_by_connected_pixels():
    from training import segmentation as seg

    # One connected chair region: its left half 1 m away, its right half 3 m away (two chairs,
    # one behind the other, touching in the image). Depth splits it, 2D components do not.
    labels = np.zeros((60, 80), np.int64)
    labels[10:50, 10:70] = 1
    prob = np.zeros((4, 60, 80), np.float32)
    prob[1] = 0.9
    depth = np.zeros((60, 80), np.float32)
    depth[:, :40], depth[:, 40:] = 1.0, 3.0
    K = np.array([[60.0, 0, 40], [0, 60.0, 30], [0, 0, 1]])
    # At 3 m, pixels sampled every 2nd one lie 10 cm apart (f = 60 px): the radius grows to
    # 1.5 spacings there, so the far chair stays whole, and stays apart from the near one.
    by_depth = seg.instances_from_labels(labels, prob, depth, K, "depth", radius=0.05, min_pixels=50)
    by_pixels = seg.instances_from_labels(labels, prob, depth, K, "components", min_pixels=50)
    assert len(by_depth) == 2 and len(by_pixels) == 1
    assert all(name == "chair" and abs(score - 0.9) < 1e-6 for name, _, score in by_depth + by_pixels)
    assert sorted(int(m.sum()) for _, m, _ in by_depth) == [1200, 1200]


def test_training_on_several_datasets_with_a_warm_start(tiny_coco, tmp_path):
    parser = train.get_args_parser()
    train.main(parser.parse_args(_train_args(tiny_coco, tmp_path, "first", **{"schedule.max_steps": 2})))
    first = tmp_path / "first" / "last.pt"
    train.main(parser.parse_args(_train_args(tiny_coco, tmp_path, "second", **{
        "schedule.max_steps": 2, "data.extra_roots": f"[{tiny_coco}]", "model.init_from": str(first)})))
    a = torch.load(first, weights_only=False)
    b = torch.load(tmp_path / "second" / "last.pt", weights_only=False)
    assert b["data"]["train_annotations"] == 2 * a["data"]["train_annotations"]
    assert b["data"]["train_images"] == 2 * a["data"]["train_images"]
    assert b["config"]["model"]["init_from"] == str(first) and b["step"] == 2
    from training.data import EpochConcat
    from training.train import build_datasets
    from training.codec import HeatmapCodec
    from training.model import ModelConfig

    mc = ModelConfig(num_keypoints=6, input_width=64, input_height=64)
    cfg = b["config"]
    both, _ = build_datasets(cfg, mc, HeatmapCodec(64, 64, 4, 1.5, 5))
    assert isinstance(both, EpochConcat) and len(both) == b["data"]["train_annotations"]
    n = len(both)
    for index in (0, n // 2, n - 1, n, 3 * n + n // 2):  # indices of later passes too
        item = both[index]
        assert item["image"].shape == (3, 64, 64) and item["ann_index"] == index % n


def test_segmentation_reads_the_public_behave_layout():
    """The BEHAVE sample (another writer, no instance masks): the object mask labelled
    with the class from the root's object folder, the person's pixels over it."""
    from edgemap import behave
    from sample_paths import BEHAVE_SAMPLE as root
    from training import segmentation as seg

    ds = seg.RecordingSegDataset(root, seg.SegModelConfig(input_width=64, input_height=48))
    s = behave.load_sequence(behave.find_sequences(root)[0])
    assert len(ds) == len(s.frames) * len(s.cameras) and seg.sequence_class(s) == "chair"
    _, labels = ds.read(0)
    fp, k = ds.items[0][1], ds.items[0][2]
    obj, person = behave.load_mask(fp.object_mask[k]), behave.load_mask(fp.person_mask[k])
    assert np.array_equal(labels == seg.SEG_CLASSES.index("chair"), obj & ~person)
    assert np.array_equal(labels == seg.SEG_CLASSES.index("person"), person)
    with pytest.raises(behave.BehaveError, match="no BEHAVE sequence"):
        seg.RecordingSegDataset(root / "calibs", seg.SegModelConfig())


def test_segmentation_class_weights_are_checked():
    """loss.class_weights: one positive weight per class, or a clear error naming the field."""
    from training import segmentation as seg

    assert seg.class_weights({}, 4) is None
    assert seg.class_weights({"loss": {"class_weights": [1, 4, 3, 2]}}, 4).tolist() == [1.0, 4.0, 3.0, 2.0]
    for bad in ([1, 2], [1, 0, 1, 1], "heavy", {"sofa": 2}, {"chair": 0}):
        with pytest.raises(ValueError, match="loss.class_weights"):
            seg.class_weights({"loss": {"class_weights": bad}}, 4)
    weights = seg.class_weights({"loss": {"class_weights": {"chair": 4, "floor": 2}}}, 7, seg.SEG_CLASSES)
    assert weights.tolist() == [1.0, 4.0, 1.0, 1.0, 2.0, 1.0, 1.0]
