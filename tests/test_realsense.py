"""RealSenseSource on recordings made here: a pyrealsense2 software device, two software
sensors (depth z16, colour), rs.recorder writing a ROS 2 .db3 file, played back through
the source and compared with what was written."""
from __future__ import annotations

import contextlib
import gc
import json
import sqlite3
import time

import numpy as np
import pytest

rs = pytest.importorskip("pyrealsense2")

from runtime.sources import Frame, RealSenseError, RealSenseSource  # noqa: E402

W, H = 64, 48
STAMPS_MS = [1000.0, 1033.25, 1066.5, 1099.75, 1133.0]
BOX = (slice(10, 30), slice(20, 40))  # rows, columns of the 1.0 m box in depth pixels
T_WORLD_CAM = [[0.0, -1.0, 0.0, 1.0], [1.0, 0.0, 0.0, 2.0], [0.0, 0.0, 1.0, 3.0], [0.0, 0.0, 0.0, 1.0]]


def depth_m() -> np.ndarray:
    """(H, W) the scene in depth pixels: a wall at 1.5 m, a box face at 1.0 m."""
    d = np.full((H, W), 1.5)
    d[BOX] = 1.0
    return d


def color(i: int) -> np.ndarray:
    """(H, W, 3) RGB of frame i: R constant, G a ramp along u, B the frame index."""
    c = np.zeros((H, W, 3), np.uint8)
    c[..., 0] = 200
    c[..., 1] = 3 * np.arange(W)[None]
    c[..., 2] = 10 * i + 5
    return c


def intrinsics(fx, fy, ppx, ppy):
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = W, H, fx, fy, ppx, ppy
    intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
    return intr


def stream(kind, uid, fmt, bpp, intr):
    s = rs.video_stream()
    s.type, s.index, s.uid, s.width, s.height, s.fps, s.bpp, s.fmt = kind, 0, uid, W, H, 30, bpp, fmt
    s.intrinsics = intr
    return s


def push(sensor, profile, pixels, bpp, i):
    f = rs.software_video_frame()
    f.pixels, f.bpp, f.stride = pixels, bpp, W * bpp
    f.timestamp, f.domain, f.frame_number = STAMPS_MS[i], rs.timestamp_domain.hardware_clock, i
    f.profile = profile.as_video_stream_profile()
    sensor.on_video_frame(f)


def record(path, depth_intr, color_intr, units=0.001, translation=(0.0, 0.0, 0.0), color_fmt="rgb8",
           with_color=True):
    """Write a 5-frame recording of the scene; returns the path."""
    dev = rs.software_device()
    ds = dev.add_sensor("Depth")
    dp = ds.add_video_stream(stream(rs.stream.depth, 0, rs.format.z16, 2, depth_intr))
    ds.add_read_only_option(rs.option.depth_units, units)
    sensors, profiles = [ds], [dp]
    if with_color:
        cs = dev.add_sensor("Color")
        cp = cs.add_video_stream(stream(rs.stream.color, 1, getattr(rs.format, color_fmt), 3, color_intr))
        ext = rs.extrinsics()
        ext.rotation, ext.translation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], list(translation)
        dp.register_extrinsics_to(cp, ext)
        sensors.append(cs)
        profiles.append(cp)
    recorder = rs.recorder(str(path), dev)
    queue = rs.frame_queue(20)
    for s, p in zip(sensors, profiles):
        s.open(p)
        s.start(queue)
    z16 = np.round(depth_m() / units).astype(np.uint16)
    kept = []  # frame buffers stay alive until the recorder has written them
    for i in range(len(STAMPS_MS)):
        kept.append(z16.copy())
        push(ds, dp, kept[-1], 2, i)
        if with_color:
            c = color(i) if color_fmt == "rgb8" else np.ascontiguousarray(color(i)[..., ::-1])
            kept.append(c)
            push(cs, cp, c, 3, i)
    # Every frame has to have passed the recorder before the sensors stop: check that each one
    # came out at its far end (in pyrealsense2 2.59 they all have by the time the pushes return).
    expected, got, deadline = len(STAMPS_MS) * len(sensors), 0, time.monotonic() + 20.0
    while got < expected and time.monotonic() < deadline:
        if queue.poll_for_frame():
            got += 1
        else:
            time.sleep(0.005)
    assert got == expected, f"the software sensors delivered {got} of {expected} frames"
    for s in sensors:
        s.stop()
        s.close()
    del recorder, queue, sensors, profiles, ds, dev
    if with_color:
        del cs, cp
    gc.collect()  # the recorder writes the file out when it is destroyed
    wait_for_file(path, len(STAMPS_MS), with_color)
    return path


