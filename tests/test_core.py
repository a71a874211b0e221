"""The contract modules every stage imports: schema, geometry, config, messages."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from edgemap import geometry
from edgemap.config import ConfigError, apply_overrides, load_config, save_config
from edgemap.messages import MessageError, ObjectMessage, SegmentMessage, object_id
from edgemap.objects import load_object
from edgemap.schema import class_schema
from sample_paths import SAMPLE_CHAIR as FIXTURE_OBJECT


def test_flip_permutation_is_derived_from_pairs_and_is_an_involution():
    for cls in ("chair", "table"):
        s = class_schema(cls)
        perm = s.flip_permutation()
        assert np.array_equal(perm[perm], np.arange(s.num_keypoints))
        for a, b in s.flip_pairs:
            names = {s.keypoints[a], s.keypoints[b]}
            assert {n.replace("right", "left") for n in names} == {s.keypoints[a].replace("right", "left")}
            assert len(names) == 2


def test_yaw_permutation_matches_rotated_geometry():
    # A table's keypoints at the canonical quadrants; rotating it by 180 degrees about z
    # must move each point onto the one the permutation names.
    kp = np.array([[1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1],
                   [1, 1, 0], [1, -1, 0], [-1, -1, 0], [-1, 1, 0]], float)
    s = class_schema("table")
    for turns in (1, 2, 3):
        R = geometry.rotation_about_axis([0, 0, 1], turns * np.pi / 2)
        rotated = geometry.transform_points(R, kp)
        perm = s.yaw_permutation(turns)
        np.testing.assert_allclose(rotated, kp[perm], atol=1e-9)


def test_canonical_label_index_picks_labelling_facing_camera():
    S = [np.eye(4), geometry.rotation_about_axis([0, 0, 1], np.pi)]
    T = geometry.make_T(Rotation.from_euler("z", 170, degrees=True).as_matrix(), [0, 0, 0])
    # +x of the object points to -x of the world after 170 deg; a camera at +x sees the
    # flipped labelling as the one facing it.
    assert geometry.canonical_label_index(T, S, np.array([1.0, 0, 0]), [5, 0, 2], [0, 0, 1]) == 1
    assert geometry.canonical_label_index(T, S, np.array([1.0, 0, 0]), [-5, 0, 2], [0, 0, 1]) == 0


def test_symmetric_pose_error_takes_the_group_minimum():
    S = [np.eye(4), geometry.rotation_about_axis([0, 0, 1], np.pi)]
    T = geometry.make_T(np.eye(3), [1, 2, 0])
    dt, dr = geometry.symmetric_pose_error(T @ S[1], T, S)
    assert dt < 1e-9 and dr < 1e-6
    dt, dr = geometry.symmetric_pose_error(T @ S[1], T, S[:1])
    assert dr == pytest.approx(180.0)


def test_project_backproject_round_trip():
    K = np.array([[500.0, 0, 32], [0, 500, 24], [0, 0, 1]])
    depth = np.full((48, 64), 2.0)
    pts = geometry.backproject(depth, K).reshape(-1, 3)
    uv, z = geometry.project(K, np.eye(4), pts)
    u, v = np.meshgrid(np.arange(64), np.arange(48))
    np.testing.assert_allclose(uv, np.stack([u.ravel(), v.ravel()], 1), atol=1e-9)
    np.testing.assert_allclose(z, 2.0)


def test_fixture_object_canonical_frame():
    obj = load_object(FIXTURE_OBJECT)
    kc = obj.keypoints_canonical
    assert kc[0, 0] > 0 and kc[0, 1] > 0  # front-left at +x, +y
    assert kc[4:, 2].min() > kc[:4, 2].max()  # backrest above the seat
    v = geometry.transform_points(obj.T_canonical_mesh, obj.mesh.vertices)
    assert v[:, 2].min() == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("bad", ["0.26", True, None])
def test_object_numbers_must_be_json_numbers(tmp_path, bad):
    """A keypoint coordinate given as a string ("0.26"), a boolean or null is refused, naming
    the file and the field: numpy alone would read the first two as numbers."""
    import json
    import shutil

    from edgemap.objects import ObjectModelError

    folder = tmp_path / "obj"
    shutil.copytree(FIXTURE_OBJECT, folder)
    doc = json.loads((folder / "object.json").read_text())
    doc["keypoints"][0][0] = bad
    (folder / "object.json").write_text(json.dumps(doc))
    with pytest.raises(ObjectModelError, match=r"object.json: field 'keypoints': must hold only JSON numbers"):
        load_object(folder)


def test_config_overrides_and_errors(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("a: 1\nb:\n  c: x\n")
    cfg = load_config(p, ["b.c=[1, 2]", "a=2.5"])
    assert cfg == {"a": 2.5, "b": {"c": [1, 2]}}
    with pytest.raises(ConfigError, match="no key 'b.d'"):
        apply_overrides(cfg, ["b.d=1"])
    save_config(cfg, tmp_path / "out")
    assert load_config(tmp_path / "out" / "config.yaml") == cfg


def _message():
    q = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_quat()
    return ObjectMessage(3, 70000, 12.25, 1, object_id("chairwood"), np.array([0.5, -0.2, 2.5]), q,
                         0.04, np.diag([0.01, 0.02, 0.03]), 0.8, 1234, 5)


def test_object_message_is_84_bytes_and_round_trips():
    m = _message()
    data = m.encode()
    assert len(data) == 84
    d = ObjectMessage.decode(data)
    assert (d.sensor_id, d.seq, d.stamp, d.class_id, d.object_id, d.num_points, d.detection) == \
        (3, 70000 & 0xFFFF, 12.25, 1, object_id("chairwood"), 1234, 5)
    np.testing.assert_allclose(d.position, m.position, atol=1e-6)
    np.testing.assert_allclose(d.quaternion, m.quaternion, atol=1e-6)
    np.testing.assert_allclose(d.covariance, m.covariance, atol=1e-8)


@pytest.mark.parametrize("mutate, field", [
    (lambda b: b[:-1], "length"),
    (lambda b: b"\x00" + b[1:], "magic"),
    (lambda b: b[:1] + b"\x09" + b[2:], "version"),
    (lambda b: b[:30] + bytes([b[30] ^ 0xFF]) + b[31:], "crc"),
])
def test_malformed_object_message_is_refused(mutate, field):
    with pytest.raises(MessageError, match=field):
        ObjectMessage.decode(mutate(_message().encode()))


def test_segment_message_round_trips_to_a_millimetre():
    pts = np.random.default_rng(0).uniform(-1, 1, (500, 3)) + [0, 0, 3]
    s = SegmentMessage(2, 9, 1.5, 4, pts)
    data = s.encode()
    assert len(data) == 6 * 500 + 36
    d = SegmentMessage.decode(data)
    assert np.abs(d.points - pts).max() <= 0.0006
    with pytest.raises(MessageError, match="count"):
        SegmentMessage.decode(data[:-10] + data[-4:])
