"""Which convolutions lose the most in INT8: each one left in float in turn.

    python -m export.sensitivity --checkpoint cache/runs/table_qat_f/best.pt --out cache/sens_table.json
        [--calibrate percentile] [--deconv per_tensor] [--conv-only] [--float-conv-outputs]
        [--val-ann A --val-images D] [--calib-ann A --calib-images D] [--calib-count 128]
        [--shard I/N] [--threads 1]

The checkpoint (a float or a quantization-aware one) is exported to FP32 ONNX and quantized
whole with the given settings (export.quantize.quantize_int8): the baseline. Then once per
Conv / ConvTranspose with that node left in float, each scored by OKS AP on the validation
crops, as the zoo's gate scores them (export.zoo.evaluate_model). The output lists the nodes by
the AP they give back, for `int8.candidates[].float_nodes` in configs/export.yaml (mixed
precision: TensorRT runs those layers in FP16). onnxruntime's qdq_loss_debug compares a QDQ
model's activations with the float model's tensor by tensor; what leaving a node float does to
the gate's metric no library measures, so this sweep is written here.

Data paths left out come from the checkpoint's run config, like the zoo's. Each node's result is
written to --out as it comes (atomically), and a rerun skips the nodes already there, so an
interrupted analysis resumes; --shard I/N runs every N-th node from the I-th (two processes on
two cores, the same --out path with a suffix each; merge with --merge).
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import onnx
import torch
from tqdm import tqdm

from export.onnx_export import export_onnx
from export.quantize import CALIBRATION_METHODS, dataset_crops, quantize_int8
from export.zoo import data_paths, evaluate_model
from edgemap.fileio import atomic_write_text
from edgemap.model_card import card_path, write_card
from training.model import checkpoint_card, load_checkpoint_model


def convolution_names(fp32: Path) -> list[str]:
    """The Conv / ConvTranspose node names of the graph quantize_int8 quantizes (after
    onnxruntime's quant_pre_process, which folds the BatchNorms and keeps these names)."""
    from onnxruntime.quantization import quant_pre_process

    with tempfile.TemporaryDirectory() as work:
        pre = Path(work) / "pre.onnx"
        quant_pre_process(str(fp32), str(pre))
        return [n.name for n in onnx.load(str(pre)).graph.node if n.op_type in ("Conv", "ConvTranspose")]


def write_json(path: Path, obj: dict) -> None:
    atomic_write_text(path, json.dumps(obj, indent=1) + "\n")


def ranked(results: dict) -> list[dict]:
    """The per-node results, most AP given back first."""
    base = results["baseline"]["AP"]
    rows = [{"node": k, "AP": v["AP"], "gain_points": round(100 * (v["AP"] - base), 3)}
            for k, v in results["nodes"].items()]
    return sorted(rows, key=lambda r: -r["AP"])


def analyse(args) -> dict:
    model, ckpt = load_checkpoint_model(args.checkpoint)
    entry = {"val_ann": args.val_ann, "val_images": args.val_images, "calib_ann": args.calib_ann,
             "calib_images": args.calib_images}
    paths = data_paths(ckpt["class"], entry, ckpt, "train")
    card = checkpoint_card(ckpt)
    out = Path(args.out)
    results = json.loads(out.read_text()) if out.is_file() else {}
    settings = {"checkpoint": str(args.checkpoint), "calibrate": args.calibrate, "deconv": args.deconv,
                "conv_only": args.conv_only, "float_conv_outputs": args.float_conv_outputs,
                "calib_count": args.calib_count, **{k: str(v) for k, v in paths.items()}}
    if results.get("settings") not in (None, settings):
        raise SystemExit(f"{out}: field 'settings': made with other settings ({results['settings']}); "
                         "use another --out or delete it")
    results.setdefault("settings", settings)
    results.setdefault("nodes", {})
    work = Path(tempfile.mkdtemp(prefix="sensitivity.", dir=out.parent))
    try:
        fp32 = work / "fp32.onnx"
        export_onnx(model, fp32, (card["input_height"], card["input_width"]), 17)
        calib = dataset_crops(paths["calib_ann"], paths["calib_images"], card, args.calib_count,
                              np.random.default_rng(0))
        names = convolution_names(fp32)
        index, count = args.shard
        todo = [n for i, n in enumerate(names) if i % count == index and n not in results["nodes"]]

        def score(float_nodes: list[str]) -> float:
            path = work / "int8.onnx"
            quantize_int8(fp32, path, calib, args.calibrate, args.deconv, float_conv_outputs=args.float_conv_outputs,
                          conv_only=args.conv_only, float_nodes=float_nodes)
            return float(evaluate_model(_with_card(path, card), paths["val_ann"], paths["val_images"],
                                        threads=args.threads)["AP"])

        if "baseline" not in results:
            results["fp32"] = {"AP": float(evaluate_model(_with_card(fp32, card), paths["val_ann"],
                                                          paths["val_images"], threads=args.threads)["AP"])}
            results["baseline"] = {"AP": score([])}
            write_json(out, results)
        print(f"{len(names)} convolutions, {len(todo)} to do; FP32 OKS AP {results['fp32']['AP']:.4f}, "
              f"all INT8 {results['baseline']['AP']:.4f}", flush=True)
        for name in tqdm(todo, desc="sensitivity", unit="node", disable=args.no_progress):
            results["nodes"][name] = {"AP": score([name])}
            write_json(out, results)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    results["ranked"] = ranked(results)
    write_json(out, results)
    return results


def _with_card(path: Path, card: dict) -> Path:
    """path, with the card beside it that the ONNX predictor reads."""
    write_card(card_path(path), card)
    return path


def merge(paths: list[Path], out: Path) -> dict:
    """One result file from the shards' (the same settings and baseline)."""
    parts = [json.loads(p.read_text()) for p in paths]
    first = parts[0]
    for p, part in zip(paths, parts):
        if part.get("settings") != first.get("settings"):
            raise SystemExit(f"{p}: field 'settings': differs from {paths[0]}'s")
    merged = {"settings": first["settings"], "fp32": first["fp32"], "baseline": first["baseline"],
              "nodes": {k: v for part in parts for k, v in part["nodes"].items()}}
    merged["ranked"] = ranked(merged)
    write_json(out, merged)
    return merged


def _shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shard {text!r}: expected I/N, e.g. 0/2") from None
    if not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"--shard {text!r}: I must be in 0..N-1")
    return i, n


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", help="keypoint checkpoint (.pt)")
    p.add_argument("--out", required=True, help="result JSON (resumed if it exists)")
    p.add_argument("--calibrate", default="percentile", choices=CALIBRATION_METHODS)
    p.add_argument("--deconv", default="per_tensor")
    p.add_argument("--conv-only", action="store_true")
    p.add_argument("--float-conv-outputs", action="store_true")
    p.add_argument("--val-ann")
    p.add_argument("--val-images")
    p.add_argument("--calib-ann")
    p.add_argument("--calib-images")
    p.add_argument("--calib-count", type=int, default=128)
    p.add_argument("--shard", type=_shard, default=(0, 1))
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--merge", nargs="+", type=Path, help="merge these shard results into --out (no analysis)")
    p.add_argument("--top", type=int, default=10, help="nodes to print")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv=None) -> dict:
    args = get_args_parser().parse_args(argv)
    if args.merge:
        results = merge(args.merge, Path(args.out))
    else:
        if not args.checkpoint:
            raise SystemExit("--checkpoint is required (or --merge)")
        torch.set_num_threads(max(1, args.threads))
        results = analyse(args)
    print(f"FP32 {results['fp32']['AP']:.4f}, all INT8 {results['baseline']['AP']:.4f}; left float, one at a time:")
    for row in results["ranked"][:args.top]:
        print(f"  {row['AP']:.4f} ({row['gain_points']:+.2f} points)  {row['node']}")
    return results


if __name__ == "__main__":
    main(sys.argv[1:])
