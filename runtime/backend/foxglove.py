"""A live Foxglove WebSocket server of the backend's map (foxglove-sdk): open Foxglove, "Open
connection", "Foxglove WebSocket", `ws://HOST:PORT` (default ws://127.0.0.1:8765), and the 3D
panel shows the cameras, the tracked objects with their meshes and sub-maps, and the static map.

Channels (Foxglove's own schemas, protobuf-encoded by the SDK), frame `world` right-handed, z up:

| topic | schema | content |
|---|---|---|
| `/tf` | foxglove.FrameTransforms | `world` -> `camera_<id>` per camera, `world` -> `edgemap/<class>_<track id>` per reported track |
| `/edgemap/scene` | foxglove.SceneUpdate | per track: entity `track/<id>` (box, label, voxel sub-map) every frame-set; entity `mesh/<id>` (the object's mesh as an embedded glTF model) when the track appears and every `mesh_period_s`; deletions when a track ends |
| `/edgemap/static_map` | foxglove.PointCloud | with a static map: its occupied voxels (x, y, z float32, label uint8) each time MAP.ply is written |

The server listens on 127.0.0.1 unless told otherwise: it has no access control of its own, so
another address needs the backend's TLS certificate (wss://) or an explicit
`backend.foxglove.allow_plain_remote: true` (docs/backend.md, "Foxglove").
"""
from __future__ import annotations

import ipaddress
import logging
import time

import numpy as np
from scipy.spatial.transform import Rotation

from edgemap.config import ConfigError
from runtime.backend.ros2 import track_colour, track_frame  # one name and colour per track, every output

log = logging.getLogger(__name__)

DEFAULTS = dict(enabled=False, host="127.0.0.1", port=8765, mesh_period_s=2.0, allow_plain_remote=False)
WORLD_FRAME = "world"
SCENE_TOPIC, TF_TOPIC, STATIC_TOPIC = "/edgemap/scene", "/tf", "/edgemap/static_map"
# The static map's point layout: MAP.ply's vertex (docs/formats/static_map.md), packed.
STATIC_POINT = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "u1")])


def settings(cfg_backend: dict, address: str | None = None) -> dict:
    """The `backend.foxglove` section with defaults; `address` (the --foxglove flag, HOST:PORT,
    :PORT or PORT) turns it on and wins over host and port."""
    s = {**DEFAULTS, **(cfg_backend.get("foxglove") or {})}
    unknown = set(s) - set(DEFAULTS)
    if unknown:
        raise ConfigError(f"runtime config: section 'backend.foxglove' has unknown key(s) {sorted(unknown)}; "
                          f"known: {sorted(DEFAULTS)}")
    if address is not None:
        host, _, port = str(address).rpartition(":")
        s["enabled"], s["host"] = True, host or s["host"]
        s["port"] = _port(port, "--foxglove")
    s["port"] = _port(s["port"], "backend.foxglove.port")
    return s


def _port(value, field: str) -> int:
    try:
        port = int(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{field}: {value!r} is not a port number (HOST:PORT, e.g. 127.0.0.1:8765)") from None
    if not 0 <= port <= 65535:
        raise ConfigError(f"{field}: port {port} is outside 0..65535")
    return port


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def tls_pair(s: dict, tls: tuple | None) -> tuple[bytes, bytes] | None:
    """The certificate and key (PEM bytes) the server presents (wss://), or None on loopback.
    tls: the backend's (certificate, private key) files when its links use TLS. A plain server on
    another address is refused unless the config allows it: anyone who reaches the port would
    see the map."""
    if is_loopback(s["host"]):
        return None
    if tls:
        from pathlib import Path

        return Path(tls[0]).read_bytes(), Path(tls[1]).read_bytes()
    if s["allow_plain_remote"]:
        log.warning("backend: Foxglove server on %s without TLS: anyone who reaches port %d sees the map",
                    s["host"], s["port"])
        return None
    raise ConfigError(f"backend.foxglove.host: {s['host']} is not a loopback address and the backend has no TLS "
                      "certificate (transport.tls): turn TLS on, keep the server on 127.0.0.1 (reach it over an "
                      "SSH tunnel), or set backend.foxglove.allow_plain_remote: true on a network you trust")


# ----------------------------------------------------------------------------- message builders

def _fm():
    import foxglove.messages as fm

    return fm


def _timestamp(seconds: float):
    sec = int(np.floor(seconds))
    return _fm().Timestamp(sec=sec, nsec=int(round((seconds - sec) * 1e9)) % 1_000_000_000)


def _vec(v):
    return _fm().Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quat_xyzw(q):
    return _fm().Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))


