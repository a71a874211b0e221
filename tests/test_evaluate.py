"""Evaluation: the metric code, the CLI of docs/formats/cli.md, ONNX models."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from edgemap.config import REPO_ROOT
from edgemap.schema import class_schema
from training import evaluate, train
from training.data import load_coco
from training.model import checkpoint_card, load_checkpoint_model


@pytest.fixture(scope="module")
def checkpoint(tiny_coco, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    sets = {"data.root": tiny_coco, "name": "ev", "output.dir": out, "model.input_width": 64,
            "model.input_height": 96, "optim.batch_size": 8, "data.workers": 0, "schedule.max_steps": 3,
            "eval.every_epochs": 100}
    argv = ["--config", str(REPO_ROOT / "configs" / "train.yaml")]
    for k, v in sets.items():
        argv += ["--set", f"{k}={v}"]
    train.main(train.get_args_parser().parse_args(argv))
    return out / "ev" / "last.pt"


def test_ground_truth_as_prediction_scores_one(tiny_coco):
    coco = load_coco(tiny_coco / "annotations" / "val.json")
    schema = class_schema("chair")
    anns = coco.loadAnns(coco.getAnnIds())
    results = [evaluate.result_entry(a, np.asarray(a["keypoints"], float).reshape(-1, 3), 1) for a in anns]
    ap = evaluate.coco_keypoint_ap(coco, results, schema, 1)
    assert ap["AP"] == pytest.approx(1.0) and ap["AP50"] == pytest.approx(1.0) and ap["AP75"] == pytest.approx(1.0)
    preds = np.stack([np.asarray(a["keypoints"], float).reshape(-1, 3) for a in anns])
    px = evaluate.pixel_metrics(anns, preds, schema)
    assert px["PCK@0.05"] == 1.0 and px["mean_px_error"] == 0.0
    # Shifting every keypoint by a box-sized amount must fail the metric.
    far = [evaluate.result_entry(a, np.asarray(a["keypoints"], float).reshape(-1, 3) + [a["bbox"][2], 0, 0], 1)
           for a in anns]
    assert evaluate.coco_keypoint_ap(coco, far, schema, 1)["AP"] < 0.05


def test_area_is_optional(tiny_coco, tmp_path):
    data = json.loads((tiny_coco / "annotations" / "val.json").read_text())
    for a in data["annotations"]:
        for key in ("area", "segmentation", "T_cam_object", "instance_id", "num_keypoints"):
            a.pop(key)
    path = tmp_path / "plain.json"
    path.write_text(json.dumps(data))
    coco = load_coco(path)
    ann = coco.loadAnns(coco.getAnnIds())[0]
    assert ann["area"] == ann["bbox"][2] * ann["bbox"][3] and ann["num_keypoints"] > 0


def test_cli_writes_coco_results_and_overlays(tiny_coco, checkpoint, tmp_path):
    out = tmp_path / "results.json"
    cmd = [sys.executable, "-m", "training.evaluate", "--model", str(checkpoint),
           "--ann", str(tiny_coco / "annotations" / "val.json"), "--images", str(tiny_coco / "images" / "val"),
           "--out", str(out), "--flip-test", "--overlays", str(tmp_path / "overlays"), "--workers", "0",
           "--plot", str(tmp_path / "plots" / "breakdown.png")]
    proc = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "OKS AP" in proc.stdout and "AP50" in proc.stdout and "seat_back_left" in proc.stdout
    results = json.loads(out.read_text())
    assert len(results) == 8
    assert set(results[0]) == {"image_id", "category_id", "keypoints", "score"}
    assert all(len(r["keypoints"]) == 18 and r["category_id"] == 1 for r in results)
    coco = load_coco(tiny_coco / "annotations" / "val.json")
    coco.loadRes(results)  # pycocotools accepts the file
    assert len(list((tmp_path / "overlays").glob("*.jpg"))) == 8
    assert "where OKS is lost" in proc.stdout and "pose: upright" in proc.stdout
    import cv2

    plot = cv2.imread(str(tmp_path / "plots" / "breakdown.png"))
    assert plot is not None and plot.shape[0] > 100 and plot.shape[1] > 400


def test_onnx_model_with_card_matches_checkpoint(tiny_coco, checkpoint, tmp_path):
    model, ckpt = load_checkpoint_model(checkpoint)
    card = checkpoint_card(ckpt) | {"precision": "fp32"}
    onnx_path = tmp_path / "chair.onnx"
    x = torch.zeros(1, 3, 96, 64)
    torch.onnx.export(model, (x,), str(onnx_path), input_names=["image"], output_names=["heatmaps"],
                      dynamic_axes={"image": {0: "batch"}, "heatmaps": {0: "batch"}}, opset_version=17, dynamo=False)
    (tmp_path / "chair.json").write_text(json.dumps(card))
    common = ["--ann", str(tiny_coco / "annotations" / "val.json"), "--images", str(tiny_coco / "images" / "val"),
              "--workers", "0"]
    parser = evaluate.get_args_parser()
    m_onnx = evaluate.main(parser.parse_args(["--model", str(onnx_path), "--out", str(tmp_path / "a.json"), *common]))
    m_torch = evaluate.main(parser.parse_args(["--model", str(checkpoint), "--out", str(tmp_path / "b.json"), *common]))
    assert len(json.loads((tmp_path / "a.json").read_text())) == 8
    assert m_onnx["AP"] == pytest.approx(m_torch["AP"], abs=1e-3)
    # The same heatmaps from both runtimes (a barely trained net has flat maps, so compare maps).
    crops = np.random.default_rng(0).normal(size=(2, 3, 96, 64)).astype(np.float32)
    hm_onnx = evaluate.load_predictor(onnx_path).infer(crops)
    hm_torch = evaluate.load_predictor(checkpoint).infer(crops)
    assert hm_onnx.shape == (2, 6, 24, 16)
    assert np.abs(hm_onnx - hm_torch).max() < 1e-4 * max(1.0, np.abs(hm_torch).max())


def test_onnx_without_card_names_the_missing_file(tmp_path):
    (tmp_path / "m.onnx").write_bytes(b"")
    with pytest.raises(SystemExit, match="model card not found"):
        evaluate.load_predictor(tmp_path / "m.onnx")


def test_upright_subset_keeps_the_level_objects(tiny_coco):
    from scipy.spatial.transform import Rotation

    from training.codec import HeatmapCodec
    from training.data import TopDownDataset
    from training.transforms import CropConfig

    ds = TopDownDataset(tiny_coco / "annotations" / "val.json", tiny_coco / "images" / "val", "chair",
                        CropConfig(64, 96), HeatmapCodec(64, 96), augment=None, min_keypoints=0)
    a = ds.anns[0]
    image = ds.coco.imgs[a["image_id"]]
    assert evaluate.tilt_deg(a, image) < 5.0  # the generator's chairs stand on the floor
    # The same chair laid on its back: its seat normal turns horizontal.
    T = np.asarray(image["T_world_cam"], float).reshape(4, 4)
    kp_world = np.asarray(a["keypoints_3d"], float).reshape(-1, 3) @ T[:3, :3].T
    tipped = kp_world @ Rotation.from_euler("y", 90, degrees=True).as_matrix().T @ T[:3, :3]  # back to camera axes
    assert evaluate.tilt_deg({**a, "keypoints_3d": tipped.reshape(-1).tolist()}, image) == pytest.approx(90.0, abs=1e-6)
    assert evaluate.tilt_deg({k: v for k, v in a.items() if k != "keypoints_3d"}, image) is None
    # Ground truth as the prediction: the upright subset scores one as well.
    results = [evaluate.result_entry(x, np.asarray(x["keypoints"], float).reshape(-1, 3), ds.category_id) for x in ds.anns]
    preds = np.stack([np.asarray(x["keypoints"], float).reshape(-1, 3) for x in ds.anns])
    u = evaluate.upright_metrics(ds, results, preds)
    assert u["annotations"] == u["of"] == len(ds.anns) and u["AP"] == pytest.approx(1.0) and u["mean_px_error"] == 0.0


def test_breakdown_puts_the_missing_oks_where_the_errors_are(tiny_coco):
    from pycocotools.cocoeval import COCOeval

    from training.codec import HeatmapCodec
    from training.data import TopDownDataset
    from training.transforms import CropConfig

    ds = TopDownDataset(tiny_coco / "annotations" / "val.json", tiny_coco / "images" / "val", "chair",
                        CropConfig(64, 96), HeatmapCodec(64, 96), augment=None, min_keypoints=0)
    preds = np.stack([np.asarray(x["keypoints"], float).reshape(-1, 3) for x in ds.anns])
    preds[0, :, 0] += 0.1 * ds.anns[0]["bbox"][2]  # one annotation off by a tenth of its box
    results = [evaluate.result_entry(a, p, ds.category_id) for a, p in zip(ds.anns, preds)]
    oks, counted = evaluate.object_oks(ds.anns, preds, ds.schema)
    assert counted.all() and np.allclose(oks[1:], 1.0) and 0.0 < oks[0] < 0.99
    # The same OKS as pycocotools' matrix for that annotation's image.
    dt = ds.coco.loadRes([dict(results[0])])  # loadRes adds fields in place
    ev = COCOeval(ds.coco, dt, iouType="keypoints")
    ev.params.kpt_oks_sigmas = ds.schema.sigmas
    ev.params.imgIds = [ds.anns[0]["image_id"]]
    ev._prepare()
    gts = ev._gts[ds.anns[0]["image_id"], ds.category_id]
    col = [g["id"] for g in gts].index(ds.anns[0]["id"])
    # (results hold keypoints rounded to 1e-3 px)
    assert ev.computeOks(ds.anns[0]["image_id"], ds.category_id)[0, col] == pytest.approx(oks[0], abs=1e-3)

    b = evaluate.breakdown_metrics(ds, results, preds)
    assert b["mean_oks"] == pytest.approx(oks.mean())
    assert {"pose", "image border", "occluded keypoints", "box side"} <= set(b["groups"])
    groups = evaluate.breakdown_groups(ds)
    for factor, rows in b["groups"].items():
        assert sum(r["annotations"] for r in rows.values()) == len(ds.anns)
        assert sum(r["share_of_missing_oks"] for r in rows.values()) == pytest.approx(1.0)
        for name, r in rows.items():  # all of it in the group that holds annotation 0
            assert r["share_of_missing_oks"] == pytest.approx(float(groups[factor][name][0]))
            assert r["AP"] == pytest.approx(1.0) or groups[factor][name][0]
    assert "where OKS is lost" in evaluate.format_metrics({**evaluate.pixel_metrics(ds.anns, preds, ds.schema),
                                                           "AP": 1, "AP50": 1, "AP75": 1, "AR": 1,
                                                           "annotations": 8, "breakdown": b})


def test_turns_from_the_labels_or_a_turn_model(tiny_coco, checkpoint, tmp_path):
    from export import turns
    from training import orientation

    base = ["--model", str(checkpoint), "--ann", str(tiny_coco / "annotations" / "val.json"),
            "--images", str(tiny_coco / "images" / "val"), "--workers", "0"]
    plain = evaluate.main(evaluate.get_args_parser().parse_args(base + ["--out", str(tmp_path / "a.json")]))
    labelled = evaluate.main(evaluate.get_args_parser().parse_args(base + ["--out", str(tmp_path / "b.json"),
                                                                          "--turns", "label"]))
    # Standing chairs: the labels turn none, so nothing changes.
    assert labelled["turns"] == {"source": "label", "turned": 0} and labelled["AP"] == plain["AP"]
    run = tmp_path / "turn"
    orientation.main(["train", "--class", "chair", "--train", str(tiny_coco), "--val", str(tiny_coco), "--out", str(run),
                      "--steps", "2", "--batch-size", "4", "--eval-every", "2", "--input-size", "64", "--workers", "0"])
    turns.main(["--checkpoint", str(run / "last.pt"), "--out", str(run / "turn.onnx")])
    m = evaluate.main(evaluate.get_args_parser().parse_args(base + ["--out", str(tmp_path / "c.json"),
                                                                   "--turns", str(run / "turn.onnx")]))
    assert m["turns"]["source"].endswith("turn.onnx") and 0 <= m["turns"]["turned"] <= 8
    with pytest.raises(SystemExit, match="turn model file not found"):
        evaluate.main(evaluate.get_args_parser().parse_args(base + ["--out", str(tmp_path / "d.json"),
                                                               "--turns", str(tmp_path / "none.onnx")]))


def test_a_model_trained_on_turned_crops_says_so(tiny_coco, tmp_path):
    sets = {"data.root": tiny_coco, "name": "tu", "output.dir": tmp_path, "model.input_width": 64,
            "model.input_height": 96, "optim.batch_size": 8, "data.workers": 0, "schedule.max_steps": 1,
            "eval.every_epochs": 100, "data.turns": "label"}
    argv = ["--config", str(REPO_ROOT / "configs" / "train.yaml")]
    for k, v in sets.items():
        argv += ["--set", f"{k}={v}"]
    train.main(train.get_args_parser().parse_args(argv))
    _, ckpt = load_checkpoint_model(tmp_path / "tu" / "last.pt")
    assert checkpoint_card(ckpt)["crop"]["upright_turns"] is True
