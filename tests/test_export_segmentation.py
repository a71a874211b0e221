"""export/segmentation.py: the SegNet checkpoint as ONNX FP32 / FP16 / INT8 in the zoo, with cards,
checked against PyTorch and read by the runtime's OnnxSegmenter."""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from edgemap.config import CONFIG_DIR
from edgemap.schema import OBJECT_SEG_CLASSES as SEG_CLASSES  # the 4-class model these tests export
from training.segmentation import SegModelConfig, SegNet
from training.transforms import IMAGENET_MEAN, IMAGENET_STD

W, H = 64, 48


def tiny_seg_checkpoint(data_root: Path, seed: int = 0) -> dict:
    """A random-weight 64x48 SegNet in a checkpoint dict shaped like training.segmentation's, its
    run config naming the rendered chair set. BatchNorm statistics come from a few forward passes,
    so the logits have a real range to compare."""
    torch.manual_seed(seed)
    mc = SegModelConfig(input_width=W, input_height=H, inter_channels=16)
    model = SegNet(mc)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.momentum = None  # cumulative average over the passes below
    model.train()
    with torch.no_grad():
        for _ in range(3):
            model(torch.randn(4, 3, H, W))
    model.eval()
    run_cfg = {"name": "tiny_seg", "seed": 0, "model": asdict(mc),
               "data": {"workers": 0, "sets": [{"root": str(data_root), "cls": "chair", "train_split": "train",
                                                "val_split": "val"}]}}
    return {"model_config": asdict(mc), "state_dict": model.state_dict(), "step": 7, "epoch": 1, "config": run_cfg,
            "classes": list(SEG_CLASSES), "metrics": {"mIoU": 0.1},
            "preprocess": {"color_order": "RGB", "mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD),
                           "resize": "whole image to input size (cv2.INTER_AREA)"}}


def seg_args(ckpt: Path, out: Path, *extra: str):
    from export.segmentation import get_args_parser

    sets = ["segmentation.compare_images=4", "segmentation.calibration_images=8", "segmentation.eval_batch_size=8",
            "segmentation.instance_images=4", "segmentation.input_width=null", "segmentation.input_height=null",
            "segmentation.compute=tiny test model", "latency.warmup=1", "latency.runs=3", *extra]
    argv = ["--config", str(CONFIG_DIR / "export.yaml"), "--checkpoint", str(ckpt), "--out", str(out), "--no-progress"]
    for s in sets:
        argv += ["--set", s]
    return get_args_parser().parse_args(argv)


@pytest.fixture(scope="module")
def seg_zoo(tiny_coco, tmp_path_factory):
    """The tiny model exported into a zoo folder, with a gate every INT8 model passes."""
    from export.segmentation import main

    root = tmp_path_factory.mktemp("seg_zoo")
    ckpt_path = root / "seg.pt"
    torch.save(tiny_seg_checkpoint(tiny_coco), ckpt_path)
    out = root / "zoo"
    args = seg_args(ckpt_path, out, "segmentation.int8_max_miou_drop_points=100")
    results = main(args)
    return {"out": out, "ckpt": ckpt_path, "args": args, "results": results}


def load_model(ckpt_path: Path):
    from training.segmentation import load_seg_checkpoint

    return load_seg_checkpoint(ckpt_path)[0]


