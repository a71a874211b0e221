"""Software synchronisation of the sensor streams into frame-sets, by timestamp.

The sensors are not hardware-triggered: each frame carries its own capture stamp. Frames whose
(offset-corrected) stamps lie within `tolerance_s` of a frame-set's stamp join it. A frame-set
is emitted, always in time order, when
- every expected sensor has delivered a frame to it, or
- every sensor still alive has delivered a later frame (streams are in order per sensor, so
  nothing more can come), or
- stamps newer than `max_lag_s` beyond it arrived (a lagging or stopped sensor cannot hold the
  others back), or
- it waited `timeout_s` of wall time (all streams went quiet), or `flush()` is called.
Frames for a frame-set already emitted are late: dropped, logged and counted. A stamp more than
`max_jump_s` from the consensus of the sensors' latest stamps is an outlier: dropped and
counted, so one bad stamp cannot move the watermark. A repeat of
the same (sensor, seq, stamp) is a duplicate: dropped and counted. A restarted sensor resets
its seq but its stamps go on, so it is neither late nor a duplicate.
"""
from __future__ import annotations

import logging
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger(__name__)


@dataclass
class SensorFrame:
    """One sensor's frame as the backend received it (decoded object messages, segments)."""

    sensor_id: int
    seq: int
    stamp: float
    messages: list = field(default_factory=list)  # list[ObjectMessage]
    segments: dict = field(default_factory=dict)  # detection index -> (N, 3) camera-frame points
    received: float = 0.0  # wall-clock time of arrival, s


@dataclass
class FrameSet:
    stamp: float
    frames: dict = field(default_factory=dict)  # sensor id -> SensorFrame
    created: float = 0.0

    @property
    def name(self) -> str:
        return frame_name(self.stamp)


def frame_name(stamp: float) -> str:
    """BEHAVE frame folder name of a stamp, e.g. 3.0 -> 't0003.000'."""
    return "t{:08.3f}".format(stamp)


@dataclass
class SyncStats:
    late: int = 0
    duplicate: int = 0
    unknown_sensor: int = 0
    emitted: int = 0
    incomplete: int = 0
    outlier: int = 0  # stamps that jumped more than max_jump_s away from the sensors' consensus


