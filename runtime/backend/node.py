"""The backend: decoded sensor messages -> synchronised frame-sets -> fused, tracked objects.

Backend.receive(key, payload) takes the raw bytes of one transport sample; every frame-set the
synchroniser releases is fused (runtime.backend.fusion), tracked (runtime.backend.tracking), merged into the
tracks' voxel sub-maps (runtime.backend.submap), written as one TRACKS.jsonl line and, when a state
file is configured, handed to the state writer (runtime.backend.state: a thread that writes it
atomically) so that a restarted backend continues the same tracks.
Malformed bytes are logged, counted in `Backend.counters` and dropped; nothing a sensor sends
can stop the backend.
"""
from __future__ import annotations

import logging
import time
from pathlib import Path
from dataclasses import dataclass, field

import numpy as np

from runtime.backend import fusion
from runtime.backend.refine import BackendIcp
from edgemap.config import ConfigError
from edgemap.messages import (OBJECT_DTYPE, MessageError, SegmentMessage, decode_object_messages, object_id,
                              object_records)
from edgemap.schema import CATEGORY_IDS
from runtime.backend.submap import VoxelSubmap
from runtime.backend.sync import FrameSet, SensorFrame, Synchronizer
from runtime.backend.tracking import Tracker
from edgemap.calibration import Camera
from edgemap.tracks import TracksWriter, object_record, track_record
from runtime.backend.state import StateWriter, load_state
from runtime.backend.staticmap import DEFAULTS as STATIC_DEFAULTS
from runtime.transport import ALL_OBJECTS, ALL_SEGMENTS, ALL_STATIC, FramePacket, SegmentPacket, StaticPacket, sensor_of_key

log = logging.getLogger(__name__)

DEFAULTS = dict(
    sync=dict(tolerance_s=0.05, max_lag_s=1.0, timeout_s=2.0, alive_s=5.0, offsets={}, estimate_offsets=False,
              max_jump_s=60.0, clock_window_s=10.0, live_sensors=None),
    fusion=dict(cluster_distance=0.5, identity_radius=0.0),
    tracking={},
    submap=dict(voxel_size=0.05, tau_occ=3),
    icp=False,  # runtime.backend.refine: true, false or a mapping of BackendIcpConfig's fields
    static_map=dict(STATIC_DEFAULTS),
    report_coasting=True,
    idle_exit_s=None,  # live: run until stopped (Ctrl-C) or every sensor ended its stream
)
STATE_VERSION = 1
_PACKETS = {"segments": SegmentPacket, "static": StaticPacket, "objects": FramePacket}  # by the key's last chunk
_MAX_PENDING_SEGMENTS = 512


def merged_config(config: dict | None) -> dict:
    """The backend section with defaults filled in (one level of nesting); the fusion
    settings checked (ConfigError naming `backend.fusion.<key>`)."""
    cfg = {k: (dict(v) if isinstance(v, dict) else v) for k, v in DEFAULTS.items()}
    for k, v in (config or {}).items():
        if k not in cfg:
            continue  # other keys (e.g. launch-only) are read by their own users
        cfg[k] = {**cfg[k], **(v or {})} if isinstance(cfg[k], dict) else v
    for key, v in cfg["fusion"].items():
        if key not in DEFAULTS["fusion"]:
            raise ConfigError(f"runtime config: section 'backend.fusion' has unknown key {key!r}; "
                              f"known: {sorted(DEFAULTS['fusion'])}")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0:
            raise ConfigError(f"runtime config: field 'backend.fusion.{key}' must be a number >= 0 (m), got {v!r}")
    for key, v in cfg["static_map"].items():
        if key not in STATIC_DEFAULTS:
            raise ConfigError(f"runtime config: section 'backend.static_map' has unknown key {key!r}; "
                              f"known: {sorted(STATIC_DEFAULTS)}")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0:
            raise ConfigError(f"runtime config: field 'backend.static_map.{key}' must be a number >= 0, got {v!r}")
    return cfg


