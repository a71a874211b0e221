"""System evaluation on BEHAVE-layout recordings: pose errors per stage, IoU, bandwidth, tracking.

    python -m evaluation.evaluate --source SEQ [--source SEQ ...] [--object DIR ...] --out REPORT_DIR
        [--keypoints ZOO_DIR|none] [--gt-masks | --online] [--backend inprocess|launch]
        [--max-frames N] [--config FILE] [--set key=value ...]

For every sequence and every input configuration (ground-truth masks with the recording's
ground-truth keypoints; ground-truth masks with the zoo's keypoint models; the zoo's
segmentation model with its keypoint models) it runs one EdgeNode per camera and the Backend,
and measures (docs/evaluation.md):
- pose errors (translation at the mesh centroid in cm, rotation by the geodesic angle in
  degrees, minimum over the symmetry group) of (a) PnP only, (b) PnP + ICP on the sensor,
  (c) the fused track on the backend, (d) PnP + ICP on the backend: the sensors' upright PnP
  poses (ICP's start) fused, each fused object refined by ICP against the merged segments
  of its views (backend.icp; an in-process backend fed the same segments);
- IoU of the mesh at the fused track pose and of the projected voxel sub-map (dilated 10x10)
  against the ground-truth masks, per camera and in total (pyrender, offscreen);
- bytes per object message and per segment message as the backend received them;
- MOTA, identity switches and fragmentations (motmetrics, 0.3 m gate on centroids).
Writes REPORT_DIR/report.md with tables and pictures (evaluation.report), and results.json.

--backend inprocess (default) passes the edges' encoded packets through an in-process
transport to the Backend class; --backend launch runs `runtime launch` (edge and backend
processes over zenoh) with a message log, counts the bytes in that log and replays it into
an in-process Backend for the sub-maps. Ground truth: t*/objects_gt.json (project
recordings) or the fit pickles (BEHAVE; the test sample's ground_truth.json agrees).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from edgemap import geometry
from edgemap.config import REPO_ROOT, add_config_args, load_config
from edgemap.fileio import atomic_write_text
from edgemap.objects import ObjectModel, load_objects
from runtime.zoo import DEFAULT_ZOO, PRECISIONS, zoo_models

log = logging.getLogger("evaluation.evaluate")

TRACK_GATE_M = 0.3
# A pose farther than this from the ground truth of its object is a false estimate, not a pose
# error: it counts as a miss of that object and as a false pose (online detections on people
# or clutter would otherwise enter the error statistics as metre-sized "errors").
POSE_GATE_M = 0.5
SUBMAP_DILATE_PX = 10


# pnp and icp_sensor: every sensor's poses; backend: the fused tracks of the sensors' ICP poses;
# icp_backend: the paper's third variant, the sensors' upright PnP poses fused and refined by ICP
# on the backend against the merged segments of all views (backend.icp, runtime.backend.refine).
STAGES = ("pnp", "icp_sensor", "backend", "icp_backend")


class EvaluationError(RuntimeError):
    pass


# ----------------------------------------------------------------------------- inputs

@dataclass
class InputConfig:
    """How the edges see: which detector and which source of 2D keypoints."""

    name: str  # e.g. "gt-masks+gt-keypoints"
    segmenter: str | None  # ONNX segmentation model, None = recording's masks
    keypoints: dict[str, str]  # class -> ONNX keypoint model; empty = ground-truth keypoints
    note: str = ""


def input_configs(keypoints: str | None, mode: str | None, precision: str | None) -> tuple[list[InputConfig], list[str]]:
    """The configurations to run and notes for the report (what could not be run, and why)."""
    zoo = None if keypoints == "none" else Path(keypoints) if keypoints else DEFAULT_ZOO
    kp, seg = zoo_models(zoo, precision)
    notes, out = [], []
    if zoo is not None and not kp:
        notes.append(f"zoo keypoints: no keypoint models (keypoints_<class>_<precision>.onnx with card) in {zoo}")
    # The online system first: it is what a user runs; the ground-truth rows are its comparison.
    if mode in (None, "online"):
        if seg is None:
            notes.append("online segmentation: no model in the zoo" + (f" ({zoo})" if zoo else ""))
        elif not kp:
            notes.append("online models: a segmentation model but no keypoint models in the zoo")
        else:
            out.append(InputConfig("online", seg, kp, "zoo segmentation and keypoint models"))
    if mode in (None, "gt-masks"):
        if kp:
            out.append(InputConfig("gt-masks+zoo-keypoints", None, kp, "recording's masks, zoo keypoint models"))
        out.append(InputConfig("gt-masks+gt-keypoints", None, {},
                               "recording's masks and its ground-truth 2D keypoints (upper bound of the keypoint stage)"))
    return out, notes


def expand_sources(sources: list[str]) -> list[Path]:
    """Sequence folders: each --source is a sequence, a BEHAVE root (all its sequences) or a
    folder of recording roots."""
    from edgemap import behave

    out = []
    for s in sources:
        try:
            out += behave.find_sequences(s)
        except behave.BehaveError:
            raise EvaluationError(f"{s}: --source is neither a sequence folder (info.json) nor a BEHAVE root") from None
    return out


def sequence_objects(seq_dir: Path, object_dirs: list[str]) -> list[ObjectModel]:
    """--object folders, else the sequence's objects.json (folders relative to the sequence)."""
    from edgemap import behave

    if object_dirs:
        return load_objects(object_dirs)
    seq = behave.load_sequence(seq_dir)
    if not seq.objects:
        raise EvaluationError(f"{seq_dir}: no --object given and the sequence has no objects.json")
    return load_objects([str((seq_dir / o["folder"]).resolve()) for o in seq.objects])


