"""ONNX files TensorRT and onnx.checker accept: the zoo as committed, export.graph_passes on
small real graphs, and build_engines.sh's workspace flag on old and new trtexec."""
from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from edgemap.config import REPO_ROOT
from export.engines import build_engines_script
from export.graph_passes import clean_file, float_biases, int32_dequantize_nodes, problems, sort_nodes

ZOO = REPO_ROOT / "assets" / "zoo"
ZOO_FILES = sorted(ZOO.glob("*.onnx"))


def _int32_dequantize(model: onnx.ModelProto) -> int:
    inits = {i.name: i.data_type for i in model.graph.initializer}
    return sum(n.op_type == "DequantizeLinear" and inits.get(n.input[0]) == TensorProto.INT32 for n in model.graph.node)


@pytest.mark.parametrize("path", ZOO_FILES, ids=[p.name for p in ZOO_FILES])
def test_zoo_file_passes_full_check_with_float_biases(path):
    model = onnx.load(str(path))
    onnx.checker.check_model(model, full_check=True)
    assert _int32_dequantize(model) == 0
    card = json.loads(path.with_suffix(".json").read_text())
    if card["precision"] == "int8":
        assert "INT32" not in card["quantization"]["graph"]["zero_point_types"]
        assert card["quantization"]["graph"]["op_counts"]["DequantizeLinear"] == sum(
            n.op_type == "DequantizeLinear" for n in model.graph.node)


def test_the_zoo_has_every_precision():
    assert {json.loads(p.with_suffix(".json").read_text())["precision"] for p in ZOO_FILES} == {"fp32", "fp16", "int8"}


def _conv_model(rng) -> onnx.ModelProto:
    """Two Convs with biases, out of topological order (the second listed first)."""
    w1, b1 = rng.normal(size=(4, 3, 3, 3)).astype(np.float32), rng.normal(size=4).astype(np.float32)
    w2, b2 = rng.normal(size=(2, 4, 1, 1)).astype(np.float32), rng.normal(size=2).astype(np.float32)
    nodes = [helper.make_node("Conv", ["h", "w2", "b2"], ["y"], name="conv2"),
             helper.make_node("Relu", ["c1"], ["h"], name="relu"),
             helper.make_node("Conv", ["x", "w1", "b1"], ["c1"], name="conv1", pads=[1, 1, 1, 1])]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["n", 3, 8, 8])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["n", 2, 8, 8])],
                              [numpy_helper.from_array(a, n) for a, n in ((w1, "w1"), (b1, "b1"), (w2, "w2"), (b2, "b2"))])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)


def _run(model: onnx.ModelProto, x: np.ndarray) -> np.ndarray:
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return sess.run(None, {"x": x})[0]


def test_sort_nodes_makes_an_unsorted_graph_pass_and_compute_the_same():
    rng = np.random.default_rng(0)
    model = _conv_model(rng)
    with pytest.raises(onnx.checker.ValidationError, match="topologically sorted"):
        onnx.checker.check_model(model, full_check=True)
    fixed = sort_nodes(model)
    onnx.checker.check_model(fixed, full_check=True)
    assert [n.name for n in fixed.graph.node] == ["conv1", "relu", "conv2"]
    x = rng.normal(size=(2, 3, 8, 8)).astype(np.float32)
    np.testing.assert_array_equal(_run(fixed, x), _run(model, x))  # onnxruntime orders nodes itself


@pytest.fixture(scope="module")
def int32_bias_qdq(tmp_path_factory):
    """A QDQ model from onnxruntime's quantizer with its default INT32 biases."""
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    rng = np.random.default_rng(1)
    out = tmp_path_factory.mktemp("qdq")
    onnx.save(sort_nodes(_conv_model(rng)), str(out / "fp32.onnx"))
    batches = iter([{"x": rng.normal(size=(4, 3, 8, 8)).astype(np.float32)} for _ in range(4)])

    class Reader(CalibrationDataReader):
        def get_next(self):
            return next(batches, None)

    quantize_static(str(out / "fp32.onnx"), str(out / "int8.onnx"), Reader(), quant_format=QuantFormat.QDQ,
                    per_channel=True, activation_type=QuantType.QInt8, weight_type=QuantType.QInt8,
                    extra_options={"ActivationSymmetric": True, "WeightSymmetric": True})
    return out / "int8.onnx", rng.normal(size=(3, 3, 8, 8)).astype(np.float32)


