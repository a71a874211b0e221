"""The backend end to end on messages it receives as bytes: TRACKS.jsonl, faults, restarts."""
import numpy as np
import pytest

from backend_helpers import make_chair, make_table, message, pose, ring_cameras
from runtime.backend.node import Backend
from edgemap.geometry import symmetric_pose_error
from edgemap.messages import SegmentMessage
from edgemap.tracks import read_tracks
from runtime.transport import FramePacket, SegmentPacket, objects_key, segments_key
from edgemap.geometry import invert_T


CFG = dict(sync=dict(max_lag_s=None, timeout_s=None), tracking=dict(tau_track=0.5))


@pytest.fixture
def scene(tmp_path):
    chair = make_chair(tmp_path / "chair")
    table = make_table(tmp_path / "table")
    return chair, table, ring_cameras(3)


def send(backend, cams, k, objects, stamp=None, sensors=None, segments=False):
    """Frame k of every sensor: objects = [(model, T_world_object)] seen by all of them."""
    stamp = float(k) if stamp is None else stamp
    out = []
    for sid in sensors if sensors is not None else cams:
        cam = cams[sid]
        msgs = [message(m, cam, T, k, stamp, 0.03 + 0.01 * sid, detection=i) for i, (m, T) in enumerate(objects)]
        if segments:
            segs = []
            for i, (m, T) in enumerate(objects):
                pts = m.sample_surface(200, np.random.default_rng(k * 10 + sid))
                segs.append(SegmentMessage(sid, k, stamp, i, (invert_T(cam.T_world_cam) @ T @ np.c_[pts, np.ones(200)].T).T[:, :3]))
            out += backend.receive(segments_key(sid), SegmentPacket.from_messages(sid, k, stamp, segs).encode())
        out += backend.receive(objects_key(sid), FramePacket.from_messages(sid, k, stamp, msgs).encode())
    return out


def test_tracks_jsonl_format_fusion_and_empty_frames(scene, tmp_path):
    chair, table, cams = scene
    out = tmp_path / "TRACKS.jsonl"
    b = Backend(CFG, [chair, table], cams, out_path=out)
    T_chair, T_table = pose(1.0, 0.5, 30), pose(-0.5, -0.5, 100)
    for k in range(3):
        send(b, cams, k, [(chair, T_chair), (table, T_table)], segments=True)
    send(b, cams, 3, [])  # a frame-set with no objects at all
    for sid in cams:
        b.receive(objects_key(sid), FramePacket(sid, 4, 4.0, end_of_stream=True).encode())
    b.close()
    lines = read_tracks(out)
    assert [l["frame"] for l in lines] == ["t0000.000", "t0001.000", "t0002.000", "t0003.000"]
    first = {o["object"]: o for o in lines[0]["objects"]}
    assert set(first) == {"boxchair", "boxtable"}
    assert first["boxchair"]["class"] == "chair" and first["boxchair"]["views"] == 3
    for name, T_gt, model in (("boxchair", T_chair, chair), ("boxtable", T_table, table)):
        T = np.array(first[name]["T_world_object"]).reshape(4, 4)
        dt, dr = symmetric_pose_error(T, T_gt, model.symmetry_transforms())
        assert dt < 1e-4 and dr < 0.01
    assert [o["track_id"] for o in lines[2]["objects"]] == [o["track_id"] for o in lines[0]["objects"]]
    # Frame-set 3 has no observations: the tracks coast (views 0) on the same line.
    assert all(o["views"] == 0 for o in lines[3]["objects"])
    # Segment points of 3 views x 3 frame-sets (200 each) grew each track's voxel sub-map.
    assert sorted(b.submaps) == sorted(o["track_id"] for o in lines[0]["objects"])
    assert all(sm.counts.sum() == 1800 and len(sm.occupied()) > 0 for sm in b.submaps.values())


def test_malformed_bytes_are_dropped_and_counted(scene, tmp_path):
    chair, _, cams = scene
    b = Backend(CFG, [chair], cams, out_path=tmp_path / "T.jsonl")
    good = FramePacket.from_messages(0, 0, 0.0, [message(chair, cams[0], pose(0, 0), 0, 0.0)]).encode()
    b.receive(objects_key(0), b"\x00\x01garbage")
    b.receive(objects_key(0), good[:30])  # truncated
    flipped = bytearray(good)
    flipped[40] ^= 0xFF  # corrupts one object message, its frame header stays intact
    b.receive(objects_key(0), bytes(flipped))
    b.receive(segments_key(0), b"\xb3" * 40)
    assert b.counters.malformed_packets == 3 and b.counters.malformed_messages == 1
    # The frame of the corrupted message still arrived (with no objects) and the backend goes on.
    send(b, cams, 1, [(chair, pose(0, 0))], sensors=[1, 2])
    send(b, cams, 2, [(chair, pose(0, 0))])
    b.flush()
    b.close()
    lines = read_tracks(tmp_path / "T.jsonl")
    assert [l["frame"] for l in lines] == ["t0000.000", "t0001.000", "t0002.000"]
    assert lines[0]["objects"] == [] and lines[2]["objects"][0]["views"] == 3


