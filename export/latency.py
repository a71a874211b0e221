"""ONNX Runtime latency of an exported model on this machine's CPU.

    python -m export.latency MODEL.onnx [MODEL.onnx ...] [--batch-sizes 1 6] [--runs 50] [--threads 1]

CPUExecutionProvider with `threads` intra-op threads (default 1, the fairest figure on a
shared machine), a warm-up, then the median (and 90th percentile) of `runs` timed calls per
batch size, on inputs drawn from a seeded generator. The machine description travels with
the figures: a latency means nothing without the machine that measured it.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from export.onnx_export import INPUT_NAME, onnx_session
from evaluation.bench import cpu_model


def machine_description(threads: int = 1) -> dict:
    import onnxruntime as ort

    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "onnxruntime": ort.__version__,
        "provider": "CPUExecutionProvider",
        "intra_op_threads": int(threads),
    }


def input_shape(session) -> tuple[int, int, int]:
    """(3, H, W) of a session's input; H and W must be fixed in the graph."""
    shape = session.get_inputs()[0].shape
    if not all(isinstance(d, int) for d in shape[1:]):
        raise ValueError(f"model input {INPUT_NAME!r} has no fixed (C, H, W): {shape}")
    return tuple(shape[1:])


def measure_latency(path: str | Path, batch_sizes=(1, 6), warmup: int = 10, runs: int = 50, threads: int = 1,
                    seed: int = 0) -> dict:
    """{"batch_<B>": {"median_ms", "p90_ms", "min_ms", "runs"}} for each batch size."""
    sess = onnx_session(path, threads=threads)
    chw = input_shape(sess)
    rng = np.random.default_rng(seed)
    out = {}
    for b in batch_sizes:
        x = rng.standard_normal((int(b), *chw)).astype(np.float32)
        for _ in range(warmup):
            sess.run(None, {INPUT_NAME: x})  # every output: any model, keypoints or segmentation
        times = []
        for _ in range(runs):
            t0 = time.perf_counter()
            sess.run(None, {INPUT_NAME: x})  # every output: any model, keypoints or segmentation
            times.append((time.perf_counter() - t0) * 1000.0)
        t = np.asarray(times)
        out[f"batch_{int(b)}"] = {"median_ms": round(float(np.median(t)), 3),
                                  "p90_ms": round(float(np.percentile(t, 90)), 3),
                                  "min_ms": round(float(t.min()), 3), "runs": int(runs)}
    return out


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("models", nargs="+", help="ONNX models")
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 6])
    p.add_argument("--warmup", type=int, default=10)
    p.add_argument("--runs", type=int, default=50)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", default=None, help="also write the figures as JSON here")
    return p


def main(args) -> dict:
    report = {"machine": machine_description(args.threads), "models": {}}
    print(f"machine: {report['machine']['cpu']}, {report['machine']['cores']} cores, "
          f"{report['machine']['platform']}, {args.threads} thread(s)")
    for m in args.models:
        lat = measure_latency(m, args.batch_sizes, args.warmup, args.runs, args.threads)
        report["models"][m] = lat
        print(m + ": " + ", ".join(f"{k.replace('_', ' ')} {v['median_ms']:.1f} ms" for k, v in lat.items()))
    if args.json:
        from edgemap.fileio import atomic_write_text

        atomic_write_text(args.json, json.dumps(report, indent=1))
    return report


if __name__ == "__main__":
    main(get_args_parser().parse_args(sys.argv[1:]))
