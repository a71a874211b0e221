"""The backend's outputs as standard ROS 2 messages, CDR-encoded with rosbags, on Zenoh keys a
ROS 2 system subscribes to (zenoh-bridge-ros2dds, or nodes on rmw_zenoh), and into the MCAP
message log. No ROS installation is needed; docs/backend.md, "ROS 2", gives the ROS 2 side.

Per processed frame-set, stamped with the frame-set stamp:

| topic | type | content |
|---|---|---|
| `/edgemap/tracks` | vision_msgs/msg/Detection3DArray | one Detection3D per reported track, frame `world` |
| `/tf` | tf2_msgs/msg/TFMessage | `world` -> `edgemap/<class>_<track id>` per reported track |
| `/edgemap/markers` | visualization_msgs/msg/MarkerArray | per track, in its tf frame: box, label, voxel sub-map, mesh |

With a static map (`--static-map`), each time the backend writes MAP.ply (its write period,
not per frame-set), stamped with the publish time:

| `/edgemap/static_map` | sensor_msgs/msg/PointCloud2 | the occupied voxels: x, y, z float32, label uint8, frame `world` |

Zenoh keys of a topic (both are declared; zenoh sends only where a subscriber matches):
- zenoh-bridge-ros2dds: the topic without its leading slash (`edgemap/tracks`);
- rmw_zenoh: `<domain id>/<topic without slash>/<DDS type name>/<RIHS01 type hash>`, with the
  33-byte attachment (sequence number, source timestamp, publisher GID) rmw_zenoh's
  subscriptions read, and liveliness tokens under `@ros2_lv` so `ros2 topic list` sees them.
"""
from __future__ import annotations

import colorsys
import hashlib
import logging
import struct
import time
from functools import lru_cache

import numpy as np
from scipy.spatial.transform import Rotation

from edgemap import ros2_types as rt
from edgemap.messages import MessageError, ObjectMessage, SegmentMessage
from runtime.transport import FramePacket, SegmentPacket

log = logging.getLogger(__name__)

TOPICS = {"/edgemap/tracks": rt.DETECTIONS, "/tf": rt.TF, "/edgemap/markers": rt.MARKERS}  # per frame-set
STATIC_TOPIC = "/edgemap/static_map"  # per static map write, when the backend keeps one
WORLD_FRAME = "world"
DEFAULTS = dict(enabled=False, domain_id=0, node_name="edgemap_backend", keys=["ros2dds", "rmw_zenoh"],
                mesh_period_s=2.0)
KEY_CONVENTIONS = ("ros2dds", "rmw_zenoh")
# rmw_zenoh's compact QoS text of a publisher token: the defaults, keep-last depth 10.
_RMW_ZENOH_QOS = "::,10:,:,:,,"

# visualization_msgs/msg/Marker constants
CUBE, POINTS, TEXT_VIEW_FACING, TRIANGLE_LIST = 1, 8, 9, 11
ADD, DELETE = 0, 2
# sensor_msgs/msg/PointField datatypes
UINT8, FLOAT32 = 2, 7
# A static map point as PointCloud2 data: the MAP.ply vertex layout (docs/formats/static_map.md), packed.
STATIC_POINT = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "u1")])


def settings(cfg_backend: dict, enabled: bool | None = None) -> dict:
    """The `backend.ros2` section with defaults; `enabled` (the --ros2 flag) wins when given."""
    from edgemap.config import ConfigError

    s = {**DEFAULTS, **(cfg_backend.get("ros2") or {})}
    unknown = set(s) - set(DEFAULTS)
    if unknown:
        raise ConfigError(f"runtime config: section 'backend.ros2' has unknown key(s) {sorted(unknown)}; "
                          f"known: {sorted(DEFAULTS)}")
    bad = [k for k in s["keys"] if k not in KEY_CONVENTIONS]
    if bad:
        raise ConfigError(f"runtime config: field 'backend.ros2.keys' has {bad}; known: {list(KEY_CONVENTIONS)}")
    if enabled is not None:
        s["enabled"] = bool(enabled) or bool(s["enabled"])
    return s


def track_frame(cls: str, track_id: int) -> str:
    return f"edgemap/{cls}_{int(track_id)}"