def _pose(position, q=(0.0, 0.0, 0.0, 1.0)):
    return _fm().Pose(position=_vec(position), orientation=_quat_xyzw(q))


def _colour(rgb, a: float = 1.0):
    return _fm().Color(r=float(rgb[0]), g=float(rgb[1]), b=float(rgb[2]), a=float(a))


def _transform(stamp: float, child: str, T: np.ndarray):
    return _fm().FrameTransform(timestamp=_timestamp(stamp), parent_frame_id=WORLD_FRAME, child_frame_id=child,
                                translation=_vec(T[:3, 3]), rotation=_quat_xyzw(Rotation.from_matrix(T[:3, :3]).as_quat()))


def model_glb(model) -> bytes:
    """The mesh as binary glTF (trimesh's exporter)."""
    return model.mesh.export(file_type="glb")


def static_cloud(stamp: float, centres: np.ndarray, labels: np.ndarray):
    fm = _fm()
    rows = np.zeros(len(centres), STATIC_POINT)
    rows["x"], rows["y"], rows["z"], rows["label"] = centres[:, 0], centres[:, 1], centres[:, 2], labels
    kinds = dict(x=fm.PackedElementFieldNumericType.Float32, y=fm.PackedElementFieldNumericType.Float32,
                 z=fm.PackedElementFieldNumericType.Float32, label=fm.PackedElementFieldNumericType.Uint8)
    fields = [fm.PackedElementField(name=n, offset=STATIC_POINT.fields[n][1], type=kinds[n]) for n in STATIC_POINT.names]
    return fm.PointCloud(timestamp=_timestamp(stamp), frame_id=WORLD_FRAME, pose=_pose((0, 0, 0)),
                         point_stride=STATIC_POINT.itemsize, fields=fields, data=rows.tobytes())


# ----------------------------------------------------------------------------- the output

