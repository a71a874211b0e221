"""Soak test of the backend over zenoh: many sensors at their frame rate with some garbage, for a
bounded time; the backend's memory at the start and end and the packets it took per second.

    python -m evaluation.bench_soak [--sensors 16] [--rate 10] [--garbage 0.01] [--seconds 120]
        [--objects 4] [--processes 4] [--seed 0] [--json OUT.json]

Three kinds of processes on loopback, every sample through zenoh: the backend (one process:
Backend.run on a ZenohTransport, as `runtime backend` runs it, live sync settings, every
sensor live so the wall-clock window applies), sensor processes (each sensor its own zenoh
session, as a Jetson would have) publishing the FramePackets of a room seen by a ring of
cameras (evaluation.bench_backend's synthetic scene) with wall-clock stamps, and this parent,
which samples the backend's resident memory (/proc/<pid>/status VmRSS) and CPU time once a
second. A fraction `--garbage` of the packets is replaced by bad ones, in turn: random bytes,
a flipped byte (CRC), garbage object messages, a stamp a day ahead, another sensor's header on
this sensor's key. Prints the figures; the backend's counters say where each bad packet went.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from runtime.transport import FramePacket, ZenohTransport, objects_key

GARBAGE_KINDS = ("random bytes", "flipped byte", "garbage messages", "future stamp", "spoofed header")


# ----------------------------------------------------------------------------- the backend process

class CountingTransport(ZenohTransport):
    """The backend's zenoh transport, counting the samples it took out of its inbox."""

    samples = 0
    bytes = 0
    delays: list = []  # s from a packet's stamp to the backend taking it (packets with a plausible stamp)

    def receive(self, timeout: float = 0.1):
        sample = super().receive(timeout)
        if sample is not None:
            self.samples += 1
            self.bytes += len(sample[1])
            if len(sample[1]) >= 16:
                delay = time.time() - struct.unpack_from("<d", sample[1], 8)[0]
                if abs(delay) < 3600:
                    self.delays.append(delay)
        return sample


def backend_main(endpoint: str, sensors: int, objects: int, seconds: float) -> None:
    from evaluation.bench_backend import objects as make_objects, ring
    from runtime.backend.node import Backend

    cfg = dict(sync=dict(live_sensors=list(range(sensors))), idle_exit_s=30.0)
    backend = Backend(cfg, make_objects(objects), ring(sensors))
    with CountingTransport(listen=[endpoint]) as transport:
        backend.run(transport, max_seconds=seconds, ready=lambda: print("READY", flush=True))
        d = np.array(transport.delays or [np.nan])
        counters = dict(backend.counters.as_dict(), samples=transport.samples, bytes=transport.bytes,
                        delay_median_s=round(float(np.median(d)), 3), delay_p95_s=round(float(np.percentile(d, 95)), 3),
                        delay_max_s=round(float(d.max()), 3))
    counters.update({f"sync_{k}": v for k, v in backend.sync.stats.__dict__.items()})
    print("COUNTERS " + json.dumps(counters), flush=True)


# ----------------------------------------------------------------------------- the sensor processes

def sensors_main(endpoint: str, ids: list[int], n_sensors: int, objects: int, rate: float, garbage: float,
                 seconds: float, seed: int) -> None:
    from evaluation.bench_backend import objects as make_objects, ring

    cams, models = ring(n_sensors), make_objects(objects)
    rng = np.random.default_rng(seed + 1000 * ids[0])
    poses = _poses(models, np.random.default_rng(seed))
    views = {i: _views(cams, models, poses, i) for i in ids}
    links = {i: ZenohTransport(connect=[endpoint]) for i in ids}
    for i, t in links.items():
        if not t.wait_for_subscribers(objects_key(i), 120.0):
            raise SystemExit(f"sensor {i}: the backend's subscription never matched")
    sent = dict(valid=0, garbage=0, skipped=0, **{k: 0 for k in GARBAGE_KINDS})
    # Frames on the wall clock's grid of 1/rate s, the same in every process (as if the cameras
    # were triggered together); a process that falls behind skips frames, as a camera drops
    # them, so stamps stay capture times and never fall behind the backend's clock.
    end = time.time() + seconds
    tick, k = math.ceil(time.time() * rate), 0
    while tick / rate < end:
        late = time.time() - tick / rate
        if late < 0:
            time.sleep(-late)
        elif late > 1.0 / rate:
            behind = int(late * rate)
            sent["skipped"] += behind * len(ids)
            tick += behind
        stamp = tick / rate
        for i in ids:
            payload = _packet(views[i], i, k, stamp, rng)
            if rng.random() < garbage:
                kind = GARBAGE_KINDS[sent["garbage"] % len(GARBAGE_KINDS)]
                payload = _garbage(kind, payload, i, k, stamp, n_sensors, rng)
                sent["garbage"] += 1
                sent[kind] += 1
            else:
                sent["valid"] += 1
            links[i].publish(objects_key(i), payload)
        tick, k = tick + 1, k + 1
    for i, t in links.items():
        t.publish(objects_key(i), FramePacket(i, k & 0xFFFF, tick / rate, end_of_stream=True).encode())
    time.sleep(1.0)  # let the last samples leave
    for t in links.values():
        t.close()
    print("SENT " + json.dumps(sent), flush=True)


