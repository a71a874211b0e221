"""The live Foxglove WebSocket server: a WebSocket client (the `websockets` library) speaking
Foxglove's protocol subscribes to every channel and decodes each message by the protobuf schema
the server advertises."""
import asyncio
import base64
import json
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from backend_helpers import make_chair, make_table, pose, ring_cameras, wait_for
from edgemap.config import CONFIG_DIR, ConfigError, load_config
from runtime.backend import foxglove as fox
from runtime.backend.node import Backend
from test_backend import CFG, send

TOPICS = {fox.SCENE_TOPIC, fox.TF_TOPIC, fox.STATIC_TOPIC}


class Client:
    """Connects, subscribes to every advertised channel, and keeps (topic, decoded message)."""

    def __init__(self, url: str):
        self.url, self.got, self.lock = url, [], threading.Lock()
        self.subscribed, self.stop, self.error = threading.Event(), threading.Event(), None
        self.thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)
        self.thread.start()

    async def _run(self):
        import websockets

        try:
            async with websockets.connect(self.url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                                          max_size=None) as ws:
                channels = {}
                while set(c["topic"] for c in channels.values()) != TOPICS:
                    msg = json.loads(await asyncio.wait_for(ws.recv(), 60))
                    if msg["op"] == "advertise":
                        channels.update({c["id"]: c for c in msg["channels"]})
                subs = {i + 1: c for i, c in enumerate(channels.values())}
                decoders = {sid: _decoder(c) for sid, c in subs.items()}
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                    {"id": sid, "channelId": c["id"]} for sid, c in subs.items()]}))
                self.subscribed.set()
                while not self.stop.is_set():
                    try:
                        data = await asyncio.wait_for(ws.recv(), 0.2)
                    except asyncio.TimeoutError:
                        continue
                    if isinstance(data, bytes) and data[0] == 0x01:  # message data
                        sid, _log_time = struct.unpack_from("<IQ", data, 1)
                        with self.lock:
                            self.got.append((subs[sid]["topic"], decoders[sid](data[13:])))
        except Exception as e:  # surfaced by the test
            self.error = e
            self.subscribed.set()

    def messages(self, topic):
        with self.lock:
            return [m for t, m in self.got if t == topic]

    def close(self):
        self.stop.set()
        self.thread.join(timeout=10)


