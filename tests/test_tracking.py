"""Constant-velocity tracking and timestamp synchronisation."""
import numpy as np

from backend_helpers import pose
from runtime.backend.fusion import FusedObject
from runtime.backend.sync import SensorFrame, Synchronizer
from runtime.backend.tracking import Tracker


def fused(x, y, yaw=0.0, views=2, object_id=7, class_id=1):
    return FusedObject(class_id, object_id, pose(x, y, yaw), np.eye(3) * 0.01, 0.05, list(range(views)))


def test_chair_moved_while_hidden_keeps_its_track_id():
    tr = Tracker(dict(tau_track=0.3, t_lost=5.0))
    v = 0.25  # m/s along x; frame-sets 1 s apart
    for k in range(4):
        out = tr.update(float(k), [fused(v * k, 0.0)])
    tid = out[0].track_id
    for k in range(4, 7):  # hidden by a person for three frame-sets, still moving
        out = tr.update(float(k), [])
        assert [t.track_id for t in out] == [tid] and out[0].views == 0
        assert np.allclose(tr.predicted_pose(out[0], float(k))[:3, 3], [v * k, 0, 0], atol=1e-6)
    # It reappears 1.75 m from where it was last seen, far beyond tau_track of its old
    # position, but next to the constant-velocity prediction.
    out = tr.update(7.0, [fused(v * 7, 0.0)])
    assert [t.track_id for t in out] == [tid] and out[0].views == 2
    assert len(tr.tracks) == 1


def test_without_velocity_a_far_reappearance_is_a_new_track():
    tr = Tracker(dict(tau_track=0.3))
    tr.update(0.0, [fused(0.0, 0.0)])
    out = tr.update(1.0, [fused(2.0, 0.0)])
    assert len(tr.tracks) == 2 and {t.track_id for t in out} == {1, 2}


def test_one_frame_false_detection_is_never_reported_and_cleaned_up():
    tr = Tracker(dict(n_min=2, n_window=3, confirm_views=2))
    reported = set()
    for k in range(6):
        objs = [fused(0.0, 0.0)]
        if k == 1:
            objs.append(fused(2.0, 1.0, views=1))  # a single view, a single frame
        reported |= {t.track_id for t in tr.update(float(k), objs)}
    assert reported == {1}
    assert [t.track_id for t in tr.tracks] == [1]


def test_track_lost_after_t_lost_and_single_view_track_confirmed_by_hits():
    tr = Tracker(dict(t_lost=2.0, n_min=2, confirm_views=3))
    assert tr.update(0.0, [fused(0, 0, views=1)]) == []  # tentative
    assert len(tr.update(1.0, [fused(0.01, 0, views=1)])) == 1  # second hit: confirmed
    tr.update(2.0, [])
    tr.update(3.0, [])
    assert len(tr.tracks) == 1
    tr.update(3.5, [])
    assert tr.tracks == []


def test_gating_respects_object_model_and_orientation_is_smoothed():
    tr = Tracker(dict(rotation_gain=0.5))
    tr.update(0.0, [fused(0, 0, 0.0, object_id=1)])
    out = tr.update(1.0, [fused(0.05, 0, 10.0, object_id=1), fused(0.0, 0.0, object_id=2)])
    ids = {t.object_id: t for t in out}
    assert ids[1].track_id == 1 and ids[2].track_id == 2
    R = ids[1].T_world_object[:3, :3]
    assert np.isclose(np.degrees(np.arctan2(R[1, 0], R[0, 0])), 5.0, atol=1e-6)


def test_track_state_round_trip():
    tr = Tracker()
    for k in range(3):
        tr.update(float(k), [fused(0.1 * k, 0.0)])
    tr2 = Tracker()
    tr2.restore(tr.state())
    a, b = tr.update(3.0, [fused(0.3, 0.0)]), tr2.update(3.0, [fused(0.3, 0.0)])
    assert [t.track_id for t in a] == [t.track_id for t in b]
    assert np.allclose(a[0].T_world_object, b[0].T_world_object)


# ----------------------------------------------------------------------- synchronisation

