"""The PnP pose refit on the floor (pose.fit_on_floor, edge.pnp_floor_fit): from a small crop
with a few pixels of keypoint error, six-degree-of-freedom PnP gets the range wrong and making
its pose upright keeps that error; the same keypoints with the object standing on the floor
(yaw and floor position only) give the range from the keypoints' image rows. A chair under a
seated person shows its keypoints on a small crop, so this is where it lost its pose."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from edge_helpers import look_at, make_chair_folder
from edgemap import geometry
from runtime.edge import pointcloud, pose

W, H = 320, 240
F = W / 2  # 90 deg horizontal field of view, as the recordings' cameras
K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1.0]])


@pytest.fixture(scope="module")
def chair(tmp_path_factory):
    # The mesh out of its canonical frame (as dataset templates are), so the fit works in the mesh's coordinates.
    T = geometry.make_T(Rotation.from_euler("x", 90, degrees=True).as_matrix(), [0.1, 0.0, -0.2])
    return make_chair_folder(tmp_path_factory.mktemp("obj") / "boxchair", T_mesh_canonical=T)


def _view(chair, distance: float, yaw_deg: float):
    """(T_cam_object, floor plane in the camera frame) of the chair standing at the world origin."""
    T_world_object = geometry.make_T(Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix(), [0, 0, 0]) \
        @ chair.T_canonical_mesh
    T_cw = geometry.invert_T(look_at((distance, 0.8, 2.4), (0, 0, 0.4)))
    return T_cw @ T_world_object, pointcloud.transform_plane(T_cw, np.array([0, 0, 1.0, 0.0]))


def _project(T, pts):
    P = geometry.transform_points(T, pts)
    return P[:, :2] / P[:, 2:3] * F + [(W - 1) / 2, (H - 1) / 2]


def _errors(chair, T_est, T_true):
    return geometry.symmetric_pose_error(T_est, T_true, chair.symmetry_transforms(), chair.mesh.centroid)


def test_exact_keypoints_give_the_exact_pose_on_the_floor(chair):
    T, plane = _view(chair, 4.0, 30.0)
    uv = _project(T, chair.keypoints)
    inl = np.ones(len(uv), bool)
    # A start 30 cm and 20 deg off on the floor.
    T_floor = pose.floor_frame(plane)
    yaw, xy = pose.floor_coordinates(chair, T_floor, T)
    start = pose.pose_on_floor(chair, T_floor, yaw + np.radians(20), xy + [0.3, -0.1])
    fit, rms = pose.fit_on_floor(chair, start, plane, uv, inl, 0, K, np.zeros(5))
    dt, dr = _errors(chair, fit, T)
    assert rms < 0.05 and dt < 1e-3 and dr < 0.1


def test_floor_fit_recovers_the_range_that_pnp_gets_wrong(chair):
    """Small crops (a chair 4-5 m from a 320x240 camera, about 40 px high), 1.5 px of keypoint
    noise: PnP then upright against PnP refit on the floor, over 40 draws."""
    rng = np.random.default_rng(0)
    upright, fitted = [], []
    for i in range(40):
        T, plane = _view(chair, 4.0 + (i % 5) * 0.25, 15.0 * i)
        uv = _project(T, chair.keypoints) + rng.normal(0, 1.5, (len(chair.keypoints), 2))
        r = pose.pnp_best_model(uv, np.ones(len(uv)), [chair], K, np.zeros(5))
        if r is None:
            continue
        up = pose.make_upright(chair, r.T_cam_object, plane)
        fit, _ = pose.fit_on_floor(chair, up, plane, uv, r.inliers, r.labelling, K, np.zeros(5))
        upright.append(_errors(chair, up, T)[0])
        fitted.append(_errors(chair, fit, T)[0])
    assert len(upright) >= 30
    print(f"upright PnP {np.mean(upright) * 100:.1f} cm, refit on the floor {np.mean(fitted) * 100:.1f} cm "
          f"(worst {np.max(upright) * 100:.1f} / {np.max(fitted) * 100:.1f})")
    # Measured: 21.7 cm against 5.1 cm (worst 73.1 / 14.8 cm).
    assert np.mean(fitted) < 0.3 * np.mean(upright)
    assert np.mean(fitted) < 0.08 and np.max(fitted) < 0.5 * np.max(upright)


def test_the_node_associates_small_chairs_that_upright_pnp_puts_off_their_segment(chair):
    """The node end to end (ray-cast depth, the recording's 2D keypoints with 1.5 px of noise,
    a chair about 40 px high): upright PnP puts some skeletons farther than tau_dist from their
    segment (eq. 2 drops them); refit on the floor, every chair is associated and ICP's start
    lies within a few cm. The stage counts say where."""
    from edge_helpers import posed, render
    from runtime.edge.node import EdgeNode
    from runtime.edge.segmentation import GroundTruthDetector
    from runtime.sources import Frame, GtObject, gt_keypoints_2d

    rng = np.random.default_rng(1)
    scenes = []
    for i in range(6):
        T = geometry.make_T(Rotation.from_euler("z", 40 + 50 * i, degrees=True).as_matrix(), [0, 0, 0]) \
            @ chair.T_canonical_mesh
        T_wc = look_at((4.5, 0.8, 2.4), (0, 0, 0.4))
        depth, ids = render([posed(chair, T)], K, T_wc, W, H)
        kp = gt_keypoints_2d(chair, geometry.invert_T(T_wc) @ T, K, np.zeros(5), (W, H))
        kp[:, :2] += rng.normal(0, 1.5, (len(kp), 2))
        frame = Frame(0, 1.0, np.full((H, W, 3), 128, np.uint8), depth, K, np.zeros(5), T_wc, 0, "t0001.000",
                      instance_mask=np.where(ids == 0, 1, 0).astype(np.uint16), floor_world=np.array([0, 0, 1.0, 0]),
                      gt_objects=[GtObject(chair.name, "chair", T, 1, kp)])
        scenes.append((frame, T))

    def run(fit: bool):
        node = EdgeNode({"edge": {"pnp_floor_fit": fit, "segment_fallback_unassociated": False}}, [chair], None,
                        GroundTruthDetector({chair.name: chair.cls}))
        starts = []
        for frame, T in scenes:
            for d in node.process(frame):
                starts.append(_errors(chair, frame.T_world_cam @ d.debug["upright_pose"], T)[0])
        return node.stats, starts

    off, starts_off = run(False)
    on, starts_on = run(True)
    print(f"associated {off.associated} -> {on.associated} of {on.pnp}; ICP starts "
          f"{np.mean(starts_off) * 100:.1f} -> {np.mean(starts_on) * 100:.1f} cm")
    assert off.pnp == on.pnp == len(scenes)
    assert off.associated < len(scenes) and on.associated == len(scenes) == on.sent
    assert np.mean(starts_on) < 0.05
