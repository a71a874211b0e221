"""Far objects under stereo depth noise: the edge's clustering reaches along the ray as far as
the noise there (pointcloud.range_compressed), so a chair 6 m from a 320x240 camera keeps its
segment, and two chairs side by side at that range stay two clusters. Depth ray-cast with
trimesh, noise from the generator's stereo model (scenegen/depthnoise.py)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from edge_helpers import look_at, make_chair_folder, posed, render
from edgemap import geometry
from runtime.edge import pointcloud
from runtime.edge.node import EdgeConfig, EdgeNode
from runtime.edge.segmentation import GroundTruthDetector
from runtime.sources import Frame
from scenegen.depthnoise import DepthNoise

W, H = 320, 240
F = W / 2  # 90 deg horizontal field of view, as the recordings' D455 colour camera
K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1.0]])


@pytest.fixture(scope="module")
def chair(tmp_path_factory):
    return make_chair_folder(tmp_path_factory.mktemp("obj") / "boxchair")


def _frame(meshes, distance: float, seed: int, target=(0.0, 0.0, 0.4)):
    """(Frame with noisy depth, ids, the depth without noise) of world meshes seen from `distance` m, camera 2.4 m up."""
    T_wc = look_at((target[0] + distance, target[1], 2.4), target)
    depth, ids = render(meshes, K, T_wc, W, H)
    noisy = DepthNoise().apply(depth, F, np.random.default_rng(seed))
    frame = Frame(0, 1.0, np.full((H, W, 3), 128, np.uint8), noisy, K, np.zeros(5), T_wc, 0, "t0001.000",
                  instance_mask=np.where(ids >= 0, ids + 1, 0).astype(np.uint16),
                  floor_world=np.array([0, 0, 1.0, 0.0]))
    return frame, ids, depth


def _segment(chair, frame, mask, **cfg):
    node = EdgeNode({"edge": cfg}, [chair], None, GroundTruthDetector({chair.name: chair.cls}))
    return node.segment_points(mask, frame, node.floor_plane(frame, []))


def test_compression_leaves_near_points_and_grows_the_reach_along_the_ray():
    a = pointcloud.stereo_sigma_coefficient(F, 0.095, 0.08)
    assert a == pytest.approx(0.08 / (F * 0.095))
    near = np.array([[0.1, 0.2, 1.5], [0.0, 0.0, 2.0]])
    assert pointcloud.range_compressed(near, 0.05, a, 2.0) is near  # z0 = 2.18 m: nothing to do
    far = near * 3
    assert pointcloud.range_compressed(far, 0.05, 0.0, 2.0) is far  # no noise model: off
    assert pointcloud.range_compressed(far, 0.05, a, 0.0) is far
    # Two points on one ray at 6 m, 2 sigma_z apart, come within the radius; two across the
    # ray at 6 m, 10 cm apart, stay farther apart than it.
    z, sz = 6.0, a * 36.0
    along = pointcloud.range_compressed(np.array([[0, 0, z], [0, 0, z + 2 * sz]]), 0.05, a, 2.0)
    assert np.linalg.norm(along[1] - along[0]) < 0.05
    across = pointcloud.range_compressed(np.array([[0, 0, z], [0.1, 0, z]]), 0.05, a, 2.0)
    assert np.linalg.norm(across[1] - across[0]) > 0.05
    # Directions kept: every point moves along its own ray.
    pts = np.random.default_rng(0).uniform([-3, -2, 1], [3, 2, 8], (50, 3))
    out = pointcloud.range_compressed(pts, 0.05, a, 2.0)
    assert np.allclose(np.cross(out, pts), 0, atol=1e-9)
    ray = np.outer(np.linspace(1, 8, 30), [0.1, -0.2, 1.0])
    assert np.all(np.diff(pointcloud.range_compressed(ray, 0.05, a, 2.0)[:, 2]) > 0)


@pytest.mark.parametrize("seed", range(3))
def test_a_far_chair_keeps_its_segment_under_stereo_noise(chair, seed):
    T = geometry.make_T(Rotation.from_euler("z", 30, degrees=True).as_matrix(), [0, 0, 0])
    frame, ids, clean = _frame([posed(chair, T)], 6.0, seed)
    mask = ids == 0
    valid = int(np.count_nonzero(mask & (frame.depth_m > 0)))
    # sigma_z at 6 m is 0.19 m here, four times the 5 cm radius: the fixed radius leaves
    # clusters under min_points (40) and nothing of the chair.
    assert len(_segment(chair, frame, mask, cluster_noise_sigmas=0.0)) == 0
    pts = _segment(chair, frame, mask)
    assert len(pts) >= 0.6 * valid
    # The points are the chair's: none lies beyond 4 sigma_z of its noiseless points above the
    # floor (the thin legs the sensor model mostly drops are what the segment lacks).
    truth = pointcloud.depth_points(clean, mask, K)
    plane = pointcloud.transform_plane(frame.T_cam_world, np.array([0, 0, 1.0, 0]))
    truth = truth[pointcloud.plane_distance(plane, truth) > 0.02]
    from scipy.spatial import cKDTree
    assert cKDTree(truth).query(pts)[0].max() < 4 * pointcloud.stereo_sigma_coefficient(F, 0.095, 0.08) * 6.5 ** 2


def test_two_far_chairs_side_by_side_stay_apart(chair):
    # Two chairs 6 m from the camera, side by side across the view, 0.25 m between them.
    Ts = [geometry.make_T(np.eye(3), [0, -0.35, 0]), geometry.make_T(np.eye(3), [0, 0.35, 0])]
    frame, ids, _ = _frame([posed(chair, T) for T in Ts], 6.0, 0)
    both = (ids >= 0) & (frame.depth_m > 0)
    v, u, pts = pointcloud.masked_points(both, frame.depth_m, K)
    owner = ids[v, u]
    plane = pointcloud.transform_plane(frame.T_cam_world, np.array([0, 0, 1.0, 0]))
    keep = pointcloud.plane_distance(plane, pts) > 0.02
    pts, owner = pts[keep], owner[keep]
    c = EdgeConfig()
    a = pointcloud.stereo_sigma_coefficient(F, c.stereo_baseline_m, c.stereo_disparity_sigma_px)
    metric = pointcloud.range_compressed(pts, c.cluster_radius, a, c.cluster_noise_sigmas)
    clusters = pointcloud.euclidean_clusters(metric, c.cluster_radius, c.min_points)
    assert len(clusters) >= 2
    for cl in clusters:  # no cluster holds both chairs
        assert len(np.unique(owner[cl])) == 1
    assert {int(owner[clusters[0][0]]), int(owner[clusters[1][0]])} == {0, 1}
    # A radius that grows with the noise in every direction (2 sigma_z) joins them.
    wide = pointcloud.euclidean_clusters(pts, 2 * a * 36.0, c.min_points)
    assert len(np.unique(owner[wide[0]])) == 2


def test_far_chairs_get_poses_with_their_stage_counts(chair):
    """The node end to end at 5 m (the recording's 2D keypoints): the fixed radius segments
    nothing; the noise-aware clustering and fit figures give a pose of every chair, within a
    few cm (the PnP pose is exact here; ICP against the noisy points moves it)."""
    from runtime.sources import GtObject, gt_keypoints_2d

    scenes = []
    for seed in range(3):
        T = geometry.make_T(Rotation.from_euler("z", 30 + 20 * seed, degrees=True).as_matrix(), [0, 0, 0])
        frame, _, _ = _frame([posed(chair, T)], 5.0, seed)
        frame.gt_objects = [GtObject(chair.name, "chair", T, 1,
                                     gt_keypoints_2d(chair, frame.T_cam_world @ T, K, frame.dist, frame.size))]
        scenes.append((frame, T))

    def run(**edge):
        node = EdgeNode({"edge": edge}, [chair], None, GroundTruthDetector({chair.name: chair.cls}))
        errors = []
        for frame, T in scenes:
            for d in node.process(frame):
                errors.append(geometry.symmetric_pose_error(frame.T_world_cam @ d.T_cam_object, T,
                                                            chair.symmetry_transforms(), chair.mesh.centroid))
        return node.stats, errors

    stats, errors = run(cluster_noise_sigmas=0.0, icp_noise_sigmas=0.0)
    assert (stats.detections, stats.segmented, stats.sent) == (3, 0, 0)
    stats, errors = run()
    assert (stats.segmented, stats.pnp, stats.associated, stats.icp_dropped, stats.sent) == (3, 3, 3, 0, 3)
    for dt, dr in errors:
        assert dt < 0.08 and dr < 20.0
    # Without the noise-aware fit figures the same segments' right poses fall under the
    # fitness gate (a 3 cm radius keeps few points with sigma_z 0.13 m at 5 m).
    stats, _ = run(icp_noise_sigmas=0.0)
    assert stats.segmented == 3 and stats.icp_dropped >= 1
