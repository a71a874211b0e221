"""FP16 and INT8 (QDQ) versions of an exported FP32 keypoint model, and a look at the result.

    python -m export.quantize --model chair_fp32.onnx --card-from CKPT.pt --ann A.json --images DIR
        --out chair_int8.onnx [--calibrate minmax|entropy|percentile]
        [--deconv per_tensor|exclude|per_channel|subpixel]

FP16: onnxruntime.transformers.float16 with keep_io_types=True, so the model still takes and
returns float32 and a reader feeds it exactly as the FP32 model; its nodes are then sorted
(export.graph_passes) so the file passes onnx.checker's full check.

INT8: the explicit-quantization (QDQ) form that TensorRT builds INT8 engines from without a
calibration cache. quant_pre_process first (shape inference and graph optimisation; it folds
the BatchNorms that follow the ConvTranspose layers into their weights), then quantize_static
with QuantFormat.QDQ, per-channel weights, signed 8-bit activations and weights, symmetric
ranges (every zero point 0, as TensorRT requires), calibrated on crops made exactly as in
training (training.data.TopDownDataset without augmentation). Conv biases stay float
(QuantizeBias False; export.graph_passes folds any INT32 bias DequantizeLinear left), and the
file passes onnx.checker's full check.

ConvTranspose weights (ONNX layout (Cin, Cout/g, kh, kw)): onnxruntime quantizes them per
output channel, i.e. on axis 1. TensorRT's INT8 deconvolution kernels only take per-tensor or
per-input-channel (axis 0) weight scales (NVIDIA/TensorRT issues #1694, #2380), so axis 1 is
not a safe choice for a Jetson. `deconv` picks what to do with them:
  per_tensor   one symmetric scale per ConvTranspose weight (TensorRT accepts it; default)
  exclude      leave ConvTranspose in float (TensorRT runs it in FP16 with --fp16)
  per_channel  onnxruntime's default, axis 1 (accurate on onnxruntime; a risk on TensorRT)
  subpixel     rewritten as Conv 3x3 + DepthToSpace first (export.subpixel, exact), so the
               weights are an ordinary Conv's, per output channel on axis 0
The fallback without any ConvTranspose is a model trained with `model.head=upsample`.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np
import onnx
from onnx import numpy_helper

from export.graph_passes import clean
from export.onnx_export import INPUT_NAME
from export.subpixel import rewrite_conv_transpose

CALIBRATION_METHODS = ("minmax", "entropy", "percentile")
DECONV_MODES = ("per_tensor", "exclude", "per_channel", "subpixel")


# ---------------------------------------------------------------- FP16
def to_fp16(src: str | Path, dst: str | Path) -> Path:
    """FP32 ONNX -> FP16 weights and compute, float32 input and output. Atomic."""
    from onnxruntime.transformers.float16 import convert_float_to_float16

    model = convert_float_to_float16(onnx.load(str(src)), keep_io_types=True)
    # The converter appends the input Cast after the nodes that read it: sort, then check fully.
    model, _ = clean(model)
    onnx.checker.check_model(model, full_check=True)
    return _save_atomic(model, dst)


def _save_atomic(model: onnx.ModelProto, dst: str | Path) -> Path:
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=dst.parent, prefix=f".{dst.name}.", suffix=".tmp")
    os.close(fd)
    try:
        onnx.save(model, tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes owner-only files
        os.replace(tmp, dst)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return dst


# ---------------------------------------------------------------- calibration data
def dataset_crops(ann_file: str | Path, images_dir: str | Path, card: dict, count: int,
                  rng: np.random.Generator) -> np.ndarray:
    """Up to `count` network inputs (N, 3, H, W) float32 from the ground-truth boxes of a COCO
    keypoints file, cropped and normalised exactly as training and evaluation do it
    (TopDownDataset without augmentation, the card's size, padding, mean and std); the
    annotations are a random subset drawn from `rng`, in file order."""
    from training.codec import HeatmapCodec
    from training.data import TopDownDataset
    from training.transforms import CropConfig

    crop = CropConfig(int(card["input_width"]), int(card["input_height"]), float(card["crop"]["padding"]))
    out = card["output"]
    codec = HeatmapCodec(crop.input_width, crop.input_height, int(out.get("stride", 4)), float(out.get("sigma", 2.0)))
    dataset = TopDownDataset(ann_file, images_dir, card["class"], crop, codec, augment=None, min_keypoints=0,
                             mean=card["mean"], std=card["std"])
    n = min(int(count), len(dataset))
    picks = np.sort(rng.choice(len(dataset), size=n, replace=False))
    return np.stack([dataset[int(i)]["image"].numpy() for i in picks]).astype(np.float32)


def _calibration_reader(crops: np.ndarray, batch_size: int):
    from onnxruntime.quantization import CalibrationDataReader

    class CropReader(CalibrationDataReader):
        """Feeds (B, 3, H, W) batches of prepared crops to the calibrator."""

        def __init__(self):
            self._batches = iter([crops[i:i + batch_size] for i in range(0, len(crops), batch_size)])

        def get_next(self):
            batch = next(self._batches, None)
            return None if batch is None else {INPUT_NAME: np.ascontiguousarray(batch, np.float32)}

    return CropReader()


# ---------------------------------------------------------------- INT8
def quantize_int8(src: str | Path, dst: str | Path, crops: np.ndarray, calibrate: str = "minmax",
                  deconv: str = "per_tensor", batch_size: int = 8, float_ends: bool = False,
                  float_se: bool = False, float_conv_outputs: bool = False, conv_only: bool = False,
                  float_nodes: list[str] | tuple[str, ...] = ()) -> Path:
    """FP32 ONNX -> INT8 QDQ ONNX calibrated on `crops` (N, 3, H, W). Atomic.

    float_ends: the first and the last convolution (the image-facing stem and the 1x1 heatmap
    layer, the two most sensitive to quantization) stay in float; TensorRT runs them in FP16
    (mixed precision with --int8 --fp16).
    float_se: MobileNetV3's squeeze-and-excitation blocks (pool, fc1, fc2, hard sigmoid, the
    scaling Mul) stay in float: their per-channel gates are known to lose much in INT8.
    float_conv_outputs: no Q/DQ on the outputs of Conv / ConvTranspose, only on their inputs
    and weights: the placement NVIDIA recommends for TensorRT (it fuses the activation after a
    convolution) and the one training.qat simulates; also leaves the heatmaps unrounded.
    conv_only: quantize only Conv / ConvTranspose (their inputs and weights, and their outputs
    unless float_conv_outputs); the element-wise operators between them (Add, Mul, HardSwish,
    HardSigmoid, GlobalAveragePool) stay float and TensorRT fuses them in FP16. With
    float_conv_outputs this is TensorRT's recommended Q/DQ placement, and training.qat's.
    float_nodes: names of nodes of the preprocessed graph (export.sensitivity lists them, most
    sensitive first) that stay float: mixed precision, FP16 on TensorRT."""
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quant_pre_process, quantize_static

    if calibrate not in CALIBRATION_METHODS:
        raise ValueError(f"int8 calibrate: {calibrate!r} is not one of {CALIBRATION_METHODS}")
    if deconv not in DECONV_MODES:
        raise ValueError(f"int8 deconv: {deconv!r} is not one of {DECONV_MODES}")
    if len(crops) == 0:
        raise ValueError("int8 calibration: no crops")
    method = {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
              "percentile": CalibrationMethod.Percentile}[calibrate]
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=dst.parent, prefix=".quantize.") as work:
        pre = Path(work) / "preprocessed.onnx"
        quant_pre_process(str(src), str(pre))
        if deconv == "subpixel":
            # After quant_pre_process: it folds the BatchNorms into the ConvTranspose weights,
            # which the rewrite then carries into the Conv's.
            model, _ = rewrite_conv_transpose(onnx.load(str(pre)), str(src))
            onnx.save(model, str(pre))
        nodes = onnx.load(str(pre)).graph.node
        deconvs = [n for n in nodes if n.op_type == "ConvTranspose"]
        # QuantizeBias False: Conv biases stay float (no INT32 DequantizeLinear), as TensorRT's
        # explicit quantization takes them.
        extra = {"ActivationSymmetric": True, "WeightSymmetric": True, "QuantizeBias": False}
        if float_conv_outputs:
            extra["OpTypesToExcludeOutputQuantization"] = ["Conv", "ConvTranspose"]
        # Not CalibMaxIntermediateOutputs: in onnxruntime 1.32 MinMaxCalibrater clears the held
        # activations at that count without computing their ranges first, so data is lost.
        exclude = []
        if deconv == "per_tensor":
            # A per-tensor override makes the quantizer skip per-channel for just these weights.
            extra["TensorQuantOverrides"] = {n.input[1]: [{"symmetric": True}] for n in deconvs}
        elif deconv == "exclude":
            exclude = [n.name for n in deconvs]
            if any(not name for name in exclude):
                raise ValueError(f"{src}: a ConvTranspose node has no name; cannot exclude it")
        if float_ends:
            convs = [n for n in nodes if n.op_type in ("Conv", "ConvTranspose")]
            ends = [convs[0].name, convs[-1].name] if convs else []
            if any(not name for name in ends):
                raise ValueError(f"{src}: the first or last convolution has no name; cannot keep it in float")
            exclude += [e for e in ends if e not in exclude]
        if float_se:
            gates = {n.output[0] for n in nodes if n.op_type == "HardSigmoid"}
            exclude += [n.name for n in nodes if n.name and (
                n.op_type in ("GlobalAveragePool", "HardSigmoid") or "/fc1/" in n.name or "/fc2/" in n.name
                or (n.op_type == "Mul" and gates & set(n.input)))]
        if float_nodes:
            names = {n.name for n in nodes}
            missing = [name for name in float_nodes if name not in names]
            if missing:
                raise ValueError(f"{src}: int8 float_nodes: no node named {missing[0]!r} in the graph "
                                 f"(python -m export.sensitivity lists the convolutions' names)")
            exclude += [name for name in float_nodes if name not in exclude]
        tmp = Path(work) / "int8.onnx"
        quantize_static(str(pre), str(tmp), _calibration_reader(crops, batch_size), quant_format=QuantFormat.QDQ,
                        per_channel=True, activation_type=QuantType.QInt8, weight_type=QuantType.QInt8,
                        calibrate_method=method, nodes_to_exclude=exclude, extra_options=extra,
                        op_types_to_quantize=["Conv", "ConvTranspose"] if conv_only else None)
        # A QDQ source (a graph that already held DequantizeLinear) can still bring INT32 biases;
        # fold them, sort, and check fully.
        model, _ = clean(onnx.load(str(tmp)))
        onnx.checker.check_model(model, full_check=True)
        _save_atomic(model, dst)
    return dst


def inspect_qdq(path: str | Path) -> dict:
    """What a QDQ graph holds: op counts, zero points, and for every Conv / ConvTranspose how
    its weight is stored ("per_tensor", "axis_0", "axis_1", or "float" when not quantized)."""
    graph = onnx.load(str(path)).graph
    inits = {i.name: i for i in graph.initializer}
    producer = {out: n for n in graph.node for out in n.output}
    zero_points = []
    for n in graph.node:
        if n.op_type in ("QuantizeLinear", "DequantizeLinear") and len(n.input) > 2 and n.input[2] in inits:
            zero_points.append(numpy_helper.to_array(inits[n.input[2]]).ravel())
    zp = np.concatenate(zero_points) if zero_points else np.zeros(0)
    weights: dict[str, Counter] = {}
    for n in graph.node:
        if n.op_type not in ("Conv", "ConvTranspose"):
            continue
        weights.setdefault(n.op_type, Counter())[_weight_storage(n.input[1], producer, inits)] += 1
    return {
        "op_counts": dict(Counter(n.op_type for n in graph.node)),
        "zero_points": {"tensors": len(zero_points), "values": int(zp.size), "nonzero": int(np.count_nonzero(zp))},
        "zero_point_types": sorted({onnx.TensorProto.DataType.Name(inits[n.input[2]].data_type)
                                    for n in graph.node if n.op_type == "DequantizeLinear"
                                    and len(n.input) > 2 and n.input[2] in inits}),
        "weights": {op: dict(c) for op, c in weights.items()},
    }


def _weight_storage(name: str, producer: dict, inits: dict) -> str:
    dq = producer.get(name)
    if dq is None or dq.op_type != "DequantizeLinear":
        return "float"
    scale = numpy_helper.to_array(inits[dq.input[1]]) if dq.input[1] in inits else np.zeros(1)
    if scale.size == 1:
        return "per_tensor"
    # ONNX DequantizeLinear's axis defaults to 1 when the attribute is absent.
    axis = next((a.i for a in dq.attribute if a.name == "axis"), 1)
    return f"axis_{axis}"


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="FP32 ONNX model (export.onnx_export)")
    p.add_argument("--out", required=True, help="ONNX file to write")
    p.add_argument("--precision", choices=("fp16", "int8"), default="int8")
    p.add_argument("--checkpoint", help="int8: the checkpoint the model came from (for its crop settings)")
    p.add_argument("--ann", help="int8: COCO keypoints file for calibration crops")
    p.add_argument("--images", help="int8: folder the file_name entries of --ann are relative to")
    p.add_argument("--count", type=int, default=256, help="int8: calibration crops")
    p.add_argument("--calibrate", choices=CALIBRATION_METHODS, default="minmax")
    p.add_argument("--deconv", choices=DECONV_MODES, default="per_tensor")
    p.add_argument("--float-ends", action="store_true", help="keep the first and last convolution in float")
    p.add_argument("--float-se", action="store_true", help="keep the squeeze-and-excitation blocks in float")
    p.add_argument("--seed", type=int, default=0)
    return p


def main(args) -> dict:
    if args.precision == "fp16":
        print(f"wrote {to_fp16(args.model, args.out)}")
        return {}
    if not (args.checkpoint and args.ann and args.images):
        raise SystemExit("int8 needs --checkpoint, --ann and --images for calibration crops")
    from training.model import checkpoint_card, load_checkpoint_model

    _, ckpt = load_checkpoint_model(args.checkpoint)
    crops = dataset_crops(args.ann, args.images, checkpoint_card(ckpt), args.count, np.random.default_rng(args.seed))
    quantize_int8(args.model, args.out, crops, args.calibrate, args.deconv, float_ends=args.float_ends, float_se=args.float_se)
    report = inspect_qdq(args.out)
    print(f"wrote {args.out}: calibrated on {len(crops)} crops ({args.calibrate}), ConvTranspose {args.deconv}")
    print(f"zero points: {report['zero_points']}; weights: {report['weights']}")
    return report


if __name__ == "__main__":
    main(get_args_parser().parse_args(sys.argv[1:]))
