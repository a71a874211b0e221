"""The static map's cost: the edge's static view per frame, its bytes, and the backend's map
update per frame-set.

    python -m evaluation.bench_staticmap [SEQUENCE] [--passes 3] [--hold 60] [--set edge.KEY=VALUE] [--json OUT]

On a recording (default: the committed demo): every camera's frames become StaticPackets as
the edge makes them (runtime/edge/staticcloud.py; objects and people cleared with the
recording's masks, so the timing does not depend on a network), and every frame-set's
packets are decoded and integrated into a StaticMap (runtime/backend/staticmap.py) the way
the backend does. CPU time (time.process_time; run with OMP_NUM_THREADS=1 for one core),
median over frames and passes; the map's write (occupied voxels, MAP.ply) is timed once at
the end. Per frame-set: what a live backend spends, backend.static_map.views_per_frame_set
views (0: all of them), and what it takes to integrate every camera's view of a frame-set.
Bytes: the encoded StaticPacket, against the 84-byte ObjectMessage; the traffic the sending
rule gives (a look every edge.static_period_s, a view sent on change or every
edge.static_keepalive_s): each camera's first frame held still for --hold seconds (a room where
nothing moves), then the recording (the chair moves), bytes sent over that time. The map's
write: the whole of it, and the snapshot of the grid the frame-set loop takes before the
writer thread does the rest (runtime/backend/mapwriter.py). The map's state (the grid's .npz
beside the backend's state file, every backend.static_map.state_period_s): the state writer
thread's write of the same snapshot (`state_write_ms`; runtime/backend/state.py), CPU and
wall clock (it fsyncs).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from edgemap.config import REPO_ROOT, add_config_args, load_config
from edgemap.fileio import atomic_write_text
from edgemap.messages import OBJECT_MESSAGE_SIZE

DEMO = REPO_ROOT / "assets" / "recordings" / "demo"


def edge_packets(seq_dir: Path, cfg: dict, hold_s: float = 60.0) -> tuple[dict, list[float], dict]:
    """{stamp: [StaticPacket bytes of every camera]} (a view of every frame: what the timing
    and the backend take), the edge's CPU seconds per view, and what the sending rule (look
    every static_period_s, send on change or keepalive) sends: {looks, sent, bytes, seconds}."""
    from edgemap import behave, masks
    from runtime.edge.node import EdgeConfig
    from runtime.edge.pointcloud import transform_plane
    from runtime.edge.staticcloud import StaticCloud, StaticCloudConfig
    from runtime.sources import BehaveSource

    c = EdgeConfig.from_dict(cfg)
    every = StaticCloudConfig(period_s=0.0, stride=c.static_stride, mask_margin_px=c.static_mask_margin_px,
                             floor_margin=c.static_floor_margin, ceiling_min_height=c.static_ceiling_min_height,
                             wall_min_height=c.static_wall_min_height)
    rule = dataclasses.replace(every, period_s=c.static_period_s, keepalive_s=c.static_keepalive_s,
                               change_fraction=c.static_change_fraction, change_m=c.static_change_m)
    seq = behave.load_sequence(seq_dir)
    by_stamp: dict = {}
    times = []
    sending = {"looks": 0, "sent": 0, "bytes": 0, "seconds": 0.0}
    for cam in sorted(seq.cameras):
        maker, sender = StaticCloud(every, c.seed), StaticCloud(rule, c.seed)
        views = []
        for f in BehaveSource(seq_dir, cam, []):
            exclude = np.zeros(f.depth_m.shape, bool)
            for m in (f.instance_mask is not None and masks.is_target(f.instance_mask), f.person_mask, f.object_mask):
                if m is not None and m is not False:
                    exclude |= m
            plane = transform_plane(f.T_cam_world, f.floor_world) if f.floor_world is not None else None
            t0 = time.process_time()
            packet = maker.make(f, exclude, plane)
            times.append(time.process_time() - t0)
            by_stamp.setdefault(f.stamp, []).append(packet.encode())
            views.append((f, exclude, plane))
        for f, exclude, plane in replay(views, hold_s, rule.period_s):
            sent = sender.make(f, exclude, plane)
            sending["bytes"] += len(sent.encode()) if sent is not None else 0
        sending["looks"] += sender.looks
        sending["sent"] += sender.sent
        sending["seconds"] += hold_s + (views[-1][0].stamp - views[0][0].stamp) + rule.period_s
    return by_stamp, times, sending


def replay(views: list, hold_s: float, period_s: float):
    """The sensor's frames as a live sensor would give them: its first frame held still for
    hold_s seconds (a room where nothing moves, one frame each period_s), then the recording."""
    f0 = views[0][0]
    step = max(period_s, 1e-3)
    for i in range(int(round(hold_s / step))):
        yield (dataclasses.replace(f0, stamp=f0.stamp + i * step), *views[0][1:])
    for f, exclude, plane in views:
        yield dataclasses.replace(f, stamp=f.stamp + hold_s), exclude, plane


def backend_times(seq_dir: Path, by_stamp: dict, bcfg: dict, passes: int):
    """CPU seconds per frame-set (decode + integrate every packet) and per view, the final
    write's (snapshot, occupied voxels, MAP.ply), the snapshot's alone (what the frame-set loop
    pays; the writer thread does the rest), the map's voxels, and the state write's CPU and
    wall seconds (the snapshot's .npz)."""
    from runtime.backend.staticmap import StaticMap
    from runtime.launch import cameras_from_sequence
    from runtime.transport import StaticPacket

    cameras = cameras_from_sequence(seq_dir)
    times, views = [], []
    for _ in range(passes):
        smap = StaticMap(**bcfg)
        for stamp in sorted(by_stamp):
            t0 = time.process_time()
            for raw in by_stamp[stamp]:
                t1 = time.process_time()
                p = StaticPacket.decode(raw)
                smap.integrate(p.depth_m, p.labels, p.K, cameras[p.sensor_id].T_world_cam)
                views.append(time.process_time() - t1)
            times.append(time.process_time() - t0)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.process_time()
        snap = smap.snapshot()
        snapshot_s = time.process_time() - t0
        _, n, _ = snap.write(Path(tmp) / "MAP.ply")
        write_s = time.process_time() - t0
        t0, w0 = time.process_time(), time.perf_counter()
        snap.save(Path(tmp) / "STATE.static.npz")
        state_s = (time.process_time() - t0, time.perf_counter() - w0)
    return times, views, write_s, snapshot_s, n, state_s


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m evaluation.bench_staticmap", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("source", nargs="?", default=str(DEMO), help="a recording (sequence folder or root with one)")
    ap.add_argument("--passes", type=int, default=3)
    ap.add_argument("--hold", type=float, default=60.0,
                    help="s, the sending rule's traffic: each camera's first frame held still this long, then the recording")
    add_config_args(ap, "runtime.yaml")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    from runtime.backend.node import merged_config
    from runtime.launch import resolve_sequence

    cfg = load_config(args.config, args.overrides)
    seq = resolve_sequence(args.source)
    by_stamp, edge_s, sending = edge_packets(seq, cfg, args.hold)
    sizes = [len(b) for v in by_stamp.values() for b in v]
    backend_s, view_s, write_s, snapshot_s, voxels, state_s = backend_times(seq, by_stamp, merged_config(cfg.get("backend"))["static_map"],
                                               args.passes)
    period = float(cfg.get("edge", {}).get("static_period_s", 1.0))
    budget = int(merged_config(cfg.get("backend"))["static_map"]["views_per_frame_set"])
    out = dict(source=str(seq), cameras=len(next(iter(by_stamp.values()))), frame_sets=len(by_stamp),
               stride=cfg.get("edge", {}).get("static_stride"), edge_ms_per_view=1000 * statistics.median(edge_s),
               packet_bytes_median=statistics.median(sizes), packet_bytes_max=max(sizes),
               bytes_per_s_per_sensor_every_look=statistics.median(sizes) / period if period > 0 else None,
               hold_s=args.hold, looks=sending["looks"], views_sent=sending["sent"],
               bytes_per_s_per_sensor_sent=sending["bytes"] / max(sending["seconds"], 1e-9),
               object_message_bytes=OBJECT_MESSAGE_SIZE,
               backend_ms_per_view=1000 * statistics.median(view_s), backend_ms_per_view_max=1000 * max(view_s),
               views_per_frame_set=budget,
               backend_ms_per_frame_set=1000 * statistics.median(view_s) * (budget if budget > 0 else len(sizes) / len(by_stamp)),
               backend_ms_per_frame_set_every_view=1000 * statistics.median(backend_s),
               write_ms=1000 * write_s, snapshot_ms_in_loop=1000 * snapshot_s, voxels=voxels,
               state_write_ms=1000 * state_s[0], state_write_wall_ms=1000 * state_s[1])
    for k, v in out.items():
        print(f"{k:>28}: {round(v, 2) if isinstance(v, float) else v}")
    if args.json:
        atomic_write_text(args.json, json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