def test_every_precision_matches_pytorch_and_cards_say_how_to_run_it(seg_zoo, tiny_coco):
    import training.segmentation as seg

    out, res = seg_zoo["out"], seg_zoo["results"]
    assert res["published"] == ["fp32", "fp16", "int8"]
    checks = res["checks"]
    scale = checks["fp32"]["max_abs_reference"]
    assert scale > 0.1 and checks["fp32"]["images"] == 4
    assert checks["fp32"]["max_abs_diff"] < 1e-4 * scale and checks["fp32"]["argmax_agreement"] > 0.999
    assert checks["fp16"]["max_abs_diff"] < 2e-2 * scale and checks["fp16"]["argmax_agreement"] > 0.95
    assert checks["int8"]["max_abs_diff"] > checks["fp32"]["max_abs_diff"]  # it really is quantized
    ckpt_sha = hashlib.sha256(seg_zoo["ckpt"].read_bytes()).hexdigest()
    for p in ("fp32", "fp16", "int8"):
        onnx_path = out / f"segmentation_{p}.onnx"
        card = json.loads(onnx_path.with_suffix(".json").read_text())
        assert card["task"] == "semantic_segmentation" and card["precision"] == p
        assert card["model_file"] == onnx_path.name
        assert card["sha256"] == hashlib.sha256(onnx_path.read_bytes()).hexdigest()
        assert card["classes"] == list(SEG_CLASSES)
        assert (card["input_width"], card["input_height"], card["color_order"]) == (W, H, "RGB")
        assert card["mean"] == pytest.approx(list(IMAGENET_MEAN)) and card["std"] == pytest.approx(list(IMAGENET_STD))
        assert "INTER_AREA" in card["resize"]["method"]
        assert card["input"] == {"name": "input", "shape": ["batch", 3, H, W], "dtype": "float32", "layout": "NCHW"}
        assert card["output"]["name"] == "logits" and card["output"]["layout"] == "NCHW"
        assert card["output"]["shape"] == ["batch", len(SEG_CLASSES), H, W]
        assert card["output"]["resolution"].startswith("input/1")
        m = card["metrics"]
        assert 0.0 <= m["mIoU"] <= 1.0 and 0.0 <= m["pixel_accuracy"] <= 1.0
        assert set(m["IoU"]) == set(SEG_CLASSES) and m["IoU"]["table"] in (None, 0.0)  # a chair-only set
        assert m["images"] == 8 and m["split"][0].endswith("val.json") and "vs_pytorch" in m
        assert card["latency"]["batch_1"]["median_ms"] > 0 and card["machine"]["cpu"]
        td = card["training_data"]
        assert td["image_count"] == 16 and td["roots"] == [str(tiny_coco)] and td["compute"] == "tiny test model"
        assert card["compute"] == "tiny test model"
        assert card["source_checkpoint"]["sha256"] == ckpt_sha and card["source_checkpoint"]["step"] == 7
        assert card["export"]["opset"] == 17 and card["export"]["settings_sha256"]
        assert card["zoo"]["published"] == ["fp32", "fp16", "int8"]
        if hasattr(seg, "evaluate_instances"):
            assert m["instances"]["images"] == 4 and "box_AP" in m["instances"]["components"]
    int8 = json.loads((out / "segmentation_int8.json").read_text())
    assert int8["quantization"]["graph"]["zero_points"]["nonzero"] == 0 and int8["quantization"]["gate"]["passed"]
    assert not list(out.glob(".staging*")) and not list(out.glob(".*latency*"))


def test_dynamic_batch_axis(seg_zoo):
    from export.onnx_export import onnx_session

    sess = onnx_session(seg_zoo["out"] / "segmentation_fp32.onnx")
    assert sess.get_inputs()[0].name == "input" and sess.get_outputs()[0].name == "logits"
    for n in (1, 3):
        y = sess.run(["logits"], {"input": np.zeros((n, 3, H, W), np.float32)})[0]
        assert y.shape == (n, len(SEG_CLASSES), H, W)