@pytest.mark.parametrize("stamp", [float("nan"), float("inf"), float("-inf")])
def test_a_non_finite_stamp_changes_nothing(scene, tmp_path, stamp):
    """A well-formed packet of a calibrated sensor with a NaN or infinite stamp is dropped and
    counted; the tracks of the valid stream are the same as without it, and every line of
    TRACKS.jsonl is JSON."""
    chair, _, cams = scene
    runs = {}
    for name, poison in (("clean", False), ("poisoned", True)):
        b = Backend(CFG, [chair], cams, out_path=tmp_path / f"{name}.jsonl")
        for k in range(3):
            if poison and k == 1:
                bad = FramePacket.from_messages(0, 99, stamp, [message(chair, cams[0], pose(0, 0), 99, 1.0)])
                b.receive(objects_key(0), bad.encode())
                b.receive(segments_key(0), SegmentPacket(0, 99, stamp, []).encode())
            send(b, cams, k, [(chair, pose(0.1 * k, 0))])
        b.flush()
        b.close()
        runs[name] = (tmp_path / f"{name}.jsonl").read_text(), b.counters.malformed_packets
    assert runs["poisoned"][0] == runs["clean"][0] and runs["poisoned"][1] == 2 and runs["clean"][1] == 0
    assert all("NaN" not in line and "Infinity" not in line for line in runs["poisoned"][0].splitlines())


def test_unknown_sensor_and_object_are_dropped(scene, tmp_path):
    chair, table, cams = scene
    b = Backend(CFG, [chair], cams)
    b.receive(objects_key(9), FramePacket(9, 0, 0.0).encode())
    send(b, cams, 0, [(table, pose(0, 0))])  # a table model the backend was not given
    assert b.counters.unknown_sensor == 1 and b.counters.unknown_object == 3


def test_a_spoofed_sensor_id_on_another_sensors_key_is_refused(scene, tmp_path):
    """Sensor 0's packets (objects and segments) published on sensor 1's key change nothing in
    the tracks and are counted: the key is the sensor the link was allowed to publish as."""
    chair, _, cams = scene
    runs = {}
    for name, spoof in (("clean", False), ("spoofed", True)):
        b = Backend(CFG, [chair], cams, out_path=tmp_path / f"{name}.jsonl")
        for k in range(3):
            if spoof:
                m = message(chair, cams[0], pose(1.5, 1.0), k, float(k))
                b.receive(objects_key(1), FramePacket.from_messages(0, k, float(k), [m]).encode())
                b.receive(segments_key(1), SegmentPacket(0, k, float(k), []).encode())
            send(b, cams, k, [(chair, pose(0.1 * k, 0))])
        b.flush()
        b.close()
        runs[name] = (tmp_path / f"{name}.jsonl").read_text(), b.counters.key_mismatch
    assert runs["spoofed"] == (runs["clean"][0], 6) and runs["clean"][1] == 0


def test_backend_restart_keeps_tracks_consistent(scene, tmp_path):
    chair, table, cams = scene
    out, state = tmp_path / "TRACKS.jsonl", tmp_path / "state.json"
    objs = lambda k: [(chair, pose(0.1 * k, 0, 0)), (table, pose(-1, 0, 0))]
    b = Backend(CFG, [chair, table], cams, out_path=out, state_path=state)
    for k in range(3):
        send(b, cams, k, objs(k))
    ids_before = {o["object"]: o["track_id"] for o in read_tracks(out)[-1]["objects"]}
    b.state_writer.flush()  # the state writer has written the last frame-set's state
    del b  # then killed: no close, no flush
    b2 = Backend(CFG, [chair, table], cams, out_path=out, state_path=state)
    send(b2, cams, 2, objs(2))  # replayed after the restart: late, dropped
    assert b2.sync.stats.late == 3
    for k in range(3, 5):
        send(b2, cams, k, objs(k))
    b2.close()
    lines = read_tracks(out)
    assert [l["frame"] for l in lines] == [f"t{k:04d}.000" for k in range(5)]
    assert {o["object"]: o["track_id"] for o in lines[-1]["objects"]} == ids_before
    assert b2.tracker.next_id == 3