def _decoder(channel: dict):
    """The protobuf message class of an advertised channel, built from its FileDescriptorSet."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    assert channel["encoding"] == channel["schemaEncoding"] == "protobuf"
    files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in files.file:
        pool.AddSerializedFile(f.SerializeToString())
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))
    return cls.FromString


def test_a_foxglove_client_sees_cameras_tracks_meshes_and_the_static_map(tmp_path):
    chair, table, cams = make_chair(tmp_path / "chair"), make_table(tmp_path / "table"), ring_cameras(3)
    out = fox.FoxgloveOutputs(port=0)
    b = Backend(dict(CFG, tracking=dict(tau_track=0.5, t_lost=1.0)), [chair, table], cams, outputs=[out])
    client = Client(out.url)
    try:
        assert client.subscribed.wait(60) and client.error is None, client.error
        T_chair, T_table = pose(1.0, 0.5, 30), pose(-0.5, -0.5, 100)
        k = 0

        def scene_has_both_tracks():
            ids = {e.id for m in client.messages(fox.SCENE_TOPIC) for e in m.entities}
            return {i.split("/")[0] for i in ids} == {"track", "mesh"} and len(ids) == 4

        # The server sends only after it has processed the subscription: keep the frames coming.
        while not scene_has_both_tracks():
            send(b, cams, k, [(chair, T_chair), (table, T_table)], segments=True)
            k += 1
            assert k < 600, "no scene update with both tracks"
            time.sleep(0.05)
        centres = np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [0.0, 2.0, 1.0]])
        out.log_static_map(centres, np.array([1, 1, 2]), 0.05)
        wait_for(lambda: client.messages(fox.STATIC_TOPIC), "the static map")
        for j in range(k, k + 6):  # the objects leave: their tracks end
            send(b, cams, j, [])
        wait_for(lambda: any(m.deletions for m in client.messages(fox.SCENE_TOPIC)), "the deletions")
    finally:
        client.close()
        b.close()
    assert client.error is None, client.error

    tf = [m for m in client.messages(fox.TF_TOPIC) if len(m.transforms) == 5][-1]
    frames = {t.child_frame_id: t for t in tf.transforms}
    assert {f"camera_{sid}" for sid in cams} <= set(frames)
    assert all(t.parent_frame_id == "world" for t in tf.transforms)
    track_frames = sorted(f for f in frames if f.startswith("edgemap/"))
    assert [f.split("/")[1].split("_")[0] for f in track_frames] == ["chair", "table"]
    for f, T in zip(track_frames, (T_chair, T_table)):
        p = frames[f].translation
        assert np.allclose([p.x, p.y, p.z], T[:3, 3], atol=1e-3)
    c0 = frames["camera_0"].translation
    assert np.allclose([c0.x, c0.y, c0.z], cams[0].T_world_cam[:3, 3], atol=1e-6)

    entities = {e.id: e for m in client.messages(fox.SCENE_TOPIC) for e in m.entities}
    track = next(e for i, e in entities.items() if i.startswith("track/") and e.frame_id.startswith("edgemap/chair"))
    box = track.cubes[0].size
    assert np.allclose([box.x, box.y, box.z], [0.5, 0.5, 0.9], atol=1e-6) and track.frame_locked
    assert "chair" in track.texts[0].text and len(track.cubes) > 1  # box + the sub-map's voxels
    mesh = next(e for i, e in entities.items() if i.startswith("mesh/"))
    assert mesh.models[0].media_type == "model/gltf-binary" and mesh.models[0].data[:4] == b"glTF"
    deleted = {d.id for m in client.messages(fox.SCENE_TOPIC) for d in m.deletions}
    assert {i.split("/")[0] for i in deleted} == {"track", "mesh"}

    cloud = client.messages(fox.STATIC_TOPIC)[-1]
    assert cloud.frame_id == "world" and cloud.point_stride == 13
    rows = np.frombuffer(cloud.data, fox.STATIC_POINT)
    assert np.allclose(np.stack([rows["x"], rows["y"], rows["z"]], 1), centres) and list(rows["label"]) == [1, 1, 2]
    assert out.dropped == 0


def test_settings_and_the_remote_address_rule(tmp_path):
    assert fox.settings({})["enabled"] is False
    s = fox.settings({}, "0.0.0.0:9000")
    assert s["enabled"] and s["host"] == "0.0.0.0" and s["port"] == 9000
    assert fox.settings({}, ":9001")["host"] == "127.0.0.1"
    with pytest.raises(ConfigError, match="backend.foxglove"):
        fox.settings({"foxglove": {"prot": 1}})
    with pytest.raises(ConfigError, match="--foxglove"):
        fox.settings({}, "localhost:http")
    assert fox.tls_pair(fox.settings({}, "127.0.0.1:0"), None) is None
    with pytest.raises(ConfigError, match="not a loopback address"):
        fox.tls_pair(s, None)
    assert fox.tls_pair({**s, "allow_plain_remote": True}, None) is None
    (tmp_path / "c.pem").write_bytes(b"CERT")
    (tmp_path / "k.pem").write_bytes(b"KEY")
    assert fox.tls_pair(s, (tmp_path / "c.pem", tmp_path / "k.pem")) == (b"CERT", b"KEY")


def test_foxglove_defaults_are_runtime_yaml():
    assert load_config(CONFIG_DIR / "runtime.yaml")["backend"]["foxglove"] == fox.DEFAULTS


@pytest.mark.slow
def test_backend_replay_serves_foxglove_and_counts_nothing_dropped(tmp_path):
    """The command line: `runtime backend --replay LOG --foxglove 127.0.0.1:0` on a log written
    by a backend (no viewer connected: the server runs and the counters say so)."""
    from edgemap.calibration import save_calibration
    from edgemap.message_log import McapMessageLog

    chair, table, cams = make_chair(tmp_path / "chair"), make_table(tmp_path / "table"), ring_cameras(3)
    log_path = tmp_path / "log.mcap"
    b = Backend(CFG, [chair, table], cams, message_log=McapMessageLog(log_path))
    for k in range(3):
        send(b, cams, k, [(chair, pose(0.1 * k, 0, 0)), (table, pose(-1, 0, 0))], segments=True)
    b.flush()
    b.close()
    calib = save_calibration(cams, tmp_path / "calib.json")
    r = subprocess.run([sys.executable, "-m", "runtime.cli", "backend", "--object", str(tmp_path / "chair"),
                        "--object", str(tmp_path / "table"), "--cameras", str(calib), "--replay", str(log_path),
                        "--out", str(tmp_path / "T.jsonl"), "--foxglove", "127.0.0.1:0"],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout + r.stderr
    counters = json.loads(next(line for line in r.stdout.splitlines() if '"backend"' in line))["backend"]
    assert counters["foxglove_dropped"] == 0 and counters["frame_sets"] == 3
