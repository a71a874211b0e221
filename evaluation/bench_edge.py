"""Per-stage time of the edge node on one core, on a frame with six objects.

    python -m evaluation.bench_edge [--objects N] [--repeats 15] [--zoo assets/zoo] [--size 640 480]
        [--json FILE] [--columns TEXT ...] [--profile N]

The frame: N object models of assets/objects/ (chairs, the test split first) standing on a
floor in two rows, seen by one camera, rendered with pyrender (OSMesa, offscreen): colour,
depth, instance masks (nearest surface wins) and ground-truth 2D keypoints. The EdgeNode runs
on it with the recording-style ground-truth detector, once per keypoint source: every
precision of the zoo's keypoint models (batched over the detections, intra_op_num_threads=1)
or, without a zoo, the ground-truth keypoints (said in the output). Then once per precision of
the zoo's segmentation model as the detector, with the FP32 keypoint models: the online edge
(its detection stage is the network plus the depth clustering that splits classes into
instances; the frame is a pyrender image, not a generator render, so what the network finds in
it is shown in the detections row, and the later stages' times follow from that). OMP_NUM_THREADS=1 and
OpenCV's thread count 1 keep everything on one core.

Times are CPU seconds of the process (time.process_time): on one thread that is the work the
frame needs, whatever else the machine runs (wall time on a shared machine adds the waits for
the CPU), and a library that started more threads would show as more time, not less.
Stages are timed by wrapping the node's own stage methods on the instance, so the pipeline is
exactly EdgeNode.process: detection and masks, floor plane, segments (back-projection, voxel
grid, outlier filter, clustering), keypoints (ONNX predict), PnP (the keypoint stage minus
the network), association (eq. 2), ICP refinement with the message built, message encoding.

--columns runs only the named columns (e.g. `fp32` `"online fp32 seg + fp32"`);
--profile N runs each column's frame `repeats` more times under cProfile, after the timed runs
(the profiler's overhead stays out of the table), and prints the N functions with the most
own time (ms per frame).
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before numpy and onnxruntime start their pools
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import argparse  # noqa: E402
import cProfile  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402
import pstats  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from edgemap import geometry  # noqa: E402
from edgemap.config import REPO_ROOT, add_config_args, load_config  # noqa: E402
from edgemap.fileio import atomic_write_text  # noqa: E402
from edgemap.objects import ObjectModel, load_object  # noqa: E402
from runtime.sources import Frame, GtObject, gt_keypoints_2d  # noqa: E402

STAGES = ("detection", "floor", "segments", "keypoints", "pnp", "association", "icp", "encode")


def pick_objects(count: int, folder: Path = REPO_ROOT / "assets" / "objects") -> list[ObjectModel]:
    """`count` chair models of the catalogue, test split first (seeds 9000 and up)."""
    dirs = sorted((p for p in folder.glob("chair_*") if (p / "object.json").is_file()),
                  key=lambda p: (not p.name.endswith(tuple(f"{s:04d}" for s in range(9000, 10000))), p.name))
    if len(dirs) < 1:
        raise FileNotFoundError(f"{folder}: no chair object folders (chair_*/object.json)")
    return [load_object(dirs[i % len(dirs)]) for i in range(count)]


def look_at(eye, target) -> np.ndarray:
    """(4, 4) T_world_cam, OpenCV axes, world +z up."""
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    return geometry.make_T(np.column_stack([x, np.cross(z, x), z]), eye)


def six_object_frame(models: list[ObjectModel], size=(640, 480), seed: int = 0) -> Frame:
    """A rendered frame with the models on the floor (z = 0), two rows, random yaw."""
    import pyrender

    rng = np.random.default_rng(seed)
    w, h = size
    f = 0.5 * w / np.tan(np.radians(35))
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]])
    T_world_cam = look_at(np.array([-3.2, 0.0, 2.2]), np.array([0.0, 0.0, 0.3]))
    n = len(models)
    cols = int(np.ceil(n / 2))
    poses = []
    for i, m in enumerate(models):
        r, c = divmod(i, cols)
        xy = np.array([0.9 * r - 0.45, 0.9 * (c - (cols - 1) / 2)])
        yaw = rng.uniform(-np.pi, np.pi)
        T_world_canon = geometry.make_T(geometry.rotation_about_axis([0, 0, 1], yaw)[:3, :3], [*xy, 0.0])
        poses.append(T_world_canon @ m.T_canonical_mesh)
    cv_to_gl = np.diag([1.0, -1.0, -1.0, 1.0])
    renderer = pyrender.OffscreenRenderer(w, h)
    try:
        scene = pyrender.Scene(ambient_light=[0.4, 0.4, 0.4], bg_color=[0.8, 0.8, 0.85, 1.0])
        floor = pyrender.Mesh.from_trimesh(_floor_mesh(), smooth=False)
        scene.add(floor)
        nodes = [scene.add(pyrender.Mesh.from_trimesh(m.mesh, smooth=False), pose=T) for m, T in zip(models, poses)]
        cam = pyrender.IntrinsicsCamera(K[0, 0], K[1, 1], K[0, 2], K[1, 2], znear=0.05, zfar=30)
        scene.add(cam, pose=T_world_cam @ cv_to_gl)
        scene.add(pyrender.DirectionalLight(intensity=3.0), pose=T_world_cam @ cv_to_gl)
        color, depth = renderer.render(scene)
        # Instance ids: each object's own depth, the nearest surface wins (floor included).
        ids = np.zeros((h, w), np.uint16)
        for i, node in enumerate(nodes):
            for other in nodes + [next(iter(scene.get_nodes(obj=floor)))]:
                other.mesh.is_visible = other is node
            d = renderer.render(scene, flags=pyrender.RenderFlags.DEPTH_ONLY)
            ids[(d > 0) & (np.abs(d - depth) < 1e-3)] = i + 1
    finally:
        renderer.delete()
    frame = Frame(0, 0.0, color.copy(), depth.astype(np.float32), K, np.zeros(0), T_world_cam, 0, "bench",
                  floor_world=np.array([0, 0, 1.0, 0.0]), instance_mask=ids,
                  person_mask=np.zeros((h, w), bool))
    T_cam_world = geometry.invert_T(T_world_cam)
    frame.gt_objects = [GtObject(m.name, m.cls, T, i + 1, gt_keypoints_2d(m, T_cam_world @ T, K, np.zeros(0), (w, h)))
                        for i, (m, T) in enumerate(zip(models, poses))]
    return frame


def _floor_mesh():
    import trimesh

    return trimesh.creation.box([12, 12, 0.01], geometry.make_T(np.eye(3), [0, 0, -0.005]))


class StageTimer:
    """Wraps the stage methods of one or more EdgeNodes on the instances and sums seconds per
    stage over all of them; a detector or keypoint model the nodes share is wrapped once."""

    def __init__(self, nodes):
        self.t, self._wrapped = {s: 0.0 for s in STAGES}, set()
        for node in nodes if isinstance(nodes, (list, tuple)) else [nodes]:
            self._wrap(node.detector, "detect", "detection")
            for attr, stage in (("floor_plane", "floor"), ("_segment", "segments"), ("_keypoints", "keypoints_total"),
                                ("_associate", "association"), ("_refine", "icp"), ("encode", "encode")):
                self._wrap(node, attr, stage)
            for model in node.keypoint_models.values():
                self._wrap(model, "predict", "keypoints")

    def _wrap(self, obj, attr, stage):
        if (id(obj), attr) in self._wrapped:
            return
        self._wrapped.add((id(obj), attr))
        inner = getattr(obj, attr)

        def timed(*a, **k):
            t0 = time.process_time()
            try:
                return inner(*a, **k)
            finally:
                self.t[stage] = self.t.get(stage, 0.0) + time.process_time() - t0

        setattr(obj, attr, timed)

    def reset(self):
        self.t = {s: 0.0 for s in STAGES}

    def stages(self) -> dict[str, float]:
        """Seconds per stage; PnP = the keypoint stage minus the network."""
        t = dict(self.t)
        t["pnp"] = t.pop("keypoints_total", 0.0) - t["keypoints"]
        return {s: t[s] for s in STAGES}


def bench_node(frame: Frame, models, keypoint_models: dict, repeats: int, cfg: dict, detector=None,
               profile: int = 0) -> dict:
    """Median ms per stage and for the whole frame (process + encode), after one warm-up.
    detector: default the ground-truth masks (no network time). profile > 0: then `repeats`
    more runs under cProfile, its `profile` functions of most own time in "profile"."""
    from runtime.edge.node import EdgeNode
    from runtime.edge.segmentation import GroundTruthDetector

    detector = detector or GroundTruthDetector({m.name: m.cls for m in models})
    node = EdgeNode(cfg.get("edge", {}), models, keypoint_models, detector)
    timer = StageTimer(node)
    node.encode(node.process(frame))  # warm-up: model clouds, ONNX sessions
    per_stage, totals, counts = {s: [] for s in STAGES}, [], []
    for _ in range(repeats):
        timer.reset()
        t0 = time.process_time()
        dets = node.process(frame)
        node.encode(dets)
        totals.append(time.process_time() - t0)
        counts.append(len(dets))
        for s, v in timer.stages().items():
            per_stage[s].append(v)
    out = {"stages_ms": {s: 1000 * float(np.median(v)) for s, v in per_stage.items()},
           "total_ms": 1000 * float(np.median(totals)), "detections": int(np.median(counts))}
    if profile > 0:
        out["profile"] = profile_node(node, frame, repeats, profile)
    return out


def profile_node(node, frame: Frame, repeats: int, top: int) -> str:
    """cProfile's table of the `top` functions with the most own time over `repeats` frames, in
    ms per frame. Compiled extension methods (cKDTree queries, numpy's C loops called from
    Python code of the same module) count as their caller's own time."""
    prof = cProfile.Profile()
    for _ in range(repeats):
        prof.enable()
        node.encode(node.process(frame))
        prof.disable()
    stats = pstats.Stats(prof)
    rows = sorted(stats.stats.items(), key=lambda kv: -kv[1][2])[:top]  # (file, line, name): (cc, nc, tt, ct, callers)
    lines = [f"{'own ms':>8} {'with callees':>12} {'calls':>7}  function (per frame, {repeats} frames, under cProfile)"]
    for (path, line, name), (_, calls, own, cum, _) in rows:
        where = f"{Path(path).name}:{line}({name})" if line else name
        lines.append(f"{1000 * own / repeats:8.1f} {1000 * cum / repeats:12.1f} {calls / repeats:7.1f}  {where}")
    return "\n".join(lines)