@dataclass
class Counters:
    malformed_packets: int = 0
    malformed_messages: int = 0
    malformed_segments: int = 0
    unknown_object: int = 0
    identity_conflicts: int = 0  # views dropped because nearby views of the class named another model
    unknown_sensor: int = 0
    key_mismatch: int = 0  # packets whose header names another sensor than the key they came on
    frame_sets: int = 0
    messages: int = 0
    inbox_full: int = 0  # samples the transport dropped: its inbox was full (samples or bytes)
    icp_refined: int = 0  # fused objects backend.icp moved onto their merged segments
    icp_kept: int = 0  # fused objects it left as fused (too few points, low fitness)
    static_packets: int = 0  # static scene views received (integrated when the backend keeps a static map)
    static_superseded: int = 0  # static views replaced by a newer one of the sensor before they were integrated
    malformed_static: int = 0  # static packets dropped: unreadable

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class FrameResult:
    stamp: float
    frame: str
    observations: list
    fused: list
    records: list = field(default_factory=list)  # the TRACKS.jsonl objects
    tracks: list = field(default_factory=list)  # (Track, T_world_object reported)


def static_state_path(state_path) -> Path:
    """Where the static map's grid is kept beside the state file (STATE.static.npz)."""
    p = Path(state_path)
    return p.with_name(p.stem + ".static.npz")