def test_sensor_that_stops_lags_and_has_clock_offset(scene, tmp_path):
    chair, _, cams = scene
    cfg = dict(sync=dict(max_lag_s=1.5, timeout_s=None, alive_s=3.0, offsets={2: 0.25}),
               tracking=dict(tau_track=0.5))
    b = Backend(cfg, [chair], cams, out_path=tmp_path / "T.jsonl")
    T = pose(0, 0, 0)
    for k in range(3):
        send(b, cams, k, [(chair, T)], sensors=[0, 1])
        send(b, cams, k, [(chair, T)], stamp=k + 0.25, sensors=[2])  # its clock is 0.25 s ahead
    for k in range(3, 8):  # sensor 2 stops
        send(b, cams, k, [(chair, T)], sensors=[0, 1])
    send(b, cams, 3, [(chair, T)], stamp=3.25, sensors=[2])  # and lags: too late now
    b.flush()
    b.close()
    lines = read_tracks(tmp_path / "T.jsonl")
    assert [l["frame"] for l in lines] == [f"t{k:04d}.000" for k in range(8)]
    assert [l["objects"][0]["views"] for l in lines] == [3, 3, 3, 2, 2, 2, 2, 2]
    assert len({l["objects"][0]["track_id"] for l in lines}) == 1
    assert b.sync.stats.late == 1


def test_rerun_recording_is_written(scene, tmp_path):
    from runtime.backend.viz import RerunRecorder

    chair, table, cams = scene
    rrd = tmp_path / "map.rrd"
    b = Backend(CFG, [chair, table], cams, viz=RerunRecorder(rrd, cams))
    for k in range(2):
        send(b, cams, k, [(chair, pose(0.2 * k, 0, 0)), (table, pose(-1, 0, 0))], segments=True)
    b.flush()
    b.close()
    assert rrd.is_file()
    import rerun as rr

    paths = {c.entity_path for c in rr.dataframe.load_recording(str(rrd)).schema().component_columns()}
    for tid in (1, 2):
        for part in ("object/mesh", "object/submap", "skeleton", "ellipsoid", "trajectory"):
            assert f"/world/tracks/{tid}/{part}" in paths
    assert {"/world/floor", "/world/cameras/0", "/world/observations"} <= paths


def test_mcap_message_log_replays_to_the_same_tracks(scene, tmp_path):
    from edgemap.message_log import McapMessageLog, read_mcap_messages

    chair, table, cams = scene
    log_path = tmp_path / "msgs.mcap"
    b = Backend(CFG, [chair, table], cams, out_path=tmp_path / "live.jsonl", message_log=McapMessageLog(log_path))
    for k in range(3):
        send(b, cams, k, [(chair, pose(0.1 * k, 0, 0)), (table, pose(-1, 0, 0))], segments=True)
    b.receive(objects_key(0), b"junk")  # logged as received
    b.flush()
    b.close()
    samples = list(read_mcap_messages(log_path))
    assert len(samples) == 3 * 3 * 2 + 1 and samples[-1][:2] == (objects_key(0), b"junk")
    r = Backend(CFG, [chair, table], cams, out_path=tmp_path / "replay.jsonl")
    r.replay(samples)
    assert read_tracks(tmp_path / "replay.jsonl") == read_tracks(tmp_path / "live.jsonl")
    assert r.counters.malformed_packets == 1


def test_sensor_restart_resets_seq_and_keeps_the_track(scene, tmp_path):
    chair, _, cams = scene
    b = Backend(CFG, [chair], cams, out_path=tmp_path / "T.jsonl")
    for k in range(6):
        for sid in cams:
            seq = k - 3 if (sid == 1 and k >= 3) else k  # sensor 1 restarted before frame 3
            m = message(chair, cams[sid], pose(0, 0), seq, float(k))
            b.receive(objects_key(sid), FramePacket.from_messages(sid, seq, float(k), [m]).encode())
    b.close()
    lines = read_tracks(tmp_path / "T.jsonl")
    assert len(lines) == 6 and all(l["objects"][0]["views"] == 3 for l in lines)
    assert {l["objects"][0]["track_id"] for l in lines} == {1}
    assert b.sync.stats.duplicate == 0 and b.sync.stats.late == 0


def test_rerun_floor_from_calibration_plane(scene, tmp_path):
    import rerun as rr
    from runtime.backend.viz import RerunRecorder

    _, _, cams = scene
    rec = RerunRecorder(tmp_path / "f.rrd", cams, floor=np.array([0, 0, 1.0, 0.0]))
    rec.close()
    recording = rr.dataframe.load_recording(str(tmp_path / "f.rrd"))
    paths = {c.entity_path for c in recording.schema().component_columns()}
    assert "/world/floor" in paths
    # The world frame says z is up (rerun's ViewCoordinates at /world, right-handed).
    columns = [c for c in recording.schema().component_columns() if c.entity_path == "/world"]
    assert any("ViewCoordinates" in str(c) for c in columns), columns


