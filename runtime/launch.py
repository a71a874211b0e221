"""The runtime's nodes as functions, and `launch`, which runs them as separate processes.

- run_edge: one sensor node. Reads frames from a source, runs the EdgeNode, publishes one
  FramePacket per frame (and a SegmentPacket when the node sends segment points, a
  StaticPacket when its static scene view is due) on the sensor's keys, then an end-of-stream
  packet.
- run_backend: subscribes to every sensor, runs the Backend until every sensor ended its
  stream (or nothing came for `idle_exit_s`), writes TRACKS.jsonl and optionally an .rrd.
- launch: for a recording, writes the calibration beside the output, starts the backend and
  one edge process per camera over zenoh on loopback, and ends when the recording ends.
"""
from __future__ import annotations

import copy
import dataclasses
import logging
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from edgemap.config import ConfigError, save_config
from edgemap.objects import load_objects
from runtime.transport import FramePacket, SegmentPacket, ZenohTransport, objects_key, segments_key, static_key

log = logging.getLogger(__name__)
READY_LINE = "EDGEMAP BACKEND READY"


class LaunchError(RuntimeError):
    pass


def resolve_sequence(path: str | Path) -> Path:
    """A BEHAVE sequence folder, given itself or a dataset root that holds exactly one."""
    path = Path(path)
    if (path / "info.json").is_file():
        return path
    seqs = sorted(p for p in (path / "sequences").glob("*") if (p / "info.json").is_file())
    if len(seqs) == 1:
        return seqs[0]
    if not seqs:
        raise LaunchError(f"{path}: --source is neither a sequence folder (no info.json) nor a BEHAVE root "
                          "with sequences/<name>/info.json")
    raise LaunchError(f"{path}: holds {len(seqs)} sequences ({', '.join(p.name for p in seqs[:5])}...); "
                      "pass one sequence folder as --source")


def cameras_from_sequence(seq_dir: Path) -> dict:
    """The backend's cameras (edgemap.calibration.Camera) from a BEHAVE sequence's calibration."""
    from edgemap import behave
    from edgemap.calibration import Camera

    seq = behave.load_sequence(seq_dir)
    return {k: Camera(k, c.K, c.T_world_cam, c.width, c.height, c.dist) for k, c in seq.cameras.items()}


def load_cameras(path: str | Path) -> dict:
    """--cameras: a calibration JSON (edgemap.calibration) or a BEHAVE sequence / root."""
    from edgemap.calibration import load_calibration

    path = Path(path)
    return load_calibration(path) if path.is_file() else cameras_from_sequence(resolve_sequence(path))


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def backend_config(cfg: dict, recording: bool) -> dict:
    """The backend section; for recordings its `recording` overrides apply (frames come as fast
    as the nodes run, so the synchroniser waits for every sensor instead of for wall time)."""
    b = copy.deepcopy(cfg.get("backend", {}))
    rec = b.pop("recording", {}) or {}
    if recording:
        for k, v in rec.items():
            b[k] = {**b.get(k, {}), **v} if isinstance(v, dict) else v
    return b


# ----------------------------------------------------------------------------- nodes

def run_edge(node, source, transport, max_frames: int | None = None, subscriber_timeout: float = 30.0) -> int:
    """Publish every frame of `source` through `node`. Returns the number of frames sent."""
    sent, sensor_id, seq, stamp = 0, None, 0, 0.0
    for frame in source:
        if max_frames is not None and sent >= max_frames:
            break
        if sensor_id is None:
            sensor_id = int(frame.sensor_id)
            keys = (objects_key(sensor_id), segments_key(sensor_id), static_key(sensor_id))
            if not all(transport.wait_for_subscribers(k, subscriber_timeout) for k in keys):
                log.warning("edge %d: no backend subscribed after %.0f s; publishing anyway", sensor_id, subscriber_timeout)
        seq, stamp = sent, float(frame.stamp)
        encoded = node.encode(node.process(frame))
        segs = [s for _, s in encoded if s is not None]
        static = node.static_packet() if hasattr(node, "static_packet") else None
        if static is not None:  # before the frame, so the backend has it when the frame-set closes
            transport.publish(static_key(sensor_id), dataclasses.replace(static, seq=seq).encode())
        if segs:  # segments first, so they usually wait for their frame at the backend
            transport.publish(segments_key(sensor_id), SegmentPacket(sensor_id, seq, stamp, segs).encode())
        transport.publish(objects_key(sensor_id), FramePacket(sensor_id, seq, stamp, [o for o, _ in encoded]).encode())
        sent += 1
        log.info("edge %d: frame %d stamp %.3f, %d objects", sensor_id, seq, stamp, len(encoded))
    if sensor_id is not None:
        transport.publish(objects_key(sensor_id), FramePacket(sensor_id, seq + 1, stamp, end_of_stream=True).encode())
    return sent


