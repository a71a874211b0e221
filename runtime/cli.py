"""`runtime` command line: edge, backend, launch.

    runtime edge --source PATH --camera I --object DIR [--object DIR ...] --connect ENDPOINT [--max-frames N]
    runtime backend --object DIR [...] --cameras CALIB --listen ENDPOINT --out TRACKS.jsonl [--rrd FILE] [--mcap LOG]
    runtime backend --object DIR [...] --cameras CALIB --replay LOG.mcap --out TRACKS.jsonl
    runtime launch --source PATH --object DIR [...] --out TRACKS.jsonl [--rrd FILE] [--config FILE] [--set K=V]

ENDPOINT is a zenoh locator, e.g. tcp/127.0.0.1:7447. CALIB is a calibration JSON
(runtime/tracks_io.py) or a BEHAVE sequence folder. Every command reads configs/runtime.yaml
(`edge:` and `backend:` sections) unless --config names another file.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from runtime.config import ConfigError, add_config_args, apply_overrides, load_config

log = logging.getLogger("runtime")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--object", dest="objects", action="append", default=[], metavar="DIR",
                   help="object model folder (object.json + mesh); repeat for every object present")
    p.add_argument("--keypoints", action="append", default=[], metavar="CLASS=MODEL.onnx",
                   help="edge: keypoint model per class (model card beside it); without one, the recording's "
                        "ground-truth keypoints or the segment-only pose are used")
    p.add_argument("--segmenter", default=None, metavar="MODEL.onnx",
                   help="edge: ONNX segmentation model; without it (and --detector), detections come from the "
                        "recording's masks")
    p.add_argument("--detector", default=None, metavar="MODEL.onnx",
                   help="edge: your own ONNX box detector (card: docs/edge.md); with --segmenter too, each box's "
                        "pixels are the segmenter's class pixels inside it")
    p.add_argument("--zoo", default=None, metavar="DIR",
                   help="edge: take the keypoint and segmentation models from a zoo folder (e.g. assets/zoo) "
                        "where --keypoints / --segmenter do not name them")
    p.add_argument("-v", "--verbose", action="store_true")
    add_config_args(p, "runtime.yaml")


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="runtime", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    e = sub.add_parser("edge", help="run one sensor node and publish its object messages")
    _common(e)
    e.add_argument("--source", help="BEHAVE sequence folder or root with one sequence")
    e.add_argument("--camera", type=int, help="camera id within the recording")
    e.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    e.add_argument("--deployment", type=Path, help="deployment file: objects, endpoints and this sensor's source")
    e.add_argument("--sensor", type=int, help="with --deployment: which sensor entry this node runs")
    e.add_argument("--max-frames", type=int, default=None)
    b = sub.add_parser("backend", help="fuse and track the sensors' objects")
    _common(b)
    b.add_argument("--cameras", help="calibration JSON or BEHAVE sequence folder")
    b.add_argument("--deployment", type=Path,
                   help="deployment file: fills --object, --cameras, --listen, --out, --state, --rrd, --mcap not given")
    b.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="zenoh endpoint to listen on")
    b.add_argument("--replay", type=Path, default=None, metavar="LOG.mcap",
                   help="instead of listening, feed a recorded message log (written with --mcap) through")
    b.add_argument("--out", type=Path, help="TRACKS.jsonl")
    b.add_argument("--rrd", type=Path, default=None, help="rerun recording to write")
    b.add_argument("--mcap", type=Path, default=None, metavar="LOG.mcap", help="write every received sample to an MCAP file")
    b.add_argument("--state", type=Path, default=None,
                   help="state file: written after every frame-set, read at start (backend restarts)")
    b.add_argument("--recording", action="store_true",
                   help="apply backend.recording (sync waits for every sensor, for recordings replayed at full speed)")
    la = sub.add_parser("launch", help="backend + one edge process per camera of a recording")
    _common(la)
    la.add_argument("--source", required=True, help="BEHAVE sequence folder or root with one sequence")
    la.add_argument("--out", required=True, type=Path)
    la.add_argument("--rrd", type=Path, default=None)
    la.add_argument("--mcap", type=Path, default=None, metavar="LOG.mcap", help="the backend logs every sample it received")
    return ap


def _apply_zoo(args) -> None:
    """--zoo DIR: keypoint models for classes --keypoints leaves out, and the segmenter."""
    if not getattr(args, "zoo", None):
        return
    from runtime.evaluate import zoo_models

    if not Path(args.zoo).is_dir():
        raise ConfigError(f"--zoo {args.zoo}: not a folder")
    kp, seg = zoo_models(Path(args.zoo))
    given = {item.partition("=")[0] for item in args.keypoints}
    args.keypoints = list(args.keypoints) + [f"{c}={p}" for c, p in sorted(kp.items()) if c not in given]
    if not args.segmenter and not args.detector:
        if seg is None:
            raise ConfigError(f"--zoo {args.zoo}: no segmentation model (seg*.onnx with its card) in the zoo")
        args.segmenter = seg


def _detector(args, objects, cfg: dict):
    from runtime.segmentation import GroundTruthDetector, OnnxDetector, OnnxSegmenter

    segmenter = OnnxSegmenter.from_config(args.segmenter, cfg.get("segmenter")) if args.segmenter else None
    if args.detector:
        return OnnxDetector(args.detector, segmenter)
    if segmenter is not None:
        return segmenter
    return GroundTruthDetector({m.name: m.cls for m in objects})


def _keypoint_models(items: list[str]) -> dict:
    out = {}
    for item in items:
        cls, sep, path = item.partition("=")
        if not sep or not path:
            raise ConfigError(f"--keypoints {item!r}: expected CLASS=MODEL.onnx")
        out[cls] = path
    return out


def _apply_deployment(args, cfg: dict) -> tuple[dict | None, dict]:
    """Load --deployment (if given): its objects join --object, its config lies over cfg."""
    if not getattr(args, "deployment", None):
        return None, cfg
    from runtime.launch import load_deployment, merge_config

    dep = load_deployment(args.deployment)
    args.objects = args.objects or dep["objects"]
    # runtime.yaml, then the deployment's thresholds, then --set: the command line wins.
    return dep, apply_overrides(merge_config(load_config(args.config), dep["config"]), args.overrides)


def _need(value, what: str):
    if not value:
        raise ConfigError(f"missing {what}")
    return value


def cmd_edge(args, cfg) -> int:
    from runtime.edge import EdgeNode
    from runtime.launch import resolve_sequence, run_edge, sensor_source
    from runtime.objects import load_objects
    from runtime.sources import BehaveSource
    from runtime.transport import ZenohTransport

    dep, cfg = _apply_deployment(args, cfg)
    objects = load_objects(_need(args.objects, "--object (or a deployment's objects)"))
    if dep is not None:
        if args.sensor is None:
            raise ConfigError("--deployment needs --sensor ID")
        entry = dep["sensors"].get(args.sensor)
        if entry is None:
            raise ConfigError(f"{dep['path']}: field 'sensors': no entry with id {args.sensor}")
        source = sensor_source(entry, objects, args.max_frames)
        connect = args.connect or entry.get("connect") or []
    else:
        if args.source is None or args.camera is None:
            raise ConfigError("give --source and --camera, or --deployment and --sensor")
        source = BehaveSource(resolve_sequence(args.source), args.camera, objects, max_frames=args.max_frames)
        connect = args.connect
    node = EdgeNode(cfg.get("edge", {}), objects, _keypoint_models(args.keypoints), _detector(args, objects, cfg))
    with ZenohTransport(connect=_need(connect, "--connect ENDPOINT")) as transport:
        n = run_edge(node, source, transport, args.max_frames)
    log.info("edge: sent %d frames", n)
    return 0


def cmd_backend(args, cfg) -> int:
    from runtime.launch import READY_LINE, backend_config, load_cameras, resolve_sequence, run_backend

    dep, cfg = _apply_deployment(args, cfg)
    if dep is not None:
        b = dep["backend"]
        args.cameras = args.cameras or dep["calibration"]
        args.listen = args.listen or ([] if args.replay else list(b.get("listen") or []))
        for key in ("out", "state", "rrd", "mcap"):
            if getattr(args, key) is None and b.get(key):
                setattr(args, key, Path(b[key]))
    _need(args.objects, "--object (or a deployment's objects)")
    _need(args.cameras, "--cameras (or a deployment's calibration)")
    _need(args.out, "--out (or a deployment's backend.out)")
    if bool(args.listen) == bool(args.replay):
        raise ConfigError("runtime backend: give --listen ENDPOINT or --replay LOG.mcap (one of them)")
    cameras = load_cameras(args.cameras)
    floor = None
    if not Path(args.cameras).is_file():
        from runtime import behave

        floor = behave.load_sequence(resolve_sequence(args.cameras)).floor_world

    def ready():
        print(READY_LINE, flush=True)

    counters = run_backend(backend_config(cfg, args.recording), args.objects, cameras, args.listen, args.out,
                           args.rrd, args.state, floor, ready, args.mcap, args.replay)
    print(json.dumps({"backend": counters}), flush=True)
    return 0


def cmd_launch(args, cfg) -> int:
    from runtime.launch import launch

    _need(args.objects, "--object")
    extra = [a for k in args.keypoints for a in ("--keypoints", k)]
    extra += ["--segmenter", args.segmenter] if args.segmenter else []
    extra += ["--detector", args.detector] if args.detector else []
    return launch(args.source, args.objects, args.out, args.rrd, args.config, args.overrides, cfg=cfg, extra_args=extra,
                  mcap=args.mcap)


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        cfg = load_config(args.config, args.overrides)
        _apply_zoo(args)
        return {"edge": cmd_edge, "backend": cmd_backend, "launch": cmd_launch}[args.command](args, cfg)
    except (ConfigError, ValueError, RuntimeError, FileNotFoundError) as e:
        print(f"runtime {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
