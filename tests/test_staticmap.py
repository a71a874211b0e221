"""The static map: the edge's labelled static view, the StaticPacket, the backend's voxel map,
MAP.ply / MAP.json, carving, objects and people left out, restart. Scenes are rendered here
with Open3D's ray caster: a floor, a cabinet, a box that moves, a person."""
import json

import numpy as np
import open3d as o3d
import pytest
import trimesh

from backend_helpers import make_chair, pose
from edgemap.calibration import Camera
from edgemap.geometry import invert_T, make_T
from edgemap.messages import MessageError
from runtime.backend.node import Backend, static_state_path
from runtime.backend.staticmap import StaticMap
from runtime.edge.staticcloud import StaticCloud, StaticCloudConfig, scene_labels, view_change
from runtime.sources import Frame
from runtime.transport import (STATIC_LABELS, FramePacket, StaticPacket, objects_key, static_key)

W, H = 160, 120
K = np.array([[80.0, 0, 79.5], [0, 80.0, 59.5], [0, 0, 1]])
FLOOR = STATIC_LABELS.index("floor")
CABINET = ((1.0, -1.0), (0.6, 0.4, 1.0))  # centre on the floor, size
BOX = (0.5, 0.5, 0.9)


def _box(centre_xy, size) -> trimesh.Trimesh:
    b = trimesh.creation.box(extents=size)
    b.apply_translation([centre_xy[0], centre_xy[1], size[2] / 2])
    return b


def _floor() -> trimesh.Trimesh:
    f = trimesh.creation.box(extents=(5.0, 5.0, 0.1))
    f.apply_translation([0, 0, -0.05])
    return f


def cameras(n: int = 3) -> dict[int, Camera]:
    """Cameras 2.2 m high on a 2.8 m circle, looking at the middle of the floor."""
    out = {}
    for i in range(n):
        a = 2 * np.pi * (i + 0.5) / n
        c = np.array([2.8 * np.cos(a), 2.8 * np.sin(a), 2.2])
        z = np.array([0, 0, 0.3]) - c
        z /= np.linalg.norm(z)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        out[i] = Camera(i, K, make_T(np.stack([x, np.cross(z, x), z], 1), c), W, H)
    return out