def run_backend(cfg_backend: dict, object_dirs, cameras, listen: list[str], out: Path, rrd: Path | None = None,
                state: Path | None = None, floor=None, ready=None, mcap: Path | None = None,
                replay: Path | None = None, ros2: bool | None = None, zenoh_settings: dict | None = None,
                static_map: Path | None = None, foxglove: str | None = None, tls: tuple | None = None) -> dict:
    """Run the backend on zenoh until the streams end (or on a recorded MCAP message log);
    returns its counters. ros2 (or backend.ros2.enabled) publishes the tracks as ROS 2 messages
    on the backend's zenoh session (runtime.backend.ros2); an MCAP log holds them in any case.
    zenoh_settings: the links' security (runtime.security). foxglove (HOST:PORT, or
    backend.foxglove.enabled) serves the map to Foxglove (runtime.backend.foxglove); tls: the
    backend's (certificate, private key) files, which a Foxglove server off loopback presents."""
    from runtime.backend import foxglove as fox
    from runtime.backend import ros2 as ros2_out
    from runtime.backend.node import Backend
    from edgemap.message_log import McapMessageLog, read_mcap_messages

    objects = load_objects(object_dirs)
    ros = ros2_out.settings(cfg_backend, ros2)
    fg = fox.settings(cfg_backend, foxglove)
    fg_tls = fox.tls_pair(fg, tls) if fg["enabled"] else None
    if ros["enabled"] and replay is not None:
        raise ConfigError("--ros2 publishes on the backend's zenoh session: it needs --listen, not --replay")
    viz = None
    if rrd is not None:
        from runtime.backend.viz import RerunRecorder

        viz = RerunRecorder(rrd, cameras, floor=floor, **cfg_backend.get("viz", {}))
    message_log = McapMessageLog(mcap, describe=ros2_out.describe_sample) if mcap else None

    def make_backend(transport=None):
        publisher = None
        if ros["enabled"]:
            publisher = ros2_out.ZenohRos2Publisher(transport.session, ros["keys"], ros["domain_id"], ros["node_name"],
                                                    static_map=static_map is not None)
        outputs = [ros2_out.Ros2Outputs(publisher, message_log, ros["mesh_period_s"])] if publisher or message_log else []
        if fg["enabled"]:
            outputs.append(fox.FoxgloveOutputs(fg["host"], fg["port"], fg["mesh_period_s"], tls=fg_tls))
        return Backend(cfg_backend, objects, cameras, out_path=out, state_path=state, viz=viz,
                       message_log=message_log, outputs=outputs, static_map_path=static_map)

    if replay is not None:
        backend = make_backend()
        backend.replay(read_mcap_messages(replay))
    else:
        with ZenohTransport(listen=listen, settings=zenoh_settings) as transport:
            backend = make_backend(transport)
            backend.run(transport, ready=ready)
    counters = backend.counters.as_dict()
    counters.update({f"sync_{k}": v for k, v in backend.sync.stats.__dict__.items()})
    if ros["enabled"]:
        counters["ros2_dropped"] = sum(o.dropped for o in backend.outputs if isinstance(o, ros2_out.Ros2Outputs))
    if fg["enabled"]:
        counters["foxglove_dropped"] = sum(o.dropped for o in backend.outputs if isinstance(o, fox.FoxgloveOutputs))
    return counters


# ----------------------------------------------------------------------------- launch

def _forward(stream, prefix: str, ready: threading.Event) -> None:
    for line in iter(stream.readline, ""):
        if line.strip() == READY_LINE:
            ready.set()
        sys.stdout.write(f"{prefix}{line}")
        sys.stdout.flush()


# launch's backend and edges are its own children on 127.0.0.1: plain loopback links, whatever
# security the config sets up for sensors on other machines (docs/security.md).
LOOPBACK_LINKS = ("transport.tls.enabled=false", "transport.auth.user=null", "transport.auth.password_file=null",
                  "transport.auth.users_file=null", "transport.access_control.enabled=false")