# ----------------------------------------------------------------------------- matching

def centroid(model: ObjectModel) -> np.ndarray:
    """(3,) mesh-frame point where translation errors are measured (surface centroid)."""
    return np.asarray(model.mesh.centroid, float)


def match_by_name(est: list[tuple[str, np.ndarray]], gt: list[tuple[str, np.ndarray]],
                  max_dist: float | None = None) -> list[tuple[int, int]]:
    """(estimate index, GT index) pairs: same object name, nearest positions (Hungarian) when
    a name occurs more than once, and no farther apart than max_dist (if given).
    est/gt: (name, (3,) world position)."""
    pairs = []
    for name in {n for n, _ in est}:
        ei = [i for i, (n, _) in enumerate(est) if n == name]
        gi = [j for j, (n, _) in enumerate(gt) if n == name]
        if not gi:
            continue
        cost = np.array([[np.linalg.norm(est[i][1] - gt[j][1]) for j in gi] for i in ei])
        for a, b in zip(*linear_sum_assignment(cost)):
            if max_dist is None or cost[a, b] <= max_dist:
                pairs.append((ei[a], gi[b]))
    return pairs


@dataclass
class PoseError:
    seq: str
    config: str
    stage: str
    frame: str
    camera: int | None  # None for the backend
    object: str
    t_m: float
    r_deg: float


