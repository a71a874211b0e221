"""ROS 2 message types for the backend's outputs and the message log, without a ROS installation.

The standard types (std_msgs, geometry_msgs, sensor_msgs, tf2_msgs, visualization_msgs) come from rosbags'
ROS 2 Jazzy type store (their definitions are the same in Humble, Jazzy and Kilted). Two packages
are registered here from definitions written for this project:

- `vision_msgs` (Detection3DArray and what it holds): not in rosbags' stores. The fields follow
  the public interface of vision_msgs 4.x, the ROS 2 Humble/Jazzy release
  (github.com/ros-perception/vision_msgs, branch ros2), so that a ROS 2 node with the real
  package installed decodes the same bytes and its type hash matches.
- `edgemap_msgs`: the project's own types for the received sensor packets in the MCAP log
  (docs/formats/message_log.md).

rosbags is imported on first use: the rest of `edgemap` does not need it.
"""
from __future__ import annotations

from functools import lru_cache

# vision_msgs 4.x (ROS 2 Humble and newer), package vision_msgs, folder msg/: field lists only.
VISION_MSGS = {
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": "ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n",
    "vision_msgs/msg/BoundingBox3D": "geometry_msgs/Pose center\ngeometry_msgs/Vector3 size\n",
    "vision_msgs/msg/Detection3D": ("std_msgs/Header header\nObjectHypothesisWithPose[] results\n"
                                    "BoundingBox3D bbox\nstring id\n"),
    "vision_msgs/msg/Detection3DArray": "std_msgs/Header header\nDetection3D[] detections\n",
}

# The project's own types: one received transport sample, with what the backend decoded from it.
EDGEMAP_MSGS = {
    "edgemap_msgs/msg/ObjectObservation": """\
# One 84-byte object message of a frame packet, decoded (edgemap/messages.py); camera frame.
uint8 class_id
uint8 detection
uint32 object_id
geometry_msgs/Pose pose
float32 assoc_distance
float64[9] covariance
float32 confidence
uint16 num_points
bool valid
""",
    "edgemap_msgs/msg/Segment": """\
# One segment message of a segment packet: the object's points, camera frame, m,
# flattened: x0 y0 z0 x1 y1 z1 ...
uint8 detection
float32[] points
""",
    "edgemap_msgs/msg/SensorPacket": """\
# One transport sample as the backend received it.
# data: the bytes exactly as received (a replay feeds these); key: the zenoh key.
# decoded: false when the packet header did not decode (then only key and data are set).
string key
uint8[] data
bool decoded
string error
uint16 sensor_id
uint16 seq
float64 stamp
bool end_of_stream
ObjectObservation[] objects
Segment[] segments
""",
}

SENSOR_PACKET = "edgemap_msgs/msg/SensorPacket"
DETECTIONS = "vision_msgs/msg/Detection3DArray"
TF = "tf2_msgs/msg/TFMessage"
MARKERS = "visualization_msgs/msg/MarkerArray"
POINTCLOUD = "sensor_msgs/msg/PointCloud2"


@lru_cache(maxsize=1)
def typestore():
    """The rosbags type store: ROS 2 Jazzy's types plus vision_msgs and edgemap_msgs."""
    try:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    except ImportError:
        raise RuntimeError("ROS 2 messages need the 'rosbags' package (pip install rosbags)") from None
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name, text in {**VISION_MSGS, **EDGEMAP_MSGS}.items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


def msg(typename: str, **fields):
    """A message object of `typename` (rosbags dataclass)."""
    return _classes()[typename](**fields)


@lru_cache(maxsize=1)
def _classes() -> dict:
    return typestore().types


def serialize(message, typename: str) -> bytes:
    """CDR bytes (little-endian, with the 4-byte encapsulation header) as ROS 2 puts them on the wire."""
    return bytes(typestore().serialize_cdr(message, typename, little_endian=True))


def deserialize(data: bytes, typename: str):
    return typestore().deserialize_cdr(data, typename)


def definition(typename: str) -> str:
    """The ros2msg text of a type with every type it uses (the MCAP `ros2msg` schema encoding)."""
    return typestore().generate_msgdef(typename, ros_version=2)[0]


def type_hash(typename: str) -> str:
    """The REP-2011 type hash (`RIHS01_<sha256>`) that rmw_zenoh puts into its key expressions."""
    return typestore().hash_rihs01(typename)


def dds_type_name(typename: str) -> str:
    """`pkg/msg/Name` -> `pkg::msg::dds_::Name_`, the type name ROS 2 declares in DDS and rmw_zenoh keys."""
    pkg, kind, name = typename.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def time_msg(seconds: float):
    """builtin_interfaces/msg/Time of a stamp in seconds."""
    sec = int(seconds // 1)
    nanosec = min(int(round((seconds - sec) * 1e9)), 999_999_999)
    return msg("builtin_interfaces/msg/Time", sec=sec, nanosec=nanosec)


def header(seconds: float, frame_id: str):
    return msg("std_msgs/msg/Header", stamp=time_msg(seconds), frame_id=frame_id)
