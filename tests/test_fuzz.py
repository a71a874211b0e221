"""Property-based fuzzing (hypothesis) of every decoder that takes bytes or files from outside:
frame and segment packets, object and segment messages, calibration JSON (the backend's and
BEHAVE's), fit pickles, object.json and model cards. Whatever arrives, a decoder returns a
value or raises its own error type, which names the file or the field; nothing else escapes.
Bounded: a few hundred examples per decoder, well under a minute together."""
from __future__ import annotations

import json
import math
import os
import pickle
import struct
import zlib
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edgemap import behave
from edgemap.calibration import CalibrationError, load_calibration
from edgemap.messages import OBJECT_MESSAGE_SIZE, MessageError, ObjectMessage, SegmentMessage
from edgemap.objects import ObjectModelError, load_object
from runtime.edge.keypoints import ModelCardError, load_card
from runtime.edge.orientation import load_turn_card
from runtime.transport import STATIC_LABELS, FramePacket, SegmentPacket, StaticPacket
from sample_paths import BEHAVE_SEQ, SAMPLE_CHAIR

# CI runs a fixed draw (derandomize): a red run must come from a change, not from chance.
# EDGEMAP_FUZZ_EXAMPLES=N explores N fresh random examples per decoder instead.
_EXPLORE = int(os.environ.get("EDGEMAP_FUZZ_EXAMPLES", "0"))
FUZZ = settings(max_examples=_EXPLORE or 150, derandomize=not _EXPLORE, database=None, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

# JSON values of any shape: what a hostile or broken file may hold where a field is expected.
# No subnormal floats: a native library loaded earlier in the test session may have switched the
# CPU to flush-to-zero, where hypothesis refuses to draw them (and JSON readers never see them).
JSON = st.recursive(st.none() | st.booleans() | st.integers(-2**40, 2**40) |
                    st.floats(allow_nan=False, allow_infinity=False, allow_subnormal=False) | st.text(max_size=8),
                    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=5),
                    max_leaves=20)


def _valid_frame_packet() -> bytes:
    msg = ObjectMessage(2, 5, 1.5, 1, 7, np.array([0.1, 0.2, 2.0]), np.array([0.0, 0.0, 0.0, 1.0]), 0.05,
                        np.eye(3) * 1e-4, 0.9, 120, 0)
    return FramePacket(2, 5, 1.5, [msg.encode()]).encode()


def _mutations(valid: bytes):
    """Random bytes, and the valid packet with bytes flipped, cut or appended."""
    flips = st.lists(st.tuples(st.integers(0, len(valid) - 1), st.integers(1, 255)), min_size=1, max_size=6)
    flipped = flips.map(lambda fs: bytes(b ^ next((x for i, x in fs if i == j), 0) for j, b in enumerate(valid)))
    return st.one_of(st.binary(max_size=400), flipped, st.integers(0, len(valid)).map(lambda n: valid[:n]),
                     st.binary(max_size=40).map(lambda tail: valid + tail))


def _valid_segment_packet() -> bytes:
    seg = SegmentMessage(2, 5, 1.5, 0, np.zeros((5, 3), np.float32))
    return SegmentPacket(2, 5, 1.5, [seg.encode()]).encode()


def _decode_packet(packet_cls, message_cls, data: bytes) -> None:
    """A packet decodes or raises MessageError; so does every message it holds."""
    try:
        p = packet_cls.decode(data)
    except MessageError:
        return
    assert math.isfinite(p.stamp)
    for raw in getattr(p, "messages", None) or getattr(p, "segments", []):
        try:
            message_cls.decode(raw)
        except MessageError:
            pass


@FUZZ
@given(_mutations(_valid_frame_packet()))
def test_frame_packets(data):
    _decode_packet(FramePacket, ObjectMessage, data)


@FUZZ
@given(_mutations(_valid_segment_packet()))
def test_segment_packets_and_messages(data):
    _decode_packet(SegmentPacket, SegmentMessage, data)


def _valid_static_packet() -> bytes:
    K = np.array([[60.0, 0, 39.5], [0, 60.0, 29.5], [0, 0, 1]])
    return StaticPacket(2, 5, 1.5, np.full((6, 8), 2.5, np.float32), np.ones((6, 8), np.uint8), K).encode()


def _resealed(fields) -> bytes:
    """A StaticPacket with any header fields and body, but a CRC that matches: what gets past
    the CRC to the checks behind it."""
    (w, h, fx, fy, cx, cy, stamp, body) = fields
    head = struct.pack("<BBBBHHdHHffffI", 0xB4, 1, 0, 0, 2, 5, stamp, w, h, fx, fy, cx, cy, len(body))
    return head + struct.pack("<I", zlib.crc32(body, zlib.crc32(head))) + body


_BODIES = st.one_of(st.binary(max_size=300), st.binary(max_size=300).map(zlib.compress),
                    st.integers(0, 5000).map(lambda n: zlib.compress(bytes(n))))