def pose_error(model: ObjectModel, T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    return geometry.symmetric_pose_error(T_est, T_gt, model.symmetry_transforms(), centroid(model))


# ----------------------------------------------------------------------------- running

@dataclass
class SequenceRun:
    """Everything one sequence under one input configuration produced."""

    seq: str
    config: str
    errors: list[PoseError] = field(default_factory=list)
    missed: dict = field(default_factory=lambda: {s: 0 for s in STAGES})  # GT objects without estimate
    false: dict = field(default_factory=lambda: {s: 0 for s in STAGES})  # estimates matching no GT object
    gt_count: dict = field(default_factory=lambda: {s: 0 for s in STAGES})
    frame_sets: list = field(default_factory=list)  # (frame name, records, {track_id: submap world pts})
    gt_frames: dict = field(default_factory=dict)  # frame name -> {camera: Frame}
    bytes: dict = field(default_factory=dict)
    tracks_path: str | None = None
    static_map: dict = field(default_factory=dict)  # evaluation.staticmap figures of the run's MAP.ply
    centres: dict = field(default_factory=dict)  # object name -> (3,) mesh-frame centroid
    scenario: str | None = None  # the generator's scenario (recording root's config.yaml)
    edge_seconds: float = 0.0  # CPU seconds of the edge nodes (every thread of the process)
    edge_frames: int = 0
    edge_stats: dict = field(default_factory=dict)  # EdgeStats summed over the cameras' nodes


def _detector(cfg: InputConfig, objects, seg_cfg: dict | None = None):
    from runtime.edge.segmentation import GroundTruthDetector, OnnxSegmenter

    if cfg.segmenter:
        return OnnxSegmenter.from_config(cfg.segmenter, seg_cfg)
    return GroundTruthDetector({m.name: m.cls for m in objects})


def _slim(frame):
    """The parts of a Frame the IoU and overlays need later (masks, calibration, colour)."""
    from runtime.sources import Frame

    return Frame(frame.sensor_id, frame.stamp, frame.color, np.zeros((0, 0), np.float32), frame.K, frame.dist,
                 frame.T_world_cam, frame.seq, frame.name, object_mask=frame.object_mask,
                 object_name=frame.object_name, instance_mask=frame.instance_mask,
                 person_mask=frame.person_mask, gt_objects=frame.gt_objects)


def _edge_errors(run: SequenceRun, by_name: dict, frame, dets) -> None:
    """Stage (a) and (b) errors of one camera frame's detections against its ground truth."""
    gts = [g for g in frame.gt_objects if g.name in by_name and _visible(frame, g)]
    for stage, key in (("pnp", "pnp_pose"), ("icp_sensor", "icp_pose")):
        est = [(d.debug["object"], frame.T_world_cam @ d.debug[key]) for d in dets if d.debug.get(key) is not None]
        pairs = match_by_name([(n, T[:3, 3]) for n, T in est], [(g.name, g.T_world_object[:3, 3]) for g in gts],
                              POSE_GATE_M)
        run.gt_count[stage] += len(gts)
        run.missed[stage] += len(gts) - len(pairs)
        run.false[stage] += len(est) - len(pairs)
        for i, j in pairs:
            m = by_name[gts[j].name]
            dt, dr = pose_error(m, est[i][1], gts[j].T_world_object)
            run.errors.append(PoseError(run.seq, run.config, stage, frame.name, frame.sensor_id, m.name, dt, dr))


def _visible(frame, g, min_pixels: int = 50) -> bool:
    """Whether the GT object shows in this camera (enough mask pixels)."""
    m = gt_mask(frame, g)
    return m is not None and int(m.sum()) >= min_pixels


def gt_mask(frame, g) -> np.ndarray | None:
    """(H, W) bool mask of GT object g: the sequence object's obj_rend_mask (its full
    silhouette, BEHAVE's mask), else the project's instance mask (its visible pixels)."""
    if frame.object_mask is not None and g.name == frame.object_name:
        return frame.object_mask
    if frame.instance_mask is not None:
        return frame.instance_mask == g.instance_id
    return None


def scored_region(frame, g) -> np.ndarray | None:
    """(H, W) bool pixels where IoU is scored: everything for a full silhouette; for a
    visible-pixel instance mask, everything but the person (the renderings have no people)."""
    full = frame.object_mask is not None and g.name == frame.object_name
    if full or frame.person_mask is None:
        return None
    return ~frame.person_mask


def scenario_of(root: Path) -> str | None:
    """The scenario a project recording was made from (its root's config.yaml), else None."""
    import yaml

    try:
        cfg = yaml.safe_load((Path(root) / "config.yaml").read_text())
    except (OSError, yaml.YAMLError):
        return None
    return cfg.get("scenario") if isinstance(cfg, dict) and isinstance(cfg.get("scenario"), str) else None


def run_sequence(seq_dir: Path, objects: list[ObjectModel], icfg: InputConfig, cfg: dict, out_dir: Path,
                 backend_mode: str = "inprocess", max_frames: int | None = None,
                 rrd: Path | None = None) -> SequenceRun:
    """Edges (one EdgeNode per camera, in-process, for the stage errors) and the backend;
    `rrd`: the backend's rerun recording to write."""
    from edgemap import behave
    from runtime.edge.node import EdgeNode
    from runtime.sources import BehaveSource

    seq = behave.load_sequence(seq_dir)
    run = SequenceRun(seq_dir.name, icfg.name, centres={m.name: centroid(m) for m in objects},
                      scenario=scenario_of(seq.root))
    by_name = {m.name: m for m in objects}
    cams = sorted(seq.cameras)
    sources = [BehaveSource(seq_dir, k, objects, max_frames=max_frames) for k in cams]
    nodes = [EdgeNode(cfg.get("edge", {}), objects, dict(icfg.keypoints), _detector(icfg, objects, cfg.get("segmenter"))) for _ in cams]
    packets = []  # (key, payload) in publishing order, as run_edge sends them
    pnp_packets = []  # the same with the upright PnP poses: the backend-ICP variant's input
    from runtime.transport import FramePacket, SegmentPacket, objects_key, segments_key, static_key

    last = {}
    for frames in zip(*sources):
        for node, frame in zip(nodes, frames):
            t0 = time.process_time()  # CPU time: wall time on a loaded machine measures the load
            dets = node.process(frame)
            encoded = node.encode(dets)
            static = node.static_packet()
            run.edge_seconds += time.process_time() - t0
            run.edge_frames += 1
            _edge_errors(run, by_name, frame, dets)
            sid, seqno = int(frame.sensor_id), frame.seq
            segs = [s for _, s in encoded if s is not None]
            if static is not None:
                packets.append((static_key(sid), static.encode()))
            if segs:
                seg_packet = (segments_key(sid), SegmentPacket(sid, seqno, frame.stamp, segs).encode())
                packets.append(seg_packet)
                pnp_packets.append(seg_packet)
            packets.append((objects_key(sid), FramePacket(sid, seqno, frame.stamp, [o for o, _ in encoded]).encode()))
            pnp_packets.append((objects_key(sid), FramePacket(sid, seqno, frame.stamp, pnp_messages(dets)).encode()))
            run.gt_frames.setdefault(frame.name, {})[sid] = _slim(frame)
            last[sid] = (seqno, frame.stamp)
    run.edge_stats = _summed_stats(nodes)
    for sid, (seqno, stamp) in last.items():
        packets.append((objects_key(sid), FramePacket(sid, seqno + 1, stamp, end_of_stream=True).encode()))
        pnp_packets.append(packets[-1])
    tracks = out_dir / f"tracks_{run.seq}_{run.config}.jsonl"
    if backend_mode == "launch":
        received = _launch(seq_dir, objects, icfg, cfg, tracks, max_frames, rrd)
    else:
        received = _inprocess_transport(packets)
    run.bytes = bandwidth(received)
    run.tracks_path = str(tracks)
    inproc = backend_mode != "launch"
    static_map = out_dir / f"map_{run.seq}_{run.config}.ply"
    results = _backend_replay(received, objects, seq, cfg, tracks if inproc else None, rrd if inproc else None,
                              static_map)
    from evaluation.staticmap import evaluate as evaluate_map

    run.static_map = evaluate_map(static_map, seq_dir, objects)
    for res, submaps in results:
        run.frame_sets.append((res.frame, res.records, submaps))
    _backend_errors(run, by_name, "backend", [(r.frame, r.records) for r, _ in results])
    icp_cfg = {**cfg, "backend": {**cfg.get("backend", {}), "icp": cfg.get("backend", {}).get("icp") or True}}
    icp_results = _backend_replay(_inprocess_transport(pnp_packets), objects, seq, icp_cfg, None)
    _backend_errors(run, by_name, "icp_backend", [(r.frame, r.records) for r, _ in icp_results])
    return run


def _summed_stats(nodes) -> dict:
    """The nodes' EdgeStats (runtime.edge.node) added up field by field."""
    total: dict = {}
    for node in nodes:
        for key, value in node.stats.as_dict().items():
            total[key] = total.get(key, 0) + value
    return total


def pnp_messages(dets) -> list[bytes]:
    """The encoded object messages of the detections with a PnP pose, that pose made upright
    on the floor (ICP's start, Detection3D.debug["upright_pose"]) in place of the ICP pose."""
    import dataclasses

    from scipy.spatial.transform import Rotation

    out = []
    for d in dets:
        T = d.debug.get("upright_pose") if d.debug.get("pnp_pose") is not None else None
        if T is not None:
            out.append(dataclasses.replace(d.message, position=T[:3, 3].copy(),
                                           quaternion=Rotation.from_matrix(T[:3, :3]).as_quat()).encode())
    return out


def _inprocess_transport(packets) -> list[tuple[str, bytes]]:
    """The packets through an in-process transport: what a subscribed backend receives."""
    from runtime.transport import ALL_OBJECTS, ALL_SEGMENTS, ALL_STATIC, InProcessBus, InProcessTransport

    bus = InProcessBus()
    edge, backend = InProcessTransport(bus), InProcessTransport(bus, queue_size=len(packets) + 1)
    backend.subscribe(ALL_OBJECTS)
    backend.subscribe(ALL_SEGMENTS)
    backend.subscribe(ALL_STATIC)
    for key, payload in packets:
        edge.publish(key, payload)
    out = []
    while (sample := backend.receive(timeout=0.0)) is not None:
        out.append(sample)
    return out


def _launch(seq_dir, objects, icfg: InputConfig, cfg, tracks: Path, max_frames, rrd=None) -> list[tuple[str, bytes]]:
    """`runtime launch` (separate processes over zenoh) with the backend's message log; returns
    the samples the backend received over the network."""
    from runtime.launch import launch
    from edgemap.message_log import read_mcap_messages

    mcap = tracks.with_suffix(".mcap")
    # The launch's edges get the configuration as explicit flags: ground truth only where it says so.
    extra = [a for c, p in icfg.keypoints.items() for a in ("--keypoints", f"{c}={p}")]
    extra += ["--segmenter", icfg.segmenter] if icfg.segmenter else ["--gt-masks"]
    extra += [] if icfg.keypoints else ["--gt-keypoints"]
    if max_frames is not None:
        raise EvaluationError("--max-frames works with --backend inprocess only (runtime launch plays whole recordings)")
    code = launch(seq_dir, [str(m.folder) for m in objects], tracks, rrd, cfg=cfg, extra_args=extra, mcap=mcap)
    if code != 0:
        raise EvaluationError(f"runtime launch on {seq_dir} failed (exit code {code}); see its log above")
    return [(k, p) for k, p, *_ in read_mcap_messages(mcap)]


def _backend_replay(samples, objects, seq, cfg: dict, tracks: Path | None, rrd: Path | None = None,
                    static_map: Path | None = None):
    """Feed received samples through a Backend; [(FrameResult, {track_id: (M, 3) world voxel
    centres of its sub-map at that frame-set})]. seq: the behave.Sequence; static_map: the
    MAP.ply it writes at the end."""
    from runtime.backend.node import Backend
    from runtime.launch import backend_config, cameras_from_sequence

    bcfg = backend_config(cfg, recording=True)
    cameras = cameras_from_sequence(seq.folder)
    viz = None
    if rrd is not None:
        from runtime.backend.viz import RerunRecorder

        viz = RerunRecorder(rrd, cameras, floor=seq.floor_world, **bcfg.get("viz", {}))
    backend = Backend(bcfg, objects, cameras, out_path=tracks, viz=viz, static_map_path=static_map)
    out = []

    def keep(results):
        for r in results:
            subs = {t.track_id: backend.submaps[t.track_id].occupied_world(T)
                    for t, T in r.tracks if t.track_id in backend.submaps}
            out.append((r, subs))

    for key, payload in samples:
        keep(backend.receive(key, payload))
    keep(backend.flush())
    backend.close()
    return out


def _backend_errors(run: SequenceRun, by_name: dict, stage: str, frame_sets) -> None:
    """Stage (c) or (d): the tracks of every frame-set, [(frame name, TRACKS records)], against
    the frame's ground truth."""
    for frame_name, records in frame_sets:
        cams = run.gt_frames.get(frame_name, {})
        if not cams:
            continue
        any_frame = next(iter(cams.values()))
        gts = [g for g in any_frame.gt_objects if g.name in by_name and any(_visible(f, g) for f in cams.values())]
        est = [(r["object"], np.array(r["T_world_object"]).reshape(4, 4)) for r in records if r["views"] > 0]
        pairs = match_by_name([(n, T[:3, 3]) for n, T in est], [(g.name, g.T_world_object[:3, 3]) for g in gts],
                              POSE_GATE_M)
        run.gt_count[stage] += len(gts)
        run.missed[stage] += len(gts) - len(pairs)
        run.false[stage] += len(est) - len(pairs)
        for i, j in pairs:
            m = by_name[gts[j].name]
            dt, dr = pose_error(m, est[i][1], gts[j].T_world_object)
            run.errors.append(PoseError(run.seq, run.config, stage, frame_name, None, m.name, dt, dr))


# ----------------------------------------------------------------------------- bandwidth

def bandwidth(samples: list[tuple[str, bytes]]) -> dict:
    """Byte counts of the received payloads: whole packets (with the transport's headers) and
    the object and segment messages inside them."""
    from edgemap.messages import SegmentMessage
    from runtime.transport import FramePacket, SegmentPacket

    b = dict(frame_packets=0, frame_packet_bytes=0, object_messages=0, object_message_bytes=0,
             segment_packets=0, segment_packet_bytes=0, segment_messages=0, segment_message_bytes=0,
             segment_points=0, static_packets=0, static_packet_bytes=0)
    for key, payload in samples:
        if key.endswith("/static"):
            b["static_packets"] += 1
            b["static_packet_bytes"] += len(payload)
        elif key.endswith("/segments"):
            p = SegmentPacket.decode(payload)
            b["segment_packets"] += 1
            b["segment_packet_bytes"] += len(payload)
            b["segment_messages"] += len(p.segments)
            b["segment_message_bytes"] += sum(len(s) for s in p.segments)
            b["segment_points"] += sum(len(SegmentMessage.decode(s).points) for s in p.segments)
        else:
            p = FramePacket.decode(payload)
            if p.end_of_stream:
                continue
            b["frame_packets"] += 1
            b["frame_packet_bytes"] += len(payload)
            b["object_messages"] += len(p.messages)
            b["object_message_bytes"] += sum(len(m) for m in p.messages)
    return b


# ----------------------------------------------------------------------------- IoU

class SilhouetteRenderer:
    """Mesh silhouettes in a camera with pyrender (OSMesa, offscreen); one renderer per size."""

    def __init__(self):
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
        import pyrender

        self.pyrender = pyrender
        self._renderers: dict = {}
        self._meshes: dict = {}

    def depth(self, model: ObjectModel, T_cam_mesh: np.ndarray, K: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """(H, W) float depth of the mesh posed in the camera (0 = not covered)."""
        pr = self.pyrender
        w, h = size
        if size not in self._renderers:
            self._renderers[size] = pr.OffscreenRenderer(w, h)
        key = (size, model.name)  # a pyrender mesh stays bound to the GL context it was first drawn in
        if key not in self._meshes:
            self._meshes[key] = pr.Mesh.from_trimesh(model.mesh, smooth=False)
        scene = pr.Scene()
        scene.add(self._meshes[key], pose=T_cam_mesh)
        cv_to_gl = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV camera axes -> OpenGL's
        scene.add(pr.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2], K[1, 2], znear=0.05, zfar=50.0), pose=cv_to_gl)
        return self._renderers[size].render(scene, flags=pr.RenderFlags.DEPTH_ONLY)

    def close(self):
        for r in self._renderers.values():
            r.delete()
        self._renderers = {}