def _poses(models, rng):
    from edgemap.geometry import make_T
    from scipy.spatial.transform import Rotation

    return [make_T(Rotation.from_euler("z", rng.uniform(0, 2 * np.pi)).as_matrix(),
                   [rng.uniform(-3, 3), rng.uniform(-3, 3), 0.0]) for _ in models]


def _views(cams, models, poses, sensor: int) -> list[tuple]:
    """What `sensor` sees, once: (class id, object id, position, quaternion) in its camera frame."""
    from edgemap.geometry import invert_T
    from edgemap.messages import object_id
    from edgemap.schema import CATEGORY_IDS
    from scipy.spatial.transform import Rotation

    T_cam_world = invert_T(cams[sensor].T_world_cam)
    out = []
    for m, T in zip(models, poses):
        Tc = T_cam_world @ T
        out.append((CATEGORY_IDS[m.cls], object_id(m.name), Tc[:3, 3], Rotation.from_matrix(Tc[:3, :3]).as_quat()))
    return out


def _packet(views, sensor: int, k: int, stamp: float, rng) -> bytes:
    from edgemap.messages import ObjectMessage

    msgs = [ObjectMessage(sensor, k & 0xFFFF, stamp, cls, oid, p + rng.normal(0, 0.02, 3), q, 0.05,
                          np.eye(3) * 1e-3, 0.8, 100, det) for det, (cls, oid, p, q) in enumerate(views)]
    return FramePacket.from_messages(sensor, k & 0xFFFF, stamp, msgs).encode()


def _garbage(kind: str, payload: bytes, sensor: int, k: int, stamp: float, n_sensors: int, rng) -> bytes:
    if kind == "random bytes":
        return rng.bytes(int(rng.integers(1, 2000)))
    if kind == "flipped byte":
        b = bytearray(payload)
        b[int(rng.integers(0, 22))] ^= 0xFF
        return bytes(b)
    if kind == "garbage messages":
        return FramePacket(sensor, k & 0xFFFF, stamp, [rng.bytes(84) for _ in range(4)]).encode()
    if kind == "future stamp":
        return FramePacket(sensor, k & 0xFFFF, stamp + 86400.0).encode()
    return FramePacket((sensor + 1) % n_sensors, k & 0xFFFF, stamp).encode()  # spoofed header


# ----------------------------------------------------------------------------- the parent

def rss_mib(pid: int) -> float:
    """Resident memory of a process, MiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"process {pid} has no VmRSS")


def cpu_s(pid: int) -> float:
    """User + system CPU time of a process, s."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run(sensors: int, rate: float, garbage: float, seconds: float, objects: int, processes: int, seed: int) -> dict:
    from runtime.launch import free_tcp_port

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    me = [sys.executable, "-m", "evaluation.bench_soak"]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    backend = subprocess.Popen(me + ["--role", "backend", "--endpoint", endpoint, "--sensors", str(sensors),
                                     "--objects", str(objects), "--seconds", str(seconds + 120)],
                               stdout=subprocess.PIPE, text=True, env=env)
    if backend.stdout.readline().strip() != "READY":
        raise RuntimeError(f"the backend did not start (exit code {backend.wait()})")
    groups = np.array_split(np.arange(sensors), max(1, min(processes, sensors)))
    pubs = [subprocess.Popen(me + ["--role", "sensors", "--endpoint", endpoint, "--ids", ",".join(map(str, g)),
                                   "--sensors", str(sensors), "--objects", str(objects), "--rate", str(rate),
                                   "--garbage", str(garbage), "--seconds", str(seconds), "--seed", str(seed)],
                            stdout=subprocess.PIPE, text=True, env=env) for g in groups]
    samples = []  # (wall s since start, RSS MiB, CPU s)
    t0 = time.monotonic()
    while any(p.poll() is None for p in pubs) and backend.poll() is None:
        try:
            samples.append((time.monotonic() - t0, rss_mib(backend.pid), cpu_s(backend.pid)))
        except (OSError, RuntimeError):
            break  # the backend ended on the sensors' end of stream (a zombie has no memory)
        time.sleep(1.0)
    sent = _sum([_tagged(p.communicate()[0], "SENT") for p in pubs])
    if any(p.returncode != 0 for p in pubs):
        backend.kill()
        raise RuntimeError(f"a sensor process failed: exit codes {[p.returncode for p in pubs]}")
    out, _ = backend.communicate(timeout=300)
    counters = _tagged(out, "COUNTERS")
    return _figures(sensors, rate, garbage, seconds, objects, sent, counters, samples)