def zoo_keypoint_models(zoo: Path) -> dict[str, dict[str, Path]]:
    """{precision: {class: path}} of assets/zoo/keypoints_<class>_<precision>.onnx with cards."""
    out: dict[str, dict[str, Path]] = {}
    for p in sorted(Path(zoo).glob("keypoints_*_*.onnx")) if Path(zoo).is_dir() else []:
        parts = p.stem.split("_", 2)
        if len(parts) == 3 and p.with_suffix(".json").is_file():
            out.setdefault(parts[2], {})[parts[1]] = p
    return out


def recorded_frame(seq_dir: Path, camera: int | None, index: int) -> tuple[Frame, list[ObjectModel], int]:
    """Frame `index` of a BEHAVE-layout sequence (its objects from objects.json); camera None:
    the camera that sees the most objects in that frame (ground-truth instance masks > 200 px).
    Returns the frame, the models and the camera."""
    from edgemap import behave
    from evaluation.evaluate import sequence_objects
    from runtime.sources import BehaveSource

    models = sequence_objects(seq_dir, [])
    cams = sorted(behave.load_sequence(seq_dir).cameras) if camera is None else [camera]
    best = None
    for k in cams:
        src = BehaveSource(seq_dir, k, models)
        frame = src.read(index, src.sequence.frames[index])
        n = visible_objects(frame)
        if best is None or n > best[0]:
            best = (n, frame, k)
    return best[1], models, best[2]


