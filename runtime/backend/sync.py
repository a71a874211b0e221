"""Software synchronisation of the sensor streams into frame-sets, by timestamp.

The sensors are not hardware-triggered: each frame carries its own capture stamp. Frames whose
(offset-corrected) stamps lie within `tolerance_s` of a frame-set's stamp join it. The
synchroniser's front is the sensors' consensus: the second-largest of the latest stamps of the
sensors still running (the largest while only one runs), so one sensor (or one packet) stamped
ahead cannot move it. A frame-set is emitted, always in time order, when
- every expected sensor has delivered a frame to it, or
- every missing sensor cannot still deliver: it ended its stream, it delivered nothing for
  `alive_s` of wall time (stopped), or it already delivered a later frame (streams are in
  order per sensor), or
- the front passed it by more than `max_lag_s` (a lagging sensor cannot hold the others back),
  or
- it waited `timeout_s` of wall time and the front has reached it, or `flush()` is called.
Frames for a frame-set already emitted are late: dropped, logged and counted. A stamp more than
`max_jump_s` from the median of the other running sensors' latest stamps (its own latest while
it is alone) is an outlier; so is a live sensor's stamp more than `clock_window_s` from the backend's
wall clock (recordings replay old stamps, so this applies to the `live_sensors` only). Outliers
are dropped and counted, in total and per sensor. A repeat of the same (sensor, seq, stamp) is
a duplicate: dropped and counted. A restarted sensor resets its seq but its stamps go on, so it
is neither late nor a duplicate.
"""
from __future__ import annotations

import bisect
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


_WHY = {"jump": "far from the other sensors' stamps (max_jump_s)", "clock": "off the backend's clock (clock_window_s)"}


@dataclass
class SyncStats:
    late: int = 0
    duplicate: int = 0
    unknown_sensor: int = 0
    emitted: int = 0
    incomplete: int = 0
    outlier: int = 0  # stamps dropped: more than max_jump_s from the sensors' consensus or off the wall clock
    clock_outlier: int = 0  # of those: a live sensor's stamp more than clock_window_s from the backend's clock
    outlier_by_sensor: dict = field(default_factory=dict)  # sensor id -> outliers dropped