class Synchronizer:
    """Groups SensorFrames into FrameSets. `add()` and `poll()` return the frame-sets that
    became ready, oldest first."""

    def __init__(self, sensors, tolerance_s: float = 0.05, max_lag_s: float = 1.0,
                 timeout_s: float = 2.0, offsets: dict | None = None, estimate_offsets: bool = False,
                 alive_s: float = 5.0, max_jump_s: float | None = 60.0, dedup_window: int = 256,
                 clock=time.monotonic):
        self.sensors = sorted(int(s) for s in sensors)
        # None disables a rule: recordings replayed as fast as the nodes run have no real lag.
        self.tolerance_s = tolerance_s
        self.max_lag_s = np.inf if max_lag_s is None else float(max_lag_s)
        self.timeout_s = np.inf if timeout_s is None else float(timeout_s)
        self.offsets = {int(k): float(v) for k, v in (offsets or {}).items()}
        self.estimate_offsets = estimate_offsets
        self.alive_s = np.inf if alive_s is None else float(alive_s)
        self.max_jump_s = np.inf if max_jump_s is None else float(max_jump_s)
        self.clock = clock
        self.pending: list[FrameSet] = []
        self.last_emitted: float = -np.inf
        self.latest_stamp: dict[int, float] = {}
        self.stats = SyncStats()
        self.ended: set[int] = set()
        self._seen: dict[int, deque] = {s: deque(maxlen=dedup_window) for s in self.sensors}
        self._arrival: dict[int, deque] = {s: deque(maxlen=50) for s in self.sensors}

    def corrected(self, sensor_id: int, stamp: float) -> float:
        """Stamp on the common clock: the sensor's configured or estimated offset removed."""
        return stamp - self.offsets.get(sensor_id, 0.0)

    def _update_offset_estimate(self, frame: SensorFrame) -> None:
        # Offset of a sensor = median(stamp - arrival) minus the same for the first sensor; the
        # network delay is common to both and cancels. Only meaningful for live streams.
        self._arrival[frame.sensor_id].append(frame.stamp - frame.received)
        ref = self._arrival[self.sensors[0]]
        if ref and frame.sensor_id != self.sensors[0]:
            self.offsets[frame.sensor_id] = float(np.median(self._arrival[frame.sensor_id]) - np.median(ref))

    def add(self, frame: SensorFrame) -> list[FrameSet]:
        if frame.sensor_id not in self._seen:
            self.stats.unknown_sensor += 1
            log.warning("sync: frame from sensor %d, which is not in the deployment; dropped", frame.sensor_id)
            return []
        frame.received = frame.received or self.clock()
        key = (frame.seq, frame.stamp)
        if key in self._seen[frame.sensor_id]:
            self.stats.duplicate += 1
            log.info("sync: duplicate frame sensor %d seq %d; dropped", frame.sensor_id, frame.seq)
            return []
        self._seen[frame.sensor_id].append(key)
        if self.estimate_offsets:
            self._update_offset_estimate(frame)
        t = self.corrected(frame.sensor_id, frame.stamp)
        if not self._plausible(frame.sensor_id, t):
            self.stats.outlier += 1
            log.warning("sync: sensor %d seq %d stamp %.3f is more than %.0f s from the sensors' stamps; dropped",
                        frame.sensor_id, frame.seq, t, self.max_jump_s)
            return []
        if t <= self.last_emitted + self.tolerance_s:
            self.stats.late += 1
            log.warning("sync: late frame sensor %d seq %d stamp %.3f (frame-set %.3f already out); dropped",
                        frame.sensor_id, frame.seq, t, self.last_emitted)
            return []
        self.latest_stamp[frame.sensor_id] = max(t, self.latest_stamp.get(frame.sensor_id, -np.inf))
        self._insert(frame, t)
        return self.poll()

    def _plausible(self, sensor: int, t: float) -> bool:
        """Whether stamp t of `sensor` lies within max_jump_s of the consensus: the median of
        the other sensors' latest stamps (of its own latest while it is the only one). One
        packet with a stamp far in the future (or past) must not move the synchroniser's
        watermark and make every real frame after it late."""
        others = [v for s, v in self.latest_stamp.items() if s != sensor]
        ref = float(np.median(others)) if others else self.latest_stamp.get(sensor)
        return ref is None or abs(t - ref) <= self.max_jump_s

    def _insert(self, frame: SensorFrame, t: float) -> None:
        best = None
        for fs in self.pending:
            if abs(fs.stamp - t) <= self.tolerance_s and frame.sensor_id not in fs.frames:
                if best is None or abs(fs.stamp - t) < abs(best.stamp - t):
                    best = fs
        if best is None:
            best = FrameSet(stamp=t, created=self.clock())
            self.pending.append(best)
            self.pending.sort(key=lambda f: f.stamp)
        best.frames[frame.sensor_id] = frame

    def end_stream(self, sensor_id: int) -> list[FrameSet]:
        """A sensor said it ended: later frame-sets no longer wait for it."""
        self.ended.add(int(sensor_id))
        return self.poll()

    def _can_still_come(self, sensor: int, fs: FrameSet) -> bool:
        """Whether a frame of `sensor` for `fs` may still arrive. A sensor that never delivered
        blocks (it may be starting); one that ended, went stale for `alive_s` (stopped) or
        already delivered a later frame (streams are in order) does not."""
        if sensor in self.ended:
            return False
        if sensor not in self.latest_stamp:
            return True
        newest = max(self.latest_stamp.values())
        last = self.latest_stamp[sensor]
        return not (last < newest - self.alive_s or last > fs.stamp + self.tolerance_s)

    def _ready(self, fs: FrameSet, now: float) -> bool:
        missing = [s for s in self.sensors if s not in fs.frames]
        if not any(self._can_still_come(s, fs) for s in missing):
            return True
        newest = max(self.latest_stamp.values(), default=-np.inf)
        return newest > fs.stamp + self.max_lag_s or now - fs.created > self.timeout_s

    def poll(self) -> list[FrameSet]:
        """Frame-sets ready now. Emitting one emits every older pending one first."""
        now = self.clock()
        ready_upto = -1
        for i, fs in enumerate(self.pending):
            if self._ready(fs, now):
                ready_upto = i
        out = self.pending[:ready_upto + 1]
        self.pending = self.pending[ready_upto + 1:]
        return [self._emit(fs) for fs in out]

    def flush(self) -> list[FrameSet]:
        out, self.pending = self.pending, []
        return [self._emit(fs) for fs in out]

    def _emit(self, fs: FrameSet) -> FrameSet:
        self.last_emitted = max(self.last_emitted, fs.stamp)
        self.stats.emitted += 1
        if len(fs.frames) < len(self.sensors):
            self.stats.incomplete += 1
        # The frame-set stamp is the mean of its members' corrected stamps.
        fs.stamp = float(np.mean([self.corrected(s, f.stamp) for s, f in fs.frames.items()]))
        return fs