def _figures(sensors, rate, garbage, seconds, objects, sent, counters, samples) -> dict:
    # Memory "at start": once the first 10 s of traffic have warmed up the imports and buffers.
    warm = next((s for s in samples if s[0] >= 10.0), samples[0])
    end = samples[-1]
    half = next(s for s in samples if s[0] >= (warm[0] + end[0]) / 2)
    span = end[0] - warm[0]
    return dict(sensors=sensors, rate_hz=rate, garbage=garbage, seconds=seconds, objects_per_view=objects,
                sent=sent, backend=counters,
                rss_start_mib=round(warm[1], 1), rss_end_mib=round(end[1], 1),
                rss_max_mib=round(max(s[1] for s in samples), 1), rss_half_mib=round(half[1], 1),
                rss_growth_mib_per_min=round((end[1] - warm[1]) / span * 60.0, 2) if span > 0 else None,
                packets_per_s=round(counters["samples"] / seconds, 1),  # over the sending time
                backend_cpu_fraction=round((end[2] - warm[2]) / span, 3) if span > 0 else None)


def _tagged(text: str, tag: str) -> dict:
    for line in (text or "").splitlines():
        if line.startswith(tag + " "):
            return json.loads(line[len(tag) + 1:])
    raise RuntimeError(f"no {tag} line in a child's output: {text[-2000:]!r}")


def _sum(dicts: list[dict]) -> dict:
    return {k: sum(d[k] for d in dicts) for k in dicts[0]}


def summary(f: dict) -> str:
    b, s = f["backend"], f["sent"]
    bad = ", ".join(f"{k} {s[k]}" for k in GARBAGE_KINDS)
    return "\n".join([
        f"{f['sensors']} sensors at {f['rate_hz']:g} Hz, {f['objects_per_view']} objects each, "
        f"{100 * f['garbage']:g} % garbage, {f['seconds']:g} s",
        f"sent: {s['valid']} valid packets, {s['garbage']} bad ({bad}); {s['skipped']} frames skipped "
        "(a sensor process behind its frame clock)",
        f"backend took {b['samples']} samples ({f['packets_per_s']} per s), {b['frame_sets']} frame-sets, "
        f"{b['messages']} object messages; from stamp to backend: median {b['delay_median_s']} s, "
        f"95 % {b['delay_p95_s']} s, max {b['delay_max_s']} s",
        f"dropped and counted: malformed packets {b['malformed_packets']}, malformed messages "
        f"{b['malformed_messages']}, outliers {b['sync_outlier']} (off the clock {b['sync_clock_outlier']}), "
        f"key mismatch {b['key_mismatch']}, late {b['sync_late']}, inbox full {b['inbox_full']}",
        f"backend memory (RSS): {f['rss_start_mib']} MiB after 10 s, {f['rss_half_mib']} MiB half way, "
        f"{f['rss_end_mib']} MiB at the end, "
        f"max {f['rss_max_mib']} MiB ({f['rss_growth_mib_per_min']} MiB/min); CPU {f['backend_cpu_fraction']} of a core",
    ])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sensors", type=int, default=16)
    ap.add_argument("--rate", type=float, default=10.0, help="frames per second per sensor")
    ap.add_argument("--garbage", type=float, default=0.01, help="fraction of packets replaced by bad ones")
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--objects", type=int, default=4, help="objects every sensor sees")
    ap.add_argument("--processes", type=int, default=4, help="sensor processes (the sensors split among them)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--role", choices=("parent", "backend", "sensors"), default="parent", help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--ids", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.role == "backend":
        backend_main(a.endpoint, a.sensors, a.objects, a.seconds)
        return 0
    if a.role == "sensors":
        sensors_main(a.endpoint, [int(i) for i in a.ids.split(",")], a.sensors, a.objects, a.rate, a.garbage,
                     a.seconds, a.seed)
        return 0
    f = run(a.sensors, a.rate, a.garbage, a.seconds, a.objects, a.processes, a.seed)
    print(summary(f))
    if a.json:
        from edgemap.fileio import atomic_write_text

        atomic_write_text(a.json, json.dumps(f, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