class FoxgloveOutputs:
    """A backend output (`Backend(outputs=[...])`): a Foxglove WebSocket server with the channels
    of the module docstring. Each instance has its own foxglove Context, so the channels of two
    backends in one process (tests) stay apart; port 0 picks a free port (`self.port`)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, mesh_period_s: float = 2.0,
                 tls: tuple[bytes, bytes] | None = None, clock=time.time_ns):
        import foxglove
        from foxglove.channels import FrameTransformsChannel, PointCloudChannel, SceneUpdateChannel

        self.context = foxglove.Context()
        cert, key = tls if tls else (None, None)
        self.server = foxglove.start_server(name="edgemap backend", host=host, port=int(port), context=self.context,
                                            tls_cert=cert, tls_key=key)
        self.port = self.server.port
        self.url = f"{'wss' if tls else 'ws'}://{host}:{self.port}"
        self.scene = SceneUpdateChannel(SCENE_TOPIC, context=self.context)
        self.tf = FrameTransformsChannel(TF_TOPIC, context=self.context)
        self.static = PointCloudChannel(STATIC_TOPIC, context=self.context)
        self.mesh_period_s = float(mesh_period_s)
        self.clock = clock
        self._live: set[int] = set()
        self._mesh_sent: dict[int, float] = {}
        self._glb: dict[str, bytes] = {}  # object name -> its mesh as glTF, built once
        self.dropped = 0  # messages the server failed to take
        log.info("backend: Foxglove WebSocket server at %s", self.url)

    def log_frame(self, backend, result) -> None:
        stamp, t_ns = float(result.stamp), self.clock()
        transforms = [_transform(stamp, f"camera_{sid}", cam.T_world_cam) for sid, cam in sorted(backend.cameras.items())]
        entities, live = [], set()
        for t, T in result.tracks:
            model = backend.models[t.object_id]
            frame = track_frame(model.cls, t.track_id)
            live.add(t.track_id)
            transforms.append(_transform(stamp, frame, T))
            entities.append(self._track_entity(stamp, frame, t, model, backend.submaps.get(t.track_id)))
            last = self._mesh_sent.get(t.track_id)
            if last is None or stamp - last >= self.mesh_period_s or stamp < last:
                # The mesh is the heaviest part: sent when the track appears, then every
                # mesh_period_s for viewers that join late; frame-locked to the track's frame.
                entities.append(self._mesh_entity(stamp, frame, t.track_id, self._model_glb(model)))
                self._mesh_sent[t.track_id] = stamp
        fm = _fm()
        deletions = []
        for tid in sorted(self._live - live):
            self._mesh_sent.pop(tid, None)
            deletions += [fm.SceneEntityDeletion(timestamp=_timestamp(stamp), type=fm.SceneEntityDeletionType.MatchingId,
                                                 id=f"{kind}/{tid}") for kind in ("track", "mesh")]
        self._live = live
        self._log(self.tf, fm.FrameTransforms(transforms=transforms), t_ns)
        self._log(self.scene, fm.SceneUpdate(deletions=deletions, entities=entities), t_ns)

    def log_static_map(self, centres, labels, voxel_size) -> None:
        t_ns = self.clock()
        self._log(self.static, static_cloud(t_ns / 1e9, np.asarray(centres, float), np.asarray(labels)), t_ns)

    def _log(self, channel, message, t_ns: int) -> None:
        """A message the server cannot take costs that message, counted, never the backend."""
        try:
            channel.log(message, log_time=t_ns)
        except Exception as e:  # the SDK raises its own errors
            self.dropped += 1
            if self.dropped == 1 or self.dropped % 100 == 0:
                log.warning("backend: Foxglove output on %s failed (%d dropped so far): %s", channel.topic(),
                            self.dropped, e)

    @staticmethod
    def _track_entity(stamp, frame, t, model, submap):
        fm = _fm()
        rgb = track_colour(t.track_id)
        lo, hi = np.asarray(model.mesh.bounds, float)
        cubes = [fm.CubePrimitive(pose=_pose((lo + hi) / 2), size=_vec(hi - lo), color=_colour(rgb, 0.25))]
        if submap is not None:
            s = submap.voxel_size
            cubes += [fm.CubePrimitive(pose=_pose(p), size=_vec((s, s, s)), color=_colour(rgb, 0.9))
                      for p in submap.occupied()]
        label = fm.TextPrimitive(pose=_pose(((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2] + 0.15)), billboard=True,
                                 font_size=14.0, scale_invariant=True, color=_colour((1, 1, 1)),
                                 text=f"{model.cls} {t.track_id} ({model.name})")
        meta = [fm.KeyValuePair(key="object", value=model.name), fm.KeyValuePair(key="views", value=str(t.views))]
        return fm.SceneEntity(timestamp=_timestamp(stamp), frame_id=frame, id=f"track/{t.track_id}",
                              frame_locked=True, metadata=meta, cubes=cubes, texts=[label])

    def _model_glb(self, model) -> bytes:
        if model.name not in self._glb:
            self._glb[model.name] = model_glb(model)
        return self._glb[model.name]

    @staticmethod
    def _mesh_entity(stamp, frame, track_id, glb_bytes: bytes):
        fm = _fm()
        glb = fm.ModelPrimitive(pose=_pose((0, 0, 0)), scale=_vec((1, 1, 1)), color=_colour(track_colour(track_id), 0.8),
                                override_color=True, media_type="model/gltf-binary", data=glb_bytes)
        return fm.SceneEntity(timestamp=_timestamp(stamp), frame_id=frame, id=f"mesh/{track_id}", frame_locked=True,
                              models=[glb])

    def close(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None