def visible_objects(frame: Frame) -> int:
    if frame.instance_mask is None:
        return 0
    return sum(int((frame.instance_mask == g.instance_id).sum() > 200) for g in frame.gt_objects
               if g.instance_id is not None)


def run(objects: int, repeats: int, zoo: Path, size, seed: int = 0, source: Path | None = None,
        camera: int | None = None, frame_index: int = 0, config: str | Path | None = None,
        overrides: list[str] = (), columns: list[str] | None = None, profile: int = 0) -> dict:
    """The bench's figures; columns: only the runs of these names (None: every run); profile:
    see profile_node."""
    from runtime.edge.keypoints import KeypointModel

    cv2.setNumThreads(1)
    cfg = load_config(config or REPO_ROOT / "configs" / "runtime.yaml", list(overrides))
    if source is None:
        models = pick_objects(objects)
        frame = six_object_frame(models, tuple(size), seed)
        what = "rendered with pyrender: chairs of assets/objects on a floor, one camera"
    else:
        frame, models, camera = recorded_frame(Path(source), camera, frame_index)
        objects, size = len(models), [frame.depth_m.shape[1], frame.depth_m.shape[0]]
        what = f"{source}, camera {camera}, frame {frame_index} ({frame.name}): a Blender render"
    visible = visible_objects(frame)
    result = {"objects": objects, "visible_objects": visible, "size": list(size), "repeats": repeats,
              "omp_num_threads": os.environ.get("OMP_NUM_THREADS"), "python": platform.python_version(),
              "frame": what, "runs": {}}
    zoo_models = zoo_keypoint_models(zoo)

    def wanted(name: str) -> bool:
        return columns is None or name in columns

    def bench(name: str, kms: dict, run_cfg: dict, detector=None) -> None:
        if wanted(name):
            result["runs"][name] = bench_node(frame, models, kms, repeats, run_cfg, detector, profile)

    if not zoo_models:
        result["note"] = f"no keypoint models in {zoo}: keypoints are the frame's ground truth (no network time)"
        bench("gt_keypoints", {}, cfg)
    for prec, by_cls in sorted(zoo_models.items()):
        if wanted(prec):
            kms = {c: KeypointModel(p, threads=1) for c, p in by_cls.items() if c in {m.cls for m in models}}
            if kms:
                bench(prec, kms, cfg)
    segs = sorted(Path(zoo).glob("segmentation_*.onnx")) if Path(zoo).is_dir() else []
    fp32 = zoo_models.get("fp32")
    for seg in segs:
        if not (seg.with_suffix(".json").is_file() and fp32):
            continue
        from runtime.edge.segmentation import OnnxSegmenter

        # The online edge: the zoo's segmentation finds the instances (detection = the network
        # plus the depth clustering that splits its classes into instances).
        kms = {c: KeypointModel(p, threads=1) for c, p in fp32.items() if c in {m.cls for m in models}}
        name = f"online {seg.stem.split('_', 1)[1]} seg + fp32"
        if not (wanted(name) or wanted(name + ", no flip test")):
            continue
        segmenter = OnnxSegmenter.from_config(seg, cfg.get("segmenter"), threads=1)
        bench(name, kms, cfg, segmenter)
        if seg.stem.endswith("fp32") and cfg.get("edge", {}).get("keypoint_flip_test"):
            # The flip test doubles the keypoint network's time: the same run without it.
            plain = {**cfg, "edge": {**cfg["edge"], "keypoint_flip_test": False}}
            bench(name + ", no flip test", kms, plain, segmenter)
    result["keypoint_flip_test"] = bool(cfg.get("edge", {}).get("keypoint_flip_test"))
    return result