def test_run_loop_ends_when_every_sensor_ended(scene, tmp_path):
    from runtime.transport import InProcessBus, InProcessTransport

    chair, _, cams = scene
    bus = InProcessBus()
    rx, tx = InProcessTransport(bus), InProcessTransport(bus)

    def publish_recording():  # called once the backend's subscriptions stand
        for k in range(3):
            for sid, cam in cams.items():
                m = message(chair, cam, pose(0.1 * k, 0), k, float(k))
                tx.publish(objects_key(sid), FramePacket.from_messages(sid, k, float(k), [m]).encode())
        for sid in cams:
            tx.publish(objects_key(sid), FramePacket(sid, 3, 2.0, end_of_stream=True).encode())

    b = Backend(dict(CFG, idle_exit_s=30.0), [chair], cams, out_path=tmp_path / "T.jsonl")
    b.run(rx, max_seconds=30.0, ready=publish_recording)
    lines = read_tracks(tmp_path / "T.jsonl")
    assert len(lines) == 3 and all(l["objects"][0]["views"] == 3 for l in lines)
    assert b.sync.ended == {0, 1, 2}


def test_fusion_settings_are_checked_by_name():
    import pytest

    from runtime.backend.node import merged_config
    from edgemap.config import ConfigError

    assert merged_config({"fusion": {"identity_radius": 0.2}})["fusion"] == {"cluster_distance": 0.5, "identity_radius": 0.2}
    with pytest.raises(ConfigError, match=r"backend\.fusion\.identity_radius"):
        merged_config({"fusion": {"identity_radius": "abc"}})
    with pytest.raises(ConfigError, match=r"backend\.fusion\.cluster_distance"):
        merged_config({"fusion": {"cluster_distance": -1}})
    with pytest.raises(ConfigError, match=r"'backend\.fusion' has unknown key 'radius'"):
        merged_config({"fusion": {"radius": 0.3}})


def test_a_megabyte_of_garbage_messages_writes_one_line(scene, tmp_path, caplog):
    """A packet with a valid header and a megabyte of garbage messages: every message counted,
    one warning for the packet, later ones within a second held back and counted."""
    import logging

    chair, _, cams = scene
    b = Backend(CFG, [chair], cams, out_path=tmp_path / "T.jsonl")
    garbage = [bytes([i % 251]) * 84 for i in range(12000)]  # 12000 x 84 bytes, about 1 MB
    with caplog.at_level(logging.WARNING, logger="runtime.backend.node"):
        for seq in range(3):
            b.receive(objects_key(0), FramePacket(0, seq, float(seq), garbage).encode())
    b.close()
    assert b.counters.malformed_messages == 3 * 12000
    lines = [r for r in caplog.records if "object messages" in r.getMessage()]
    assert len(lines) == 1 and "dropped 12000 of 12000 object messages" in lines[0].getMessage()


def test_the_inbox_is_bounded_in_bytes():
    from runtime.transport import InProcessBus, InProcessTransport

    bus = InProcessBus()
    rx, tx = InProcessTransport(bus, queue_bytes=10_000), InProcessTransport(bus)
    rx.subscribe("edgemap/sensors/*/objects")
    for _ in range(5):
        tx.publish("edgemap/sensors/0/objects", b"x" * 3000)
    assert rx.dropped_full == 2  # three fit in 10 kB
    assert rx.receive(0.01) is not None
    tx.publish("edgemap/sensors/0/objects", b"x" * 3000)  # room again for one
    assert rx.dropped_full == 2


@pytest.mark.parametrize("stamp", [1e9, -1e9])
def test_a_stamp_far_from_the_others_changes_nothing(scene, tmp_path, stamp):
    """One well-formed packet of a calibrated sensor, stamped far in the future (or past), is
    dropped as an outlier: the valid stream gives the same tracks and nothing is late after it."""
    chair, _, cams = scene
    cfg = {**CFG, "sync": {**CFG.get("sync", {}), "max_lag_s": 1.0, "timeout_s": 2.0, "alive_s": 5.0}}
    runs = {}
    for name, poison in (("clean", False), ("poisoned", True)):
        b = Backend(cfg, [chair], cams, out_path=tmp_path / f"{name}.jsonl")
        for k in range(4):
            if poison and k == 2:
                bad = FramePacket.from_messages(0, 99, stamp, [message(chair, cams[0], pose(0, 0), 99, stamp)])
                b.receive(objects_key(0), bad.encode())
            send(b, cams, k, [(chair, pose(0.1 * k, 0))])
        b.flush()
        b.close()
        runs[name] = (tmp_path / f"{name}.jsonl").read_text(), b.sync.stats
    assert runs["poisoned"][0] == runs["clean"][0]
    assert runs["poisoned"][1].outlier == 1 and runs["poisoned"][1].late == 0