def launch(source, object_dirs, out, rrd=None, config_path=None, overrides=(), cfg: dict | None = None,
           extra_args=(), mcap=None, ros2: bool = False, startup_timeout: float = 120.0, run_timeout: float | None = None,
           backend_grace_s: float = 180.0, static_map=None, foxglove: str | None = None) -> int:
    """Backend + one edge process per camera of a recording, over zenoh on 127.0.0.1.
    extra_args: the edges' model flags (runtime.zoo.EdgeModels.edge_args)."""
    from edgemap import behave

    seq_dir = resolve_sequence(source)
    if not behave.load_sequence(seq_dir).frames:
        raise LaunchError(f"{seq_dir}: no frame folders (t<seconds>.<ms>/, docs/formats/behave.md): the recording "
                          "is empty; nothing was started")
    out = Path(out)
    cameras = cameras_from_sequence(seq_dir)
    from edgemap.calibration import save_calibration

    calib = save_calibration(cameras, out.with_name(out.stem + ".calibration.json"))
    if cfg is not None:
        save_config(cfg, out.parent, out.stem + ".config.yaml")
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    common = [a for o in object_dirs for a in ("--object", str(o))]
    if config_path:
        common += ["--config", str(config_path)]
    for o in overrides:
        common += ["--set", o]
    if (cfg or {}).get("transport"):
        common += [a for o in LOOPBACK_LINKS for a in ("--set", o)]
    if log.getEffectiveLevel() <= logging.INFO:
        common.append("--verbose")
    cmd_b = [sys.executable, "-m", "runtime.cli", "backend", *common, "--cameras", str(calib), "--listen", endpoint,
             "--out", str(out), "--recording"] + (["--rrd", str(rrd)] if rrd else []) + (["--mcap", str(mcap)] if mcap else [])
    cmd_b += ["--ros2"] if ros2 else []
    cmd_b += ["--foxglove", foxglove] if foxglove else []
    cmd_b += ["--static-map", str(static_map)] if static_map else []
    backend = subprocess.Popen(cmd_b, stdout=subprocess.PIPE, text=True, bufsize=1)
    ready = threading.Event()
    fwd = threading.Thread(target=_forward, args=(backend.stdout, "[backend] ", ready), daemon=True)
    fwd.start()
    edges = []
    try:
        deadline = time.monotonic() + startup_timeout
        while not ready.wait(0.2):
            if backend.poll() is not None or time.monotonic() > deadline:
                raise LaunchError(f"backend did not start (exit code {backend.poll()}); command: {' '.join(cmd_b)}")
        log.info("launch: backend pid %d listening on %s", backend.pid, endpoint)
        for cam in sorted(cameras):
            cmd_e = [sys.executable, "-m", "runtime.cli", "edge", *common, *extra_args, "--source", str(seq_dir),
                     "--camera", str(cam), "--connect", endpoint]
            edges.append(subprocess.Popen(cmd_e))
        codes, code_b = supervise(backend, dict(zip(sorted(cameras), edges)), run_timeout, backend_grace_s)
    except BaseException:
        for p in edges + [backend]:
            if p.poll() is None:
                p.terminate()
        raise
    fwd.join(timeout=5)
    failed = [f"edge {cam} exited with {c}" for cam, c in codes.items() if c != 0]
    if code_b != 0:
        failed.append(f"backend exited with {code_b}")
    for f in failed:
        log.error("launch: %s", f)
        print(f"runtime launch: {f}", file=sys.stderr, flush=True)
    return 1 if failed else 0


def supervise(backend, edges: dict, run_timeout: float | None = None, backend_grace_s: float = 180.0,
              poll_s: float = 0.1) -> tuple[dict, int]:
    """Watch the backend and every edge until the run ends: ({camera: exit code}, backend's).

    - Every edge exits 0: the backend ends by itself on their end-of-stream packets (after
      `backend_grace_s` it is interrupted: it flushes and writes its last lines).
    - An edge fails: the other edges are stopped and the backend interrupted at once, so the
      run ends within a second or two instead of waiting for a stream that will never end.
    - The backend dies: every edge is stopped at once (nothing would receive their frames).
    TRACKS.jsonl stays valid in every case: the backend writes whole lines, flushed one by one."""
    deadline = None if run_timeout is None else time.monotonic() + run_timeout
    codes: dict = {}
    while len(codes) < len(edges):
        for cam, e in edges.items():
            if cam not in codes and e.poll() is not None:
                codes[cam] = e.returncode
        if any(c != 0 for c in codes.values()) or backend.poll() is not None:
            break
        if deadline is not None and time.monotonic() > deadline:
            raise subprocess.TimeoutExpired("runtime launch", run_timeout)
        time.sleep(poll_s)
    running = {cam: e for cam, e in edges.items() if cam not in codes}
    if running and backend.poll() == 0:
        # The backend ended on every end of stream; the edges are closing their sessions.
        for cam, e in running.items():
            try:
                codes[cam] = e.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                pass
        running = {cam: e for cam, e in running.items() if cam not in codes}
    if running and backend.poll() is not None:
        log.error("launch: backend exited with %s while %d edge(s) ran; stopping them", backend.returncode, len(running))
    codes.update(_stop(running))
    if any(c != 0 for c in codes.values()) and backend.poll() is None:
        backend.send_signal(signal.SIGINT)  # a failed edge never sends its end of stream: flush and end now
    try:
        code_b = backend.wait(timeout=backend_grace_s)
    except subprocess.TimeoutExpired:
        log.warning("launch: backend still running %.0f s after the edges ended; interrupting it", backend_grace_s)
        backend.send_signal(signal.SIGINT)
        code_b = backend.wait(timeout=60)
    return dict(sorted(codes.items())), code_b


