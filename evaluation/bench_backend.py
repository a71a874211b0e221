"""Backend update time against the number of sensors and objects.

    python -m evaluation.bench_backend [--sensors 4 16 64] [--objects 10 100] [--frames 8] [--seed 0] [--ros2] [--state]
        [--config configs/runtime.yaml] [--set backend.fusion.identity_radius=0] [--json FIGURES.json] [--plot COST.png [--compare OTHER.json]]

Synthetic but real bytes: every sensor on a ring sees every object (the worst case for the
fusion), with seeded noise on the poses; each frame-set's packets go through Backend.receive
(decoding, synchronisation, world transform, identity vote, clustering, symmetry alignment,
fusion, tracking) with the runtime config's backend settings (its `recording` sync: every
frame-set waits for every sensor) and without file output. Prints the median CPU time per
frame-set (time.process_time, the first frame-set left out); run it with OMP_NUM_THREADS=1
for one core. --json writes the figures, --plot the cost against sensors (one line per
object count; --compare draws another run's --json beside it, dashed). --ros2 adds what the ROS 2
outputs cost on top (runtime.backend.ros2: building and CDR-encoding the tracks, tf and markers
of a frame-set, no network; every object carries the mesh of the catalogue's office chair or
apron table, sent once, when its track appears): median CPU ms and bytes per frame-set, and the
bytes of the frame-set that carried the meshes. --state runs the backend with a state file (in a
temporary folder): the frame-set loop takes the state's snapshot, the state writer's thread
encodes and writes it (runtime/backend/state.py); it adds the loop thread's own CPU time per
frame-set (time.thread_time, `loop_ms_median`) beside the process's, which counts the writer
thread's work when it falls inside a frame-set.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from edgemap.config import CONFIG_DIR, load_config
from edgemap.fileio import atomic_write_text
from runtime.backend.node import Backend
from edgemap.geometry import invert_T, make_T
from edgemap.messages import ObjectMessage, object_id
from edgemap.objects import ObjectModel
from edgemap.schema import CATEGORY_IDS
from edgemap.calibration import Camera
from runtime.transport import FramePacket, objects_key

_CHAIR_KP = np.array([[0.25, 0.25, 0.45], [0.25, -0.25, 0.45], [-0.25, -0.25, 0.45], [-0.25, 0.25, 0.45],
                      [-0.25, 0.25, 0.9], [-0.25, -0.25, 0.9]])
_TABLE_KP = np.array([[0.6, 0.4, 0.75], [0.6, -0.4, 0.75], [-0.6, -0.4, 0.75], [-0.6, 0.4, 0.75],
                      [0.6, 0.4, 0.0], [0.6, -0.4, 0.0], [-0.6, -0.4, 0.0], [-0.6, 0.4, 0.0]])


def ring(n: int, radius: float = 8.0) -> dict[int, Camera]:
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    cams = {}
    for i in range(n):
        a = 2 * np.pi * i / n
        c = np.array([radius * np.cos(a), radius * np.sin(a), 2.0])
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        cams[i] = Camera(i, K, make_T(np.stack([x, np.cross(z, x), z], 1), c), 640, 480)
    return cams


def objects(n: int) -> list[ObjectModel]:
    """Models without mesh files (the backend needs names, classes, keypoints and symmetry)."""
    out = []
    for i in range(n):
        table = i % 3 == 2
        out.append(ObjectModel(Path("."), f"bench_{i:03d}", "table" if table else "chair", "mesh.ply",
                               np.array([0, 0, 1.0]), _TABLE_KP if table else _CHAIR_KP, "yaw2" if table else "none"))
    return out


def frame_packets(cams, models, poses, k: int, rng: np.random.Generator) -> list[tuple[str, bytes]]:
    out = []
    for sid, cam in cams.items():
        T_cam_world = invert_T(cam.T_world_cam)
        msgs = []
        for d, (m, T) in enumerate(zip(models, poses)):
            Tc = T_cam_world @ T
            q = (Rotation.from_matrix(Tc[:3, :3]) * Rotation.from_rotvec(rng.normal(0, 0.02, 3))).as_quat()
            msgs.append(ObjectMessage(sid, k, float(k), CATEGORY_IDS[m.cls], object_id(m.name),
                                      Tc[:3, 3] + rng.normal(0, 0.02, 3), q, float(rng.uniform(0.02, 0.1)),
                                      np.eye(3) * 0.01, 0.9, 200, d % 256))
        out.append((objects_key(sid), FramePacket.from_messages(sid, k, float(k), msgs).encode()))
    return out


def backend_config(path: Path, overrides: list[str] = ()) -> dict:
    """The runtime config's backend section (with `--set` overrides) and its `recording` sync
    laid over (no lag or wall-clock timeouts: the benchmark feeds frame-sets as fast as it can)."""
    cfg = dict(load_config(path, overrides).get("backend") or {})
    rec = cfg.pop("recording", None) or {}
    cfg["sync"] = {**(cfg.get("sync") or {}), **(rec.get("sync") or {}), "max_lag_s": None, "timeout_s": None}
    return cfg


def bench(n_sensors: int, n_objects: int, frames: int, seed: int, config: dict | None = None,
          ros2: bool = False, state: bool = False) -> dict:
    """Median and minimum CPU seconds per frame-set (the first one left out when there are
    more); with ros2 also the ROS 2 outputs' median CPU ms and bytes per frame-set and the
    bytes of the first frame-set's outputs; with state, a state file written (the loop
    thread's own median CPU ms beside)."""
    if state:
        with tempfile.TemporaryDirectory() as tmp:
            return _bench(n_sensors, n_objects, frames, seed, config, ros2, Path(tmp) / "state.json")
    return _bench(n_sensors, n_objects, frames, seed, config, ros2, None)