class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def frame(sensor, seq, stamp):
    return SensorFrame(sensor, seq, stamp, [])


def test_sync_emits_complete_sets_in_order_with_jitter():
    sync = Synchronizer([0, 1, 2], tolerance_s=0.05, clock=Clock())
    out = []
    for k in range(3):
        for s in (2, 0, 1):
            out += sync.add(frame(s, k, k + 0.01 * s))
    assert [len(fs.frames) for fs in out] == [3, 3, 3]
    assert [fs.name for fs in out] == ["t0000.010", "t0001.010", "t0002.010"]


def test_sync_missing_late_and_duplicate():
    clock = Clock()
    sync = Synchronizer([0, 1, 2], tolerance_s=0.05, max_lag_s=1.5, timeout_s=2.0, alive_s=3.0, clock=clock)
    out = sync.add(frame(0, 0, 0.0)) + sync.add(frame(1, 0, 0.0))
    assert out == []  # sensor 2 has not delivered yet: wait
    assert sync.add(frame(1, 0, 0.0)) == [] and sync.stats.duplicate == 1
    out = sync.add(frame(0, 1, 1.0)) + sync.add(frame(1, 1, 1.0))
    assert out == []  # 1.0 s newer: still within max_lag
    assert sync.add(frame(0, 2, 2.0)) == []  # one sensor ahead does not move the front
    out = sync.add(frame(1, 2, 2.0))  # the sensors' consensus is 2.0 s past frame-set 0: the missing sensor lags
    assert [(fs.name, sorted(fs.frames)) for fs in out] == [("t0000.000", [0, 1])]
    assert sync.add(frame(2, 0, 0.0)) == [] and sync.stats.late == 1  # the lagging frame came too late
    clock.t = 10.0  # all streams quiet beyond the timeout
    out = sync.poll()
    assert [fs.name for fs in out] == ["t0001.000", "t0002.000"] and sync.stats.incomplete == 3


def test_sync_stopped_sensor_and_restarted_sensor():
    clock = Clock()  # one frame a second of wall time
    sync = Synchronizer([0, 1], tolerance_s=0.05, max_lag_s=None, timeout_s=None, alive_s=2.0, clock=clock)
    out = []
    for k in range(3):
        clock.t = float(k)
        out += sync.add(frame(0, k, float(k))) + sync.add(frame(1, k, float(k)))
    assert len(out) == 3
    # Sensor 1 stops. Once it is stale (no frame for alive_s of wall time), sensor 0 is not held back.
    for k in range(3, 7):
        clock.t = float(k)
        out += sync.add(frame(0, k, float(k)))
    # Frame-sets 3 and 4 wait for it; at 5 it is stale and everything pending goes out.
    assert [fs.name for fs in out][3:] == ["t0003.000", "t0004.000", "t0005.000", "t0006.000"]
    # Sensor 1 restarts: seq starts again at 0, stamps go on; it is accepted, not a duplicate.
    clock.t = 7.0
    out = sync.add(frame(1, 0, 7.0)) + sync.add(frame(0, 7, 7.0))
    assert sync.stats.duplicate == 0
    assert [fs.name for fs in out] == ["t0007.000"]
    assert sorted(out[-1].frames) == [0, 1]


def test_sync_front_is_the_consensus_not_the_largest_stamp():
    """One frame of one sensor stamped 30 s ahead (within max_jump_s) releases nothing early
    and makes nothing late, its own sensor's next frames included; it waits for the others."""
    clock = Clock()
    sync = Synchronizer([0, 1, 2], tolerance_s=0.05, max_lag_s=1.0, timeout_s=2.0, alive_s=5.0, clock=clock)
    out = []
    for k in range(6):
        clock.t = float(k)
        if k == 1:
            out += sync.add(frame(2, 99, 31.0))
        for s in (2, 0, 1) if k != 1 else (0, 1, 2):
            out += sync.add(frame(s, k, float(k)))
    assert [(fs.name, len(fs.frames)) for fs in out] == [(f"t{k:04d}.000", 3) for k in range(6)]
    assert sync.stats.late == 0 and sync.front() == 5.0
    assert [fs.stamp for fs in sync.pending] == [31.0]  # until the others reach it, or the end


