"""Backend update time against the number of sensors and objects.

    python -m evaluation.bench_backend [--sensors 4 16 64] [--objects 10 100] [--frames 8] [--seed 0] [--ros2]

Synthetic but real bytes: every sensor on a ring sees every object (the worst case for the
fusion), with seeded noise on the poses; each frame-set's packets go through Backend.receive
(decoding, synchronisation, world transform, clustering, symmetry alignment, fusion, tracking)
without file output. Prints the median time per frame-set. --ros2 adds what the ROS 2 outputs
cost on top (runtime.backend.ros2: building and CDR-encoding the tracks, tf and markers of a
frame-set, no network; every object carries the mesh of the catalogue's office chair or apron
table, sent once, when its track appears): median CPU ms and bytes per frame-set, and the bytes of
the frame-set that carried the meshes.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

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


def bench(n_sensors: int, n_objects: int, frames: int, seed: int, ros2: bool = False):
    """Median seconds per frame-set; with ros2 also (median ROS 2 output CPU s, median bytes,
    bytes of the first frame-set's outputs)."""
    rng = np.random.default_rng(seed)
    cams, models = ring(n_sensors), objects(n_objects)
    side = int(np.ceil(np.sqrt(n_objects)))
    poses = [make_T(Rotation.from_euler("z", rng.uniform(0, 360), degrees=True).as_matrix(),
                    [1.5 * (i % side), 1.5 * (i // side), 0.0]) for i in range(n_objects)]
    sink = _Ros2Cost(models) if ros2 else None
    backend = Backend(dict(sync=dict(max_lag_s=None, timeout_s=None)), models, cams, outputs=[sink] if sink else [])
    times = []
    for k in range(frames):
        packets = frame_packets(cams, models, poses, k, rng)
        t0 = time.perf_counter()
        for key, data in packets:
            backend.receive(key, data)
        times.append(time.perf_counter() - t0)
    assert backend.counters.frame_sets == frames and len(backend.tracker.confirmed()) == n_objects
    med = float(np.median(times[1:] if frames > 1 else times))
    if sink is None:
        return med
    return med, float(np.median(sink.cpu[1:] or sink.cpu)), float(np.median(sink.bytes[1:] or sink.bytes)), sink.bytes[0]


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


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sensors", type=int, nargs="+", default=[4, 16, 64])
    ap.add_argument("--objects", type=int, nargs="+", default=[10, 100])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ros2", action="store_true", help="also what the ROS 2 outputs cost per frame-set")
    args = ap.parse_args(argv)
    head = f"{'sensors':>8} {'objects':>8} {'messages':>9} {'ms/frame-set':>13}"
    print(head + (f" {'ros2 cpu ms':>12} {'ros2 kB':>8} {'ros2 kB, meshes':>16}" if args.ros2 else ""))
    for s in args.sensors:
        for o in args.objects:
            r = bench(s, o, args.frames, args.seed, args.ros2)
            line = f"{s:>8} {o:>8} {s * o:>9} {1000 * (r[0] if args.ros2 else r):>13.1f}"
            if args.ros2:
                line += f" {1000 * r[1]:>12.1f} {r[2] / 1000:>8.1f} {r[3] / 1000:>16.1f}"
            print(line, flush=True)


if __name__ == "__main__":
    main()