def _stop(procs: dict, grace_s: float = 2.0) -> dict:
    """Terminate processes, kill those still there after grace_s; their exit codes."""
    for p in procs.values():
        p.terminate()
    end = time.monotonic() + grace_s
    out = {}
    for cam, p in procs.items():
        try:
            out[cam] = p.wait(timeout=max(0.0, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            out[cam] = p.wait()
    return out


# ----------------------------------------------------------------------------- deployments

SOURCE_KINDS = ("behave", "realsense")


def _deployment_error(path, fieldname, problem):
    return LaunchError(f"{path}: field '{fieldname}': {problem}")


def load_deployment(path: str | Path) -> dict:
    """A deployment file (YAML, e.g. configs/deployment_example.yaml): the calibration, the
    objects, where the backend listens and writes, and each sensor's source and endpoints.
    Paths are resolved relative to the file. Errors name the file and the field."""
    import yaml

    path = Path(path)
    try:
        d = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise LaunchError(f"{path}: deployment file not found") from None
    except yaml.YAMLError as e:
        raise LaunchError(f"{path}: not valid YAML: {e}") from None
    if not isinstance(d, dict):
        raise _deployment_error(path, "-", "top level must be a mapping")
    def rel(p):
        return None if p is None else str((path.parent / str(p)).resolve())

    if not isinstance(d.get("calibration"), str):
        raise _deployment_error(path, "calibration", "missing or not a path (calibration JSON or BEHAVE sequence)")
    objs = d.get("objects")
    if not isinstance(objs, list) or not objs or not all(isinstance(o, str) for o in objs):
        raise _deployment_error(path, "objects", "must be a non-empty list of object folders")
    backend = d.get("backend") or {}
    if not isinstance(backend, dict):
        raise _deployment_error(path, "backend", "must be a mapping")
    sensors = d.get("sensors") or []
    if not isinstance(sensors, list):
        raise _deployment_error(path, "sensors", "must be a list")
    out_sensors = {}
    for i, s in enumerate(sensors):
        if not isinstance(s, dict) or not isinstance(s.get("id"), int):
            raise _deployment_error(path, f"sensors[{i}].id", "must be an integer")
        if s.get("source") not in SOURCE_KINDS:
            raise _deployment_error(path, f"sensors[{i}].source", f"must be one of {SOURCE_KINDS}")
        for key in ("path", "calibration", "recording"):
            if key in s:
                s[key] = rel(s[key])
        out_sensors[s["id"]] = s
    config = d.get("config") or {}
    if not isinstance(config, dict):
        raise _deployment_error(path, "config", "must be a mapping of runtime.yaml sections to override")
    _resolve_transport_paths(config, rel)
    return dict(path=str(path), calibration=rel(d["calibration"]), objects=[rel(o) for o in objs],
                backend={k: (rel(v) if k in ("out", "state", "rrd", "mcap", "static_map") else v) for k, v in backend.items()},
                sensors=out_sensors, config=config)


TRANSPORT_PATHS = (("tls", "root_ca"), ("tls", "certificate"), ("tls", "private_key"), ("auth", "password_file"),
                   ("auth", "users_file"))


def _resolve_transport_paths(config: dict, rel) -> None:
    """A deployment's certificate and password files are relative to the deployment file."""
    transport = config.get("transport")
    if not isinstance(transport, dict):
        return
    for group, key in TRANSPORT_PATHS:
        g = transport.get(group)
        if isinstance(g, dict) and isinstance(g.get(key), str):
            g[key] = rel(g[key])


def merge_config(base: dict, extra: dict) -> dict:
    """`extra` laid over `base`, mapping by mapping (a deployment's thresholds over runtime.yaml)."""
    out = copy.deepcopy(base)
    for k, v in extra.items():
        out[k] = merge_config(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


def live_sensor_ids(deployment: dict) -> list[int]:
    """The deployment's live sensors: cameras (realsense) not replaying a recording. Their
    stamps are on the wall clock, so the backend checks them against its own."""
    return sorted(i for i, s in deployment["sensors"].items() if s["source"] == "realsense" and not s.get("recording"))


def sensor_source(entry: dict, objects, max_frames: int | None):
    """The frame source of a deployment's sensor entry."""
    from runtime.sources import BehaveSource, RealSenseSource

    if entry["source"] == "behave":
        return BehaveSource(resolve_sequence(entry["path"]), int(entry.get("camera", entry["id"])), objects,
                            max_frames=max_frames)
    return RealSenseSource(entry["calibration"], entry.get("recording"), max_frames=max_frames)