def iou(a: np.ndarray, b: np.ndarray, region: np.ndarray | None = None) -> float:
    """Intersection over union of two (H, W) bool masks, within `region` when given."""
    if region is not None:
        a, b = a & region, b & region
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else float("nan")


def submap_mask(points_world: np.ndarray, frame, dilate_px: int = SUBMAP_DILATE_PX) -> np.ndarray:
    """(H, W) bool: the sub-map's voxel centres projected into the camera, dilated."""
    h, w = frame.color.shape[:2]
    m = np.zeros((h, w), np.uint8)
    if len(points_world):
        uv, z = geometry.project(frame.K, frame.T_cam_world, points_world)
        ok = (z > 0.05) & np.all(np.isfinite(uv), 1)
        uv = np.round(uv[ok]).astype(int)
        inside = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < w) & (uv[:, 1] < h)
        m[uv[inside, 1], uv[inside, 0]] = 1
    if dilate_px > 1:
        m = cv2.dilate(m, np.ones((dilate_px, dilate_px), np.uint8))
    return m > 0


def track_masks(renderer: SilhouetteRenderer, tracks: list[tuple[ObjectModel, np.ndarray]], frame) -> list[np.ndarray]:
    """(H, W) bool silhouettes of the posed meshes in one camera, occluding each other
    (a pixel belongs to the nearest mesh), as the ground-truth instance masks do."""
    h, w = frame.color.shape[:2]
    depths = []
    for model, T_world in tracks:
        d = renderer.depth(model, frame.T_cam_world @ T_world, frame.K, (w, h))
        depths.append(np.where(d > 0, d, np.inf))
    if not depths:
        return []
    stack = np.stack(depths)
    nearest = np.argmin(stack, 0)
    covered = np.isfinite(stack.min(0))
    return [covered & (nearest == i) for i in range(len(depths))]