def wait_for_file(path, n, with_color, timeout_s=20.0):
    """Wait until the .db3 (rosbag2 sqlite) holds n image messages per stream.

    The recorder writes from its own thread and writes out what is pending when it is
    destroyed. Counting the rows tells a short file from a playback that loses frames."""
    want = {"Depth_0": n, **({"Color_0": n} if with_color else {})}
    deadline, got = time.monotonic() + timeout_s, {}
    while time.monotonic() < deadline:
        try:
            with contextlib.closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as con:
                rows = con.execute("select t.name, count(*) from messages m join topics t on m.topic_id = t.id "
                                   "where t.name like '%/image/data/%' group by t.name").fetchall()
            got = {s: sum(c for name, c in rows if f"/{s}/" in name) for s in want}
        except sqlite3.Error:
            got = {}
        if got == want:
            return
        time.sleep(0.05)
    raise AssertionError(f"{path} holds {got} image messages, expected {want}")


@pytest.fixture
def calibration(tmp_path):
    p = tmp_path / "cam7.yaml"
    p.write_text("sensor_id: 7\nT_world_cam: " + json.dumps(np.ravel(T_WORLD_CAM).tolist()) + "\n")
    return p


@pytest.fixture(scope="module")
def shared_geometry(tmp_path_factory):
    """Depth and colour with the same intrinsics and no offset (already aligned)."""
    intr = intrinsics(50.0, 51.0, 31.5, 23.5)
    return record(tmp_path_factory.mktemp("rs") / "same.db3", intr, intr)


@pytest.fixture(scope="module")
def offset_geometry(tmp_path_factory):
    """Colour with longer focal lengths, shifted principal point and a 10 cm baseline, BGR pixels
    and depth units of 0.5 mm: the source has to align, reorder and scale."""
    return record(tmp_path_factory.mktemp("rs") / "offset.db3", intrinsics(50.0, 50.0, 31.5, 23.5),
                  intrinsics(60.0, 60.0, 33.0, 22.0), units=0.0005, translation=(0.1, 0.0, 0.0),
                  color_fmt="bgr8")


def test_shared_geometry_frames(shared_geometry, calibration):
    frames = list(RealSenseSource(calibration, shared_geometry))
    assert len(frames) == len(STAMPS_MS)
    for i, f in enumerate(frames):
        assert isinstance(f, Frame) and f.seq == i
        assert f.sensor_id == 7
        np.testing.assert_allclose(f.T_world_cam, T_WORLD_CAM)
        np.testing.assert_allclose(f.K, [[50.0, 0, 31.5], [0, 51.0, 23.5], [0, 0, 1]])
        np.testing.assert_array_equal(f.dist, np.zeros(5))
        assert f.depth_m.dtype == np.float32 and f.depth_m.shape == (H, W)
        # Every pixel: same geometry needs no resampling, so there are no alignment holes.
        np.testing.assert_allclose(f.depth_m, depth_m(), atol=1e-4)
        assert f.color.dtype == np.uint8
        np.testing.assert_array_equal(f.color, color(i))
    np.testing.assert_allclose([f.stamp for f in frames], np.array(STAMPS_MS) / 1000.0, atol=1e-9)
    assert np.all(np.diff([f.stamp for f in frames]) > 0)


def in_box(ud, vd, grow=0.0) -> np.ndarray:
    """Whether depth-pixel coordinates fall in the box's pixels, the box grown by `grow` px."""
    rows, cols = BOX
    return ((ud > cols.start - 0.5 - grow) & (ud < cols.stop - 0.5 + grow)
            & (vd > rows.start - 0.5 - grow) & (vd < rows.stop - 0.5 + grow))


