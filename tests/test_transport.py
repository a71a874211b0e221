"""Frame packets and pub/sub: zenoh between two processes on loopback, and the in-process twin."""
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from runtime.launch import free_tcp_port
from edgemap.messages import MessageError, ObjectMessage, SegmentMessage
from runtime.transport import (ALL_OBJECTS, ALL_SEGMENTS, FramePacket, InProcessBus, InProcessTransport,
                               SegmentPacket, ZenohTransport, objects_key, segments_key)


def msg(sensor=3, seq=5, det=0):
    return ObjectMessage(sensor, seq, 1.5, 1, 1234, np.array([0.1, 0.2, 2.0]), np.array([0, 0, 0, 1.0]), 0.04,
                         np.eye(3) * 0.01, 0.8, 120, det)


def test_frame_packet_round_trip_and_errors():
    p = FramePacket.from_messages(3, 5, 1.5, [msg(det=0), msg(det=1)])
    data = p.encode()
    assert len(data) == 22 + 2 * 84
    q = FramePacket.decode(data)
    assert (q.sensor_id, q.seq, q.stamp, q.end_of_stream) == (3, 5, 1.5, False)
    assert [ObjectMessage.decode(m).detection for m in q.messages] == [0, 1]
    empty = FramePacket.decode(FramePacket(3, 6, 2.5).encode())
    assert empty.messages == []
    assert FramePacket.decode(FramePacket(3, 7, 2.5, end_of_stream=True).encode()).end_of_stream
    with pytest.raises(MessageError, match="count"):
        FramePacket.decode(data[:-10])
    bad = bytearray(data)
    bad[5] ^= 1
    with pytest.raises(MessageError, match="crc"):
        FramePacket.decode(bytes(bad))
    with pytest.raises(MessageError, match="magic"):
        FramePacket.decode(b"\x00" * 30)


def test_segment_packet_round_trip():
    pts = np.random.default_rng(0).uniform(-1, 1, (50, 3))
    p = SegmentPacket.from_messages(2, 9, 3.0, [SegmentMessage(2, 9, 3.0, 0, pts), SegmentMessage(2, 9, 3.0, 1, pts[:5])])
    q = SegmentPacket.decode(p.encode())
    segs = [SegmentMessage.decode(s) for s in q.segments]
    assert [len(s.points) for s in segs] == [50, 5]
    assert np.abs(segs[0].points - pts).max() < 1e-3
    with pytest.raises(MessageError):
        SegmentPacket.decode(p.encode()[:-3])


def test_in_process_transport_matches_keys():
    bus = InProcessBus()
    a, b = InProcessTransport(bus), InProcessTransport(bus)
    a.subscribe(ALL_OBJECTS)
    b.publish(objects_key(4), b"x")
    b.publish(segments_key(4), b"y")  # nobody subscribed
    assert a.receive(0.1) == ("edgemap/sensors/4/objects", b"x")
    assert a.receive(0.01) is None
    assert b.wait_for_subscribers(objects_key(1), 0.1) and not b.wait_for_subscribers(segments_key(1), 0.1)


PUBLISHER = textwrap.dedent("""
    import sys
    import numpy as np
    from edgemap.messages import ObjectMessage
    from runtime.transport import FramePacket, ZenohTransport, objects_key, segments_key
    sensor = int(sys.argv[2])
    with ZenohTransport(connect=[sys.argv[1]]) as t:
        assert t.wait_for_subscribers(objects_key(sensor), 20.0), "no subscriber"
        assert t.wait_for_subscribers(segments_key(sensor), 20.0), "no subscriber"
        for seq in range(10):
            m = ObjectMessage(sensor, seq, float(seq), 1, 77, np.array([seq, 0, 2.0]), np.array([0, 0, 0, 1.0]),
                              0.05, np.eye(3) * 0.01)
            t.publish(objects_key(sensor), FramePacket.from_messages(sensor, seq, float(seq), [m]).encode())
        t.publish(segments_key(sensor), b"not a packet")
        t.publish(objects_key(sensor), FramePacket(sensor, 10, 9.0, end_of_stream=True).encode())
""")


def test_zenoh_pub_sub_between_two_processes_on_loopback():
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with ZenohTransport(listen=[endpoint]) as sub:
        sub.subscribe(ALL_OBJECTS)
        sub.subscribe(ALL_SEGMENTS)
        procs = [subprocess.Popen([sys.executable, "-c", PUBLISHER, endpoint, str(s)]) for s in (1, 2)]
        got, ended, raw = {1: [], 2: []}, set(), []
        deadline = time.monotonic() + 60
        while ended != {1, 2} and time.monotonic() < deadline:
            sample = sub.receive(0.1)
            if sample is None:
                continue
            key, payload = sample
            if key.endswith("/segments"):
                raw.append(payload)
                continue
            p = FramePacket.decode(payload)
            assert key == objects_key(p.sensor_id)
            if p.end_of_stream:
                ended.add(p.sensor_id)
            else:
                got[p.sensor_id].append(ObjectMessage.decode(p.messages[0]).seq)
        codes = [p.wait(timeout=900) for p in procs]
        while (sample := sub.receive(0.5)) is not None:  # samples on the other key may trail
            raw.append(sample[1])
    assert codes == [0, 0]
    assert got == {1: list(range(10)), 2: list(range(10))}
    assert raw == [b"not a packet"] * 2
