"""Backend update time against the number of sensors and objects.

    python -m evaluation.bench_backend [--sensors 4 16 64] [--objects 10 100] [--frames 8] [--seed 0]

Synthetic but real bytes: every sensor on a ring sees every object (the worst case for the
fusion), with seeded noise on the poses; each frame-set's packets go through Backend.receive
(decoding, synchronisation, world transform, clustering, symmetry alignment, fusion, tracking)
without file output. Prints the median time per frame-set.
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


def bench(n_sensors: int, n_objects: int, frames: int, seed: int) -> float:
    """Median seconds per frame-set."""
    rng = np.random.default_rng(seed)
    cams, models = ring(n_sensors), objects(n_objects)
    side = int(np.ceil(np.sqrt(n_objects)))
    poses = [make_T(Rotation.from_euler("z", rng.uniform(0, 360), degrees=True).as_matrix(),
                    [1.5 * (i % side), 1.5 * (i // side), 0.0]) for i in range(n_objects)]
    backend = Backend(dict(sync=dict(max_lag_s=None, timeout_s=None)), models, cams)
    times = []
    for k in range(frames):
        packets = frame_packets(cams, models, poses, k, rng)
        t0 = time.perf_counter()
        for key, data in packets:
            backend.receive(key, data)
        times.append(time.perf_counter() - t0)
    assert backend.counters.frame_sets == frames and len(backend.tracker.confirmed()) == n_objects
    return float(np.median(times[1:] if frames > 1 else times))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sensors", type=int, nargs="+", default=[4, 16, 64])
    ap.add_argument("--objects", type=int, nargs="+", default=[10, 100])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    print(f"{'sensors':>8} {'objects':>8} {'messages':>9} {'ms/frame-set':>13}")
    for s in args.sensors:
        for o in args.objects:
            ms = 1000 * bench(s, o, args.frames, args.seed)
            print(f"{s:>8} {o:>8} {s * o:>9} {ms:>13.1f}", flush=True)


if __name__ == "__main__":
    main()