def iou_of_run(run: SequenceRun, by_name: dict, renderer: SilhouetteRenderer) -> list[dict]:
    """Per frame-set, camera and matched object: mesh IoU and sub-map IoU."""
    rows = []
    for frame_name, records, submaps in run.frame_sets:
        cams = run.gt_frames.get(frame_name, {})
        if not cams:
            continue
        est = [r for r in records if r["views"] > 0 and r["object"] in by_name]
        posed = [(by_name[r["object"]], np.array(r["T_world_object"]).reshape(4, 4)) for r in est]
        for cam, frame in sorted(cams.items()):
            gts = [g for g in frame.gt_objects if g.name in by_name and _visible(frame, g)]
            pairs = match_by_name([(r["object"], T[:3, 3]) for r, (_, T) in zip(est, posed)],
                                  [(g.name, g.T_world_object[:3, 3]) for g in gts])
            masks = track_masks(renderer, posed, frame)
            # The same rendering at the ground-truth poses: the ceiling the masks allow (masks
            # with holes, mesh detail a template lacks).
            ceiling = track_masks(renderer, [(by_name[g.name], g.T_world_object) for g in gts], frame)
            for i, j in pairs:
                gm, region = gt_mask(frame, gts[j]), scored_region(frame, gts[j])
                sub = submaps.get(est[i]["track_id"])
                sub_iou = iou(submap_mask(sub, frame), gm, region) if sub is not None and len(sub) else float("nan")
                rows.append(dict(seq=run.seq, config=run.config, frame=frame_name, camera=cam, object=gts[j].name,
                                 mesh_iou=iou(masks[i], gm, region), mesh_iou_gt_pose=iou(ceiling[j], gm, region),
                                 submap_iou=sub_iou))
    return rows