def test_runtime_segmenter_reads_the_export(seg_zoo, tiny_coco):
    from runtime.edge.segmentation import OnnxSegmenter

    bgr = cv2.imread(str(sorted((tiny_coco / "images" / "val").glob("*.jpg"))[0]))
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    seg = OnnxSegmenter(seg_zoo["out"] / "segmentation_fp32.onnx")
    labels = seg.labels(rgb)
    assert labels.shape == rgb.shape[:2] and labels.max() < len(SEG_CLASSES)
    # The same pixels as PyTorch, read as the card says: the image resized with INTER_AREA and
    # normalised, softmax, probabilities resized bilinearly to the image, argmax.
    x = cv2.resize(rgb, (W, H), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    x = ((x - np.float32(IMAGENET_MEAN)) / np.float32(IMAGENET_STD)).transpose(2, 0, 1)[None]
    with torch.no_grad():
        prob = torch.softmax(load_model(seg_zoo["ckpt"])(torch.from_numpy(np.ascontiguousarray(x))), 1)[0].numpy()
    expected = np.stack([cv2.resize(q, rgb.shape[1::-1], interpolation=cv2.INTER_LINEAR) for q in prob]).argmax(0)
    assert (labels == expected).mean() > 0.999


def test_class_weights_shift_the_decision_towards_a_class(seg_zoo, tiny_coco):
    """segmenter.class_weights multiply the class probabilities (renormalised): a large chair
    weight makes chair every pixel's label, a neutral mapping changes nothing, bad ones are refused."""
    from edgemap.config import ConfigError
    from runtime.edge.segmentation import OnnxSegmenter

    rgb = cv2.cvtColor(cv2.imread(str(sorted((tiny_coco / "images" / "val").glob("*.jpg"))[0])), cv2.COLOR_BGR2RGB)
    path = seg_zoo["out"] / "segmentation_fp32.onnx"
    plain = OnnxSegmenter(path)
    p = plain.probabilities(rgb)
    assert np.array_equal(OnnxSegmenter(path, class_weights={"chair": 1}).labels(rgb), plain.labels(rgb))
    chair = SEG_CLASSES.index("chair")
    shifted = OnnxSegmenter.from_config(path, {"class_weights": {"chair": 1e6}})
    q = shifted.probabilities(rgb)
    assert np.allclose(q.sum(0), 1, atol=1e-4) and (shifted.labels(rgb) == chair).all()
    # Probabilities times the weights, renormalised (at the network's resolution, then resized).
    w = np.ones(len(SEG_CLASSES), np.float32)
    w[chair] = 3
    r = OnnxSegmenter(path, class_weights={"chair": 3}).probabilities(rgb)
    assert np.allclose(r, p * w[:, None, None] / (p * w[:, None, None]).sum(0), atol=2e-3)
    for bad, field in (({"sofa": 2}, "class_weights.sofa"), ({"chair": 0}, "class_weights.chair"),
                       ([1, 2], "class_weights")):
        with pytest.raises(ConfigError, match=f"segmenter.{field}"):
            OnnxSegmenter.from_config(path, {"class_weights": bad})


def test_zoo_index_lists_the_segmentation_model(seg_zoo):
    out = seg_zoo["out"]
    readme = (out / "README.md").read_text()
    row = next(line for line in readme.splitlines() if line.startswith("| segmentation_fp32.onnx"))
    card = json.loads((out / "segmentation_fp32.json").read_text())
    assert f"{card['metrics']['mIoU']:.4f}" in row and f"{W}x{H}" in row
    assert "mIoU (val)" in readme
    script = (out / "build_engines.sh").read_text()
    assert "build_seg segmentation_int8.onnx segmentation_int8.engine 48 64 --int8 --fp16" in script
    assert "build_seg segmentation_fp32.onnx segmentation_fp16.engine 48 64 --fp16" in script
    assert "--optShapes=input:1x3x${h}x${w}" in script
    sums = dict(line.split("  ")[::-1] for line in (out / "SHA256SUMS").read_text().splitlines())
    assert set(sums) >= {f"segmentation_{p}.{s}" for p in ("fp32", "fp16", "int8") for s in ("onnx", "json")}
    for name, digest in sums.items():
        assert hashlib.sha256((out / name).read_bytes()).hexdigest() == digest


def test_rerun_is_idempotent(seg_zoo, capsys):
    from export.segmentation import main

    before = {p.name: p.read_bytes() for p in seg_zoo["out"].iterdir()}
    assert main(seg_zoo["args"]) == {"skipped": True}
    assert "up to date" in capsys.readouterr().out
    assert {p.name: p.read_bytes() for p in seg_zoo["out"].iterdir()} == before


def test_zoo_refuses_int8_that_fails_the_miou_gate(seg_zoo, tmp_path):
    """export.zoo with only the segmentation model, and a limit no INT8 model can meet: no INT8
    file (a stale one from before is removed), the refusal in the cards and the README."""
    from export.zoo import get_args_parser, main

    out = tmp_path / "zoo"
    out.mkdir()
    for suffix in (".onnx", ".json"):
        (out / f"segmentation_int8{suffix}").write_bytes((seg_zoo["out"] / f"segmentation_int8{suffix}").read_bytes())
    sets = [f"out={out}", "classes=null", f"segmentation.checkpoint={seg_zoo['ckpt']}",
            "segmentation.input_width=null", "segmentation.input_height=null",
            "segmentation.int8_max_miou_drop_points=-100", "segmentation.compare_images=2",
            "segmentation.int8_candidates=[{calibrate: minmax, float_se: true}]",
            "segmentation.calibration_images=4", "segmentation.instance_images=1", "latency.warmup=1", "latency.runs=3"]
    argv = ["--config", str(CONFIG_DIR / "export.yaml"), "--no-progress"] + [a for s in sets for a in ("--set", s)]
    res = main(get_args_parser().parse_args(argv))["segmentation"]
    assert res["published"] == ["fp32", "fp16"] and res["int8"]["published"] is False
    assert not (out / "segmentation_int8.onnx").exists() and not (out / "segmentation_int8.json").exists()
    card = json.loads((out / "segmentation_fp32.json").read_text())
    assert card["zoo"]["int8"]["published"] is False and "not published" in card["zoo"]["int8"]["reason"]
    cand = card["zoo"]["int8"]["candidates"][0]
    assert "mIoU" in card["zoo"]["int8"]["reason"] and (cand["calibrate"], cand["float_se"]) == ("minmax", True)
    readme = (out / "README.md").read_text()
    assert "- segmentation: INT8 mIoU" in readme and "OKS AP" not in readme  # no keypoint models here
    assert "segmentation_int8" not in (out / "build_engines.sh").read_text()
    assert "segmentation_fp32.onnx" in (out / "SHA256SUMS").read_text()


def test_instance_metrics_hook(seg_zoo, monkeypatch):
    """With training.segmentation.evaluate_instances present, its result goes under
    metrics.instances, called with an image -> probabilities predictor around the ONNX model."""
    import training.segmentation as seg
    from export.segmentation import OnnxLogits, evaluate_model, split_sets

    calls = []

    def fake(predict, sets, **kw):
        calls.append(kw)
        prob = predict(np.zeros((96, 128, 3), np.uint8))
        return {"components": {"box_AP": 0.25}, "shape": list(prob.shape), "sum": float(prob.sum(0).mean())}

    ckpt = torch.load(seg_zoo["ckpt"], weights_only=False)
    sets = split_sets(ckpt, "val_split")
    monkeypatch.delattr(seg, "evaluate_instances", raising=False)
    assert "instances" not in evaluate_model(load_model(seg_zoo["ckpt"]), ckpt, sets)
    monkeypatch.setattr(seg, "evaluate_instances", fake, raising=False)
    m = evaluate_model(OnnxLogits(seg_zoo["out"] / "segmentation_fp32.onnx"), ckpt, sets, instance_images=3)
    assert m["instances"]["components"] == {"box_AP": 0.25} and calls[0]["max_images"] == 3
    assert m["instances"]["shape"] == [len(SEG_CLASSES), 96, 128] and m["instances"]["sum"] == pytest.approx(1.0)


def test_zoo_models_picks_segmentation_by_precision(tmp_path):
    from runtime.zoo import zoo_models

    for p in ("fp16", "fp32", "int8"):
        (tmp_path / f"segmentation_{p}.onnx").write_bytes(b"")
        (tmp_path / f"segmentation_{p}.json").write_text("{}")
    assert Path(zoo_models(tmp_path)[1]).name == "segmentation_fp32.onnx"
    assert Path(zoo_models(tmp_path, "int8")[1]).name == "segmentation_int8.onnx"
    (tmp_path / "segmentation_int8.json").unlink()  # refused INT8: no card
    assert Path(zoo_models(tmp_path, "int8")[1]).name == "segmentation_fp32.onnx"


def test_export_for_a_larger_input_than_training(seg_zoo, tmp_path):
    """The fully convolutional network exported for another input size: graph and card agree."""
    from export.segmentation import main

    out = tmp_path / "zoo"
    args = seg_args(seg_zoo["ckpt"], out, "segmentation.input_width=96", "segmentation.input_height=64",
                    "segmentation.int8_candidates=[]")
    main(args)
    card = json.loads((out / "segmentation_fp32.json").read_text())
    assert (card["input_width"], card["input_height"]) == (96, 64)
    import onnxruntime as ort

    sess = ort.InferenceSession(str(out / "segmentation_fp32.onnx"), providers=["CPUExecutionProvider"])
    assert sess.get_inputs()[0].shape[2:] == [64, 96]


def test_training_data_leaves_out_validation_only_sets(tiny_coco):
    """A set with train_split: null only validated the model: the card's training data is the
    other sets, and the warm start it came from is named."""
    from export.segmentation import seg_training_data

    ckpt = tiny_seg_checkpoint(tiny_coco)
    ckpt["config"]["data"]["sets"].append({"root": "elsewhere/val_only", "cls": "chair", "train_split": None,
                                           "val_split": "val"})
    ckpt["config"]["model"]["init_from"] = "assets/zoo/segmentation_fp32.onnx"
    td = seg_training_data(ckpt, "tiny")
    assert td["roots"] == [str(tiny_coco)] and td["image_count"] == 16
    assert td["initialised_from"] == "assets/zoo/segmentation_fp32.onnx"


def test_training_data_describes_recording_sets_and_they_validate(tiny_coco):
    """A folder of BEHAVE recordings (format behave) in the run config: the card counts its
    frames and sequences, and the export's validation reads it."""
    from export.segmentation import seg_training_data, split_sets
    from sample_paths import BEHAVE_SAMPLE

    sample = str(BEHAVE_SAMPLE)
    ckpt = tiny_seg_checkpoint(tiny_coco)
    ckpt["config"]["data"]["sets"].append({"root": sample, "format": "behave", "train_split": "all", "val_split": "all"})
    td = seg_training_data(ckpt, "tiny")
    rec = td["sets"][1]
    assert rec["format"] == "behave" and rec["image_count"] == 12 and rec["sequences"] == 1
    assert td["image_count"] == 16 + 12
    val = split_sets(ckpt, "val_split")
    assert len(val) == 2 and len(val[1]) == 12 and val[1][0]["labels"].shape == (H, W)
