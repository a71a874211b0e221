"""Symmetry-aware learning: the loss and the evaluation's matching take the best labelling over
the object's symmetry group (tables) when asked, and are unchanged otherwise."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from edgemap.config import REPO_ROOT
from edgemap.schema import class_schema
from training import evaluate, train
from training.codec import HeatmapCodec
from training.data import TopDownDataset
from training.loss import heatmap_loss
from training.transforms import CropConfig


def _dataset(root, cls, split="train", size=64):
    return TopDownDataset(root / "annotations" / f"{split}.json", root / "images" / split, cls,
                          CropConfig(size, size, 1.25), HeatmapCodec(size, size, sigma=2.0), min_keypoints=0)


def _batch(ds, count=4):
    return torch.utils.data.default_collate([ds[i] for i in range(count)])


def test_the_groups_of_each_symmetry():
    table, chair = class_schema("table"), class_schema("chair")
    assert (chair.symmetry_permutations("none") == np.arange(6)).all()
    yaw2 = table.symmetry_permutations("yaw2")
    assert (yaw2[0] == np.arange(8)).all() and (yaw2[1] == [2, 3, 0, 1, 6, 7, 4, 5]).all()
    assert (yaw2[2] == yaw2[0]).all() and (yaw2[3] == yaw2[1]).all()  # padded cyclically to 4 rows
    assert len({tuple(r) for r in table.symmetry_permutations("yaw4")}) == 4


def test_best_loss_forgives_an_equivalent_labelling_and_only_that(tiny_table_coco, tiny_coco):
    ds = _dataset(tiny_table_coco, "table")
    b = _batch(ds)
    assert b["label_perms"].shape == (4, 4, 8)
    half = torch.as_tensor(class_schema("table").yaw_permutation(2))
    turned = b["heatmaps"][:, half]  # the half-turned labelling of every table: as right as the rule's
    rule = heatmap_loss(turned, b["heatmaps"], b["weights"])
    best = heatmap_loss(turned, b["heatmaps"], b["weights"], b["label_perms"])
    assert rule.item() > 1e-4 and best.item() < 1e-9
    swapped = b["heatmaps"][:, [1, 0, 2, 3, 4, 5, 6, 7]]  # a left-right swap is no symmetry of a table
    assert heatmap_loss(swapped, b["heatmaps"], b["weights"], b["label_perms"]).item() > 1e-5
    chairs = _batch(_dataset(tiny_coco, "chair"))
    pred = torch.rand_like(chairs["heatmaps"])
    assert torch.equal(heatmap_loss(pred, chairs["heatmaps"], chairs["weights"], chairs["label_perms"]),
                       heatmap_loss(pred, chairs["heatmaps"], chairs["weights"]))


def test_best_matching_scores_an_equivalent_labelling_as_right(tiny_table_coco):
    ds = _dataset(tiny_table_coco, "table", "val")
    gt = np.stack([ds.keypoints(a) for a in ds.anns])
    turned = gt[:, class_schema("table").yaw_permutation(2)]
    turned[..., 2] = 1.0  # confidences

    def ap(preds):
        results = [evaluate.result_entry(a, p, ds.category_id) for a, p in zip(ds.anns, preds)]
        return evaluate.coco_keypoint_ap(ds.coco, results, ds.schema, ds.category_id)["AP"]

    assert ap(turned) < 0.3
    relabelled, choice = evaluate.best_labelling(ds, turned)
    assert (choice % 2 == 1).all() and ap(relabelled) == pytest.approx(1.0)
    same, choice = evaluate.best_labelling(ds, np.concatenate([gt[..., :2], np.ones_like(gt[..., :1])], -1))
    assert (choice == 0).all() and np.allclose(same[..., :2], gt[..., :2])


def test_flip_test_aligns_the_flipped_labelling():
    table = class_schema("table")
    perms = table.symmetry_permutations("yaw2")[None]
    ref = np.random.default_rng(0).random((1, 8, 6, 5)).astype(np.float32)
    turned = ref[:, table.yaw_permutation(2)]
    assert np.array_equal(evaluate.align_labelling(ref, turned, perms), ref)


def test_a_run_with_the_best_loss_trains_and_evaluates_both_ways(tiny_table_coco, tmp_path):
    sets = {"data.root": tiny_table_coco, "data.cls": "table", "name": "sym", "output.dir": tmp_path,
            "model.input_width": 64, "model.input_height": 64, "optim.batch_size": 4, "data.workers": 0,
            "schedule.steps": 3, "schedule.warmup_steps": 1, "eval.every_epochs": 100, "loss.symmetry": "best"}
    argv = ["--config", str(REPO_ROOT / "configs" / "train.yaml")]
    for k, v in sets.items():
        argv += ["--set", f"{k}={v}"]
    metrics = train.main(train.get_args_parser().parse_args(argv))
    assert metrics["symmetry"] == {"matching": "best", "relabelled": metrics["symmetry"]["relabelled"]}
    log = [json.loads(line) for line in (tmp_path / "sym" / "log.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["loss"]) for r in log if r["kind"] == "train")
    ckpt = tmp_path / "sym" / "last.pt"
    oks = {}
    for mode in ("rule", "best"):
        out = tmp_path / f"{mode}.json"
        cmd = [sys.executable, "-m", "training.evaluate", "--model", str(ckpt),
               "--ann", str(tiny_table_coco / "annotations" / "val.json"), "--images",
               str(tiny_table_coco / "images" / "val"), "--out", str(out), "--metrics-out", str(tmp_path / f"m_{mode}.json"),
               "--workers", "0", "--flip-test", "--symmetry", mode]
        run = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True)
        assert run.returncode == 0, run.stderr
        m = json.loads((tmp_path / f"m_{mode}.json").read_text())
        assert m["symmetry"]["matching"] == mode and len(json.loads(out.read_text())) == 8
        oks[mode] = m["breakdown"]["mean_oks"]
    assert "best labelling over the symmetry group" in run.stdout
    assert oks["best"] >= oks["rule"] - 1e-9


def test_a_bad_symmetry_mode_names_the_field(tiny_table_coco, tmp_path):
    argv = ["--config", str(REPO_ROOT / "configs" / "train.yaml"), "--set", "loss.symmetry=always",
            "--set", f"output.dir={tmp_path}"]
    with pytest.raises(SystemExit, match="loss.symmetry"):
        train.main(train.get_args_parser().parse_args(argv))