def test_sync_sensor_back_after_a_long_stop_is_no_outlier():
    clock = Clock()
    sync = Synchronizer([0, 1], tolerance_s=0.05, max_lag_s=1.0, timeout_s=2.0, alive_s=5.0, clock=clock)
    sync.add(frame(0, 0, 0.0)) + sync.add(frame(1, 0, 0.0))
    for k in range(1, 300):  # sensor 0 stops; sensor 1 goes on for five minutes
        clock.t = float(k)
        sync.add(frame(1, k, float(k)))
    clock.t = 300.0
    out = sync.add(frame(0, 1, 300.0)) + sync.add(frame(1, 300, 300.0))
    assert sync.stats.outlier == 0 and [sorted(fs.frames) for fs in out][-1] == [0, 1]


def test_sync_drops_live_stamps_off_the_wall_clock_and_counts_per_sensor():
    wall = Clock()
    wall.t = 1000.0
    sync = Synchronizer([0, 1], tolerance_s=0.05, max_lag_s=None, timeout_s=None, clock_window_s=10.0,
                        live_sensors=[0], clock=Clock(), wall_clock=wall)
    out = sync.add(frame(0, 0, 1000.5)) + sync.add(frame(1, 0, 1000.5))
    assert len(out) == 1
    assert sync.add(frame(0, 1, 1030.0)) == []  # 30 s ahead of the backend's clock
    assert sync.add(frame(1, 1, 1030.0)) == []  # sensor 1 is a recording: no clock window, a frame-set starts
    assert (sync.stats.outlier, sync.stats.clock_outlier, sync.stats.outlier_by_sensor) == (1, 1, {0: 1})
    assert sync.add(frame(1, 2, 5e6)) == []  # far from sensor 0's stamps
    assert (sync.stats.outlier, sync.stats.clock_outlier, sync.stats.outlier_by_sensor) == (2, 1, {0: 1, 1: 1})


def test_sync_clock_offset_and_end_of_stream():
    sync = Synchronizer([0, 1], tolerance_s=0.05, offsets={1: 0.5}, max_lag_s=None, timeout_s=None, clock=Clock())
    out = sync.add(frame(0, 0, 1.0)) + sync.add(frame(1, 0, 1.5))  # sensor 1's clock runs 0.5 s ahead
    assert len(out) == 1 and sorted(out[0].frames) == [0, 1] and out[0].stamp == 1.0
    assert sync.add(frame(0, 1, 2.0)) == []
    out = sync.end_stream(1)
    assert [fs.name for fs in out] == ["t0002.000"]


def test_unique_object_keeps_its_track_after_a_jump_and_big_turns_are_not_smoothed():
    tr = Tracker(dict(tau_track=0.3, unique_objects=True, rotation_gain=0.5, rotation_snap_deg=20))
    tr.update(0.0, [fused(0.0, 0.0, 0.0)])
    out = tr.update(1.0, [fused(1.5, 1.0, 60.0)])  # carried 1.8 m and turned 60 deg
    assert [t.track_id for t in out] == [1] and len(tr.tracks) == 1
    R = out[0].T_world_object[:3, :3]
    assert np.isclose(np.degrees(np.arctan2(R[1, 0], R[0, 0])), 60.0, atol=1e-6)


def test_sync_estimates_clock_offsets_from_arrival_times():
    clock = Clock()
    sync = Synchronizer([0, 1], tolerance_s=0.05, estimate_offsets=True, max_lag_s=None, timeout_s=None, clock=clock)
    out = []
    for k in range(4):
        clock.t = 100.0 + k  # both frames arrive together; sensor 1's clock is 0.7 s ahead
        out += sync.add(frame(0, k, float(k))) + sync.add(frame(1, k, k + 0.7))
    assert np.isclose(sync.offsets[1], 0.7)
    assert [sorted(fs.frames) for fs in out] == [[0, 1]] * 4