_SMALL = st.floats(-1e6, 1e6, allow_subnormal=False) | st.sampled_from([float("nan"), float("inf"), 0.0])


@FUZZ
@given(_mutations(_valid_static_packet()) | st.tuples(st.integers(0, 40), st.integers(0, 40), _SMALL, _SMALL, _SMALL,
                                                      _SMALL, _SMALL, _BODIES).map(_resealed))
def test_static_packets(data):
    """A static packet decodes to a consistent view or raises MessageError."""
    try:
        p = StaticPacket.decode(data)
    except MessageError:
        return
    assert math.isfinite(p.stamp) and p.depth_m.shape == p.labels.shape and p.depth_m.size > 0
    assert np.all(np.isfinite(p.depth_m)) and p.labels.max() < len(STATIC_LABELS) and p.K[0, 0] > 0


@FUZZ
@given(st.binary(min_size=OBJECT_MESSAGE_SIZE, max_size=OBJECT_MESSAGE_SIZE) | st.binary(max_size=120))
def test_object_messages(data):
    try:
        m = ObjectMessage.decode(data)
    except MessageError:
        return
    assert np.all(np.isfinite(m.position)) and np.all(np.isfinite(m.quaternion))


def _write(tmp_path_factory, name: str, text: str | bytes) -> Path:
    path = tmp_path_factory.mktemp("fuzz") / name
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return path


@FUZZ
@given(st.one_of(JSON.map(json.dumps), st.fixed_dictionaries({"sensors": st.lists(
    st.fixed_dictionaries({"id": JSON, "K": JSON, "width": JSON, "height": JSON, "T_world_cam": JSON}), max_size=3)}
).map(json.dumps), st.binary(max_size=60)))
def test_backend_calibration(tmp_path_factory, text):
    path = _write(tmp_path_factory, "calibration.json", text)
    try:
        load_calibration(path)
    except CalibrationError as e:
        assert str(path) in str(e)


@FUZZ
@given(st.one_of(JSON.map(json.dumps), st.binary(max_size=60)))
def test_behave_intrinsics_and_extrinsics(tmp_path_factory, text):
    path = _write(tmp_path_factory, "calibration.json", text)
    for load in (behave.load_intrinsics, behave.load_extrinsics):
        try:
            load(path)
        except behave.BehaveError as e:
            assert str(path) in str(e)


@FUZZ
@given(st.one_of(
    st.binary(max_size=200),
    st.tuples(JSON, st.integers(0, pickle.HIGHEST_PROTOCOL)).map(lambda v: pickle.dumps(v[0], protocol=v[1])),
    st.integers(0, pickle.HIGHEST_PROTOCOL).map(
        lambda p: pickle.dumps({"angle": np.zeros(3), "trans": np.ones(3)}, protocol=p)[:-3]),  # cut short
))
def test_fit_pickles(tmp_path_factory, data):
    path = _write(tmp_path_factory, "x_fit.pkl", data)
    try:
        behave.load_fit_pkl(path)
    except behave.BehaveError as e:
        assert str(path) in str(e)


@FUZZ
@given(st.dictionaries(st.sampled_from(["name", "class", "mesh", "up", "keypoints", "symmetry", "source", "x"]),
                       JSON, max_size=7))
def test_object_json(tmp_path_factory, overrides):
    """The sample chair's object.json with fields replaced by anything."""
    folder = tmp_path_factory.mktemp("obj")
    for f in SAMPLE_CHAIR.iterdir():
        (folder / f.name).write_bytes(f.read_bytes())
    doc = json.loads((SAMPLE_CHAIR / "object.json").read_text()) | overrides
    (folder / "object.json").write_text(json.dumps(doc))
    try:
        load_object(folder)
    except ObjectModelError as e:
        assert "object.json" in str(e)


CARD = {"input_width": 64, "input_height": 96, "mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225],
        "color_order": "RGB", "keypoint_names": ["a", "b"], "crop": {"padding": 1.25, "aspect_ratio": 0.667},
        "output": {"type": "heatmaps", "stride": 4, "blur_kernel": 5}, "class": "chair"}


@FUZZ
@given(st.dictionaries(st.sampled_from(sorted(CARD) + ["min_prob", "turns"]), JSON, max_size=6),
       st.booleans())
def test_model_cards(tmp_path_factory, overrides, garbage):
    path = _write(tmp_path_factory, "model.json", b"\x00{" if garbage else json.dumps(CARD | overrides))
    for load in (load_card, load_turn_card):
        try:
            load(path)
        except ModelCardError as e:
            assert str(path) in str(e)


def test_the_sample_decodes():
    """The fuzzed decoders read the real files they are fuzzed around."""
    seq = behave.load_sequence(BEHAVE_SEQ)
    assert seq.cameras and seq.frames
    assert load_object(SAMPLE_CHAIR).cls == "chair"
    assert struct.calcsize("<I") == 4
