"""Graph passes that make an exported ONNX file one TensorRT's parser and onnx.checker accept.

    python -m export.graph_passes FILE.onnx ...           (rewrites each file in place, atomically)
    python -m export.graph_passes --check FILE.onnx ...   (only reports; exit 1 when one is not clean)

A clean file passes `onnx.checker.check_model(full_check=True)` (which needs the nodes in
topological order and the shapes consistent) and has no DequantizeLinear fed by an INT32
tensor: INT8 QDQ models keep their Conv biases in float, the form TensorRT's explicit
quantization takes (INT8 activations and weights; it adds the bias in float itself).

- `sort_nodes`: the FP16 converter appends its input Cast after the nodes that read it;
  onnx_ir's TopologicalSortPass (stable) puts it first.
- `float_biases`: every DequantizeLinear whose input is an INT32 initializer (onnxruntime's
  quantized bias, also in QDQ files made before `QuantizeBias: False`) is replaced by the float
  initializer it computes, (x - zero_point) * scale, so the model computes the same values.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import onnx
import onnx_ir as ir
from onnx_ir.passes.common import RemoveUnusedNodesPass, RemoveUnusedOpsetsPass, TopologicalSortPass

from edgemap.fileio import atomic_write_bytes


def sort_nodes(model: onnx.ModelProto) -> onnx.ModelProto:
    """The model with its nodes in topological order (stable: independent nodes keep their order)."""
    m = ir.from_proto(model)
    TopologicalSortPass()(m)
    return ir.to_proto(m)


def float_biases(model: onnx.ModelProto) -> tuple[onnx.ModelProto, int]:
    """The model with every DequantizeLinear of an INT32 initializer folded into a float32
    initializer of the same values, the now unused INT32 tensors, scales and zero points
    dropped; and how many were folded."""
    m = ir.from_proto(model)
    folded = 0
    for node in list(m.graph):
        if node.op_type != "DequantizeLinear" or node.domain not in ("", "ai.onnx"):
            continue
        x = node.inputs[0]
        if x is None or not x.is_initializer() or x.const_value is None or x.const_value.dtype != ir.DataType.INT32:
            continue
        out = node.outputs[0]
        if out.is_graph_output():
            raise ValueError(f"DequantizeLinear {node.name!r}: its output is a graph output; not a bias")
        const = ir.Value(name=out.name, shape=ir.Shape(x.const_value.shape),
                         type=ir.TensorType(ir.DataType.FLOAT),
                         const_value=ir.tensor(_dequantize(node), name=out.name))
        out.name = f"{out.name}__quantized"  # frees the name for the float initializer
        ir.convenience.replace_all_uses_with(out, const)
        m.graph.remove(node, safe=True)
        m.graph.register_initializer(const)
        folded += 1
    RemoveUnusedNodesPass()(m)  # also drops the unused INT32 biases, scales and zero points
    RemoveUnusedOpsetsPass()(m)  # the quantizer declares contrib domains the graph does not use
    return ir.to_proto(m), folded


def _dequantize(node: ir.Node) -> np.ndarray:
    """ONNX DequantizeLinear of a constant: y = (x - zero_point) * scale, with per-axis scales
    broadcast along `axis` (default 1). Written here because a general constant folder
    (onnxscript's optimizer) would fold the weights' DequantizeLinear too, which must stay."""
    x = node.inputs[0].const_value.numpy().astype(np.int64)
    scale = node.inputs[1].const_value.numpy().astype(np.float32)
    zp_value = node.inputs[2] if len(node.inputs) > 2 else None
    zp = zp_value.const_value.numpy().astype(np.int64) if zp_value is not None and zp_value.const_value is not None \
        else np.zeros_like(scale, dtype=np.int64)
    if scale.size > 1:
        attr = node.attributes.get("axis")
        axis = (attr.as_int() if attr is not None else 1) % x.ndim
        shape = [1] * x.ndim
        shape[axis] = scale.size
        scale, zp = scale.reshape(shape), zp.reshape(shape)
    return ((x - zp).astype(np.float32) * scale).astype(np.float32)


def clean(model: onnx.ModelProto) -> tuple[onnx.ModelProto, dict]:
    """Both passes; returns the model and what changed."""
    model, folded = float_biases(model)
    return sort_nodes(model), {"int32_biases_folded": folded}


def int32_dequantize_nodes(model: onnx.ModelProto) -> list[str]:
    """Names of the DequantizeLinear nodes fed by an INT32 tensor (initializer or Constant)."""
    types = {i.name: i.data_type for i in model.graph.initializer}
    types.update({n.output[0]: a.t.data_type for n in model.graph.node if n.op_type == "Constant"
                  for a in n.attribute if a.name == "value"})
    return [n.name or n.output[0] for n in model.graph.node
            if n.op_type == "DequantizeLinear" and types.get(n.input[0]) == onnx.TensorProto.INT32]


def problems(path: str | Path) -> list[str]:
    """What keeps a file from being clean, each naming the file; empty when it is."""
    path = Path(path)
    model = onnx.load(str(path))
    found = []
    try:
        onnx.checker.check_model(model, full_check=True)
    except (onnx.checker.ValidationError, onnx.shape_inference.InferenceError) as e:
        found.append(f"{path}: onnx.checker full check: {str(e).splitlines()[0]}")
    int32 = int32_dequantize_nodes(model)
    if int32:
        found.append(f"{path}: {len(int32)} DequantizeLinear node(s) fed by INT32 tensors (quantized biases), "
                     f"e.g. {int32[0]!r}")
    return found


def clean_file(path: str | Path) -> dict:
    """Rewrite `path` clean, atomically; a file already clean is left untouched."""
    path = Path(path)
    if not problems(path):
        return {"rewritten": False}
    cleaned, changes = clean(onnx.load(str(path)))
    onnx.checker.check_model(cleaned, full_check=True)
    atomic_write_bytes(path, cleaned.SerializeToString())
    return {**changes, "rewritten": True}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("files", nargs="+")
    p.add_argument("--check", action="store_true", help="only report what is not clean")
    args = p.parse_args(argv)
    bad = 0
    for f in args.files:
        if not args.check:
            print(f"{f}: {clean_file(f)}")
        found = problems(f)
        bad += bool(found)
        print("\n".join(found) if found else f"{f}: clean")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