class Synchronizer:
    """Groups SensorFrames into FrameSets. `add()` and `poll()` return the frame-sets that
    became ready, oldest first."""

    def __init__(self, sensors, tolerance_s: float = 0.05, max_lag_s: float = 1.0,
                 timeout_s: float = 2.0, offsets: dict | None = None, estimate_offsets: bool = False,
                 alive_s: float = 5.0, max_jump_s: float | None = 60.0, clock_window_s: float | None = None,
                 live_sensors=None, dedup_window: int = 256, clock=time.monotonic, wall_clock=time.time):
        self.sensors = sorted(int(s) for s in sensors)
        # None disables a rule: recordings replayed as fast as the nodes run have no real lag.
        self.tolerance_s = tolerance_s
        self.max_lag_s = np.inf if max_lag_s is None else float(max_lag_s)
        self.timeout_s = np.inf if timeout_s is None else float(timeout_s)
        self.offsets = {int(k): float(v) for k, v in (offsets or {}).items()}
        self.estimate_offsets = estimate_offsets
        self.alive_s = np.inf if alive_s is None else float(alive_s)
        self.max_jump_s = np.inf if max_jump_s is None else float(max_jump_s)
        self.clock_window_s = np.inf if clock_window_s is None else float(clock_window_s)
        self.live_sensors = {int(s) for s in (live_sensors or ())}
        self.clock, self.wall_clock = clock, wall_clock
        self.pending: list[FrameSet] = []
        self.last_emitted: float = -np.inf
        self.latest_stamp: dict[int, float] = {}  # the stamp of each sensor's most recent frame
        # (stamp, sensor) of latest_stamp, sorted: the consensus (median, front) of every
        # frame is read off it instead of sorting the sensors' stamps for each frame.
        self._by_stamp: list[tuple[float, int]] = []
        self.heard: dict[int, float] = {}  # clock() when each sensor's most recent frame came
        self.stats = SyncStats()
        self._warned: dict = {}  # (kind, sensor) -> clock() of its last warning
        self.ended: set[int] = set()
        self._seen: dict[int, deque] = {s: deque(maxlen=dedup_window) for s in self.sensors}
        self._seen_keys: dict[int, set] = {s: set() for s in self.sensors}  # the same keys, for the look-up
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
        seen, keys = self._seen[frame.sensor_id], self._seen_keys[frame.sensor_id]
        if key in keys:
            self.stats.duplicate += 1
            log.info("sync: duplicate frame sensor %d seq %d; dropped", frame.sensor_id, frame.seq)
            return []
        if len(seen) == seen.maxlen:
            keys.discard(seen[0])  # leaves the window with the append
        seen.append(key)
        keys.add(key)
        if self.estimate_offsets:
            self._update_offset_estimate(frame)
        t = self.corrected(frame.sensor_id, frame.stamp)
        why = self._implausible(frame.sensor_id, t)
        if why:
            self.stats.outlier += 1
            self.stats.clock_outlier += why == "clock"
            by = self.stats.outlier_by_sensor
            by[frame.sensor_id] = by.get(frame.sensor_id, 0) + 1
            self._warn("outlier", frame.sensor_id, "sync: sensor %d seq %d stamp %.3f is %s; dropped (%d from it so far)",
                       frame.sensor_id, frame.seq, t, _WHY[why], by[frame.sensor_id])
            return []
        if t <= self.last_emitted + self.tolerance_s:
            self.stats.late += 1
            self._warn("late", frame.sensor_id, "sync: late frame sensor %d seq %d stamp %.3f (frame-set %.3f already "
                       "out); dropped (%d late frames in all)", frame.sensor_id, frame.seq, t, self.last_emitted,
                       self.stats.late)
            return []
        self._set_latest(frame.sensor_id, t)
        self.heard[frame.sensor_id] = frame.received
        self._insert(frame, t)
        return self.poll()

    def _implausible(self, sensor: int, t: float) -> str | None:
        """Why stamp t of `sensor` is an outlier ("jump", "clock"), None if it is not.
        "jump": more than max_jump_s from the consensus, the median of the other running
        sensors' latest stamps (its own latest while it is the only one): one packet stamped far in the
        future (or past) must not make every real frame after it late. "clock": a live
        sensor's stamp more than clock_window_s from the backend's wall clock."""
        now = self.clock()  # stopped sensors' old stamps are no reference for one that goes on
        ref = self._median_of_others(sensor, self._running(now))
        if ref is not None and abs(t - ref) > self.max_jump_s:
            return "jump"
        if sensor in self.live_sensors and abs(t - self.wall_clock()) > self.clock_window_s:
            return "clock"
        return None

    def _set_latest(self, sensor: int, t: float) -> None:
        old = self.latest_stamp.get(sensor)
        if old is not None:
            del self._by_stamp[bisect.bisect_left(self._by_stamp, (old, sensor))]
        bisect.insort(self._by_stamp, (t, sensor))
        self.latest_stamp[sensor] = t

    def _running(self, now: float) -> list[tuple[float, int]]:
        """(stamp, sensor) of the running sensors' latest stamps, sorted. The usual case, no
        sensor stopped, is told without looking at every sensor's stamp."""
        if (not self.ended or self.ended.isdisjoint(self.latest_stamp)) and \
                (self.alive_s == np.inf or not self.heard or now - min(self.heard.values()) <= self.alive_s):
            return self._by_stamp
        return [e for e in self._by_stamp if not self._stopped(e[1], now)]

    def _median_of_others(self, sensor: int, running: list[tuple[float, int]]) -> float | None:
        """The median of the running sensors' latest stamps but `sensor`'s (as np.median of
        them); `sensor`'s own latest while it is the only one running; None if none runs."""
        own = self.latest_stamp.get(sensor)
        i = len(running)  # where `sensor` sits in `running`, len: not there
        if own is not None:
            j = bisect.bisect_left(running, (own, sensor))
            if j < len(running) and running[j][1] == sensor:
                i = j
        n = len(running) - (i < len(running))
        if n == 0:
            return own if i < len(running) else None
        at = lambda k: running[k if k < i else k + 1][0]  # noqa: E731  the k-th of the others
        return float(at(n // 2)) if n % 2 else float((at(n // 2 - 1) + at(n // 2)) / 2)

    def _warn(self, kind: str, sensor: int, fmt: str, *args) -> None:
        """log.warning at most once a second per kind and sensor: a stream of bad stamps must
        not write a line per frame (the counts are in the lines that are written)."""
        now = self.clock()
        if now - self._warned.get((kind, sensor), -np.inf) >= 1.0:
            self._warned[(kind, sensor)] = now
            log.warning(fmt, *args)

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

    def _stopped(self, sensor: int, now: float) -> bool:
        return sensor in self.ended or now - self.heard.get(sensor, now) > self.alive_s

    def front(self, now: float | None = None) -> float:
        """The consensus of the running sensors' latest stamps: the second-largest (the
        largest while one sensor runs; of every sensor once all stopped). One sensor stamped
        ahead of the others cannot move it, so it cannot release or make late the others'
        frames."""
        now = self.clock() if now is None else now
        running = self._running(now)
        if not running:
            return self._by_stamp[-1][0] if self._by_stamp else -np.inf
        return running[-2][0] if len(running) > 1 else running[-1][0]

    def _can_still_come(self, sensor: int, fs: FrameSet, now: float, front: float) -> bool:
        """Whether a frame of `sensor` for `fs` may still arrive. A sensor that never delivered
        blocks (it may be starting); one that ended, delivered nothing for `alive_s` of wall
        time (stopped) or already delivered a later frame (streams are in order) does not.
        A later frame counts up to the front only: one packet stamped ahead must not make the
        sensor's next real frames late."""
        if sensor in self.ended:
            return False
        if sensor not in self.latest_stamp:
            return True
        later = min(self.latest_stamp[sensor], front) > fs.stamp + self.tolerance_s
        return not (self._stopped(sensor, now) or later)

    def _ready(self, fs: FrameSet, now: float, front: float) -> bool:
        if len(fs.frames) == len(self.sensors):  # add() takes frames of these sensors only
            return True
        if not any(self._can_still_come(s, fs, now, front) for s in self.sensors if s not in fs.frames):
            return True
        if front > fs.stamp + self.max_lag_s:
            return True
        # A frame-set ahead of the front (one sensor's stamps ahead of the others) waits for it.
        return now - fs.created > self.timeout_s and fs.stamp <= front + self.tolerance_s

    def poll(self) -> list[FrameSet]:
        """Frame-sets ready now. Emitting one emits every older pending one first."""
        now = self.clock()
        front = self.front(now)
        ready_upto = -1
        for i, fs in enumerate(self.pending):
            if self._ready(fs, now, front):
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