def _bench(n_sensors, n_objects, frames, seed, config, ros2, state_path) -> dict:
    rng = np.random.default_rng(seed)
    cams, models = ring(n_sensors), objects(n_objects)
    side = int(np.ceil(np.sqrt(n_objects)))
    poses = [make_T(Rotation.from_euler("z", rng.uniform(0, 360), degrees=True).as_matrix(),
                    [1.5 * (i % side), 1.5 * (i // side), 0.0]) for i in range(n_objects)]
    sink = _Ros2Cost(models) if ros2 else None
    backend = Backend(config or dict(sync=dict(max_lag_s=None, timeout_s=None)), models, cams,
                      outputs=[sink] if sink else [], state_path=state_path)
    times, loop = [], []
    for k in range(frames):
        packets = frame_packets(cams, models, poses, k, rng)
        t0, l0 = time.process_time(), time.thread_time()
        for key, data in packets:
            backend.receive(key, data)
        times.append(time.process_time() - t0)
        loop.append(time.thread_time() - l0)
    assert backend.counters.frame_sets == frames and len(backend.tracker.confirmed()) == n_objects
    backend.close()
    if sink is not None:  # the backend's own cost: the ROS 2 outputs are reported apart
        times = [t - c for t, c in zip(times, sink.cpu)]
        loop = [t - c for t, c in zip(loop, sink.cpu)]
    t = times[1:] if frames > 1 else times
    out = dict(sensors=n_sensors, objects=n_objects, messages=n_sensors * n_objects, frames=len(t),
               ms_median=round(1000 * float(np.median(t)), 3), ms_min=round(1000 * float(np.min(t)), 3))
    if state_path is not None:
        out["loop_ms_median"] = round(1000 * float(np.median(loop[1:] if frames > 1 else loop)), 3)
    if sink is not None:
        out.update(ros2_ms=round(1000 * float(np.median(sink.cpu[1:] or sink.cpu)), 3),
                   ros2_bytes=float(np.median(sink.bytes[1:] or sink.bytes)), ros2_bytes_meshes=sink.bytes[0])
    return out


class _Ros2Cost:
    """A backend output that times runtime.backend.ros2's messages of each frame-set."""

    def __init__(self, models):
        from edgemap.objects import load_object
        from runtime.backend import ros2

        assets = Path(__file__).resolve().parent.parent / "assets" / "objects"
        meshes = {c: load_object(assets / f).mesh for c, f in (("chair", "chair_office_0000"), ("table", "table_apron_0000"))}
        for m in models:  # the bench's models have no mesh file: lend them the catalogue's
            m.__dict__["mesh"] = meshes[m.cls]
        self.ros2, self.out = ros2, ros2.Ros2Outputs(mesh_period_s=float("inf"))
        self.cpu, self.bytes = [], []

    def log_frame(self, backend, result) -> None:
        from edgemap import ros2_types

        t0 = time.process_time()
        n = sum(len(ros2_types.serialize(m, t)) for _, t, m in self.out.messages(backend, result))
        self.cpu.append(time.process_time() - t0)
        self.bytes.append(n)

    def close(self) -> None:
        pass


def plot(rows: list[dict], path: Path, compare: list[dict] | None = None, labels=("this run", "compared")) -> Path:
    """CPU ms per frame-set against sensors (log-log), one line per object count."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for style, label, data in (("-o", labels[0], rows), ("--s", labels[1], compare or [])):
        for n in sorted({r["objects"] for r in data}):
            rs = sorted((r for r in data if r["objects"] == n), key=lambda r: r["sensors"])
            ax.plot([r["sensors"] for r in rs], [r["ms_median"] for r in rs], style, label=f"{label}, {n} objects")
    ax.axhline(10.0, color="grey", lw=0.8, ls=":", label="10 ms")
    ax.set(xscale="log", yscale="log", xlabel="sensors (each sees every object)", ylabel="CPU ms per frame-set (median)",
           title="Backend cost per frame-set, one core")
    ax.set_xticks(sorted({r["sensors"] for r in rows + (compare or [])}))
    ax.get_xaxis().set_major_formatter(matplotlib.ticker.ScalarFormatter())
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sensors", type=int, nargs="+", default=[4, 16, 64])
    ap.add_argument("--objects", type=int, nargs="+", default=[10, 100])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ros2", action="store_true", help="also what the ROS 2 outputs cost per frame-set")
    ap.add_argument("--state", action="store_true", help="with a state file (the loop thread's own CPU time beside)")
    ap.add_argument("--config", type=Path, default=CONFIG_DIR / "runtime.yaml", help="runtime config (its backend section)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a runtime config value, e.g. backend.fusion.identity_radius=0")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    ap.add_argument("--plot", type=Path, default=None, help="PNG of the cost against sensors")
    ap.add_argument("--compare", type=Path, default=None, help="another run's --json, drawn dashed in --plot")
    ap.add_argument("--labels", nargs=2, default=["this run", "compared"], help="legend names of the two runs")
    ap.add_argument("--replot", type=Path, default=None, help="plot this --json instead of measuring")
    args = ap.parse_args(argv)
    if args.replot:
        if not args.plot:
            ap.error("--replot needs --plot")
        rows = json.loads(args.replot.read_text())["rows"]
        compare = json.loads(args.compare.read_text())["rows"] if args.compare else None
        print(f"plot: {plot(rows, args.plot, compare, args.labels)}")
        return
    cfg = backend_config(args.config, args.overrides)
    head = f"{'sensors':>8} {'objects':>8} {'messages':>9} {'ms/frame-set':>13}"  # evaluation.results reads these 4
    print(head + (f" {'ros2 cpu ms':>12} {'ros2 kB':>8} {'ros2 kB, meshes':>16}" if args.ros2 else "")
          + (f" {'loop thread ms':>15}" if args.state else ""))
    rows = []
    for s in args.sensors:
        for o in args.objects:
            r = bench(s, o, args.frames, args.seed, cfg, args.ros2, args.state)
            rows.append(r)
            line = f"{s:>8} {o:>8} {s * o:>9} {r['ms_median']:>13.1f}"
            if args.ros2:
                line += f" {r['ros2_ms']:>12.1f} {r['ros2_bytes'] / 1000:>8.1f} {r['ros2_bytes_meshes'] / 1000:>16.1f}"
            if args.state:
                line += f" {r['loop_ms_median']:>15.1f}"
            print(line, flush=True)
    if args.json:
        atomic_write_text(args.json, json.dumps(dict(unit="CPU ms per frame-set", config=str(args.config), overrides=args.overrides,
                                                     frames=args.frames, seed=args.seed, state=args.state, rows=rows), indent=1) + "\n")
    if args.plot:
        compare = json.loads(args.compare.read_text())["rows"] if args.compare else None
        print(f"plot: {plot(rows, args.plot, compare, args.labels)}", file=sys.stderr)


if __name__ == "__main__":
    main()