# ----------------------------------------------------------------------------- tracking

def tracking_metrics(run: SequenceRun, gate_m: float = TRACK_GATE_M) -> dict:
    """MOTA, identity switches, fragmentations (motmetrics) of the reported tracks (coasting
    ones included) against the GT objects seen by a camera, matched on the distance of the
    mesh centroids with a gate."""
    import motmetrics as mm

    def centres(items):
        return np.array([geometry.transform_points(T, run.centres.get(n, np.zeros(3))[None])[0]
                         for n, T in items]).reshape(-1, 3)

    acc = mm.MOTAccumulator(auto_id=True)
    gt_ids: dict[tuple, int] = {}  # motmetrics wants numeric ids
    for frame_name, records, _ in run.frame_sets:
        frames = list(run.gt_frames.get(frame_name, {}).values())
        if not frames:
            continue
        gts = [g for g in frames[0].gt_objects if any(_visible(f, g) for f in frames)]
        gt_pos = centres([(g.name, g.T_world_object) for g in gts])
        hyp_pos = centres([(r["object"], np.array(r["T_world_object"]).reshape(4, 4)) for r in records])
        d2 = mm.distances.norm2squared_matrix(gt_pos, hyp_pos, max_d2=gate_m ** 2)
        acc.update([gt_ids.setdefault((g.name, g.instance_id), len(gt_ids)) for g in gts], [r["track_id"] for r in records], np.sqrt(d2))
    names = ["num_frames", "mota", "motp", "num_switches", "num_fragmentations", "num_misses",
             "num_false_positives", "num_objects", "num_unique_objects"]
    s = mm.metrics.create().compute(acc, metrics=names, name="run").loc["run"]
    return {k: (float(s[k]) if k in ("mota", "motp") else int(s[k])) for k in names}


