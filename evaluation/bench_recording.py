"""Online edge time over whole recordings: every camera and every frame, one core.

    python -m evaluation.bench_recording SEQ [SEQ ...] [--zoo assets/zoo] [--precision fp32]
        [--passes N] [--json FILE] [--config configs/runtime.yaml] [--set edge.KEY=VALUE ...]

bench_edge times the stages on one frame; this is the other view a user needs: what the
online node (the zoo's segmentation and keypoint models) costs on average over a recording,
whose frames differ in how many objects and fallback segments they hold. One EdgeNode per
camera, as on the sensors; the first WARMUP frames warm the nodes up (onnxruntime sessions,
sampled model clouds, floor planes), then every frame is timed once. OMP_NUM_THREADS=1 and OpenCV's thread count 1 keep it on one core.
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402

from edgemap.config import add_config_args, load_config  # noqa: E402

WARMUP = 4  # frames processed before the timing starts


def run(sources: list[str], zoo: Path, precision: str | None, cfg: dict, passes: int = 1) -> list[dict]:
    """[{sequence, frames, ms_per_frame, stages_ms, poses}] per sequence folder: the fastest of
    `passes` timed passes over every frame (the machine's load only ever adds time), and that
    pass's milliseconds per frame in each stage (evaluation.bench_edge's stages)."""
    from edgemap import behave
    from evaluation.bench_edge import StageTimer
    from runtime.edge.node import EdgeNode
    from runtime.edge.keypoints import KeypointModel
    from evaluation.evaluate import expand_sources, sequence_objects
    from runtime.zoo import zoo_models
    from runtime.edge.segmentation import OnnxSegmenter
    from runtime.sources import BehaveSource

    cv2.setNumThreads(1)
    keypoints, seg_path = zoo_models(zoo, precision)
    if seg_path is None:
        raise SystemExit(f"{zoo}: no segmentation model with a card (the online edge needs one)")
    segmenter = OnnxSegmenter.from_config(seg_path, cfg.get("segmenter"), threads=1)
    # One intra-op thread for the keypoint networks too: onnxruntime's default pool takes every
    # core (and spins on the idle one between runs), which is not the one-core figure.
    keypoints = {c: KeypointModel(p, threads=1) for c, p in keypoints.items()}
    out = []
    for seq_dir in expand_sources(sources):
        objects = sequence_objects(seq_dir, [])
        cameras = sorted(behave.load_sequence(seq_dir).cameras)
        frames = [(k, f) for k in cameras for f in BehaveSource(seq_dir, k, objects)]
        nodes = {k: EdgeNode(cfg.get("edge", {}), objects, keypoints, segmenter) for k in cameras}
        timer = StageTimer(list(nodes.values()))
        for k, f in frames[:WARMUP]:
            nodes[k].process(f)
        best = None
        for _ in range(max(1, passes)):
            timer.reset()
            t0, poses = time.process_time(), 0
            for k, f in frames:
                found = nodes[k].process(f)
                nodes[k].encode(found)
                poses += len(found)
            ms = (time.process_time() - t0) / max(1, len(frames)) * 1000
            if best is None or ms < best["ms_per_frame"]:
                best = {"sequence": seq_dir.name, "frames": len(frames), "ms_per_frame": ms, "poses": poses,
                        "stages_ms": {s: v * 1000 / max(1, len(frames)) for s, v in timer.stages().items()}}
        out.append(best)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sources", nargs="+", help="BEHAVE-layout sequence folders or recordings")
    p.add_argument("--zoo", type=Path, default=Path(__file__).resolve().parent.parent / "assets" / "zoo")
    p.add_argument("--precision", default="fp32")
    p.add_argument("--passes", type=int, default=1, help="timed passes; the fastest is reported")
    p.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    add_config_args(p, "runtime.yaml")
    args = p.parse_args(argv)
    cfg = load_config(args.config, args.overrides)
    rows = run(args.sources, args.zoo, args.precision, cfg, args.passes)
    if args.json:
        from edgemap.fileio import atomic_write_text

        atomic_write_text(args.json, json.dumps({"passes": args.passes, "precision": args.precision,
                                                 "sequences": rows}, indent=1) + "\n")
    for r in rows:
        stages = ", ".join(f"{s} {v:.1f}" for s, v in r["stages_ms"].items())
        print(f"{r['sequence']}: {r['ms_per_frame']:.1f} CPU ms per frame over {r['frames']} camera frames, "
              f"{r['poses']} poses (online, one core); ms per frame: {stages}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