class Backend:
    def __init__(self, config: dict | None, objects: list, cameras: dict[int, Camera], out_path=None,
                 state_path=None, viz=None, message_log=None, clock=time.monotonic, outputs=(), static_map_path=None):
        self.cfg = merged_config(config)
        self.cameras = cameras
        self.models = {object_id(m.name): m for m in objects}
        self.symmetries_of = {oid: m.symmetry_transforms() for oid, m in self.models.items()}
        self.class_ids = {oid: CATEGORY_IDS[m.cls] for oid, m in self.models.items()}
        self.clock = clock
        self.sync = Synchronizer(sorted(cameras), clock=clock, **self.cfg["sync"])
        self.tracker = Tracker(self.cfg["tracking"], self.symmetries_of)
        self.icp = BackendIcp.from_config(self.cfg["icp"], self.models, cameras)  # None: off
        self.submaps: dict[int, VoxelSubmap] = {}
        self.counters = Counters()
        self._warned: dict[int, tuple[float, int]] = {}  # sensor (-1: any key) -> (last warning, held back)
        self.viz = viz
        self.message_log = message_log  # edgemap.message_log.McapMessageLog or None
        self.outputs = list(outputs)  # more consumers of each FrameResult (runtime.backend.ros2.Ros2Outputs)
        self.state_path = state_path
        self._pending_segments: dict = {}
        self._closed = False
        self.static_map_path = None if static_map_path is None else Path(static_map_path)
        self.static_map = None
        self._static_pending: list[StaticPacket] = []  # views not yet integrated, oldest first
        self._static_written = self._static_saved = clock()
        self._last_boxes: list = []
        resumed = self._restore()
        if self.static_map_path is not None and self.static_map is None:
            from runtime.backend.staticmap import StaticMap

            self.static_map = StaticMap(**self.cfg["static_map"])
        self._map_writer = None
        if self.static_map is not None:
            from runtime.backend.mapwriter import MapWriter

            self._map_writer = MapWriter(self.static_map_path)
        self.state_writer = StateWriter(state_path, static_state_path(state_path)) if state_path else None
        self.writer = TracksWriter(out_path, append=resumed) if out_path else None

    # ----- input -----
    def receive(self, key: str, payload: bytes) -> list[FrameResult]:
        """One transport sample -> the frame-sets it completed, processed."""
        if self.message_log is not None:
            self.message_log.write(key, payload, time.time_ns())
        try:
            kind = _PACKETS.get(key.rsplit("/", 1)[-1], FramePacket)
            # Object packets keep their messages as one run of bytes (decode_object_messages).
            packet = kind.decode(payload, split=False) if kind is FramePacket else kind.decode(payload)
        except MessageError as e:
            if key.endswith("/static"):
                self.counters.malformed_static += 1
            else:
                self.counters.malformed_packets += 1
            self._warn(-1, "dropped malformed sample on %s: %s", key, e)
            return []
        if sensor_of_key(key) != packet.sensor_id:
            # The key is the sensor the link was allowed to publish as (access control,
            # docs/security.md); a header naming another sensor is a spoof.
            self.counters.key_mismatch += 1
            self._warn(-1, "dropped a packet on %s whose header names sensor %d", key, packet.sensor_id)
            return []
        if isinstance(packet, SegmentPacket):
            self._receive_segments(packet)
            return []
        if isinstance(packet, StaticPacket):
            self._receive_static(packet)
            return []
        if packet.sensor_id not in self.cameras:
            self.counters.unknown_sensor += 1
            self._warn(packet.sensor_id, "sensor %d has no calibration; dropped its frame", packet.sensor_id)
            return []
        if packet.end_of_stream:
            log.info("backend: sensor %d ended its stream", packet.sensor_id)
            return self._process_all(self.sync.end_stream(packet.sensor_id))
        frame = SensorFrame(packet.sensor_id, packet.seq, packet.stamp, self._decode_messages(packet))
        frame.segments = self._pending_segments.pop((packet.sensor_id, packet.seq, packet.stamp), {})
        self.sync.ended.discard(packet.sensor_id)  # a sensor that comes back is expected again
        return self._process_all(self.sync.add(frame))

    def _decode_messages(self, packet: FramePacket) -> np.ndarray:
        out, bad, first = decode_object_messages(packet.body, packet.sensor_id)
        if bad:
            # One line per packet, however many of its messages are bad: a hostile packet of a
            # megabyte must not write a million lines.
            self.counters.malformed_messages += bad
            self._warn(packet.sensor_id, "sensor %d seq %d: dropped %d of %d object messages (first: %s)",
                       packet.sensor_id, packet.seq, bad, bad + len(out), first)
        self.counters.messages += len(out)
        return out

    def _warn(self, sensor: int, fmt: str, *args) -> None:
        """log.warning at most once per second per sensor; the lines held back are counted in
        the next one that is written."""
        now = time.monotonic()
        last, held = self._warned.get(sensor, (-1e9, 0))
        if now - last < 1.0:
            self._warned[sensor] = (last, held + 1)
            return
        self._warned[sensor] = (now, 0)
        log.warning("backend: " + fmt + (f" ({held} similar lines held back)" if held else ""), *args)

    def _receive_segments(self, packet: SegmentPacket) -> None:
        segs = {}
        for raw in packet.segments:
            try:
                s = SegmentMessage.decode(raw)
            except MessageError as e:
                self.counters.malformed_segments += 1
                self._warn(packet.sensor_id, "sensor %d: dropped malformed segment message: %s", packet.sensor_id, e)
                continue
            segs[s.detection] = s.points
        key = (packet.sensor_id, packet.seq, packet.stamp)
        for fs in self.sync.pending:  # segments that came after their frame
            f = fs.frames.get(packet.sensor_id)
            if f is not None and (f.seq, f.stamp) == key[1:]:
                f.segments.update(segs)
                return
        if len(self._pending_segments) >= _MAX_PENDING_SEGMENTS:
            self._pending_segments.pop(next(iter(self._pending_segments)))
        self._pending_segments[key] = segs

    def _receive_static(self, packet: StaticPacket) -> None:
        """A static scene view: kept until the next frame-set, which integrates it with the
        tracked objects' boxes of that moment."""
        if packet.sensor_id not in self.cameras:
            self.counters.unknown_sensor += 1
            self._warn(packet.sensor_id, "sensor %d has no calibration; dropped its static packet", packet.sensor_id)
            return
        self.counters.static_packets += 1
        if self.static_map is not None:
            if int(self.cfg["static_map"]["views_per_frame_set"]) > 0:  # live: a sensor's newest view only
                before = len(self._static_pending)
                self._static_pending = [p for p in self._static_pending if p.sensor_id != packet.sensor_id]
                self.counters.static_superseded += before - len(self._static_pending)
            self._static_pending.append(packet)

    def _update_static(self, final: bool = False):
        """Integrate waiting static views, at most views_per_frame_set of them (0: all; all
        when `final`): a view costs about 10 ms, and views come at about 1 Hz per sensor, so
        a live backend spreads them over its frame-sets. Then write the map when due (and
        always when `final`). Returns the grid's snapshot when its state is due (and when
        `final`), for the state writer; else None."""
        if self.static_map is None:
            return None
        self._publish_static_map()
        c = self.cfg["static_map"]
        budget = int(c["views_per_frame_set"])
        n = len(self._static_pending) if final or budget <= 0 else budget
        todo, self._static_pending = self._static_pending[:n], self._static_pending[n:]
        for p in todo:
            self.static_map.integrate(p.depth_m, p.labels, p.K, self.cameras[p.sensor_id].T_world_cam, self._last_boxes)
        now = self.clock()
        snapshot = None  # one copy of the grid's blocks for the map and the state when both are due
        if final or now - self._static_written >= float(c["write_period_s"]):
            snapshot = self.static_map.snapshot()
            self.write_static_map(wait=final, snapshot=snapshot)
            self._static_written = now
        if self.state_path and (final or now - self._static_saved >= float(c["state_period_s"])):
            self._static_saved = now
            return snapshot if snapshot is not None else self.static_map.snapshot()
        return None

    def write_static_map(self, wait: bool = False, snapshot=None) -> None:
        """MAP.ply of the map now (or of `snapshot`, a copy of its grid taken in this
        frame-set), written by the writer thread (runtime/backend/mapwriter.py): the loop only
        copies the grid's blocks. wait: until it (and every earlier write) is on disk and has
        gone to the outputs."""
        snapshot = snapshot if snapshot is not None else self.static_map.snapshot()
        self._map_writer.submit(snapshot, self._last_boxes, self.static_map.packets, always=wait)
        if wait:
            self._publish_static_map(wait=True)

    def _publish_static_map(self, wait: bool = False) -> None:
        """The maps the writer finished, to the rerun and ROS 2 outputs (from this thread)."""
        takers = [o for o in (self.viz, *self.outputs) if hasattr(o, "log_static_map")]
        for centres, labels in self._map_writer.finished(wait):
            for o in takers:
                o.log_static_map(centres, labels, self.static_map.voxel_size)

    def _boxes(self, tracks) -> list:
        """(T_world_object, lo, hi) of the reported tracks: the mesh's box in its frame."""
        out = []
        for t, T in tracks:
            lo, hi = self.models[t.object_id].mesh.bounds
            out.append((T, lo, hi))
        return out

    def poll(self) -> list[FrameResult]:
        """Frame-sets released by time alone (timeouts)."""
        return self._process_all(self.sync.poll())

    def flush(self) -> list[FrameResult]:
        return self._process_all(self.sync.flush())

    # ----- processing -----
    def _process_all(self, framesets: list[FrameSet]) -> list[FrameResult]:
        return [self.process(fs) for fs in framesets]

    def observations(self, fs: FrameSet) -> fusion.Observations:
        """The frame-set's views of loaded objects in the world, all sensors in one batch."""
        frames = [(sid, f, object_records(f.messages)) for sid, f in fs.frames.items() if len(f.messages)]
        if not frames:
            return fusion.Observations.empty()
        msgs = np.frombuffer(b"".join(m.data for _, _, m in frames), OBJECT_DTYPE)  # one copy, no per-field work
        camera = np.repeat(np.arange(len(frames)), [len(m) for _, _, m in frames])
        known = fusion.known_objects(msgs["object_id"], msgs["class_id"], self.class_ids)
        for i in np.flatnonzero(~known):
            self.counters.unknown_object += 1
            log.warning("backend: sensor %d reports object id %#x class %d, not among the loaded objects",
                        msgs["sensor_id"][i], msgs["object_id"][i], msgs["class_id"][i])
        points = None
        if any(f.segments for _, f, _ in frames):
            points = [f.segments.get(int(d)) for _, f, m in frames for d in m["detection"]]
            points = [p for p, k in zip(points, known) if k]
        if not known.all():
            msgs, camera = msgs[known], camera[known]
        return fusion.world_observations(msgs, [self.cameras[sid].T_world_cam for sid, _, _ in frames], camera, points)

    def process(self, fs: FrameSet) -> FrameResult:
        obs = self.observations(fs)
        f = self.cfg["fusion"]
        obs, conflicts = fusion.resolve_identities(obs, float(f["identity_radius"]))
        self.counters.identity_conflicts += conflicts
        fused = fusion.fuse_resolved(obs, self.symmetries_of, f["cluster_distance"])
        if self.icp is not None:
            fused = self.icp.refine(fused)
            self.counters.icp_refined, self.counters.icp_kept = self.icp.refined, self.icp.kept
        confirmed = self.tracker.update(fs.stamp, fused)
        result = FrameResult(fs.stamp, fs.name, obs, fused)
        live_ids = {t.track_id for t in self.tracker.tracks}
        self.submaps = {k: v for k, v in self.submaps.items() if k in live_ids}
        for t in confirmed:
            j = self.tracker.last_matches.get(t.track_id)
            if j is None and not self.cfg["report_coasting"]:
                continue
            T = t.T_world_object if j is not None else self.tracker.predicted_pose(t, fs.stamp)
            if j is not None and fused[j].points is not None:
                sm = self.submaps.get(t.track_id)
                if sm is None:
                    sm = self.submaps[t.track_id] = VoxelSubmap(**self.cfg["submap"])
                sm.integrate(fused[j].points, T)
            m = self.models[t.object_id]
            result.records.append(object_record(t.track_id, m.cls, m.name, T, t.views))
            result.tracks.append((t, T))
        self.counters.frame_sets += 1
        if self.static_map is not None:  # the boxes need the meshes: only the map uses them
            self._last_boxes = self._boxes(result.tracks)
        grid = self._update_static()
        if self.writer:
            self.writer.write(track_record(fs.stamp, fs.name, result.records))
        if self.state_writer is not None:  # the snapshot here, the JSON and the writes in the writer's thread
            self.state_writer.submit(self.state(), grid)
        if self.viz:
            self.viz.log_frame(self, result)
        for out in self.outputs:
            out.log_frame(self, result)
        return result

    # ----- restart -----
    def state(self) -> dict:
        return dict(version=STATE_VERSION, last_emitted=self.sync.last_emitted, tracker=self.tracker.state(),
                    submaps={str(k): v.to_dict() for k, v in self.submaps.items()},
                    counters=self.counters.as_dict())

    def _restore(self) -> bool:
        state = load_state(self.state_path) if self.state_path else None
        if not state:
            return False
        if state.get("version") != STATE_VERSION:
            raise ValueError(f"{self.state_path}: field 'version' is {state.get('version')}, this backend reads {STATE_VERSION}")
        self.tracker.restore(state["tracker"])
        self.sync.last_emitted = float(state["last_emitted"])
        self.submaps = {int(k): VoxelSubmap.from_dict(v) for k, v in state.get("submaps", {}).items()}
        static = static_state_path(self.state_path)
        if self.static_map_path is not None and static.is_file():
            from runtime.backend.staticmap import StaticMap

            self.static_map = StaticMap.load(static, **self.cfg["static_map"])
            log.info("backend: restored the static map from %s", static)
        log.info("backend: restored %d tracks from %s (last frame-set %.3f)", len(self.tracker.tracks),
                 self.state_path, self.sync.last_emitted)
        return True

    # ----- live loop -----
    def run(self, transport, max_seconds: float | None = None, stop=None, ready=None) -> None:
        """Receive until every sensor ended its stream, nothing came for `idle_exit_s`, the
        optional `stop` event is set or `max_seconds` passed; then flush. `ready()` is called
        once the subscriptions stand."""
        transport.subscribe(ALL_OBJECTS)
        transport.subscribe(ALL_SEGMENTS)
        transport.subscribe(ALL_STATIC)
        if ready is not None:
            ready()
        start = last = time.monotonic()
        idle = self.cfg["idle_exit_s"]
        try:
            while True:
                now = time.monotonic()
                if stop is not None and stop.is_set():
                    break
                if max_seconds is not None and now - start > max_seconds:
                    break
                if idle is not None and now - last > idle:
                    log.warning("backend: nothing received for %.0f s; ending", idle)
                    break
                sample = transport.receive(timeout=0.05)
                if sample is None:
                    self.poll()
                else:
                    last = now
                    self.receive(*sample)
                if self.sync.ended >= set(self.cameras) and not self.sync.pending:
                    self._drain(transport)
                    break
        except KeyboardInterrupt:
            log.info("backend: interrupted; flushing")
        self.counters.inbox_full = int(getattr(transport, "dropped_full", 0))
        self.flush()
        self.close()

    def _drain(self, transport, quiet_s: float = 0.3, max_s: float = 2.0) -> None:
        """Receive what is still in flight once every sensor ended its stream: zenoh keeps the
        order of one key's samples, not across keys, so a sensor's last static view (a larger
        sample) can arrive after its end of stream. Ends after quiet_s without a sample."""
        start = last = time.monotonic()
        while (now := time.monotonic()) - last < quiet_s and now - start < max_s:
            sample = transport.receive(timeout=0.05)
            if sample is not None:
                last = time.monotonic()
                self.receive(*sample)

    def replay(self, samples) -> None:
        """Feed recorded (key, payload, ...) samples (read_mcap_messages) through, then flush."""
        for key, payload, *_ in samples:
            self.receive(key, payload)
        self.flush()
        self.close()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            grid = self._update_static(final=True)
            if self.state_writer is not None:  # everything the last frame-set saved, on disk before close returns
                self.state_writer.submit(self.state(), grid)
        finally:  # a failed write is raised after every output is closed
            try:
                if self.state_writer is not None:
                    self.state_writer.close()
            finally:
                self._close_outputs()

    def _close_outputs(self) -> None:
        if self._map_writer is not None:
            self._map_writer.close()
        for out in self.outputs:
            out.close()
        if self.message_log is not None:
            self.message_log.close()
        if self.writer:
            self.writer.close()
        if self.viz:
            self.viz.close()