def expected_aligned(K_d, K_c, t, margin=1.5) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) depth in colour pixels and (H, W) bool of the pixels to compare.

    A colour pixel's ray meets the box plane (z 1.0) and the wall (z 1.5); each point, moved
    into the depth camera (the extrinsics are depth -> colour, p_c = p_d + t), lands on a depth
    pixel. The pixel shows the box if the box point lands in the box, else the wall, unless
    the wall point is hidden from the depth camera by the box (a shadow: no depth). Pixels
    within `margin` depth pixels of an edge, where resampling decides, are not compared."""
    v, u = np.mgrid[0:H, 0:W].astype(float)
    to_depth = []
    for z in (1.0, 1.5):
        x, y = (u - K_c[0, 2]) / K_c[0, 0] * z - t[0], (v - K_c[1, 2]) / K_c[1, 1] * z - t[1]
        to_depth.append((K_d[0, 0] * x / z + K_d[0, 2], K_d[1, 1] * y / z + K_d[1, 2]))
    (ub, vb), (uw, vw) = to_depth
    box = in_box(ub, vb)
    want = np.where(box, 1.0, 1.5)
    near_box_edge = in_box(ub, vb, margin) & ~in_box(ub, vb, -margin)
    wall_hidden = ~box & in_box(uw, vw, margin)
    inside = (uw > margin) & (uw < W - 1 - margin) & (vw > margin) & (vw < H - 1 - margin)
    return want, inside & ~near_box_edge & ~wall_hidden


def test_offset_geometry_is_aligned_to_colour(offset_geometry, calibration):
    frames = list(RealSenseSource(calibration, offset_geometry))
    assert len(frames) == len(STAMPS_MS)
    K_d = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    K_c = np.array([[60.0, 0, 33.0], [0, 60.0, 22.0], [0, 0, 1]])
    want, interior = expected_aligned(K_d, K_c, (0.1, 0.0, 0.0))
    assert interior.sum() > 0.6 * H * W and (interior & (want == 1.0)).sum() > 200
    for i, f in enumerate(frames):
        np.testing.assert_allclose(f.K, K_c)  # the colour camera's: depth is in its pixels
        np.testing.assert_allclose(f.depth_m[interior], want[interior], atol=1e-3)  # units 0.5 mm read
        np.testing.assert_array_equal(f.color, color(i))  # BGR recording, RGB frame
    # The box covers more colour pixels than depth pixels (fx 60 vs 50): alignment happened.
    assert (np.abs(frames[0].depth_m - 1.0) < 1e-3).sum() > 20 * 20
    assert np.all(np.diff([f.stamp for f in frames]) > 0)


def test_max_frames_and_replay(shared_geometry, calibration):
    src = RealSenseSource(calibration, shared_geometry, max_frames=3)
    assert [f.seq for f in src] == [0, 1, 2]
    # Each iteration plays the recording again from its start.
    again = list(RealSenseSource(calibration, shared_geometry))
    assert [f.seq for f in again] == list(range(len(STAMPS_MS)))
    np.testing.assert_array_equal(again[0].color, color(0))


def test_json_calibration_with_nested_matrix(shared_geometry, tmp_path):
    p = tmp_path / "cam.json"
    p.write_text(json.dumps({"sensor_id": 0, "T_world_cam": T_WORLD_CAM}))
    src = RealSenseSource(p, shared_geometry, max_frames=1)
    assert src.sensor_id == 0
    np.testing.assert_allclose(next(iter(src)).T_world_cam, T_WORLD_CAM)


@pytest.mark.parametrize("text, field", [
    ("T_world_cam: " + json.dumps(np.eye(4).ravel().tolist()), "sensor_id"),
    ("sensor_id: -1\nT_world_cam: " + json.dumps(np.eye(4).ravel().tolist()), "sensor_id"),
    ("sensor_id: cam\nT_world_cam: " + json.dumps(np.eye(4).ravel().tolist()), "sensor_id"),
    ("sensor_id: 1", "T_world_cam"),
    ("sensor_id: 1\nT_world_cam: [1, 0, 0]", "T_world_cam"),
    ("sensor_id: 1\nT_world_cam: " + json.dumps((2 * np.eye(4)).ravel().tolist()), "T_world_cam"),
    ("sensor_id: 1\nT_world_cam: [a, b]", "T_world_cam"),
    ("[1, 2]", "-"),
    ("sensor_id: [1\n", "-"),
])
def test_bad_calibration_names_file_and_field(tmp_path, text, field):
    p = tmp_path / "bad_calib.yaml"
    p.write_text(text)
    with pytest.raises(RealSenseError) as e:
        RealSenseSource(p)
    assert e.value.field == field and "bad_calib.yaml" in str(e.value) and f"'{field}'" in str(e.value)


def test_missing_files_are_named(tmp_path, calibration):
    with pytest.raises(RealSenseError, match="nowhere.yaml"):
        RealSenseSource(tmp_path / "nowhere.yaml")
    with pytest.raises(RealSenseError, match=r"gone\.db3: field 'recording'"):
        RealSenseSource(calibration, tmp_path / "gone.db3")


def test_recording_without_colour_is_refused(tmp_path, calibration):
    intr = intrinsics(50.0, 50.0, 31.5, 23.5)
    path = record(tmp_path / "depth_only.db3", intr, intr, with_color=False)
    with pytest.raises(RealSenseError, match=r"depth_only\.db3: field 'recording'"):
        list(RealSenseSource(calibration, path))


def test_live_without_camera_names_the_device(calibration):
    if rs.context().query_devices().size() > 0:
        pytest.skip("a RealSense camera is connected: this test is for machines without one")
    with pytest.raises(RealSenseError, match="RealSense camera: field 'device'"):
        list(RealSenseSource(calibration, width=64, height=48))


def test_a_slow_consumer_gets_every_frame(shared_geometry, calibration):
    """Playback is not in real time: the reader waits for the consumer, so a node that takes
    longer per frame than the recording's frame interval (33 ms) still gets every frame, once,
    in order (a real-time playback would skip frames to keep up)."""
    frames = []
    for f in RealSenseSource(calibration, shared_geometry):
        frames.append(f)
        time.sleep(0.1)  # the slow node
    assert [f.seq for f in frames] == list(range(len(STAMPS_MS)))
    for i, f in enumerate(frames):
        np.testing.assert_array_equal(f.color, color(i))
    np.testing.assert_allclose([f.stamp for f in frames], np.array(STAMPS_MS) / 1000.0, atol=1e-9)
