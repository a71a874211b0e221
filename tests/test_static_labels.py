"""The static scene's classes end to end: a tiny Blender render (in a subprocess, so bpy and
torch never share this process) whose masks label floor, wall, ceiling and furniture
(edgemap.masks), then the segmentation trained on it beside an older set without static labels,
warm-started from a 4-class checkpoint with its head expanded."""
from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from edgemap import masks
from scenegen import coco

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(importlib.util.find_spec("bpy") is None, reason="needs bpy (Blender)")]
REPO = Path(__file__).resolve().parent.parent
TINY = ["--set", "scene.width=64", "--set", "scene.height=48", "--set", "render.samples=1",
        "--set", "render.denoiser=none", "--set", "render.max_bounces=1", "--set", "scene.frames=2",
        "--set", "scene.cameras.mounted=1", "--set", "scene.cameras.free=0", "--set", "scene.people=[1,1]",
        "--set", "labels.min_pixels=300"]


@pytest.fixture(scope="module")
def static_set(tmp_path_factory) -> Path:
    """Two scenes of one camera and two frames each, train and val, rendered by the CLI."""
    out = tmp_path_factory.mktemp("static_set")
    cmd = [sys.executable, "-m", "scenegen.dataset", "render", "--class", "chair", "--out", str(out), "--size", "4",
           "--split", "both", "--merge", *TINY]
    proc = subprocess.run(cmd, cwd=REPO, env=os.environ | {"OMP_NUM_THREADS": "1"}, capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def test_rendered_masks_label_the_static_scene(static_set):
    doc = json.loads(coco.annotations_path(static_set, "train").read_text())
    assert doc["images"] and all(img[masks.STATIC_LABELS_KEY] is True for img in doc["images"])
    ids = np.concatenate([coco.read_mask(static_set, "train", img["id"]).ravel() for img in doc["images"]])
    assert (ids == masks.FLOOR).any() and (ids == masks.WALL).any()
    assert not masks.in_range(ids, masks.OTHERS).any()  # distractors are furniture now: 3100 and up
    cats = {c["name"]: c for c in doc["categories"]}
    assert cats["chair"]["keypoints"][0] == "seat_front_left"
    assert cats["floor"]["mask_ids"] == [3000, 3000] and cats["furniture"]["segmentation_class"] == "background"
    assert cats["person"]["mask_ids"] == [1000, 1999]


def test_partial_labels_and_the_class_list():
    import torch

    from training import segmentation as seg

    ids = np.array([[0, 1, 1000, 2005, 3000, 3001, 3002, 3100]], np.uint16)
    u, i = seg.UNKNOWN_STATIC, seg.IGNORE
    assert seg.semantic_labels(ids, 1).tolist() == [[u, 1, 3, u, u, u, u, u]]
    assert seg.semantic_labels(ids, 1, static_labels=True).tolist() == [[0, 1, 3, i, 4, 5, 6, 0]]
    # A 4-class model learns the static classes and the unknown pixels as background.
    four = seg.class_lookup(seg.OBJECT_SEG_CLASSES)
    assert four[[0, 4, 5, 6, u, i]].tolist() == [0, 0, 0, 0, 0, i]
    assert seg.class_lookup(seg.SEG_CLASSES)[u] == u
    with pytest.raises(ValueError, match="model.classes"):
        seg.check_classes(["chair", "background"])
    # The marginal loss of an unknown pixel: -log(p_background + p_floor + p_wall + p_ceiling).
    logits = torch.randn(1, 7, 1, 2)
    labels = torch.tensor([[[u, 2]]])
    p = torch.softmax(logits, 1)[0, :, 0]
    want = (-torch.log(p[[0, 4, 5, 6], 0].sum()) - torch.log(p[2, 1])) / 2
    assert torch.allclose(seg.PartialCrossEntropy(seg.SEG_CLASSES)(logits, labels), want, atol=1e-6)
    # Evaluation: on an unknown pixel any static class counts as background.
    conf = seg.confusion(np.array([4, 1]), np.array([u, 1]), 7, seg.SEG_CLASSES)
    assert conf[0, 0] == 1 and conf[1, 1] == 1


def test_static_classes_train_beside_older_data_from_a_four_class_model(static_set, tiny_coco, tmp_path):
    from training import segmentation as seg

    ds = seg.SegDataset(static_set, "train", "chair", seg.SegModelConfig(input_width=64, input_height=48))
    assert ds.static_labels
    ds.set_classes(seg.SEG_CLASSES)
    _, labels = ds.read(0)
    assert (labels == seg.SEG_CLASSES.index("floor")).any() and not (labels == seg.UNKNOWN_STATIC).any()
    common = ["--set", f"output.dir={tmp_path}", "--set", "data.workers=0", "--set", "model.input_width=64",
              "--set", "model.input_height=48", "--set", "optim.batch_size=2", "--set", "model.inter_channels=16",
              "--set", "schedule.eval_every_epochs=100"]
    parser = seg.get_args_parser()
    old = f"{{root: {tiny_coco}, cls: chair, train_split: train, val_split: val}}"
    seg.main(parser.parse_args(["train", *common, "--set", f"data.sets=[{old}]", "--set", "name=four",
                                "--set", "schedule.max_steps=1"]))
    four = tmp_path / "four" / "last.pt"
    m4, ck4 = seg.load_seg_checkpoint(four)
    assert ck4["classes"] == list(seg.OBJECT_SEG_CLASSES)
    new = f"{{root: {static_set}, cls: chair, train_split: train, val_split: val}}"
    metrics = seg.main(parser.parse_args(["train", *common, "--set", f"data.sets=[{old}, {new}]", "--set", "name=seven",
                                          "--set", "schedule.max_steps=2", "--set", "optim.lr=1.0e-9",
                                          "--set", f"model.init_from={four}"]))
    m7, ck7 = seg.load_seg_checkpoint(tmp_path / "seven" / "last.pt")
    assert ck7["classes"] == list(seg.SEG_CLASSES) and ck7["model_config"]["num_classes"] == 7
    assert metrics["IoU"]["floor"] is not None and metrics["IoU"]["chair"] is not None
    # The object classes' classifier rows are the 4-class model's (a near-zero learning rate).
    w4, w7 = m4.net.classifier.high_classifier.weight, m7.net.classifier.high_classifier.weight
    assert w7.shape[0] == 7 and np.allclose(w7[:4].detach().numpy(), w4.detach().numpy(), atol=1e-4)
    # The static classes start from the background row (they split off from it).
    assert np.allclose(w7[4:].detach().numpy(), w4[:1].detach().numpy().repeat(3, 0), atol=1e-4)