def track_colour(track_id: int) -> tuple[float, float, float]:
    """The rerun view's colour of a track (golden-ratio hue steps), as 0..1 floats."""
    return colorsys.hsv_to_rgb((track_id * 0.618034) % 1.0, 0.75, 0.95)


# ----------------------------------------------------------------------------- message builders

def _vec(v):
    return rt.msg("geometry_msgs/msg/Vector3", x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _point(v):
    return rt.msg("geometry_msgs/msg/Point", x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quat(R):
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return rt.msg("geometry_msgs/msg/Quaternion", x=float(x), y=float(y), z=float(z), w=float(w))


def _pose(position, orientation=None):
    """Pose at `position` with a Quaternion message (identity when None)."""
    return rt.msg("geometry_msgs/msg/Pose", position=_point(position),
                  orientation=orientation if orientation is not None else _constants()["identity"])


@lru_cache(maxsize=1)
def _constants() -> dict:
    """Message parts every marker shares, built once (message objects are only read when encoded)."""
    return dict(identity=rt.msg("geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=0.0, w=1.0),
                forever=rt.msg("builtin_interfaces/msg/Duration", sec=0, nanosec=0),
                no_mesh=rt.msg("visualization_msgs/msg/MeshFile", filename="", data=np.zeros(0, np.uint8)),
                clear=rt.msg("std_msgs/msg/ColorRGBA", r=1.0, g=1.0, b=1.0, a=0.0))


def _identity_pose():
    return _pose((0.0, 0.0, 0.0))


def _colour(rgb, a: float = 1.0):
    return rt.msg("std_msgs/msg/ColorRGBA", r=float(rgb[0]), g=float(rgb[1]), b=float(rgb[2]), a=float(a))


def static_cloud(seconds: float, centres: np.ndarray, labels: np.ndarray):
    """sensor_msgs/msg/PointCloud2 of the static map: one unordered row, 13 bytes a point."""
    rows = np.zeros(len(centres), STATIC_POINT)
    rows["x"], rows["y"], rows["z"], rows["label"] = centres[:, 0], centres[:, 1], centres[:, 2], labels
    fields = [rt.msg("sensor_msgs/msg/PointField", name=name, offset=STATIC_POINT.fields[name][1],
                     datatype=UINT8 if name == "label" else FLOAT32, count=1) for name in STATIC_POINT.names]
    return rt.msg(rt.POINTCLOUD, header=rt.header(seconds, WORLD_FRAME), height=1, width=len(rows), fields=fields,
                  is_bigendian=False, point_step=STATIC_POINT.itemsize, row_step=STATIC_POINT.itemsize * len(rows),
                  data=np.frombuffer(rows.tobytes(), np.uint8), is_dense=True)


def _marker(hdr, ns: str, mid: int, mtype: int, action: int = ADD, pose=None, scale=(1.0, 1.0, 1.0),
            colour=None, points=(), text: str = ""):
    c = _constants()
    return rt.msg(
        "visualization_msgs/msg/Marker", header=hdr, ns=ns, id=int(mid), type=mtype, action=action,
        pose=pose if pose is not None else _identity_pose(), scale=_vec(scale),
        color=colour if colour is not None else c["clear"], lifetime=c["forever"], frame_locked=True,
        points=list(points), colors=[], texture_resource="",
        texture=rt.msg("sensor_msgs/msg/CompressedImage", header=hdr, format="", data=np.zeros(0, np.uint8)),
        uv_coordinates=[], text=text, mesh_resource="", mesh_file=c["no_mesh"], mesh_use_embedded_materials=False)


class Ros2Outputs:
    """A backend output (`Backend(outputs=[...])`): turns each processed frame-set into the ROS 2
    messages of TOPICS and hands them to the publisher (Zenoh) and/or the MCAP message log."""

    def __init__(self, publisher=None, message_log=None, mesh_period_s: float = 2.0, clock=time.time_ns):
        self.publisher, self.message_log = publisher, message_log
        self.mesh_period_s = float(mesh_period_s)
        self.clock = clock
        self._live: dict[int, str] = {}  # track id -> its tf frame, as last published
        self._mesh_sent: dict[int, float] = {}  # track id -> frame-set stamp its mesh was last sent
        self._mesh_points: dict[str, list] = {}  # object name -> its TRIANGLE_LIST points
        self.dropped = 0  # messages the publisher failed to send

    def log_frame(self, backend, result) -> None:
        t_ns = self.clock()
        for topic, typename, message in self.messages(backend, result):
            self._send(topic, typename, message, t_ns)

    def log_static_map(self, centres, labels, voxel_size) -> None:
        """The static map as the backend has just written it (MAP.ply's points and labels)."""
        t_ns = self.clock()
        self._send(STATIC_TOPIC, rt.POINTCLOUD, static_cloud(t_ns / 1e9, centres, labels), t_ns)

    def _send(self, topic, typename, message, t_ns) -> None:
        if self.publisher is not None:
            self._publish(topic, typename, message, t_ns)
        if self.message_log is not None:
            self.message_log.write_message(topic, typename, message, t_ns)

    def _publish(self, topic, typename, message, t_ns) -> None:
        """A failed put (a closing session, a network fault) costs that message, counted in
        `dropped`, never the backend."""
        try:
            self.publisher.publish(topic, typename, message, t_ns)
        except Exception as e:  # zenoh raises its own ZError
            self.dropped += 1
            if self.dropped == 1 or self.dropped % 100 == 0:
                log.warning("backend: ROS 2 output on %s failed (%d dropped so far): %s", topic, self.dropped, e)

    def messages(self, backend, result) -> list[tuple[str, str, object]]:
        stamp = float(result.stamp)
        world = rt.header(stamp, WORLD_FRAME)
        detections, transforms, markers, live = [], [], [], {}
        for t, T in result.tracks:
            model = backend.models[t.object_id]
            frame = track_frame(model.cls, t.track_id)
            live[t.track_id] = frame
            lo, hi = np.asarray(model.mesh.bounds, float)
            q = _quat(T[:3, :3])  # one rotation per track: scipy calls dominate otherwise
            box_centre = T[:3, :3] @ ((lo + hi) / 2) + T[:3, 3]
            score = t.views / max(len(backend.cameras), 1)
            detections.append(self._detection(world, t.track_id, model.cls, _pose(T[:3, 3], q), _pose(box_centre, q),
                                              hi - lo, score))
            transforms.append(rt.msg("geometry_msgs/msg/TransformStamped", header=world, child_frame_id=frame,
                                     transform=rt.msg("geometry_msgs/msg/Transform", translation=_vec(T[:3, 3]),
                                                      rotation=q)))
            markers += self._track_markers(rt.header(stamp, frame), t, model, lo, hi, backend.submaps.get(t.track_id),
                                           stamp)
        for tid, frame in self._live.items():
            if tid not in live:  # ended: delete its markers
                hdr = rt.header(stamp, frame)
                markers += [_marker(hdr, ns, tid, CUBE, action=DELETE) for ns in
                            ("edgemap/box", "edgemap/label", "edgemap/submap", "edgemap/mesh")]
                self._mesh_sent.pop(tid, None)
        self._live = live
        return [("/edgemap/tracks", rt.DETECTIONS, rt.msg(rt.DETECTIONS, header=world, detections=detections)),
                ("/tf", rt.TF, rt.msg(rt.TF, transforms=transforms)),
                ("/edgemap/markers", rt.MARKERS, rt.msg(rt.MARKERS, markers=markers))]

    @staticmethod
    def _detection(world, track_id, cls, pose, box_pose, size, score):
        # The pose covariance is not estimated (the tracker keeps the segment points' spread,
        # not a pose uncertainty): all zeros, as docs/backend.md says.
        hyp = rt.msg("vision_msgs/msg/ObjectHypothesisWithPose",
                     hypothesis=rt.msg("vision_msgs/msg/ObjectHypothesis", class_id=cls, score=float(score)),
                     pose=rt.msg("geometry_msgs/msg/PoseWithCovariance", pose=pose, covariance=np.zeros(36)))
        bbox = rt.msg("vision_msgs/msg/BoundingBox3D", center=box_pose, size=_vec(size))
        return rt.msg("vision_msgs/msg/Detection3D", header=world, results=[hyp], bbox=bbox, id=str(int(track_id)))

    def _track_markers(self, hdr, t, model, lo, hi, submap, stamp) -> list:
        tid, rgb = t.track_id, track_colour(t.track_id)
        above = ((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2] + 0.15)
        out = [_marker(hdr, "edgemap/box", tid, CUBE, pose=_pose((lo + hi) / 2), scale=hi - lo, colour=_colour(rgb, 0.3)),
               _marker(hdr, "edgemap/label", tid, TEXT_VIEW_FACING, pose=_pose(above), scale=(0.1, 0.1, 0.1),
                       colour=_colour((1, 1, 1)), text=f"{model.cls} {tid} ({model.name})")]
        if submap is not None:
            occ = submap.occupied()
            s = submap.voxel_size
            out.append(_marker(hdr, "edgemap/submap", tid, POINTS, scale=(s, s, s), colour=_colour(rgb),
                               points=[_point(p) for p in occ]))
        last = self._mesh_sent.get(tid)
        if last is None or stamp - last >= self.mesh_period_s or stamp < last:
            # The mesh is the heaviest marker (3 points a face): sent when the track appears and
            # then every mesh_period_s, for viewers that join late; frame_locked keeps it on the
            # track's tf frame in between.
            out.append(_marker(hdr, "edgemap/mesh", tid, TRIANGLE_LIST, colour=_colour(rgb, 0.8),
                               points=self._triangles(model)))
            self._mesh_sent[tid] = stamp
        return out

    def _triangles(self, model) -> list:
        """The mesh as TRIANGLE_LIST points (3 a face, mesh frame), built once per model."""
        if model.name not in self._mesh_points:
            v, f = np.asarray(model.mesh.vertices, float), np.asarray(model.mesh.faces)
            self._mesh_points[model.name] = [_point(p) for p in v[f.reshape(-1)]]
        return self._mesh_points[model.name]

    def close(self) -> None:
        if self.publisher is not None:
            self.publisher.close()


# ----------------------------------------------------------------------------- zenoh publisher

def ros2dds_key(topic: str) -> str:
    """zenoh-bridge-ros2dds (no namespace configured): the topic without its leading slash."""
    return topic.lstrip("/")


def rmw_zenoh_key(topic: str, typename: str, domain_id: int = 0) -> str:
    """rmw_zenoh: `<domain id>/<fully qualified name without leading slash>/<DDS type>/<type hash>`."""
    return f"{int(domain_id)}/{topic.lstrip('/')}/{rt.dds_type_name(typename)}/{rt.type_hash(typename)}"


def rmw_zenoh_attachment(seq: int, t_ns: int, gid: bytes) -> bytes:
    """What rmw_zenoh's subscriptions read from every sample: sequence number (i64 LE), source
    timestamp (ns since the epoch, i64 LE), GID length (one byte, 16) and the 16-byte GID."""
    return struct.pack("<qqB", int(seq), int(t_ns), 16) + bytes(gid)


class ZenohRos2Publisher:
    """Publishes ROS 2 messages (CDR) on a zenoh session under the configured key conventions:
    the TOPICS, and STATIC_TOPIC when static_map (the backend keeps a static map)."""

    def __init__(self, session, keys=KEY_CONVENTIONS, domain_id: int = 0, node_name: str = "edgemap_backend",
                 static_map: bool = False):
        import zenoh

        self.session, self.domain_id = session, int(domain_id)
        self._pubs: dict[str, list] = {}  # topic -> [(publisher, gid or None)]
        self._seq: dict[str, int] = {}
        self._tokens = []
        zid = str(session.zid())
        if "rmw_zenoh" in keys:
            self._tokens.append(session.liveliness().declare_token(
                f"@ros2_lv/{self.domain_id}/{zid}/0/0/NN/%/%/{node_name}"))
        topics = {**TOPICS, **({STATIC_TOPIC: rt.POINTCLOUD} if static_map else {})}
        for eid, (topic, typename) in enumerate(topics.items(), start=1):
            pubs = []
            # Tracks go out every frame-set: a late one is stale, so drop under congestion. The map
            # goes out once per write period and is large: block rather than lose it.
            cc = zenoh.CongestionControl.BLOCK if topic == STATIC_TOPIC else zenoh.CongestionControl.DROP
            opts = dict(congestion_control=cc, reliability=zenoh.Reliability.RELIABLE)
            if "ros2dds" in keys:
                pubs.append((session.declare_publisher(ros2dds_key(topic), **opts), None))
            if "rmw_zenoh" in keys:
                token = (f"@ros2_lv/{self.domain_id}/{zid}/0/{eid}/MP/%/%/{node_name}/{topic.replace('/', '%')}/"
                         f"{rt.dds_type_name(typename)}/{rt.type_hash(typename)}/{_RMW_ZENOH_QOS}")
                self._tokens.append(session.liveliness().declare_token(token))
                # A GID unique to this publisher (rmw_zenoh hashes its token with XXH3; any
                # 16 stable bytes identify the publisher to a subscriber).
                gid = hashlib.blake2b(token.encode(), digest_size=16).digest()
                pubs.append((session.declare_publisher(rmw_zenoh_key(topic, typename, self.domain_id), **opts), gid))
            self._pubs[topic] = pubs
            self._seq[topic] = 0

    def publishers(self, topic: str) -> list:
        return [p for p, _ in self._pubs[topic]]

    def publish(self, topic: str, typename: str, message, t_ns: int) -> None:
        data = rt.serialize(message, typename)
        self._seq[topic] += 1
        for pub, gid in self._pubs[topic]:
            if gid is None:
                pub.put(data)
            else:
                pub.put(data, attachment=rmw_zenoh_attachment(self._seq[topic], t_ns, gid))

    def close(self) -> None:
        for pubs in self._pubs.values():
            for pub, _ in pubs:
                pub.undeclare()
        for token in self._tokens:
            token.undeclare()
        self._pubs, self._tokens = {}, []


# ----------------------------------------------------------------------------- message log

def describe_sample(key: str, payload: bytes) -> dict:
    """The decoded fields of an `edgemap_msgs/msg/SensorPacket` for one received sample (the
    message log's `describe`); a sample that does not decode gets decoded=false and the error."""
    try:
        if key.endswith("/segments"):
            p = SegmentPacket.decode(payload)
            return dict(_head(p), segments=[_segment(raw) for raw in p.segments])
        p = FramePacket.decode(payload)
        return dict(_head(p), end_of_stream=p.end_of_stream, objects=[_observation(raw) for raw in p.messages])
    except (MessageError, ValueError, struct.error) as e:  # the log keeps what the backend drops
        return dict(decoded=False, error=str(e))


def _head(p) -> dict:
    return dict(decoded=True, sensor_id=int(p.sensor_id), seq=int(p.seq), stamp=float(p.stamp))


def _observation(raw: bytes):
    try:
        m = ObjectMessage.decode(raw)
    except (MessageError, ValueError, struct.error):
        return rt.msg("edgemap_msgs/msg/ObjectObservation", class_id=0, detection=0, object_id=0,
                      pose=_identity_pose(), assoc_distance=0.0, covariance=np.zeros(9), confidence=0.0,
                      num_points=0, valid=False)
    q = np.asarray(m.quaternion, float)
    pose = _pose(m.position, rt.msg("geometry_msgs/msg/Quaternion", x=q[0], y=q[1], z=q[2], w=q[3]))
    return rt.msg("edgemap_msgs/msg/ObjectObservation", class_id=m.class_id, detection=m.detection,
                  object_id=m.object_id, pose=pose, assoc_distance=float(m.assoc_distance),
                  covariance=np.asarray(m.covariance, float).reshape(9), confidence=float(m.confidence),
                  num_points=int(m.num_points), valid=True)


def _segment(raw: bytes):
    try:
        s = SegmentMessage.decode(raw)
        det, pts = s.detection, np.asarray(s.points, np.float32).reshape(-1)
    except (MessageError, ValueError, struct.error):
        det, pts = 0, np.zeros(0, np.float32)
    return rt.msg("edgemap_msgs/msg/Segment", detection=int(det), points=pts)
