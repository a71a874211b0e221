"""ROS 2 outputs: standard messages on Zenoh (decoded with rosbags) and an MCAP log whose every
channel decodes by its ros2msg schema (mcap_ros2's decoder); replays of such a log."""
import struct
import threading
import time

import numpy as np
import pytest

from backend_helpers import make_chair, make_table, pose, ring_cameras, wait_for
from edgemap import ros2_types as rt
from edgemap.message_log import McapMessageLog, read_mcap_messages
from edgemap.tracks import read_tracks
from runtime.backend import ros2
from runtime.backend.node import Backend
from runtime.launch import free_tcp_port
from runtime.transport import ZenohTransport, objects_key
from test_backend import CFG, send


@pytest.fixture
def scene(tmp_path):
    return make_chair(tmp_path / "chair"), make_table(tmp_path / "table"), ring_cameras(3)


def test_type_hashes_match_the_ros2_interfaces():
    # Values rosidl generates for these interfaces (rmw_zenoh's design.md shows the first): the
    # vision_msgs definitions written here hash like the real package's.
    assert rt.type_hash("std_msgs/msg/String") == \
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    assert rt.type_hash(rt.DETECTIONS) == \
        "RIHS01_793f5eab9595ac1c0da07873cc859db42eae51f0ee76056db8562515d830e018"
    assert ros2.ros2dds_key("/edgemap/tracks") == "edgemap/tracks"
    assert ros2.rmw_zenoh_key("/edgemap/tracks", rt.DETECTIONS, 3) == (
        "3/edgemap/tracks/vision_msgs::msg::dds_::Detection3DArray_/"
        "RIHS01_793f5eab9595ac1c0da07873cc859db42eae51f0ee76056db8562515d830e018")
    att = ros2.rmw_zenoh_attachment(7, 123, bytes(range(16)))
    assert len(att) == 33 and struct.unpack("<qqB", att[:17]) == (7, 123, 16) and att[17:] == bytes(range(16))


def test_a_zenoh_subscriber_receives_the_tracks_as_ros2_messages(scene):
    chair, table, cams = scene
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    got, lock = [], threading.Lock()

    def keep(sample):
        with lock:
            got.append((str(sample.key_expr), sample.payload.to_bytes(),
                        sample.attachment.to_bytes() if sample.attachment is not None else None))

    with ZenohTransport(listen=[endpoint]) as backend_side, ZenohTransport(connect=[endpoint]) as ros_side:
        subs = [ros_side.session.declare_subscriber(k, keep) for k in ("edgemap/tracks", "tf", "0/edgemap/tracks/*/*")]
        pub = ros2.ZenohRos2Publisher(backend_side.session)
        b = Backend(CFG, [chair, table], cams, outputs=[ros2.Ros2Outputs(pub)])
        wait_for(lambda: all(p.matching_status.matching for p in pub.publishers("/edgemap/tracks")), "the subscribers")
        T_chair, T_table = pose(1.0, 0.5, 30), pose(-0.5, -0.5, 100)
        for k in range(3):
            send(b, cams, k, [(chair, T_chair), (table, T_table)], segments=True)
        b.flush()
        n_frames = b.counters.frame_sets
        wait_for(lambda: len([g for g in got if g[0] == "edgemap/tracks"]) == n_frames, "every frame-set's tracks")
        wait_for(lambda: len([g for g in got if g[0].startswith("0/")]) == n_frames, "the rmw_zenoh copies")
        tokens = sorted(str(r.ok.key_expr) for r in ros_side.session.liveliness().get("@ros2_lv/**") if r.ok)
        zid = str(backend_side.session.zid())
        b.close()
        for s in subs:
            s.undeclare()
    tracks = [rt.deserialize(p, rt.DETECTIONS) for k, p, _ in got if k == "edgemap/tracks"]
    last = tracks[-1]
    assert last.header.frame_id == "world" and last.header.stamp.sec == 2
    by_class = {d.results[0].hypothesis.class_id: d for d in last.detections}
    assert set(by_class) == {"chair", "table"}
    for cls, T in (("chair", T_chair), ("table", T_table)):
        d = by_class[cls]
        p = d.results[0].pose.pose.position
        assert np.allclose([p.x, p.y, p.z], T[:3, 3], atol=1e-3)
        assert d.results[0].hypothesis.score == 1.0  # seen by all 3 cameras
        assert int(d.id) >= 1
    assert np.allclose([by_class["chair"].bbox.size.x, by_class["chair"].bbox.size.y, by_class["chair"].bbox.size.z],
                       [0.5, 0.5, 0.9], atol=1e-6)
    tf = [rt.deserialize(p, rt.TF) for k, p, _ in got if k == "tf"][-1]
    assert sorted(t.child_frame_id for t in tf.transforms) == sorted(
        f"edgemap/{d.results[0].hypothesis.class_id}_{d.id}" for d in last.detections)
    assert f"@ros2_lv/0/{zid}/0/0/NN/%/%/edgemap_backend" in tokens
    assert f"@ros2_lv/0/{zid}/0/1/MP/%/%/edgemap_backend/%edgemap%tracks/vision_msgs::msg::dds_::Detection3DArray_/" \
           f"{rt.type_hash(rt.DETECTIONS)}/::,10:,:,:,," in tokens and len(tokens) == 4
    rmw = [(k, p, a) for k, p, a in got if k.startswith("0/")]
    assert rmw[0][0] == ros2.rmw_zenoh_key("/edgemap/tracks", rt.DETECTIONS)
    assert [struct.unpack("<q", a[:8])[0] for _, _, a in rmw] == list(range(1, n_frames + 1))
    assert rmw[-1][1] == [p for k, p, _ in got if k == "edgemap/tracks"][-1]  # the same CDR bytes