def test_float_biases_replaces_int32_dequantize_with_the_same_values(int32_bias_qdq):
    path, x = int32_bias_qdq
    model = onnx.load(str(path))
    assert len(int32_dequantize_nodes(model)) == 2  # one per Conv bias
    fixed, folded = float_biases(model)
    assert folded == 2 and int32_dequantize_nodes(fixed) == []
    onnx.checker.check_model(fixed, full_check=True)
    inits = {i.name: i for i in fixed.graph.initializer}
    assert not any(i.data_type == TensorProto.INT32 for i in inits.values())  # unused INT32 tensors dropped
    for conv in (n for n in fixed.graph.node if n.op_type == "Conv"):
        assert inits[conv.input[2]].data_type == TensorProto.FLOAT
    # (x - 0) * scale exactly as DequantizeLinear computes it: the same outputs.
    np.testing.assert_allclose(_run(fixed, x), _run(model, x), rtol=0, atol=1e-5)


def test_clean_file_rewrites_only_what_needs_it(int32_bias_qdq, tmp_path):
    path, _ = int32_bias_qdq
    copy = tmp_path / "m.onnx"
    copy.write_bytes(path.read_bytes())
    assert any("INT32" in p for p in problems(copy))
    assert clean_file(copy) == {"int32_biases_folded": 2, "rewritten": True}
    assert problems(copy) == []
    before = copy.stat().st_mtime_ns
    assert clean_file(copy) == {"rewritten": False}
    assert copy.stat().st_mtime_ns == before


TRT_82_HELP = "&&&& RUNNING TensorRT.trtexec [TensorRT v8201] # trtexec --help\n  --workspace=N  Set workspace size in MiB.\n"
TRT_10_HELP = ("&&&& RUNNING TensorRT.trtexec [TensorRT v100300] # trtexec --help\n"
               "  --memPoolSize=poolspec  Specify the size constraints of the designated memory pool(s)\n")


@pytest.mark.parametrize("help_text, flag", [(TRT_82_HELP, "--workspace=512"),
                                             (TRT_10_HELP, "--memPoolSize=workspace:512")], ids=["trt8.2", "trt10"])
def test_build_engines_picks_the_workspace_flag_trtexec_takes(tmp_path, help_text, flag):
    """The generated script run with a stand-in trtexec that prints a real version's help and
    records the arguments of each build."""
    cards = [{"model_file": "keypoints_chair_fp32.onnx", "precision": "fp32", "input_height": 192, "input_width": 128},
             {"model_file": "segmentation_int8.onnx", "precision": "int8", "input_height": 352, "input_width": 480,
              "task": "semantic_segmentation"}]
    script = tmp_path / "build_engines.sh"
    script.write_text(build_engines_script(cards, workspace_mib=512))
    (tmp_path / "help.txt").write_text(help_text)
    fake = tmp_path / "trtexec"
    fake.write_text(f'#!/usr/bin/env bash\nif [ "$1" = --help ]; then cat {tmp_path}/help.txt; exit 0; fi\n'
                    f'echo "$@" >> {tmp_path}/calls.txt\n')
    fake.chmod(0o755)
    result = subprocess.run(["bash", str(script), str(tmp_path / "engines")], capture_output=True, text=True,
                            env={**os.environ, "TRTEXEC": str(fake)}, check=True)
    calls = (tmp_path / "calls.txt").read_text().splitlines()
    assert len(calls) == 2 and all(flag in c.split() for c in calls)
    assert not any(("--memPoolSize" in c) == ("--workspace=" in c) for c in calls)
    assert "--int8" in calls[1] and "segmentation_int8.onnx" in calls[1]
    version = help_text.split("[TensorRT v")[1].split("]")[0]
    assert f"TensorRT {version}" in result.stdout


def test_committed_build_script_is_the_generated_one():
    cards = [json.loads(p.with_suffix(".json").read_text()) for p in ZOO_FILES]
    from export.zoo import load_config

    e = load_config(ZOO / "export_config.yaml")["engines"]
    assert (ZOO / "build_engines.sh").read_text() == build_engines_script(
        cards, int(e["min_batch"]), int(e["opt_batch"]), int(e["max_batch"]), int(e["workspace_mib"]),
        int(e.get("seg_max_batch", 1)))
