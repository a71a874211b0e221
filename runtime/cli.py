"""`runtime` command line: edge, backend, launch.

    runtime edge --source PATH --camera I --object DIR [--object DIR ...] --connect ENDPOINT [--max-frames N] [MODELS]
    runtime backend --object DIR [...] --cameras CALIB --listen ENDPOINT --out TRACKS.jsonl [--rrd FILE] [--mcap LOG] [--ros2] [--foxglove [HOST:PORT]]
                    [--backend-icp] [--static-map MAP.ply]
    runtime backend --object DIR [...] --cameras CALIB --replay LOG.mcap --out TRACKS.jsonl
    runtime launch --source PATH --object DIR [...] --out TRACKS.jsonl [--static-map MAP.ply] [--rrd FILE] [--mcap LOG] [--ros2] [--foxglove [HOST:PORT]]
                   [--backend-icp] [--config FILE] [--set K=V] [MODELS]

MODELS: the edge runs the published zoo's networks (assets/zoo, or --zoo DIR): segmentation,
keypoints and turn models. Ground truth from a recording replaces a network only when asked:
--gt-masks (its masks instead of segmentation), --gt-keypoints (its 2D keypoints instead of the
keypoint networks); --no-keypoints takes every pose from its segment alone. A model the zoo
lacks, with no flag that does without it, stops the command with its name.

ENDPOINT is a zenoh locator, e.g. tcp/127.0.0.1:7447 (tls/HOST:PORT with transport.tls on:
--tls-ca, --tls-cert, --tls-key or the `transport:` section; docs/security.md). CALIB is a calibration JSON
(edgemap/calibration.py) or a BEHAVE sequence folder. Every command reads configs/runtime.yaml
(`edge:` and `backend:` sections) unless --config names another file.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from edgemap.config import ConfigError, add_config_args, apply_overrides, load_config

log = logging.getLogger("runtime")


STATIC_MAP_HELP = ("the voxel map of the static scene (objects and people left out) to write, with MAP.json "
                   "beside it (docs/formats/static_map.md): at the end, and every backend.static_map.write_period_s "
                   "while live")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--object", dest="objects", action="append", default=[], metavar="DIR",
                   help="object model folder (object.json + mesh); repeat for every object present")
    p.add_argument("-v", "--verbose", action="store_true")
    add_config_args(p, "runtime.yaml")


def _models(p: argparse.ArgumentParser) -> None:
    """The edge's networks: the zoo's by default; ground truth only by an explicit flag."""
    p.add_argument("--zoo", default=None, metavar="DIR",
                   help="model zoo folder (default: assets/zoo): segmentation, keypoint and turn models")
    p.add_argument("--keypoints", action="append", default=[], metavar="CLASS=MODEL.onnx",
                   help="keypoint model for a class (model card beside it) instead of the zoo's")
    p.add_argument("--segmenter", default=None, metavar="MODEL.onnx",
                   help="ONNX segmentation model instead of the zoo's")
    p.add_argument("--detector", default=None, metavar="MODEL.onnx",
                   help="your own ONNX box detector (card: docs/edge.md); with --segmenter too, each box's "
                        "pixels are the segmenter's class pixels inside it")
    p.add_argument("--precision", default=None, choices=("fp32", "fp16", "int8"),
                   help="zoo model precision (default: the fastest on this machine's onnxruntime)")
    p.add_argument("--gt-masks", action="store_true",
                   help="GROUND TRUTH: detections from the recording's masks instead of the segmentation network")
    p.add_argument("--gt-keypoints", action="store_true",
                   help="GROUND TRUTH: the recording's 2D keypoints instead of the keypoint networks")
    p.add_argument("--no-keypoints", action="store_true",
                   help="no keypoint network: every pose from its segment alone (class models, yaw starts, ICP)")


def _tls(p: argparse.ArgumentParser) -> None:
    """Shortcuts for the `transport.tls` keys of configs/runtime.yaml (each machine its own)."""
    p.add_argument("--tls-ca", metavar="CA.pem", help="turn TLS on: the CA certificate of the deployment")
    p.add_argument("--tls-cert", metavar="CERT.pem", help="this machine's certificate (with --tls-key)")
    p.add_argument("--tls-key", metavar="KEY.pem", help="its private key")


def link_security(args, cfg: dict, source: str = "runtime config"):
    """The sensor links' security: the config's `transport:` section with the --tls-* flags over it."""
    from runtime.security import SECTION, LinkSecurity

    section = {k: dict(v or {}) for k, v in (cfg.get(SECTION) or {}).items()}
    tls = section.setdefault("tls", {})
    if getattr(args, "tls_ca", None):
        tls.update(enabled=True, root_ca=args.tls_ca)
    for flag, key in (("tls_cert", "certificate"), ("tls_key", "private_key")):
        if getattr(args, flag, None):
            tls[key] = getattr(args, flag)
    return LinkSecurity.from_config(section, source)


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="runtime", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    e = sub.add_parser("edge", help="run one sensor node and publish its object messages")
    _common(e)
    _models(e)
    e.add_argument("--source", help="BEHAVE sequence folder or root with one sequence")
    e.add_argument("--camera", type=int, help="camera id within the recording")
    e.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    e.add_argument("--deployment", type=Path, help="deployment file: objects, endpoints and this sensor's source")
    e.add_argument("--sensor", type=int, help="with --deployment: which sensor entry this node runs")
    e.add_argument("--max-frames", type=int, default=None)
    _tls(e)
    b = sub.add_parser("backend", help="fuse and track the sensors' objects")
    _common(b)
    b.add_argument("--cameras", help="calibration JSON or BEHAVE sequence folder")
    b.add_argument("--deployment", type=Path,
                   help="deployment file: fills --object, --cameras, --listen, --out, --state, --rrd, --mcap not given")
    b.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="zenoh endpoint to listen on")
    b.add_argument("--allow-wildcard-listen", action="store_true",
                   help="accept a listen endpoint on every interface (0.0.0.0, [::]) without sensor authentication "
                        "and access control: anyone who reaches the port can then send as a sensor; the default "
                        "is to refuse it")
    b.add_argument("--replay", type=Path, default=None, metavar="LOG.mcap",
                   help="instead of listening, feed a recorded message log (written with --mcap) through")
    b.add_argument("--out", type=Path, help="TRACKS.jsonl")
    b.add_argument("--rrd", type=Path, default=None, help="rerun recording to write")
    b.add_argument("--mcap", type=Path, default=None, metavar="LOG.mcap", help="write every received sample to an MCAP file")
    b.add_argument("--ros2", action="store_true",
                   help="publish the tracks as ROS 2 messages (vision_msgs, tf, markers) on the zenoh session, "
                        "for zenoh-bridge-ros2dds or rmw_zenoh (docs/backend.md, 'ROS 2')")
    _foxglove(b)
    b.add_argument("--state", type=Path, default=None,
                   help="state file: written after every frame-set, read at start (backend restarts)")
    b.add_argument("--static-map", type=Path, default=None, metavar="MAP.ply", help=STATIC_MAP_HELP)
    b.add_argument("--recording", action="store_true",
                   help="apply backend.recording (sync waits for every sensor, for recordings replayed at full speed)")
    _backend_icp(b)
    _tls(b)
    la = sub.add_parser("launch", help="backend + one edge process per camera of a recording")
    _common(la)
    _models(la)
    la.add_argument("--source", required=True, help="BEHAVE sequence folder or root with one sequence")
    la.add_argument("--out", required=True, type=Path)
    la.add_argument("--rrd", type=Path, default=None)
    la.add_argument("--mcap", type=Path, default=None, metavar="LOG.mcap", help="the backend logs every sample it received")
    la.add_argument("--ros2", action="store_true", help="the backend publishes its tracks as ROS 2 messages (see backend --ros2)")
    _foxglove(la)
    _backend_icp(la)
    la.add_argument("--static-map", type=Path, default=None, metavar="MAP.ply", help=STATIC_MAP_HELP)
    return ap


def _foxglove(p) -> None:
    p.add_argument("--foxglove", nargs="?", const="127.0.0.1:8765", default=None, metavar="HOST:PORT",
                   help="serve the map live to Foxglove over WebSocket (default 127.0.0.1:8765; in Foxglove: Open "
                        "connection, Foxglove WebSocket, ws://HOST:PORT); docs/backend.md, 'Foxglove'")


def _backend_icp(p) -> None:
    p.add_argument("--backend-icp", action="store_true",
                   help="refine each fused object by ICP against the merged segments of all its views "
                        "(backend.icp=true; docs/backend.md)")


def resolve_edge_models(args, objects):
    """The networks (and any ground truth asked for) the edge runs for these objects' classes;
    ConfigError naming the missing model."""
    from runtime.zoo import resolve_models

    return resolve_models({m.cls for m in objects}, args.zoo, _keypoint_models(args.keypoints), args.segmenter,
                          args.detector, args.gt_masks, args.gt_keypoints, args.no_keypoints, args.precision)


def _detector(models, objects, cfg: dict):
    from runtime.edge.segmentation import GroundTruthDetector, OnnxDetector, OnnxSegmenter

    if models.gt_masks:
        return GroundTruthDetector({m.name: m.cls for m in objects}, keypoints=models.gt_keypoints)
    segmenter = OnnxSegmenter.from_config(models.segmenter, cfg.get("segmenter")) if models.segmenter else None
    if models.detector:
        return OnnxDetector(models.detector, segmenter)
    return segmenter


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


def is_wildcard_endpoint(endpoint: str) -> bool:
    """Whether a zenoh locator (tcp/HOST:PORT, udp/..., tls/...) listens on every interface."""
    host = endpoint.split("/", 1)[-1].rsplit(":", 1)[0].strip("[]")
    return host in ("0.0.0.0", "::", "")


def _need(value, what: str):
    if not value:
        raise ConfigError(f"missing {what}")
    return value


def cmd_edge(args, cfg) -> int:
    from runtime.edge.node import EdgeNode
    from runtime.launch import resolve_sequence, run_edge, sensor_source
    from edgemap.objects import load_objects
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
    security = link_security(args, cfg)
    security.check_endpoints(_need(connect, "--connect ENDPOINT"), "--connect")
    models = resolve_edge_models(args, objects)
    log.info("edge: %s", models.describe())
    node = EdgeNode(cfg.get("edge", {}), objects, models.keypoints, _detector(models, objects, cfg))
    with ZenohTransport(connect=connect, settings=security.sensor_settings()) as transport:
        n = run_edge(node, source, transport, args.max_frames)
    skipped = getattr(source, "skipped", [])
    log.info("edge: sent %d frames", n)
    # Per-stage counts (runtime.edge.node.EdgeStats): where the node loses its objects.
    print(json.dumps({"edge": {"sensor": args.camera if args.camera is not None else args.sensor,
                               **node.stats.as_dict()}}), flush=True)
    if skipped:
        # Said whatever the log level: a user must learn which files of the recording are bad.
        print(f"runtime edge: camera {args.camera if args.camera is not None else args.sensor}: "
              f"{len(skipped)} frame(s) skipped, unreadable: " + "; ".join(skipped), file=sys.stderr, flush=True)
    return 0


def cmd_backend(args, cfg) -> int:
    from runtime.backend.ros2 import settings as ros2_settings
    from runtime.launch import READY_LINE, backend_config, live_sensor_ids, load_cameras, resolve_sequence, run_backend

    dep, cfg = _apply_deployment(args, cfg)
    if dep is not None:
        b = dep["backend"]
        args.cameras = args.cameras or dep["calibration"]
        args.listen = args.listen or ([] if args.replay else list(b.get("listen") or []))
        for key in ("out", "state", "rrd", "mcap", "static_map"):
            if getattr(args, key) is None and b.get(key):
                setattr(args, key, Path(b[key]))
        sync = cfg.setdefault("backend", {}).setdefault("sync", {})
        if sync.get("live_sensors") is None:  # the clock window applies to the live cameras
            sync["live_sensors"] = live_sensor_ids(dep)
    _need(args.objects, "--object (or a deployment's objects)")
    _need(args.cameras, "--cameras (or a deployment's calibration)")
    _need(args.out, "--out (or a deployment's backend.out)")
    if bool(args.listen) == bool(args.replay):
        raise ConfigError("runtime backend: give --listen ENDPOINT or --replay LOG.mcap (one of them)")
    security = link_security(args, cfg)
    security.check_endpoints(args.listen, "--listen")
    wildcard = [e for e in args.listen if is_wildcard_endpoint(e)]
    if wildcard and not (args.allow_wildcard_listen or security.authenticates_sensors()):
        raise ConfigError(f"--listen {wildcard[0]}: listens on every network interface, and the sensor links do "
                          "not authenticate the sensors: name the interface's address (e.g. tcp/192.0.2.10:7447), "
                          "turn on mutual TLS (or user names) with access control (docs/security.md), or pass "
                          "--allow-wildcard-listen on a network you trust")
    cameras = load_cameras(args.cameras)
    floor = None
    if not Path(args.cameras).is_file():
        from edgemap import behave

        floor = behave.load_sequence(resolve_sequence(args.cameras)).floor_world

    def ready():
        print(READY_LINE, flush=True)

    ros2_domain = ros2_settings(cfg.get("backend") or {})["domain_id"]  # the ROS 2 consumers' keys in the ACL

    counters = run_backend(backend_config(cfg, args.recording), args.objects, cameras, args.listen, args.out,
                           args.rrd, args.state, floor, ready, args.mcap, args.replay,
                           args.ros2 or None, zenoh_settings=security.backend_settings(sorted(cameras), ros2_domain),
                           static_map=args.static_map, foxglove=args.foxglove,
                           tls=(security.certificate, security.private_key) if security.tls and security.certificate else None)
    print(json.dumps({"backend": counters}), flush=True)
    return 0


def cmd_launch(args, cfg) -> int:
    from runtime.launch import launch
    from edgemap.objects import load_objects

    models = resolve_edge_models(args, load_objects(_need(args.objects, "--object")))
    # Said whatever the log level: a user must see whether ground truth is in the loop.
    print(f"runtime launch: {models.describe()}", file=sys.stderr, flush=True)
    return launch(args.source, args.objects, args.out, args.rrd, args.config, args.overrides, cfg=cfg,
                  extra_args=models.edge_args(), mcap=args.mcap, ros2=args.ros2, static_map=args.static_map,
                  foxglove=args.foxglove)


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if getattr(args, "backend_icp", False):  # an override, so that launch passes it on to the backend process
        args.overrides = [*args.overrides, "backend.icp=true"]
    try:
        cfg = load_config(args.config, args.overrides)
        return {"edge": cmd_edge, "backend": cmd_backend, "launch": cmd_launch}[args.command](args, cfg)
    except (ConfigError, ValueError, RuntimeError, FileNotFoundError) as e:
        print(f"runtime {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