def test_mcap_log_decodes_on_every_channel_and_replays(scene, tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    chair, table, cams = scene
    path = tmp_path / "log.mcap"
    mlog = McapMessageLog(path, describe=ros2.describe_sample)
    b = Backend(CFG, [chair, table], cams, out_path=tmp_path / "live.jsonl", message_log=mlog,
                outputs=[ros2.Ros2Outputs(message_log=mlog)])
    for k in range(3):
        send(b, cams, k, [(chair, pose(0.1 * k, 0, 0)), (table, pose(-1, 0, 0))], segments=True)
    b.receive(objects_key(0), b"junk")
    b.flush()
    b.close()

    counts, schemas, decoded = {}, {}, {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, m in reader.iter_decoded_messages():
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            schemas[channel.topic] = schema.name
            decoded.setdefault(channel.topic, []).append(m)
    assert schemas["/edgemap/tracks"] == "vision_msgs/msg/Detection3DArray"
    assert schemas["/tf"] == "tf2_msgs/msg/TFMessage" and schemas["/edgemap/markers"] == "visualization_msgs/msg/MarkerArray"
    for sid in cams:
        assert schemas[f"/edgemap/sensors/{sid}/objects"] == schemas[f"/edgemap/sensors/{sid}/segments"] == rt.SENSOR_PACKET
    assert counts["/edgemap/tracks"] == counts["/tf"] == b.counters.frame_sets
    frames = [m for m in decoded["/edgemap/sensors/1/objects"]]
    assert [m.decoded for m in frames] == [True] * 3 and [m.seq for m in frames] == [0, 1, 2]
    assert {o.object_id for o in frames[0].objects} == set(b.models) and all(o.valid for o in frames[0].objects)
    assert len(decoded["/edgemap/sensors/1/segments"][0].segments[0].points) == 200 * 3
    junk = decoded["/edgemap/sensors/0/objects"][-1]
    assert not junk.decoded and bytes(junk.data) == b"junk" and "shorter" in junk.error
    marker_types = {mk.type for ma in decoded["/edgemap/markers"] for mk in ma.markers}
    assert {ros2.CUBE, ros2.TEXT_VIEW_FACING, ros2.POINTS, ros2.TRIANGLE_LIST} <= marker_types
    assert decoded["/edgemap/markers"][0].markers[0].header.frame_id.startswith("edgemap/")

    samples = list(read_mcap_messages(path))  # only the received samples, bytes as received
    assert len(samples) == 3 * 3 * 2 + 1 and samples[-1][:2] == (objects_key(0), b"junk")
    r = Backend(CFG, [chair, table], cams, out_path=tmp_path / "replay.jsonl")
    r.replay(samples)
    assert read_tracks(tmp_path / "replay.jsonl") == read_tracks(tmp_path / "live.jsonl")


def test_markers_of_an_ended_track_are_deleted(scene):
    chair, table, cams = scene
    out = ros2.Ros2Outputs()
    b = Backend(dict(CFG, tracking=dict(tau_track=0.5, t_lost=1.0)), [chair, table], cams)
    seen = [out.messages(b, r) for k in range(2) for r in send(b, cams, k, [(chair, pose(0, 0, 0))])]
    meshes = [sum(m.type == ros2.TRIANGLE_LIST for m in msgs[2][2].markers) for msgs in seen]
    assert meshes == [1, 0]  # when the track appears, then every mesh_period_s (2 s)
    later = [out.messages(b, r) for k in range(2, 6) for r in send(b, cams, k, [])]
    deletes = [m for msgs in later for m in msgs[2][2].markers if m.action == ros2.DELETE]
    assert {m.ns for m in deletes} == {"edgemap/box", "edgemap/label", "edgemap/submap", "edgemap/mesh"}
    assert later[-1][0][2].detections == []


def test_config_errors_name_the_field():
    from edgemap.config import ConfigError

    with pytest.raises(ConfigError, match="backend.ros2"):
        ros2.settings({"ros2": {"keyz": []}})
    with pytest.raises(ConfigError, match="backend.ros2.keys"):
        ros2.settings({"ros2": {"keys": ["dds"]}})
    assert ros2.settings({}, True)["enabled"] and not ros2.settings({})["enabled"]


@pytest.mark.slow
def test_launch_with_ros2_and_mcap_then_replay_gives_the_same_tracks(tmp_path):
    """The command lines: `runtime launch --mcap --ros2` on the BEHAVE sample, then
    `runtime backend --replay` of its log (with --recording, as launch runs the backend)."""
    import subprocess
    import sys

    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from sample_paths import BEHAVE_SAMPLE, SAMPLE_CHAIR

    out, log_path = tmp_path / "T.jsonl", tmp_path / "T.mcap"
    cli = [sys.executable, "-m", "runtime.cli"]
    r = subprocess.run(cli + ["launch", "--source", str(BEHAVE_SAMPLE), "--object", str(SAMPLE_CHAIR), "--out", str(out),
                              "--mcap", str(log_path), "--ros2", "--gt-masks", "--gt-keypoints"],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout + r.stderr
    import json

    counters = json.loads(next(l for l in r.stdout.splitlines() if '"backend"' in l).split("] ", 1)[1])["backend"]
    assert counters["ros2_dropped"] == 0 and counters["frame_sets"] == 3
    with open(log_path, "rb") as f:
        topics = {}
        for _, channel, _, m in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            topics.setdefault(channel.topic, []).append(m)
    assert len(topics["/edgemap/tracks"]) == len(read_tracks(out)) == 3
    assert {d.results[0].hypothesis.class_id for d in topics["/edgemap/tracks"][-1].detections} == {"chair"}
    replayed = tmp_path / "R.jsonl"
    r = subprocess.run(cli + ["backend", "--object", str(SAMPLE_CHAIR), "--cameras", str(tmp_path / "T.calibration.json"),
                              "--replay", str(log_path), "--out", str(replayed), "--recording"],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout + r.stderr
    assert read_tracks(replayed) == read_tracks(out)
    r = subprocess.run(cli + ["backend", "--object", str(SAMPLE_CHAIR), "--cameras", str(tmp_path / "T.calibration.json"),
                              "--replay", str(log_path), "--out", str(replayed), "--ros2"],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 2 and "--ros2" in r.stderr and "--listen" in r.stderr


def test_ros2_defaults_are_runtime_yaml():
    from edgemap.config import CONFIG_DIR, load_config

    assert load_config(CONFIG_DIR / "runtime.yaml")["backend"]["ros2"] == ros2.DEFAULTS


def test_a_failing_publisher_costs_messages_not_the_backend(scene):
    chair, table, cams = scene

    class Broken:
        def publish(self, *a):
            raise RuntimeError("session closed")

        def close(self):
            pass

    out = ros2.Ros2Outputs(Broken())
    b = Backend(CFG, [chair, table], cams, outputs=[out])
    results = [r for k in range(2) for r in send(b, cams, k, [(chair, pose(0, 0, 0))])]
    assert len(results) == 2 and out.dropped == 2 * len(ros2.TOPICS)


def test_any_bytes_are_logged_and_read_back(tmp_path):
    from hypothesis import given, settings as hsettings, strategies as st

    from runtime.transport import FramePacket, segments_key

    valid = FramePacket(1, 2, 3.0).encode()

    @hsettings(max_examples=60, deadline=None)
    @given(st.binary(max_size=300), st.booleans(), st.integers(0, len(valid)))
    def check(noise, segments, cut):
        payload = valid[:cut] + noise
        fields = ros2.describe_sample(segments_key(1) if segments else objects_key(1), payload)
        assert isinstance(fields["decoded"], bool)
        path = tmp_path / "fuzz.mcap"
        log = McapMessageLog(path, describe=ros2.describe_sample)
        log.write(objects_key(1), payload, 5)
        log.close()
        assert list(read_mcap_messages(path)) == [(objects_key(1), payload, 5)]

    check()


def test_logs_of_bare_packet_bytes_replay_too(scene, tmp_path):
    from mcap.writer import Writer

    from runtime.transport import FramePacket

    samples = [(objects_key(s), FramePacket(s, 0, 0.0).encode(), 10 + s) for s in range(3)]
    path = tmp_path / "bare.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="test")
        ids = {k: w.register_channel(k, "edgemap.frame_packet.v1", 0) for k, _, _ in samples}
        for k, p, t in samples:
            w.add_message(ids[k], t, p, t)
        w.finish()
    assert list(read_mcap_messages(path)) == samples