def format_table(result: dict) -> str:
    runs = result["runs"]
    head = ["stage"] + list(runs)
    rows = [[s] + [f"{r['stages_ms'][s]:.1f}" for r in runs.values()] for s in STAGES]
    rows.append(["**whole frame**"] + [f"{r['total_ms']:.1f}" for r in runs.values()])
    rows.append(["detections"] + [str(r["detections"]) for r in runs.values()])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m evaluation.bench_edge", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", type=int, default=6)
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--zoo", type=Path, default=REPO_ROOT / "assets" / "zoo")
    p.add_argument("--size", type=int, nargs=2, default=[640, 480], metavar=("W", "H"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None, help="write the figures as JSON")
    p.add_argument("--source", type=Path, default=None,
                   help="a BEHAVE-layout sequence folder: bench on its frame instead of the pyrender frame")
    p.add_argument("--camera", type=int, default=None, help="--source camera (default: the one seeing the most objects)")
    p.add_argument("--frame", type=int, default=0, help="--source frame index")
    p.add_argument("--columns", nargs="+", default=None, metavar="TEXT",
                   help="only these columns (names as in the table, e.g. fp32 'online fp32 seg + fp32')")
    p.add_argument("--profile", type=int, default=0, metavar="N",
                   help="after the timed runs, the N functions of most own time per column (cProfile)")
    add_config_args(p, "runtime.yaml")
    args = p.parse_args(argv)
    res = run(args.objects, args.repeats, args.zoo, args.size, args.seed, args.source, args.camera, args.frame,
              args.config, args.overrides, args.columns, args.profile)
    print(f"frame: {res['frame']}")
    print(f"edge stages, CPU ms per frame (median of {args.repeats}), {res['visible_objects']} of {res['objects']} objects "
          f"visible, {args.size[0]}x{args.size[1]}, OMP_NUM_THREADS={res['omp_num_threads']}, keypoint flip test "
          f"{'on' if res['keypoint_flip_test'] else 'off'} (configs/runtime.yaml) unless a column says otherwise")
    if "note" in res:
        print(f"note: {res['note']}")
    print(format_table(res))
    for name, r in res["runs"].items():
        if "profile" in r:
            print(f"\n{name}:\n{r['profile']}")
    if args.json:
        atomic_write_text(args.json, json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
