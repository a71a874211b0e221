"""export/: ONNX FP32 / FP16 / INT8 against PyTorch, the QDQ graph, the gate, cards and the zoo."""
from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from export.card import missing_fields
from export.gate import int8_gate
from export.onnx_export import compare, export_onnx
from export.quantize import dataset_crops, inspect_qdq, quantize_int8, to_fp16
from edgemap.config import CONFIG_DIR, REPO_ROOT
from edgemap.schema import SCHEMA_VERSION, class_schema
from training.model import ModelConfig, SimpleBaseline, checkpoint_card, load_checkpoint_model
from training.transforms import IMAGENET_MEAN, IMAGENET_STD

SIZE = 64


def tiny_checkpoint(data_root: Path, seed: int = 0) -> dict:
    """A random-weight 64x64 chair model in a checkpoint dict shaped like training.train's.

    The head's tiny initial weights are replaced by ordinary ones, and the BatchNorm statistics
    are set from a few forward passes, so the heatmaps have a real dynamic range to compare."""
    torch.manual_seed(seed)
    cfg = ModelConfig(num_keypoints=6, input_width=SIZE, input_height=SIZE)
    model = SimpleBaseline(cfg)
    for m in list(model.head.modules()) + [model.final]:
        if isinstance(m, (torch.nn.Conv2d, torch.nn.ConvTranspose2d)):
            torch.nn.init.kaiming_normal_(m.weight)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.momentum = None  # cumulative average over the passes below
    model.train()
    with torch.no_grad():
        for _ in range(4):
            model(torch.randn(8, 3, SIZE, SIZE))
    model.eval()
    schema = class_schema("chair")
    run_cfg = {"name": "tiny", "data": {"root": str(data_root), "cls": "chair", "train_split": "train",
                                        "val_split": "val"}, "crop": {"padding": 1.25},
               "augment": {"flip_prob": 0.5}}
    return {
        "model_config": cfg.to_dict(), "state_dict": model.state_dict(), "step": 10, "epoch": 1, "config": run_cfg,
        "class": "chair", "keypoint_names": list(schema.keypoints), "schema_version": SCHEMA_VERSION,
        "codec": {"stride": 4, "sigma": 1.5, "blur_kernel": 5},
        "preprocess": {"color_order": "RGB", "mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD), "padding": 1.25},
        "metrics": {"AP": 0.0}, "data": {"root": str(data_root), "train_annotations": 16, "train_images": 16,
                                        "val_annotations": 8},
    }


@pytest.fixture(scope="module")
def exported(tiny_coco, tmp_path_factory):
    """The tiny model exported in every precision, with validation crops of the rendered set."""
    out = tmp_path_factory.mktemp("export")
    ckpt = tiny_checkpoint(tiny_coco)
    model = SimpleBaseline(ModelConfig(**ckpt["model_config"]))
    model.load_state_dict(ckpt["state_dict"])
    model.eval()
    card = checkpoint_card(ckpt)
    rng = np.random.default_rng(0)
    crops = dataset_crops(tiny_coco / "annotations/val.json", tiny_coco / "images/val", card, 8, rng)
    calib = dataset_crops(tiny_coco / "annotations/train.json", tiny_coco / "images/train", card, 16, rng)
    fp32 = export_onnx(model, out / "m_fp32.onnx", (SIZE, SIZE))
    files = {"fp32": fp32, "fp16": to_fp16(fp32, out / "m_fp16.onnx")}
    for mode in ("per_tensor", "per_channel", "exclude"):
        files[f"int8_{mode}"] = quantize_int8(fp32, out / f"m_int8_{mode}.onnx", calib, "minmax", mode)
    files["int8_float_parts"] = quantize_int8(fp32, out / "m_int8_float_parts.onnx", calib, "minmax", "per_tensor",
                                              float_ends=True, float_se=True)
    files["int8_conv_inputs"] = quantize_int8(fp32, out / "m_int8_conv_inputs.onnx", calib, "minmax", "per_tensor",
                                              float_conv_outputs=True, conv_only=True)
    files["int8_subpixel"] = quantize_int8(fp32, out / "m_int8_subpixel.onnx", calib, "minmax", "subpixel",
                                           float_conv_outputs=True, conv_only=True)
    return {"model": model, "files": files, "crops": crops, "ckpt": ckpt}


def test_every_precision_matches_pytorch_on_real_crops(exported):
    crops = exported["crops"]
    assert crops.shape == (8, 3, SIZE, SIZE) and crops.dtype == np.float32
    res = {p: compare(exported["model"], f, crops) for p, f in exported["files"].items()}
    scale = res["fp32"]["max_abs_reference"]
    assert scale > 0.1  # the heatmaps have a real range, so the tolerances below mean something
    assert res["fp32"]["max_abs_diff"] < 1e-4 * scale
    assert res["fp16"]["max_abs_diff"] < 2e-2 * scale
    for mode in ("per_tensor", "per_channel", "exclude"):
        r = res[f"int8_{mode}"]
        # A random-weight network spreads rounding widely: on this model single cells move by up
        # to 0.54 of the range (AMD EPYC, AVX2; under 0.5 on an Intel Xeon),
        # the 99th percentile by 0.25, the median by 0.02. A wrong scale or zero point moves
        # whole maps by about the range.
        assert r["max_abs_diff"] < 0.75 * scale, mode
        assert r["mean_abs_diff"] < 0.1 * scale, mode
        assert r["max_abs_diff"] > res["fp32"]["max_abs_diff"]  # it really is quantized


def test_every_export_is_tensorrt_clean(exported):
    """Full onnx.checker check (sorted nodes, consistent shapes) and float Conv biases in INT8."""
    import onnx

    for precision, path in exported["files"].items():
        model = onnx.load(str(path))
        onnx.checker.check_model(model, full_check=True)
        inits = {i.name: i.data_type for i in model.graph.initializer}
        int32 = [n.name for n in model.graph.node
                 if n.op_type == "DequantizeLinear" and inits.get(n.input[0]) == onnx.TensorProto.INT32]
        assert int32 == [], precision
        if precision.startswith("int8"):
            convs = [n for n in model.graph.node if n.op_type == "Conv" and len(n.input) > 2]
            assert convs and all(inits.get(n.input[2]) == onnx.TensorProto.FLOAT for n in convs), precision


def test_dynamic_batch_axis(exported):
    from export.onnx_export import onnx_session, run_onnx

    sess = onnx_session(exported["files"]["fp32"])
    assert sess.get_inputs()[0].name == "input" and sess.get_outputs()[0].name == "heatmaps"
    for n in (1, 6):
        assert run_onnx(sess, exported["crops"][:n]).shape == (n, 6, SIZE // 4, SIZE // 4)


def test_int8_graph_is_symmetric_and_axes_are_as_documented(exported):
    expected_deconv = {"per_tensor": "per_tensor", "per_channel": "axis_1", "exclude": "float"}
    for mode, storage in expected_deconv.items():
        report = inspect_qdq(exported["files"][f"int8_{mode}"])
        assert report["zero_points"]["tensors"] > 50
        assert report["zero_points"]["nonzero"] == 0, mode
        assert report["op_counts"]["QuantizeLinear"] > 0 and report["op_counts"]["DequantizeLinear"] > 0
        # Conv weights per output channel (axis 0 of (Cout, Cin/g, kh, kw)).
        assert set(report["weights"]["Conv"]) == {"axis_0"}, mode
        assert report["weights"]["ConvTranspose"] == {storage: 3}, mode
        assert "BatchNormalization" not in report["op_counts"]  # folded by quant_pre_process


def test_int8_can_keep_sensitive_parts_in_float(exported):
    import onnx

    report = inspect_qdq(exported["files"]["int8_float_parts"])
    assert report["zero_points"]["nonzero"] == 0
    full = inspect_qdq(exported["files"]["int8_per_tensor"])
    se_convs = sum("/fc1/" in n.name or "/fc2/" in n.name for n in onnx.load(str(exported["files"]["fp32"])).graph.node)
    assert se_convs > 0
    # The stem, the heatmap layer and every squeeze-and-excitation convolution stay float.
    assert report["weights"]["Conv"]["float"] == 2 + se_convs
    assert report["weights"]["Conv"]["axis_0"] == full["weights"]["Conv"]["axis_0"] - 2 - se_convs


def test_int8_with_tensorrt_placement_rounds_only_convolution_inputs(exported):
    import onnx

    path = exported["files"]["int8_conv_inputs"]
    report = inspect_qdq(path)
    assert report["zero_points"]["nonzero"] == 0
    graph = onnx.load(str(path)).graph
    convs = [n for n in graph.node if n.op_type in ("Conv", "ConvTranspose")]
    producer = {o: n for n in graph.node for o in n.output}
    # One QuantizeLinear per convolution input (activations), weights stored as INT8 + DequantizeLinear.
    assert report["op_counts"]["QuantizeLinear"] == len(convs)
    for n in convs:
        assert producer[n.input[0]].op_type == "DequantizeLinear", n.name
    # Every rounded activation is a convolution's input (a residual Add may read the same
    # rounded tensor); the outputs of Add, Mul, HardSwish and the pools are never rounded.
    conv_inputs = {n.input[0] for n in convs}
    for n in graph.node:
        if n.op_type == "DequantizeLinear" and producer.get(n.input[0], n).op_type == "QuantizeLinear":
            assert n.output[0] in conv_inputs, n.name
    assert producer[graph.output[0].name].op_type == "Conv"
    assert set(report["weights"]["Conv"]) == {"axis_0"} and report["weights"]["ConvTranspose"] == {"per_tensor": 3}
    r = compare(exported["model"], path, exported["crops"])
    assert 1e-3 * r["max_abs_reference"] < r["mean_abs_diff"] < 0.1 * r["max_abs_reference"]  # rounded, same function


def test_gate_refuses_a_drop_over_one_and_a_half_points():
    assert int8_gate(0.700, 0.690).passed
    assert int8_gate(0.700, 0.685).passed  # exactly 1.5 points
    assert int8_gate(0.500, 0.520).passed  # INT8 better
    refused = int8_gate(0.700, 0.684)
    assert not refused.passed and refused.drop_points == pytest.approx(1.6)
    assert "not published" in refused.reason
    assert not int8_gate(0.7, 0.69, max_drop_points=0.5).passed
    with pytest.raises(ValueError, match="int8_ap"):
        int8_gate(0.7, 69.0)


def zoo_args(config: Path, out: Path, *extra: str, flags=(), table: str = "classes.table=null"):
    from export.zoo import get_args_parser

    sets = [f"out={out}", table, "segmentation.checkpoint=null", "calibration.count=16",
            "classes.chair.qat_checkpoint=null", "classes.chair.turn_checkpoint=null",
            "int8.candidates=[{calibrate: minmax, deconv: per_tensor}, {calibrate: minmax, deconv: exclude}]",
            "evaluation.compare_crops=4", "latency.warmup=1", "latency.runs=3", *extra]
    argv = ["--config", str(config), "--no-progress", *flags]
    for s in sets:
        argv += ["--set", s]
    return get_args_parser().parse_args(argv)


@pytest.fixture(scope="module")
def zoo(tiny_coco, tmp_path_factory):
    from export.zoo import main

    root = tmp_path_factory.mktemp("zoo")
    ckpt_path = root / "chair.pt"
    torch.save(tiny_checkpoint(tiny_coco), ckpt_path)
    config = CONFIG_DIR / "export.yaml"
    out = root / "zoo"
    # The table's checkpoint is not there (as after `make train CLASS=chair` alone): skipped.
    args = zoo_args(config, out, f"classes.chair.checkpoint={ckpt_path}",
                    table=f"classes.table.checkpoint={root / 'no_table.pt'}")
    results = main(args)
    return {"out": out, "args": args, "results": results, "ckpt": ckpt_path, "config": config}


def test_zoo_writes_models_cards_sums_and_engine_script(zoo):
    from training.evaluate import load_card

    out = zoo["out"]
    assert zoo["results"]["chair"]["published"] == ["fp32", "fp16", "int8"] and "table" not in zoo["results"]
    assert not list(out.glob("keypoints_table_*"))
    for p in ("fp32", "fp16", "int8"):
        onnx_path = out / f"keypoints_chair_{p}.onnx"
        card = json.loads(onnx_path.with_suffix(".json").read_text())
        assert missing_fields(card) == [], p
        load_card(onnx_path.with_suffix(".json"))  # the evaluator accepts it
        if p == "fp32":  # what a warm start from the file needs, and what its graph says
            from training.onnx_import import architecture

            assert card["architecture"] == architecture(onnx_path)
        assert card["precision"] == p and card["model_file"] == onnx_path.name
        assert card["keypoint_names"] == list(class_schema("chair").keypoints)
        assert card["input"] == {"name": "input", "shape": ["batch", 3, SIZE, SIZE], "dtype": "float32",
                                 "layout": "NCHW"}
        assert card["output"]["type"] == "heatmaps" and card["output"]["stride"] == 4
        assert card["crop"]["padding"] == 1.25 and card["crop"]["aspect_ratio"] == 1.0
        assert 0.0 <= card["metrics"]["oks_ap"] <= 1.0
        assert card["metrics"]["split"].endswith("val.json")
        assert card["latency"]["batch_1"]["median_ms"] > 0 and card["latency"]["batch_6"]["median_ms"] > 0
        assert card["machine"]["cores"] >= 1 and card["machine"]["cpu"]
        assert card["training_data"]["image_count"] == 16
        assert card["training_data"]["seed_range"] == "unknown"  # the fixture's images carry no scene_seed
        assert card["sha256"] == hashlib.sha256(onnx_path.read_bytes()).hexdigest()
    int8 = json.loads((out / "keypoints_chair_int8.json").read_text())
    assert int8["quantization"]["graph"]["zero_points"]["nonzero"] == 0
    assert int8["quantization"]["gate"]["passed"]
    sums = dict(line.split("  ")[::-1] for line in (out / "SHA256SUMS").read_text().splitlines())
    assert set(sums) >= {f"keypoints_chair_{p}.{s}" for p in ("fp32", "fp16", "int8") for s in ("onnx", "json")}
    for name, digest in sums.items():
        assert hashlib.sha256((out / name).read_bytes()).hexdigest() == digest
    script = (out / "build_engines.sh").read_text()
    assert "--saveEngine" in script and "--memPoolSize=workspace" in script and "--optShapes=input" in script
    assert "build keypoints_chair_int8.onnx keypoints_chair_int8.engine 64 64 --int8 --fp16" in script
    assert "build keypoints_chair_fp32.onnx keypoints_chair_fp16.engine 64 64 --fp16" in script
    assert "keypoints_chair_int8.onnx" in (out / "README.md").read_text()
    assert not list(out.glob(".staging*"))


def test_zoo_rerun_is_idempotent(zoo, capsys):
    from export.zoo import main

    before = {p.name: p.read_bytes() for p in zoo["out"].iterdir()}
    main(zoo["args"])
    assert "up to date" in capsys.readouterr().out
    assert {p.name: p.read_bytes() for p in zoo["out"].iterdir()} == before


def test_zoo_latency_can_be_measured_again(zoo, tmp_path):
    from export.zoo import main

    out = tmp_path / "zoo"
    shutil.copytree(zoo["out"], out)
    card_path = out / "keypoints_chair_fp32.json"
    card = json.loads(card_path.read_text())
    card["latency"]["batch_1"]["median_ms"] = 1e6  # as if timed on a very busy machine
    card_path.write_text(json.dumps(card))
    models = {p.name: p.read_bytes() for p in out.glob("*.onnx")}
    res = main(zoo_args(zoo["config"], out, "latency.runs=2", flags=["--remeasure-latency"]))
    assert sorted(res["remeasured"]) == sorted(models)
    again = json.loads(card_path.read_text())
    assert 0 < again["latency"]["batch_1"]["median_ms"] < 1e6 and set(again["latency"]) == {"batch_1", "batch_6"}
    assert again["metrics"] == card["metrics"] and again["sha256"] == card["sha256"]
    assert {p.name: p.read_bytes() for p in out.glob("*.onnx")} == models
    sums = dict(line.split("  ")[::-1] for line in (out / "SHA256SUMS").read_text().splitlines())
    assert sums[card_path.name] == hashlib.sha256(card_path.read_bytes()).hexdigest()


def test_zoo_refuses_int8_that_fails_the_gate(zoo, tiny_coco, tmp_path):
    from export.zoo import main

    out = tmp_path / "zoo"
    # A limit no INT8 model can meet: it would have to beat FP32 by 100 AP points.
    args = zoo_args(zoo["config"], out, f"classes.chair.checkpoint={zoo['ckpt']}", "int8.max_ap_drop_points=-100",
                    "int8.candidates=[{calibrate: minmax, deconv: per_tensor}]")
    res = main(args)
    assert res["chair"]["published"] == ["fp32", "fp16"]
    assert not (out / "keypoints_chair_int8.onnx").exists() and not (out / "keypoints_chair_int8.json").exists()
    card = json.loads((out / "keypoints_chair_fp32.json").read_text())
    assert card["zoo"]["int8"]["published"] is False and "not published" in card["zoo"]["int8"]["reason"]
    assert "INT8 not published" in (out / "README.md").read_text()
    assert "int8" not in (out / "build_engines.sh").read_text().split("build()")[1]


def test_zoo_candidate_calibrates_on_its_own_count(zoo, tmp_path):
    from export.zoo import ZooError, main

    out = tmp_path / "zoo"
    res = main(zoo_args(zoo["config"], out, f"classes.chair.checkpoint={zoo['ckpt']}", "calibration.count=4",
                        "int8.max_ap_drop_points=100",
                        "int8.candidates=[{calibrate: minmax, deconv: per_tensor},"
                        " {calibrate: minmax, deconv: per_tensor, calibration_count: 6}]"))
    assert res["chair"]["published"] == ["fp32", "fp16", "int8"]
    card = json.loads((out / "keypoints_chair_fp32.json").read_text())
    crops = [c["calibration_crops"] for c in card["zoo"]["int8"]["candidates"]]
    assert crops == [4, 6] and card["zoo"]["int8"]["candidates"][1]["calibration_count"] == 6
    with pytest.raises(ZooError, match=r"int8.candidates\[0\].calibration_count"):
        main(zoo_args(zoo["config"], tmp_path / "zoo2", f"classes.chair.checkpoint={zoo['ckpt']}",
                      "int8.candidates=[{calibrate: minmax, deconv: per_tensor, calibration_count: 0}]"))


def test_zoo_names_a_missing_checkpoint(tmp_path):
    from export.zoo import ZooError, main

    missing = tmp_path / "nowhere" / "best.pt"
    with pytest.raises(ZooError, match=str(missing)):
        main(zoo_args(CONFIG_DIR / "export.yaml", tmp_path / "zoo", f"classes.chair.checkpoint={missing}"))



def test_training_data_reads_generator_info_and_seed_range(tmp_path):
    from export.card import training_data

    ann = tmp_path / "annotations" / "train.json"
    ann.parent.mkdir()
    ann.write_text(json.dumps({"info": {"generator": "scenegen", "seed": 1000, "format_version": "1.0"},
                               "images": [{"id": i, "scene_seed": 1000 + i // 12} for i in range(1, 37)],
                               "annotations": [], "categories": []}))
    ckpt = {"config": {"data": {"root": str(tmp_path), "train_split": "train"}}, "step": 5}
    td = training_data(ckpt, ann)
    assert td["generator"] == "scenegen" and td["base_seed"] == 1000 and td["seed_range"] == [1000, 1003]
    assert td["image_count"] == 36 and td["generator_version"] == "unknown"


def test_zoo_quantizes_a_quantization_aware_checkpoint(zoo, tiny_coco, tmp_path):
    from export.zoo import main
    from training import qat

    ckpt = tiny_checkpoint(tiny_coco)
    model = SimpleBaseline(ModelConfig(**ckpt["model_config"]))
    model.load_state_dict(ckpt["state_dict"])
    qat.prepare(model.eval())
    qat_path = tmp_path / "chair_qat.pt"
    torch.save({**ckpt, "state_dict": qat.float_state_dict(model),
                "qat": {"enabled": True, "freeze_observers_step": 0}}, qat_path)
    out = tmp_path / "zoo"
    res = main(zoo_args(zoo["config"], out, f"classes.chair.checkpoint={zoo['ckpt']}",
                        f"classes.chair.qat_checkpoint={qat_path}", "classes.chair.qat_compute=a test",
                        "int8.max_ap_drop_points=100",
                        "int8.candidates=[{calibrate: minmax, deconv: per_tensor, from: qat}]"))
    assert res["chair"]["published"] == ["fp32", "fp16", "int8"]
    int8 = json.loads((out / "keypoints_chair_int8.json").read_text())
    fp32 = json.loads((out / "keypoints_chair_fp32.json").read_text())
    assert int8["quantization"]["from"] == "qat" and int8["quantization"]["graph"]["zero_points"]["nonzero"] == 0
    src = int8["source_checkpoint"]
    assert src["file"] == int8["checkpoint_file"] == "keypoints_chair_qat.pt" and (out / src["file"]).is_file()
    assert src["fine_tuned_from"]["sha256"] == fp32["source_checkpoint"]["sha256"]
    assert src["quantization_aware"]["compute"] == "a test"
    assert int8["quantization"]["gate"]["fp32_ap"] == fp32["metrics"]["oks_ap"]  # judged against the published FP32
    again = main(zoo_args(zoo["config"], out, f"classes.chair.checkpoint={zoo['ckpt']}",
                          f"classes.chair.qat_checkpoint={qat_path}", "classes.chair.qat_compute=a test",
                          "int8.max_ap_drop_points=100",
                          "int8.candidates=[{calibrate: minmax, deconv: per_tensor, from: qat}]"))
    assert again["chair"] == {"skipped": True}  # up to date, INT8 from the QAT copy included

    missing = main(zoo_args(zoo["config"], tmp_path / "zoo2", f"classes.chair.checkpoint={zoo['ckpt']}",
                            f"classes.chair.qat_checkpoint={tmp_path / 'none.pt'}",
                            "int8.candidates=[{calibrate: minmax, deconv: per_tensor, from: qat}]"))
    assert missing["chair"]["published"] == ["fp32", "fp16"]  # no QAT model: its candidate is skipped


@pytest.mark.parametrize("flip", [False, True])
def test_runtime_keypoints_match_the_evaluator(zoo, tiny_coco, flip):
    """The runtime's numpy crops and decoding (and its flip test) give the keypoints that
    training.evaluate scores, so the cards' OKS AP is what the edge node gets."""
    import cv2

    from runtime.edge.keypoints import KeypointModel
    from training.data import TopDownDataset
    from training.evaluate import load_predictor, predict

    path = zoo["out"] / "keypoints_chair_fp32.onnx"
    predictor = load_predictor(path)
    card = predictor.card
    dataset = TopDownDataset(tiny_coco / "annotations/val.json", tiny_coco / "images/val", "chair", predictor.crop,
                             predictor.codec, augment=None, min_keypoints=0, mean=card["mean"], std=card["std"])
    _, expected = predict(predictor, dataset, flip_test=flip, progress=False)
    runtime = KeypointModel(path)
    by_image: dict[int, list[int]] = {}
    for i, ann in enumerate(dataset.anns):
        by_image.setdefault(ann["image_id"], []).append(i)
    for image_id, idx in by_image.items():
        info = dataset.coco.imgs[image_id]
        rgb = cv2.cvtColor(cv2.imread(str(tiny_coco / "images/val" / info["file_name"])), cv2.COLOR_BGR2RGB)
        uv, conf = runtime.predict(rgb, np.array([dataset.anns[i]["bbox"] for i in idx]), flip_test=flip)
        assert np.abs(uv - expected[idx, :, :2]).max() < 0.05
        assert np.abs(conf - expected[idx, :, 2]).max() < 1e-3


def test_zoo_cards_give_the_flip_test_too(zoo):
    from export.gate import gate_both, int8_gate

    for p in ("fp32", "fp16", "int8"):
        card = json.loads((zoo["out"] / f"keypoints_chair_{p}.json").read_text())
        m = card["metrics"]
        assert 0.0 <= m["flip_test"]["oks_ap"] <= 1.0 and "flip test" in m["evaluated_with"]
        assert card["output"]["flip_pairs"] == [list(p) for p in class_schema("chair").flip_pairs]
    gate = json.loads((zoo["out"] / "keypoints_chair_int8.json").read_text())["quantization"]["gate"]
    assert "with the flip test" in gate["reason"] and gate["flip_test"]["fp32_ap"] >= 0.0
    both = gate_both(int8_gate(0.70, 0.695), int8_gate(0.72, 0.70))
    assert not both.passed and both.reason.endswith("INT8 not published") and both.drop_points == pytest.approx(0.5)
    assert gate_both(int8_gate(0.70, 0.695), int8_gate(0.72, 0.715)).passed


def test_subpixel_rewrite_is_the_same_function(exported, tmp_path):
    """ConvTranspose -> Conv 3x3 + DepthToSpace gives the FP32 network's heatmaps to float
    rounding, with no ConvTranspose left."""
    import onnx

    from export.onnx_export import onnx_session, run_onnx
    from export.subpixel import rewrite_conv_transpose

    src = exported["files"]["fp32"]
    model, count = rewrite_conv_transpose(onnx.load(str(src)), str(src))
    assert count == 3
    onnx.checker.check_model(model)
    assert not any(n.op_type == "ConvTranspose" for n in model.graph.node)
    assert sum(n.op_type == "DepthToSpace" for n in model.graph.node) == 3
    dst = tmp_path / "subpixel.onnx"
    onnx.save(model, str(dst))
    crops = exported["crops"]
    ref, got = run_onnx(onnx_session(src), crops), run_onnx(onnx_session(dst), crops)
    assert got.shape == ref.shape
    assert np.abs(got - ref).max() < 1e-5 * np.abs(ref).max()


def test_subpixel_weights_match_torch_conv_transpose():
    """The weight mapping alone, against torch's ConvTranspose2d with a bias, on odd sizes."""
    from export.subpixel import subpixel_weights

    torch.manual_seed(0)
    deconv = torch.nn.ConvTranspose2d(5, 3, 4, stride=2, padding=1)
    x = torch.randn(2, 5, 7, 4)
    w = torch.from_numpy(subpixel_weights(deconv.weight.detach().numpy()))
    y = torch.nn.functional.pixel_shuffle(torch.nn.functional.conv2d(x, w, deconv.bias.repeat_interleave(4), padding=1), 2)
    assert torch.allclose(y, deconv(x), atol=1e-5)


def test_subpixel_refuses_a_conv_transpose_it_is_not_exact_for():
    import onnx
    from onnx import helper, numpy_helper

    from export.subpixel import rewrite_conv_transpose

    w = numpy_helper.from_array(np.zeros((2, 2, 4, 4), np.float32), "w")
    node = helper.make_node("ConvTranspose", ["x", "w"], ["y"], name="up", kernel_shape=[4, 4], strides=[2, 2],
                            pads=[0, 0, 0, 0])
    graph = helper.make_graph([node], "g", [helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1, 2, 4, 4])],
                              [helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, None)], [w])
    with pytest.raises(ValueError, match=r"m\.onnx: ConvTranspose 'up' attribute pads"):
        rewrite_conv_transpose(helper.make_model(graph), "m.onnx")


def test_int8_subpixel_has_only_per_channel_conv_weights(exported):
    """The TensorRT-safe INT8 head: no ConvTranspose, every weight per output channel on axis 0,
    zero points all 0, only convolution inputs rounded."""
    report = inspect_qdq(exported["files"]["int8_subpixel"])
    assert report["zero_points"]["nonzero"] == 0
    assert "ConvTranspose" not in report["weights"] and "ConvTranspose" not in report["op_counts"]
    assert report["weights"]["Conv"] == {"axis_0": report["weights"]["Conv"]["axis_0"]}
    assert report["op_counts"]["DepthToSpace"] == 3
    r = compare(exported["model"], exported["files"]["int8_subpixel"], exported["crops"])
    per_tensor = compare(exported["model"], exported["files"]["int8_conv_inputs"], exported["crops"])
    # Finer weight scales in the head: no worse than the per-tensor ConvTranspose weights.
    assert r["mean_abs_diff"] <= 1.05 * per_tensor["mean_abs_diff"]


def test_int8_float_nodes_stay_float_and_unknown_names_are_refused(exported, tmp_path):
    from export.sensitivity import convolution_names

    names = convolution_names(exported["files"]["fp32"])
    assert len(names) > 10 and all(names)
    calib = exported["crops"]
    mixed = quantize_int8(exported["files"]["fp32"], tmp_path / "mixed.onnx", calib, "minmax", "per_tensor",
                          float_nodes=names[3:5])
    report, full = inspect_qdq(mixed), inspect_qdq(exported["files"]["int8_per_tensor"])
    assert report["weights"]["Conv"].get("float", 0) == full["weights"]["Conv"].get("float", 0) + 2
    with pytest.raises(ValueError, match="float_nodes: no node named 'nowhere'"):
        quantize_int8(exported["files"]["fp32"], tmp_path / "bad.onnx", calib, "minmax", "per_tensor",
                      float_nodes=["nowhere"])


def test_sensitivity_scores_nodes_resumes_and_merges(tiny_coco, tmp_path, capsys):
    from export import sensitivity

    ckpt = tmp_path / "tiny.pt"
    torch.save(tiny_checkpoint(tiny_coco), ckpt)
    args = ["--checkpoint", str(ckpt), "--calibrate", "minmax", "--calib-count", "8", "--no-progress"]
    names = sensitivity.convolution_names(export_onnx(load_checkpoint_model(ckpt)[0], tmp_path / "f.onnx", (SIZE, SIZE)))
    a = sensitivity.main(args + ["--out", str(tmp_path / "a.json"), "--shard", "0/25"])
    assert set(a["nodes"]) == set(names[::25])
    assert 0.0 <= a["baseline"]["AP"] <= 1.0 and 0.0 <= a["fp32"]["AP"] <= 1.0
    assert [r["AP"] for r in a["ranked"]] == sorted((r["AP"] for r in a["ranked"]), reverse=True)
    capsys.readouterr()
    again = sensitivity.main(args + ["--out", str(tmp_path / "a.json"), "--shard", "0/25"])
    assert "0 to do" in capsys.readouterr().out and again["nodes"] == a["nodes"]  # resumed: nothing redone
    b = sensitivity.main(args + ["--out", str(tmp_path / "b.json"), "--shard", "1/25"])
    merged = sensitivity.main(["--merge", str(tmp_path / "a.json"), str(tmp_path / "b.json"),
                               "--out", str(tmp_path / "m.json")])
    assert set(merged["nodes"]) == set(a["nodes"]) | set(b["nodes"])
    assert json.loads((tmp_path / "m.json").read_text())["ranked"] == merged["ranked"]
    with pytest.raises(SystemExit, match="field 'settings'"):
        sensitivity.main(args[:3] + ["percentile"] + args[4:] + ["--out", str(tmp_path / "a.json")])


def test_zoo_publishes_the_checkpoint_and_a_fine_tune_starts_from_it(zoo, tiny_coco, tmp_path):
    """keypoints_chair.pt beside the ONNX files: named and checksummed in the cards and in
    SHA256SUMS, the same function as the trained checkpoint, no optimizer state, no path of
    this machine in the cards; a training run starts from it."""
    from training import train
    from tests.test_training import _train_args

    out = zoo["out"]
    published = out / "keypoints_chair.pt"
    sums = dict(line.split("  ")[::-1] for line in (out / "SHA256SUMS").read_text().splitlines())
    for p in ("fp32", "fp16", "int8"):
        card = json.loads((out / f"keypoints_chair_{p}.json").read_text())
        assert card["checkpoint_file"] == published.name and card["checkpoint_sha256"] == sums[published.name]
        assert "path" not in card["source_checkpoint"] and card["source_checkpoint"]["file"] == published.name
        assert str(REPO_ROOT) not in json.dumps(card)  # paths in the checkout are relative to it
    ck = torch.load(published, weights_only=False)
    assert "optimizer" not in ck and ck["published_from_sha256"] == hashlib.sha256(zoo["ckpt"].read_bytes()).hexdigest()
    a, _ = load_checkpoint_model(zoo["ckpt"])
    b, _ = load_checkpoint_model(published)
    x = torch.randn(2, 3, SIZE, SIZE)
    with torch.no_grad():
        assert torch.equal(a.eval()(x), b.eval()(x))
    train.main(train.get_args_parser().parse_args(_train_args(tiny_coco, tmp_path, "fine", **{
        "schedule.max_steps": 2, "model.init_from": str(published), "model.input_width": SIZE,
        "model.input_height": SIZE})))
    fine = torch.load(tmp_path / "fine" / "last.pt", weights_only=False)
    assert fine["step"] == 2 and fine["config"]["model"]["init_from"] == str(published)


def test_zoo_index_keeps_the_entry_of_a_class_left_out(zoo, tmp_path):
    """A run with classes.chair: null (its checkpoint is not on this machine) rewrites the index
    but export_config.yaml still says what made the chair models that stay in the zoo."""
    from export.zoo import write_index
    from edgemap.config import load_config

    out = tmp_path / "zoo"
    shutil.copytree(zoo["out"], out)
    cfg = load_config(zoo["config"], [f"out={out}", "classes.chair=null", "classes.table=null"])
    write_index(out, cfg)
    kept = load_config(out / "export_config.yaml")
    assert kept["classes"]["chair"]["checkpoint"] == str(zoo["ckpt"]) and kept["classes"]["table"] is None
    sums = dict(line.split("  ")[::-1] for line in (out / "SHA256SUMS").read_text().splitlines())
    assert sums["export_config.yaml"] == hashlib.sha256((out / "export_config.yaml").read_bytes()).hexdigest()


def tiny_turn_run(tiny_coco, run: Path) -> Path:
    """A turn model trained two steps on the fixture (training.orientation)."""
    from training import orientation

    orientation.main(["train", "--class", "chair", "--train", str(tiny_coco), "--val", str(tiny_coco), "--out", str(run),
                      "--steps", "2", "--batch-size", "4", "--eval-every", "2", "--input-size", "64", "--workers", "0"])
    return run


def test_zoo_publishes_a_turn_model_and_measures_with_it(zoo, tiny_coco, tmp_path):
    from export.zoo import main
    from runtime.edge.orientation import TurnModel

    run = tiny_turn_run(tiny_coco, tmp_path / "turn")
    out = tmp_path / "zoo"
    main(zoo_args(zoo["config"], out, f"classes.chair.checkpoint={zoo['ckpt']}",
                  f"classes.chair.turn_checkpoint={run / 'last.pt'}", "classes.chair.turn_compute=a test",
                  "int8.candidates=[{calibrate: minmax, deconv: per_tensor}]"))
    turn_card = json.loads((out / "turn_chair_fp32.json").read_text())
    assert turn_card["task"] == "upright_turn" and turn_card["training_data"]["compute"] == "a test"
    assert turn_card["metrics"]["upright"] == 8 and turn_card["latency"]["batch_1"]["median_ms"] > 0
    assert turn_card["sha256"] == hashlib.sha256((out / "turn_chair_fp32.onnx").read_bytes()).hexdigest()
    TurnModel(out / "turn_chair_fp32.onnx")  # the runtime reads it
    card = json.loads((out / "keypoints_chair_fp32.json").read_text())
    assert card["metrics"]["turns"]["model"] == "turn_chair_fp32.onnx" and card["metrics"]["turns"]["of"] == 8
    assert 0.0 <= card["metrics"]["without_turn_model"]["oks_ap"] <= 1.0
    assert "turn_chair_fp32.onnx" in (out / "SHA256SUMS").read_text()
    assert "turn_chair_fp32.onnx" in (out / "build_engines.sh").read_text()
    assert "Turn models" in (out / "README.md").read_text()
    assert "| turn_chair_fp32.onnx | chair | fp32" not in (out / "README.md").read_text()  # not a keypoint row
    # Exported again without it, the class's turn model leaves the zoo.
    main(zoo_args(zoo["config"], out, f"classes.chair.checkpoint={zoo['ckpt']}",
                  "int8.candidates=[{calibrate: minmax, deconv: per_tensor}]"))
    assert not (out / "turn_chair_fp32.onnx").exists() and not (out / "turn_chair_fp32.json").exists()
    assert "turns" not in json.loads((out / "keypoints_chair_fp32.json").read_text())["metrics"]


def test_a_turn_model_is_added_to_a_published_zoo(zoo, tiny_coco, tmp_path):
    """--add-turn measures the published keypoint files with and without the turns and
    rewrites their cards; the keypoint models themselves stay as they were."""
    from export.zoo import TURNS_NOTE, ZooError, main

    out = tmp_path / "zoo"
    shutil.copytree(zoo["out"], out)
    model_bytes = (out / "keypoints_chair_fp32.onnx").read_bytes()
    run = tiny_turn_run(tiny_coco, tmp_path / "turn")
    missing = zoo_args(zoo["config"], out, "classes.chair.checkpoint=/nonexistent/last.pt")
    missing.add_turn = "chair"
    with pytest.raises(ZooError, match="turn_checkpoint"):
        main(missing)
    # min_prob 1: no box is turned, so the AP cannot drop and the gate passes.
    args = zoo_args(zoo["config"], out, "classes.chair.checkpoint=/nonexistent/last.pt",
                    f"classes.chair.turn_checkpoint={run / 'last.pt'}", "classes.chair.turn_min_prob=1.0",
                    "classes.chair.turn_compute=a test")
    args.add_turn = "chair"
    result = main(args)["chair"]
    assert result["published"], result["reason"]
    assert (out / "keypoints_chair_fp32.onnx").read_bytes() == model_bytes
    turn_card = json.loads((out / "turn_chair_fp32.json").read_text())
    assert turn_card["task"] == "upright_turn" and turn_card["min_prob"] == 1.0
    for p in ("fp32", "fp16", "int8"):
        if not (out / f"keypoints_chair_{p}.json").is_file():
            continue
        m = json.loads((out / f"keypoints_chair_{p}.json").read_text())["metrics"]
        assert m["turns"] == {"model": "turn_chair_fp32.onnx", "turned": 0, "of": 8}
        assert m["oks_ap"] == pytest.approx(m["without_turn_model"]["oks_ap"])
        assert m["measured_on"] and m["evaluated_with"].endswith(TURNS_NOTE)
    sums = dict(line.split("  ")[::-1] for line in (out / "SHA256SUMS").read_text().splitlines())
    assert sums["turn_chair_fp32.onnx"] == hashlib.sha256((out / "turn_chair_fp32.onnx").read_bytes()).hexdigest()
    assert sums["keypoints_chair_fp32.json"] == hashlib.sha256((out / "keypoints_chair_fp32.json").read_bytes()).hexdigest()
    assert not any(p.name.startswith(".staging") for p in out.iterdir())


def test_turn_gate_refuses_turns_that_lower_the_ap():
    from export.turns import turn_gate

    assert turn_gate({"AP": 0.60}, {"AP": 0.62})[0]
    passed, reason = turn_gate({"AP": 0.60, "flip_test": {"AP": 0.64}}, {"AP": 0.62, "flip_test": {"AP": 0.63}})
    assert not passed and "not published" in reason and "0.6400 -> 0.6300" in reason


def test_turn_model_starts_from_a_zoo_keypoint_file(zoo):
    """training.orientation --init-from a zoo model: the keypoint backbone's weights, read from
    the ONNX file, with the folded BatchNorms re-scaled; the features are the same function."""
    from training.model import ModelConfig, SimpleBaseline
    from training.onnx_import import rescue_checkpoint
    from training.orientation import TurnNet, init_from_keypoints

    path = zoo["out"] / "keypoints_chair_fp32.onnx"
    x = torch.randn(4, 3, 64, 64)
    net = TurnNet()
    init_from_keypoints(net, path, [x])
    rescued = rescue_checkpoint(path, path.with_suffix(".json"), CONFIG_DIR / "train.yaml")
    ref = SimpleBaseline(ModelConfig(**rescued["model_config"]))
    ref.load_state_dict(rescued["state_dict"])
    with torch.no_grad():
        torch.testing.assert_close(net.backbone.eval()(x), ref.backbone.eval()(x), rtol=1e-4, atol=1e-4)