def render(meshes: list, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Planar depth (H, W) of the meshes and the index of the mesh each pixel sees (-1: none)."""
    scene = o3d.t.geometry.RaycastingScene()
    ids = [scene.add_triangles(o3d.core.Tensor(np.asarray(m.vertices, np.float32)),
                               o3d.core.Tensor(np.asarray(m.faces, np.uint32))) for m in meshes]
    rays = scene.create_rays_pinhole(o3d.core.Tensor(K), o3d.core.Tensor(invert_T(cam.T_world_cam)), W, H)
    hit = scene.cast_rays(rays)
    t = hit["t_hit"].numpy()
    r = rays.numpy()
    pts = r[..., :3] + r[..., 3:] * np.where(np.isfinite(t), t, 0)[..., None]
    z = (pts.reshape(-1, 3) - cam.T_world_cam[:3, 3]) @ cam.T_world_cam[:3, 2]
    depth = np.where(np.isfinite(t), z.reshape(H, W), 0).astype(np.float32)
    gid = hit["geometry_ids"].numpy().astype(np.int64)
    which = np.full(gid.shape, -1)
    for i, g in enumerate(ids):
        which[(gid == g) & np.isfinite(t)] = i
    return depth, which


def view(cam: Camera, meshes: list, excluded: tuple = (), stamp: float = 0.0, seq: int = 0) -> StaticPacket:
    """The edge's StaticPacket of a rendered frame; `excluded`: indices of meshes the edge
    detected (objects, people), whose pixels it clears."""
    depth, which = render(meshes, cam)
    frame = Frame(cam.sensor_id, stamp, np.zeros((H, W, 3), np.uint8), depth, K, np.zeros(0), cam.T_world_cam, seq=seq)
    plane = np.array([0, 0, 1.0, 0.0])  # the floor z = 0 in the world, into the camera frame
    T = cam.T_world_cam
    n = T[:3, :3].T @ plane[:3]
    plane_cam = np.array([*n, plane[3] + plane[:3] @ T[:3, 3]])
    exclude = np.isin(which, list(excluded))
    return StaticCloud(StaticCloudConfig(stride=2), 0).make(frame, exclude, plane_cam)


def integrate(smap: StaticMap, cams, meshes, excluded=(), rounds: int = 1, boxes=()):
    for r in range(rounds):
        for cam in cams.values():
            p = StaticPacket.decode(view(cam, meshes, excluded, stamp=float(r)).encode())
            smap.integrate(p.depth_m, p.labels, p.K, cam.T_world_cam, boxes)


def _distance(meshes, points: np.ndarray) -> np.ndarray:
    """Distance of each point to the nearest of the meshes' surfaces."""
    scene = o3d.t.geometry.RaycastingScene()
    for m in meshes:
        scene.add_triangles(o3d.core.Tensor(np.asarray(m.vertices, np.float32)),
                            o3d.core.Tensor(np.asarray(m.faces, np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def _in_box(points, centre_xy, size, above=0.1) -> np.ndarray:
    c = np.array([centre_xy[0], centre_xy[1]])
    return (np.all(np.abs(points[:, :2] - c) <= np.array(size[:2]) / 2 + 0.05, axis=1)
            & (points[:, 2] > above) & (points[:, 2] <= size[2] + 0.05))


def test_map_of_a_floor_and_a_cabinet_is_written_to_the_spec(tmp_path):
    static = [_floor(), _box(*CABINET)]
    smap = StaticMap()
    integrate(smap, cameras(), static, rounds=2)
    path, n = smap.write(tmp_path / "MAP.ply")
    assert n > 500
    # MAP.ply read by two PLY readers: x, y, z float and a uchar label per vertex, no faces.
    cloud = trimesh.load(path, process=False)
    raw = cloud.metadata["_ply_raw"]["vertex"]["data"]
    assert raw.dtype["label"] == np.uint8 and raw.dtype["x"] == np.float32 and len(cloud.vertices) == n
    pc = o3d.t.io.read_point_cloud(str(path))
    assert pc.point.positions.shape[0] == n and "label" in pc.point
    meta = json.loads((tmp_path / "MAP.json").read_text())
    assert meta == {"voxel_size": 0.05, "labels": list(STATIC_LABELS)} and "floor" in meta["labels"]
    pts, labels = np.asarray(cloud.vertices), raw["label"]
    # Every voxel on the scene's surfaces; the cabinet's top is there; the floor is labelled floor.
    assert np.mean(_distance(static, pts) <= 0.10) > 0.99
    top = (np.abs(pts[:, 0] - 1.0) < 0.25) & (np.abs(pts[:, 1] + 1.0) < 0.15) & (np.abs(pts[:, 2] - 1.0) < 0.08)
    assert top.sum() >= 5
    on_floor = np.abs(pts[:, 2]) <= 0.05
    assert on_floor.sum() > 300 and np.mean(labels[on_floor] == FLOOR) > 0.9
    assert np.mean(labels[pts[:, 2] > 0.2] != FLOOR) > 0.95


def test_a_box_that_moves_away_leaves_no_ghost():
    """An object the edge does not detect enters the map; once it has moved, the rays that now
    pass where it stood carve it out (free space, weights capped)."""
    a, b = (-0.8, 0.6), (0.6, 0.9)
    cams, smap = cameras(), StaticMap()
    integrate(smap, cams, [_floor(), _box(a, BOX)], rounds=3)
    pts, _ = smap.occupied()
    assert _in_box(pts, a, BOX).sum() > 20  # it was mapped where it stood
    integrate(smap, cams, [_floor(), _box(b, BOX)], rounds=6)
    pts, labels = smap.occupied()
    assert _in_box(pts, a, BOX).sum() == 0  # no ghost
    assert _in_box(pts, b, BOX).sum() > 20  # and it is mapped where it stands now
    where_a = np.all(np.abs(pts[:, :2] - a) <= 0.2, axis=1) & (np.abs(pts[:, 2]) <= 0.05)
    assert where_a.sum() > 5 and np.mean(labels[where_a] == FLOOR) > 0.8  # the floor it hid is mapped


def test_people_and_tracked_objects_are_not_in_the_map():
    person = trimesh.creation.capsule(height=1.2, radius=0.2)
    person.apply_translation([0.7, -0.2, 0.8])
    chair_at = (-0.6, -0.5)
    meshes = [_floor(), person, _box(chair_at, BOX)]
    T = pose(*chair_at)
    tracked = [(T, np.array([-0.25, -0.25, 0.0]), np.array([0.25, 0.25, 0.9]))]
    smap = StaticMap()
    # The person's pixels are cleared on the edge; the chair is missed there but tracked.
    integrate(smap, cameras(), meshes, excluded=(1,), rounds=2, boxes=tracked)
    pts, labels = smap.occupied(tracked)
    assert _in_box(pts, chair_at, BOX).sum() == 0
    near_person = (np.linalg.norm(pts[:, :2] - [0.7, -0.2], axis=1) < 0.35) & (pts[:, 2] > 0.1)
    assert near_person.sum() == 0
    assert np.mean(labels[np.abs(pts[:, 2]) <= 0.05] == FLOOR) > 0.9


def test_static_view_clears_the_detected_pixels_and_labels_walls():
    cam = cameras(1)[0]
    wall = trimesh.creation.box(extents=(0.1, 6.0, 3.0))
    wall.apply_translation([2.0, 0, 1.5])  # beyond the middle of the floor, seen by the camera
    meshes = [_floor(), wall, _box((0.0, 0.0), BOX)]
    p = view(cam, meshes, excluded=(2,))
    depth, which = render(meshes, cam)
    cells = which[1::2, 1::2][:p.depth_m.shape[0], :p.depth_m.shape[1]]
    assert p.depth_m.shape == (H // 2, W // 2)
    assert np.all(p.depth_m[cells == 2] == 0)  # the object is unknown, not floor or free space
    assert np.mean(p.labels[(cells == 0) & (p.depth_m > 0)] == FLOOR) > 0.95
    on_wall = (cells == 1) & (p.depth_m > 0)
    assert on_wall.sum() > 50 and np.mean(p.labels[on_wall] == STATIC_LABELS.index("wall")) > 0.8


def test_static_packet_round_trip_and_bad_packets():
    cam = cameras(1)[0]
    p = view(cam, [_floor()], stamp=3.0, seq=7)
    raw = p.encode()
    q = StaticPacket.decode(raw)
    assert (q.sensor_id, q.seq, q.stamp) == (0, 7, 3.0) and np.allclose(q.K, p.K, atol=1e-4)
    assert np.array_equal(q.labels, p.labels) and np.allclose(q.depth_m, p.depth_m, atol=0.0006)
    flipped = bytearray(raw)
    flipped[-3] ^= 0xFF
    for bad, what in [(raw[:10], "shorter"), (bytes(flipped), "crc"), (raw + b"x", "length"),
                      (b"\xb2" + raw[1:], "magic")]:
        with pytest.raises(MessageError, match=what):
            StaticPacket.decode(bad)
    wrong = StaticPacket(0, 0, 0.0, np.zeros((4, 4)), np.full((4, 4), len(STATIC_LABELS), np.uint8), K)
    with pytest.raises(MessageError, match="labels"):
        StaticPacket.decode(wrong.encode())


def test_backend_drops_and_counts_bad_static_packets(tmp_path):
    cams = cameras(1)
    backend = Backend({}, [make_chair(tmp_path / "chair")], cams, static_map_path=tmp_path / "MAP.ply")
    good = view(cams[0], [_floor()]).encode()
    for payload in (b"", good[:40], good[:-1] + bytes([good[-1] ^ 1]), b"\xb4" * 100):
        assert backend.receive(static_key(0), payload) == []
    assert backend.counters.malformed_static == 4 and backend.counters.static_packets == 0
    stranger = StaticPacket.decode(good)
    stranger.sensor_id = 9
    backend.receive(static_key(9), stranger.encode())
    assert backend.counters.unknown_sensor == 1
    backend.receive(static_key(0), good)
    backend.receive(objects_key(0), FramePacket(0, 0, 0.0).encode())
    backend.flush()
    backend.close()
    assert backend.counters.static_packets == 1 and backend.static_map.packets == 1
    assert (tmp_path / "MAP.ply").is_file() and (tmp_path / "MAP.json").is_file()


def _run(backend, cams, meshes, stamps):
    for s in stamps:
        for sid, cam in cams.items():
            backend.receive(static_key(sid), view(cam, meshes, stamp=s, seq=int(s)).encode())
            backend.receive(objects_key(sid), FramePacket(sid, int(s), float(s)).encode())
    backend.flush()
    backend.close()


def test_the_map_survives_a_backend_restart(tmp_path):
    cams, chair = cameras(), make_chair(tmp_path / "chair")
    state, out = tmp_path / "state.json", tmp_path / "MAP.ply"
    meshes = [_floor(), _box(*CABINET)]
    first = Backend({"sync": {"max_lag_s": None, "timeout_s": None}}, [chair], cams, state_path=state,
                    static_map_path=out)
    _run(first, cams, meshes, [1.0, 2.0])
    assert static_state_path(state).is_file()
    before, _ = first.static_map.occupied()
    again = Backend({"sync": {"max_lag_s": None, "timeout_s": None}}, [chair], cams, state_path=state,
                    static_map_path=out)
    assert again.static_map.packets == 0  # restored from the file, nothing integrated yet
    restored, _ = again.static_map.occupied()
    assert len(restored) == len(before) and np.allclose(np.sort(restored, 0), np.sort(before, 0))
    _run(again, cams, meshes, [3.0])
    after, _ = again.static_map.occupied()
    assert len(after) >= 0.9 * len(before)


def test_the_map_goes_out_as_a_ros2_point_cloud_at_its_write_period(tmp_path):
    """--static-map with the ROS 2 outputs: /edgemap/static_map (sensor_msgs/msg/PointCloud2) on
    both key conventions, once per write, decoded by rosbags into MAP.ply's points; and the same
    channel in the MCAP log, decoded by mcap_ros2."""
    import threading
    import time

    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from edgemap import ros2_types as rt
    from edgemap.message_log import McapMessageLog
    from runtime.backend import ros2
    from runtime.backend.staticmap import read_map
    from runtime.launch import free_tcp_port
    from runtime.transport import ZenohTransport

    cams, chair = cameras(2), make_chair(tmp_path / "chair")
    meshes = [_floor(), _box(*CABINET)]
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    got, lock = [], threading.Lock()
    now = [0.0]

    def keep(sample):
        with lock:
            got.append((str(sample.key_expr), sample.payload.to_bytes()))

    def wait(cond, what):
        deadline = time.monotonic() + 60
        while not cond():
            assert time.monotonic() < deadline, f"gave up waiting for {what}"
            time.sleep(0.02)

    def count(prefix):
        with lock:
            return len([k for k, _ in got if k.startswith(prefix)])

    cfg = {"sync": {"max_lag_s": None, "timeout_s": None}, "static_map": {"write_period_s": 5.0}}
    mlog = McapMessageLog(tmp_path / "log.mcap", describe=ros2.describe_sample)
    with ZenohTransport(listen=[endpoint]) as backend_side, ZenohTransport(connect=[endpoint]) as ros_side:
        subs = [ros_side.session.declare_subscriber(k, keep) for k in ("edgemap/static_map", "0/edgemap/static_map/*/*")]
        pub = ros2.ZenohRos2Publisher(backend_side.session, static_map=True)
        clock = lambda: now[0]  # noqa: E731 - the backend's monotonic clock, stepped 3 s a frame-set
        b = Backend(cfg, [chair], cams, clock=clock, message_log=mlog, static_map_path=tmp_path / "MAP.ply",
                    outputs=[ros2.Ros2Outputs(pub, mlog)])
        wait(lambda: all(p.matching_status.matching for p in pub.publishers(ros2.STATIC_TOPIC)), "the subscribers")
        tokens = [str(r.ok.key_expr) for r in ros_side.session.liveliness().get("@ros2_lv/**") if r.ok]
        for s in (1.0, 2.0, 3.0, 4.0):
            now[0] += 3.0  # writes at 6 s and 12 s (5 s period), not at 3 s and 9 s
            for sid, cam in cams.items():
                b.receive(static_key(sid), view(cam, meshes, stamp=s, seq=int(s)).encode())
                b.receive(objects_key(sid), FramePacket(sid, int(s), s).encode())
        b.flush()
        b.close()  # and the last write
        assert b.counters.frame_sets == 4
        wait(lambda: count("edgemap/static_map") == 3 and count("0/") == 3, "three writes on both keys")
        for s in subs:
            s.undeclare()
    assert any(t.endswith(f"/%edgemap%static_map/sensor_msgs::msg::dds_::PointCloud2_/{rt.type_hash(rt.POINTCLOUD)}"
                          "/::,10:,:,:,,") for t in tokens)
    centres, labels, _ = read_map(tmp_path / "MAP.ply")
    assert len(centres) > 300
    clouds = {k.split("/")[0]: rt.deserialize(p, rt.POINTCLOUD) for k, p in got}  # the last of each convention
    for cloud in clouds.values():
        assert cloud.header.frame_id == "world" and cloud.height == 1 and cloud.width == len(centres)
        assert [(f.name, f.offset, f.datatype) for f in cloud.fields] == [
            ("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("label", 12, 2)]
        pts = np.frombuffer(cloud.data.tobytes(), ros2.STATIC_POINT)
        assert np.array_equal(np.stack([pts["x"], pts["y"], pts["z"]], 1), centres.astype(np.float32))
        assert np.array_equal(pts["label"], labels)
    with open(tmp_path / "log.mcap", "rb") as f:
        logged = [(s.name, m) for s, c, _, m in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages()
                  if c.topic == ros2.STATIC_TOPIC]
    assert len(logged) == 3 and logged[-1][0] == rt.POINTCLOUD
    last = logged[-1][1]
    assert last.width == len(centres) and bytes(last.data) == clouds["edgemap"].data.tobytes()


def _frame(cam, meshes, stamp):
    depth, which = render(meshes, cam)
    return Frame(cam.sensor_id, stamp, np.zeros((H, W, 3), np.uint8), depth, K, np.zeros(0), cam.T_world_cam), which


def test_static_view_is_sent_on_change_or_keepalive():
    """One look a second; a view goes out first, then only when the scene changed (the box
    moved away) or the keepalive passed; a person stepping in front (cleared pixels) is no change."""
    cam = cameras(1)[0]
    cloud = StaticCloud(StaticCloudConfig(stride=2, period_s=1.0, keepalive_s=5.0), 0)
    box, gone = [_floor(), _box((0.0, 0.0), BOX)], [_floor()]
    sent = []
    for stamp in range(12):
        meshes = box if stamp < 3 else gone
        frame, which = _frame(cam, meshes, float(stamp))
        person = np.zeros(which.shape, bool)
        if stamp == 5:
            person[:, W // 3:W // 2] = True  # a person in front of the floor
        if cloud.make(frame, person, None) is not None:
            sent.append(stamp)
    assert sent == [0, 3, 8] and cloud.looks == 12 and cloud.sent == 3
    same = np.full((4, 4), 2.0)
    assert view_change(same, same + 0.01, 0.05) == 0.0 and view_change(same, same + 0.2, 0.05) == 1.0
    assert view_change(np.zeros((4, 4)), same, 0.05) == 1.0 and view_change(same, np.zeros((4, 4)), 0.05) == 0.0


def test_static_view_takes_the_segmenters_static_classes():
    """A segmenter with floor, wall and ceiling labels the view (its other classes: other); the
    published 4-class one does not, and geometry labels the view."""
    cam = cameras(1)[0]
    frame, which = _frame(cam, [_floor()], 0.0)
    with_static = ["background", "chair", "table", "person", "floor", "wall", "ceiling"]
    seg = np.full((H, W), with_static.index("wall"), np.uint8)
    seg[H // 2:] = with_static.index("background")
    scene = scene_labels(with_static, seg)
    assert scene_labels(["background", "chair", "table", "person"], seg[:, :] * 0) is None
    p = StaticCloud(StaticCloudConfig(stride=2), 0).make(frame, None, None, scene)
    assert np.all(p.labels[:H // 4 - 1] == STATIC_LABELS.index("wall"))
    assert np.all(p.labels[H // 4 + 1:] == STATIC_LABELS.index("other"))


def test_grid_snapshot_has_open3d_voxel_layout():
    smap = StaticMap()
    integrate(smap, cameras(), [_floor(), _box(*CABINET)])
    snap = smap.snapshot()
    coords, _ = smap.grid.voxel_coordinates_and_flattened_indices()
    ours = snap.voxel_indices() * smap.voxel_size
    assert np.allclose(np.sort(ours, 0), np.sort(coords.numpy(), 0), atol=1e-5)
    centres, labels = snap.occupied()
    assert len(centres) > 300 and (labels == FLOOR).any()


def test_the_map_is_written_off_the_frame_set_loop(tmp_path, monkeypatch):
    """A write that has not finished does not hold up the frame-sets: they go on while the writer
    thread is blocked, and the finished map reaches the outputs at the next frame-set (and all
    writes before close returns)."""
    import threading

    from runtime.backend import staticmap

    release, started = threading.Event(), threading.Event()
    real = staticmap.GridSnapshot.write

    def slow(self, path, boxes=()):
        started.set()
        assert release.wait(60)
        return real(self, path, boxes)

    monkeypatch.setattr(staticmap.GridSnapshot, "write", slow)

    class Taker:
        def __init__(self):
            self.maps, self.threads = [], set()

        def log_static_map(self, centres, labels, voxel_size):
            self.maps.append(len(centres))
            self.threads.add(threading.current_thread())

        def log_frame(self, backend, result):
            pass

        def close(self):
            pass

    cams, taker, now = cameras(1), Taker(), [0.0]
    cfg = {"sync": {"max_lag_s": None, "timeout_s": None}, "static_map": {"write_period_s": 1.0}}
    b = Backend(cfg, [make_chair(tmp_path / "chair")], cams, clock=lambda: now[0], static_map_path=tmp_path / "MAP.ply",
                outputs=[taker])
    meshes = [_floor(), _box(*CABINET)]
    for s in (1.0, 2.0, 3.0):
        now[0] += 2.0
        b.receive(static_key(0), view(cams[0], meshes, stamp=s, seq=int(s)).encode())
        b.receive(objects_key(0), FramePacket(0, int(s), s).encode())
    b.flush()
    assert started.wait(60) and b.counters.frame_sets == 3 and taker.maps == []  # frame-sets went on
    release.set()
    b.close()
    assert len(taker.maps) >= 2 and taker.threads == {threading.main_thread()}
    assert (tmp_path / "MAP.ply").is_file()


def test_the_grid_state_file_is_open3ds_own_format(tmp_path):
    """StaticMap.save (a snapshot written in any thread) gives the arrays Open3D's
    VoxelBlockGrid.save writes, and Open3D's load reads it back into the same map."""
    smap = StaticMap()
    integrate(smap, cameras(), [_floor(), _box(*CABINET)])
    smap.grid.save(str(tmp_path / "open3d.npz"))
    smap.save(tmp_path / "ours.npz")
    theirs, ours = np.load(tmp_path / "open3d.npz"), np.load(tmp_path / "ours.npz")
    assert sorted(ours.keys()) == sorted(theirs.keys())
    order = lambda z: np.lexsort(z["key"].T)
    for k in theirs.keys():
        a, b = theirs[k], ours[k]
        if k == "key" or k.startswith("value_"):
            a, b = a[order(theirs)], b[order(ours)]
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b), k
    again = StaticMap.load(tmp_path / "ours.npz")
    (c0, l0), (c1, l1) = smap.occupied(), again.occupied()
    assert len(c0) > 300 and np.array_equal(c0[np.lexsort(c0.T)], c1[np.lexsort(c1.T)])


def test_a_backend_stopped_right_after_a_frame_set_restores_all_it_saved(tmp_path, monkeypatch):
    """Stopped (close) right after its last frame-set, with the state writer still busy: close
    waits until the tracks, sub-maps and the static map's grid of that frame-set are on disk,
    and a new backend restores exactly them. The grid's period is long, so only the stop saves it."""
    import time

    from backend_helpers import message
    from runtime.backend import state as state_module
    from runtime.backend import staticmap

    slow_grid, slow_state = staticmap.GridSnapshot.save, state_module.save_state

    def late(real):
        def write(*args):
            time.sleep(0.3)  # the writer is still at it when close is called
            return real(*args)
        return write

    monkeypatch.setattr(staticmap.GridSnapshot, "save", late(slow_grid))
    monkeypatch.setattr(state_module, "save_state", late(slow_state))
    cams, chair = cameras(), make_chair(tmp_path / "chair")
    state, out = tmp_path / "state.json", tmp_path / "MAP.ply"
    cfg = {"sync": {"max_lag_s": None, "timeout_s": None}, "tracking": {"tau_track": 0.5},
           "static_map": {"state_period_s": 1e6}}
    meshes = [_floor(), _box(*CABINET)]
    first = Backend(cfg, [chair], cams, state_path=state, static_map_path=out)
    for k in range(3):
        for sid, cam in cams.items():
            first.receive(static_key(sid), view(cam, meshes, stamp=float(k), seq=k).encode())
            m = message(chair, cam, pose(-1.0 + 0.1 * k, 0.8), k, float(k))
            first.receive(objects_key(sid), FramePacket.from_messages(sid, k, float(k), [m]).encode())
    first.flush()
    first.close()  # integrates the views still waiting, then saves
    saved = json.loads(json.dumps(first.state()))
    before, labels_before = first.static_map.occupied()
    assert first.state_writer.written >= 1 and static_state_path(state).is_file()
    again = Backend(cfg, [chair], cams, state_path=state, static_map_path=out)
    assert saved["tracker"]["tracks"] and again.tracker.state() == saved["tracker"]
    assert again.sync.last_emitted == saved["last_emitted"] == 2.0
    restored, labels = again.static_map.occupied()
    o0, o1 = np.lexsort(before.T), np.lexsort(restored.T)
    assert len(before) > 300 and np.array_equal(before[o0], restored[o1])
    assert np.array_equal(labels_before[o0], labels[o1])
    again.close()
