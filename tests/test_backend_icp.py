"""ICP on the backend (backend.icp): fused objects refined against the merged segments of
their views, seen from the cameras that saw them."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from backend_helpers import make_chair, message, pose, ring_cameras
from edgemap.config import ConfigError
from edgemap.geometry import invert_T, make_T, symmetric_pose_error, transform_points
from edgemap.messages import SegmentMessage, object_id
from runtime import icp
from runtime.backend.fusion import FusedObject
from runtime.backend.node import Backend
from runtime.backend.refine import BackendIcpConfig
from runtime.transport import FramePacket, SegmentPacket, objects_key, segments_key


def _seen_side(model, T_world, cam, count: int, seed: int) -> np.ndarray:
    """(N, 3) camera-frame points of the model surface facing the camera, with 3 mm noise:
    what one sensor's segment holds of the object."""
    rng = np.random.default_rng(seed)
    cloud = icp.sample_model(model, 4 * count, rng)
    T_cam = invert_T(cam.T_world_cam) @ T_world
    pts = icp.visible_points(cloud, T_cam)[:count]
    return pts + rng.normal(0, 0.003, pts.shape)


def _frame_set(backend, cams, model, T_true, T_sent, k, segments=True):
    for sid, cam in cams.items():
        msg = message(model, cam, T_sent, k, float(k), 0.03)
        if segments:
            seg = SegmentMessage(sid, k, float(k), 0, _seen_side(model, T_true, cam, 400, 10 * k + sid))
            backend.receive(segments_key(sid), SegmentPacket.from_messages(sid, k, float(k), [seg]).encode())
        out = backend.receive(objects_key(sid), FramePacket.from_messages(sid, k, float(k), [msg]).encode())
    return out


def _tracked(model, cams, T_true, T_sent, icp_cfg, segments=True):
    backend = Backend({"icp": icp_cfg, "sync": {"max_lag_s": 0.5, "timeout_s": None}}, [model], cams)
    results = []
    for k in range(4):
        results += _frame_set(backend, cams, model, T_true, T_sent, k, segments)
    results += backend.flush()
    T = results[-1].tracks[0][1]
    return backend, symmetric_pose_error(T, T_true, [np.eye(4)], model.mesh.centroid)


def test_backend_icp_pulls_the_fused_pose_onto_the_merged_segments(tmp_path):
    model = make_chair(tmp_path / "chair")
    cams = ring_cameras(3)
    T_true = pose(0.3, -0.2, 20.0)
    # Every sensor sent the same pose, 6 cm and 7 degrees of yaw off: fusion keeps the error.
    T_sent = pose(0.3 + 0.05, -0.2 - 0.035, 27.0)
    _, (dt_fused, dr_fused) = _tracked(model, cams, T_true, T_sent, False)
    backend, (dt, dr) = _tracked(model, cams, T_true, T_sent, True)
    assert dt_fused > 0.05 and dr_fused > 6.5
    assert dt < 0.01 and dr < 1.0, (dt, dr)
    assert backend.icp.refined > 0 and backend.counters.as_dict()["icp_refined"] == backend.icp.refined


def test_without_segments_or_with_a_bad_fit_the_fused_pose_stays(tmp_path):
    model = make_chair(tmp_path / "chair")
    cams = ring_cameras(3)
    T_true = pose(0.0, 0.0, 0.0)
    T_sent = pose(0.03, 0.0, 3.0)
    backend, (dt, dr) = _tracked(model, cams, T_true, T_sent, True, segments=False)
    assert backend.icp.refined == 0 and backend.icp.kept > 0
    assert abs(dt - 0.03) < 0.005 and abs(dr - 3.0) < 0.5
    # Merged points 1 m beside the fused pose: no model point within reach, the fused pose stays.
    far = make_T(np.eye(3), [1.0, 0.0, 0.0]) @ T_true
    pts = transform_points(far, model.sample_surface(300, np.random.default_rng(0)))
    f = FusedObject(1, object_id(model.name), T_sent, np.eye(3), 0.03, [0, 1, 2], pts)
    assert backend.icp.refine_one(f) is f


def test_merged_views_see_more_of_the_model_than_one():
    """icp.evaluate's visible side with several viewpoints is the union of each one's."""
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(2000, 3))
    cloud = icp.ModelCloud(pts, pts / np.linalg.norm(pts, axis=1, keepdims=True))  # a sphere's normals
    T = make_T(Rotation.from_euler("z", 10, degrees=True).as_matrix(), [0, 0, 5.0])
    # Six viewpoints 20 m out along the axes: every radial normal faces one of them.
    eyes = np.array([0, 0, 5.0]) + 20 * np.vstack([np.eye(3), -np.eye(3)])
    one = icp.visible_points(cloud, T)  # the camera at the origin, 5 m in front
    both = icp.evaluate(cloud, transform_points(T, pts), T, 0.03, eyes=eyes)
    assert len(one) < 0.6 * len(pts)
    assert both.cost_segment == pytest.approx(0.0) and both.cost == pytest.approx(0.0)  # every point seen
    assert icp.evaluate(cloud, transform_points(T, pts), T, 0.03).cost > 0.001  # the back half unseen


def test_backend_icp_settings_are_checked_by_name():
    assert BackendIcpConfig.from_value(True).enabled and not BackendIcpConfig.from_value(False).enabled
    assert BackendIcpConfig.from_value({"min_fitness": 0.5}).enabled
    with pytest.raises(ConfigError, match="backend.icp.min_fitness"):
        BackendIcpConfig.from_value({"min_fitness": "high"})
    with pytest.raises(ConfigError, match="backend.icp.*unknown keys.*iterationz"):
        BackendIcpConfig.from_value({"iterationz": 3})
    with pytest.raises(ConfigError, match="backend.icp"):
        BackendIcpConfig.from_value("yes")
