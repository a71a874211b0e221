"""ConvTranspose (4x4, stride 2, padding 1) rewritten as an equivalent Conv + DepthToSpace.

SimpleBaseline's head upsamples with three such transposed convolutions. Their INT8 weights
are the problem of docs/export.md: onnxruntime quantizes ConvTranspose weights per output
channel on axis 1, which TensorRT's deconvolution kernels do not take, and a per-tensor scale
(the TensorRT-safe choice) is coarse where the folded BatchNorm scales each output channel
differently. Rewritten as an ordinary convolution, the same layer gets per-output-channel
weights on axis 0, which every INT8 backend takes.

The rewrite (the "sub-pixel" form of a stride-2 transposed convolution; no maintained ONNX
tool does it, so it is written here). Output pixel (2m + a, 2n + b) of the transposed
convolution reads input rows m - 1, m (a = 0: kernel rows 3, 1) or m, m + 1 (a = 1: kernel
rows 2, 0), and the same for columns. So a 3x3 convolution with padding 1 and 4 * Cout output
channels, channel 4 * o + 2 * a + b holding output channel o's taps for parity (a, b) (zeros
for the taps that parity does not read), followed by DepthToSpace(blocksize 2, CRD), gives the
same output up to float rounding: tap (t, s) of the 3x3 kernel is the transposed kernel's
(a + 3 - 2t, b + 3 - 2s) where that lies in 0..3. Each new output channel holds a subset of
one old output channel's weights, so a quantizer's per-channel scale can only be finer.

The cost: the 3x3 form multiplies 36 taps per output position of the 2x-smaller grid where
the transposed convolution uses 16, so it runs slower where the zeros are computed
(onnxruntime on this CPU: the whole chair network in FP32 about 1.7 times slower at batch 12).
The FP32 and FP16 models keep ConvTranspose; the rewrite is an INT8 option for TensorRT
(`export.quantize --deconv subpixel`).
"""
from __future__ import annotations

import numpy as np
import onnx
from onnx import helper, numpy_helper

KERNEL, STRIDE, PAD = 4, 2, 1


def subpixel_weights(weight: np.ndarray) -> np.ndarray:
    """ConvTranspose weights (Cin, Cout, 4, 4) -> Conv weights (4 * Cout, Cin, 3, 3), channel
    4 * o + 2 * a + b for output channel o at output parity (row a, column b)."""
    cin, cout, kh, kw = weight.shape
    if (kh, kw) != (KERNEL, KERNEL):
        raise ValueError(f"subpixel: kernel {kh}x{kw}, only {KERNEL}x{KERNEL} is supported")
    out = np.zeros((cout, 2, 2, cin, 3, 3), weight.dtype)
    for a in range(2):
        for b in range(2):
            for t in range(3):
                for s in range(3):
                    ky, kx = a + 3 - 2 * t, b + 3 - 2 * s
                    if 0 <= ky < KERNEL and 0 <= kx < KERNEL:
                        out[:, a, b, :, t, s] = weight[:, :, ky, kx].T
    return out.reshape(4 * cout, cin, 3, 3)


def _check_node(node: onnx.NodeProto, where: str) -> None:
    """Refuse a ConvTranspose this rewrite is not exact for, naming the node and attribute."""
    attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
    expected = {"kernel_shape": [KERNEL, KERNEL], "strides": [STRIDE, STRIDE], "pads": [PAD] * 4,
                "dilations": [1, 1], "group": 1}
    for key, want in expected.items():
        got = attrs.get(key, want if key in ("dilations", "group") else None)
        got = list(got) if isinstance(got, (list, tuple)) else got
        if got != want:
            raise ValueError(f"{where}: ConvTranspose {node.name!r} attribute {key}={got}, the subpixel "
                             f"rewrite needs {want}")
    for key in ("output_padding", "output_shape"):
        if attrs.get(key) and any(attrs[key]):
            raise ValueError(f"{where}: ConvTranspose {node.name!r} has {key}={attrs[key]}; not supported")
    auto = attrs.get("auto_pad", b"NOTSET")
    if auto not in (b"NOTSET", "NOTSET"):
        raise ValueError(f"{where}: ConvTranspose {node.name!r} auto_pad={auto!r}; only explicit pads")


def rewrite_conv_transpose(model: onnx.ModelProto, where: str = "model") -> tuple[onnx.ModelProto, int]:
    """(model, count): every ConvTranspose whose weight (and bias) are initializers replaced by
    Conv(3x3, pads 1) + DepthToSpace(2, CRD) under the node's own output name. `where` names
    the file in errors. The old weights are removed when nothing else uses them."""
    graph = model.graph
    inits = {t.name: t for t in graph.initializer}
    nodes, count = [], 0
    for node in graph.node:
        if node.op_type != "ConvTranspose":
            nodes.append(node)
            continue
        _check_node(node, where)
        if node.input[1] not in inits or (len(node.input) > 2 and node.input[2] and node.input[2] not in inits):
            raise ValueError(f"{where}: ConvTranspose {node.name!r}: weight or bias is not an initializer")
        weight = numpy_helper.to_array(inits[node.input[1]])
        base = node.name or node.output[0]
        w_name = f"{node.input[1]}_subpixel"
        graph.initializer.append(numpy_helper.from_array(subpixel_weights(weight), w_name))
        inputs = [node.input[0], w_name]
        if len(node.input) > 2 and node.input[2]:
            bias = numpy_helper.to_array(inits[node.input[2]])
            b_name = f"{node.input[2]}_subpixel"
            graph.initializer.append(numpy_helper.from_array(np.repeat(bias, 4), b_name))
            inputs.append(b_name)
        mid = f"{node.output[0]}_subpixel"
        nodes.append(helper.make_node("Conv", inputs, [mid], name=f"{base}_subpixel",
                                      kernel_shape=[3, 3], pads=[1, 1, 1, 1]))
        nodes.append(helper.make_node("DepthToSpace", [mid], list(node.output), name=f"{base}_depth_to_space",
                                      blocksize=STRIDE, mode="CRD"))
        count += 1
    del graph.node[:]
    graph.node.extend(nodes)
    used = {i for n in graph.node for i in n.input}
    keep = [t for t in graph.initializer if t.name in used or t.name in {o.name for o in graph.output}]
    del graph.initializer[:]
    graph.initializer.extend(keep)
    # Shapes inferred for the old nodes' outputs stay valid (same names, same shapes); the new
    # intermediate ones are left to inference.
    return model, count