# ----------------------------------------------------------------------------- summaries

def summarise(errors: list[PoseError]) -> dict:
    """{(config, stage): {n, t_mean_cm, t_std_cm, r_mean_deg, r_std_deg}}."""
    out = {}
    for key in sorted({(e.config, e.stage) for e in errors}):
        es = [e for e in errors if (e.config, e.stage) == key]
        t = np.array([e.t_m for e in es]) * 100
        r = np.array([e.r_deg for e in es])
        out[key] = dict(n=len(es), t_mean_cm=float(t.mean()), t_std_cm=float(t.std()),
                        r_mean_deg=float(r.mean()), r_std_deg=float(r.std()))
    return out


def evaluate(sources: list[str], object_dirs: list[str], out_dir: Path, keypoints: str | None = None,
             mode: str | None = None, backend_mode: str = "inprocess", max_frames: int | None = None,
             config_path=None, overrides=(), precision: str | None = None, overlays: int = 1,
             rrd_dir: Path | None = None) -> dict:
    """Run everything and write out_dir/report.md, results.json and images/ (and, with
    rrd_dir, the backend's rerun recording per run). Returns the results dict."""
    from evaluation import report

    out_dir = Path(out_dir)
    (out_dir / "images").mkdir(parents=True, exist_ok=True)
    cfg = load_config(config_path or REPO_ROOT / "configs" / "runtime.yaml", list(overrides))
    configs, notes = input_configs(keypoints, mode, precision)
    if not configs:
        raise EvaluationError("nothing to run: " + "; ".join(notes))
    runs, iou_rows, tracking, overlay_files, rrds = [], [], {}, [], []
    renderer = SilhouetteRenderer()
    try:
        for seq_dir in expand_sources(sources):
            objects = sequence_objects(seq_dir, object_dirs)
            by_name = {m.name: m for m in objects}
            for icfg in configs:
                print(f"evaluate: {seq_dir.name} [{icfg.name}] ...", flush=True)
                rrd = Path(rrd_dir) / f"map_{seq_dir.name}_{icfg.name}.rrd" if rrd_dir else None
                run = run_sequence(seq_dir, objects, icfg, cfg, out_dir, backend_mode, max_frames, rrd)
                if rrd is not None:
                    rrds.append(str(rrd))
                runs.append(run)
                iou_rows += iou_of_run(run, by_name, renderer)
                tracking[(run.seq, run.config)] = tracking_metrics(run)
                if overlays:
                    overlay_files += report.overlays(run, by_name, renderer, out_dir / "images", overlays)
    finally:
        renderer.close()
    from evaluation.bench import machine

    results = dict(
        sources=[str(s) for s in sources], configs=[c.__dict__ for c in configs], notes=notes,
        backend=backend_mode, machine=machine(),
        errors=[e.__dict__ for r in runs for e in r.errors],
        summary={f"{c}|{s}": v for (c, s), v in summarise([e for r in runs for e in r.errors]).items()},
        summary_by_sequence={f"{r.seq}|{c}|{s}": v for r in runs for (c, s), v in summarise(r.errors).items()},
        missed={f"{r.seq}|{r.config}": dict(missed=r.missed, gt=r.gt_count, false=r.false) for r in runs},
        pose_gate_m=POSE_GATE_M,
        iou=iou_rows, bandwidth={f"{r.seq}|{r.config}": r.bytes for r in runs},
        tracking={f"{s}|{c}": v for (s, c), v in tracking.items()},
        scenarios={f"{r.seq}|{r.config}": r.scenario for r in runs},
        edge_ms_per_frame={f"{r.seq}|{r.config}": 1000 * r.edge_seconds / max(1, r.edge_frames) for r in runs},
        edge_stats={f"{r.seq}|{r.config}": r.edge_stats for r in runs},
        tracks={f"{r.seq}|{r.config}": r.tracks_path for r in runs}, rrd=rrds,
        static_map={f"{r.seq}|{r.config}": r.static_map for r in runs if r.static_map},
    )
    results["plots"] = report.error_plots(results, out_dir / "images")
    results["overlays"] = [str(Path(p).relative_to(out_dir)) for p in overlay_files]
    atomic_write_text(out_dir / "results.json", json.dumps(results, indent=1, default=float) + "\n")
    report.write_report(out_dir / "report.md", results)
    return results


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m evaluation.evaluate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--source", action="append", required=True, metavar="SEQ",
                   help="BEHAVE sequence folder, or a root (all its sequences); repeat")
    p.add_argument("--object", dest="objects", action="append", nargs="+", default=[], metavar="DIR",
                   help="object model folders (default: each sequence's objects.json)")
    p.add_argument("--out", required=True, type=Path, help="report folder")
    p.add_argument("--keypoints", default=None, metavar="ZOO_DIR|none",
                   help=f"zoo of keypoint (and segmentation) models (default {DEFAULT_ZOO} if present); "
                        "none: ground-truth keypoints only")
    p.add_argument("--precision", choices=PRECISIONS, default=None, help="zoo model precision (default: best present)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--gt-masks", dest="mode", action="store_const", const="gt-masks",
                   help="only the configurations with the recording's masks")
    g.add_argument("--online", dest="mode", action="store_const", const="online",
                   help="only the online models (zoo segmentation + keypoints)")
    p.add_argument("--backend", choices=("inprocess", "launch"), default="inprocess")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--overlays", type=int, default=1, help="frames per sequence with overlay pictures")
    add_config_args(p, "runtime.yaml")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(name)s %(levelname)s %(message)s")
    objects = [o for group in args.objects for o in group]
    try:
        res = evaluate(args.source, objects, args.out, args.keypoints, args.mode, args.backend, args.max_frames,
                       args.config, args.overrides, args.precision, args.overlays)
    except (EvaluationError, ValueError, FileNotFoundError) as e:
        print(f"evaluation.evaluate: error: {e}", file=sys.stderr)
        return 2
    from evaluation.report import pose_table_text

    print(pose_table_text(res))
    print(f"report: {args.out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
