"""Multi-view fusion: world transform, weights 1/d, slerp-like rotation mean, symmetry."""
import numpy as np
from scipy.spatial.transform import Rotation

from backend_helpers import make_chair, make_table, message, pose, ring_cameras
from runtime.backend import fusion
from edgemap.geometry import rotation_angle_deg, symmetric_pose_error
from runtime.backend.submap import VoxelSubmap, ellipsoid


def test_to_world_recovers_the_pose_and_rotates_the_covariance(tmp_path):
    chair = make_chair(tmp_path / "c")
    cam = ring_cameras(4)[1]
    T = pose(0.3, -0.2, 40)
    cov = np.array([[0.04, 0.01, 0], [0.01, 0.02, 0], [0, 0, 0.05]])
    obs = fusion.to_world(message(chair, cam, T, 0, 0.0, cov=cov), cam.T_world_cam)
    assert np.allclose(obs.T_world_object, T, atol=1e-5)
    assert np.allclose(obs.covariance, cov, atol=1e-6)


def test_two_views_fuse_with_inverse_distance_weights(tmp_path):
    chair = make_chair(tmp_path / "c")
    cams = ring_cameras(4)
    d1, d2 = 0.02, 0.06
    T1, T2 = pose(0.0, 0.0, 0.0), pose(0.4, 0.0, 20.0)
    c1, c2 = np.diag([0.01, 0.01, 0.01]), np.diag([0.05, 0.05, 0.05])
    obs = [fusion.to_world(message(chair, cams[0], T1, 0, 0.0, d1, cov=c1), cams[0].T_world_cam),
           fusion.to_world(message(chair, cams[1], T2, 0, 0.0, d2, cov=c2), cams[1].T_world_cam)]
    fused = fusion.fuse(obs, {}, cluster_distance=0.5)
    assert len(fused) == 1 and fused[0].views == 2
    w1, w2 = (1 / d1) / (1 / d1 + 1 / d2), (1 / d2) / (1 / d1 + 1 / d2)  # 0.75, 0.25
    assert np.allclose(fused[0].position, w1 * T1[:3, 3] + w2 * T2[:3, 3], atol=1e-5)
    assert np.allclose(fused[0].covariance, w1 * c1 + w2 * c2, atol=1e-6)
    # The rotation lies on the geodesic between the two, a quarter of the way from view 1.
    yaw = Rotation.from_matrix(fused[0].T_world_object[:3, :3]).as_euler("zyx", degrees=True)
    assert abs(yaw[0] - 5.0) < 0.1 and np.allclose(yaw[1:], 0, atol=1e-3)


def test_symmetric_table_views_180_degrees_apart_fuse_to_one_pose(tmp_path):
    table = make_table(tmp_path / "t")
    cams = ring_cameras(2)
    T = pose(0.1, 0.2, 30.0)
    flipped = T @ table.symmetry_transforms()[1]  # same table, the other labelling
    obs = [fusion.to_world(message(table, cams[0], T, 0, 0.0, 0.03), cams[0].T_world_cam),
           fusion.to_world(message(table, cams[1], flipped, 0, 0.0, 0.03), cams[1].T_world_cam)]
    oid = obs[0].object_id
    fused = fusion.fuse(obs, {oid: table.symmetry_transforms()})
    assert len(fused) == 1
    dt, dr = symmetric_pose_error(fused[0].T_world_object, T, table.symmetry_transforms())
    assert dt < 1e-4 and dr < 0.01
    # The labelling of the most confident (here: the first) view is kept.
    assert rotation_angle_deg(fused[0].T_world_object[:3, :3], T[:3, :3]) < 0.01


def test_two_objects_of_one_model_stay_apart(tmp_path):
    chair = make_chair(tmp_path / "c")
    cams = ring_cameras(3)
    obs = [fusion.to_world(message(chair, c, pose(x, 0, 0), 0, 0.0), c.T_world_cam)
           for c in cams.values() for x in (-1.0, 1.0)]
    fused = fusion.fuse(obs, {}, cluster_distance=0.5)
    assert sorted(round(f.position[0]) for f in fused) == [-1, 1]
    assert all(f.views == 3 for f in fused)


def test_submap_grows_in_the_object_frame_and_ellipsoid_axes():
    sm = VoxelSubmap(voxel_size=0.05, tau_occ=1)
    rng = np.random.default_rng(0)
    pts = rng.uniform([0, 0, 0], [0.2, 0.05, 0.05], (400, 3))
    T1, T2 = pose(1.0, 0.0, 0.0), pose(-1.0, 2.0, 90.0)
    sm.integrate(pts @ T1[:3, :3].T + T1[:3, 3], T1)
    n1 = len(sm.occupied())
    sm.integrate(pts @ T2[:3, :3].T + T2[:3, 3], T2)  # the same surface after the object moved
    assert len(sm.occupied()) == n1 == 4
    assert sm.counts.sum() == 800
    half, axes = ellipsoid(np.diag([0.01, 0.04, 0.09]), n_sigma=1.0)
    assert np.allclose(half, [0.1, 0.2, 0.3]) and np.isclose(np.linalg.det(axes), 1.0)
    assert rotation_angle_deg(np.abs(axes), np.eye(3)) < 1e-6


def test_views_naming_another_model_at_the_same_place_are_outvoted(tmp_path):
    """fusion identity_radius: two cameras call a chair model A, a third, with less confidence,
    calls it model B from 8 cm away; B's view is dropped instead of making a second chair.
    Far apart, or with the vote off, both models stay; other classes are not touched."""
    import dataclasses

    a, b = make_chair(tmp_path / "a", "chair_a"), make_chair(tmp_path / "b", "chair_b")
    table = make_table(tmp_path / "t")
    cams = ring_cameras(4)

    def view(model, cam, x, conf, y=0.0):
        o = fusion.to_world(message(model, cams[cam], pose(x, y, 0), 0, 0.0), cams[cam].T_world_cam)
        return dataclasses.replace(o, confidence=conf)

    obs = [view(a, 0, 0.0, 0.6), view(a, 1, 0.02, 0.5), view(b, 2, 0.08, 0.9), view(table, 3, 0.05, 0.2, y=0.1)]
    kept, dropped = fusion.resolve_identities(obs, 0.3)
    assert dropped == 1 and [o.object_id for o in kept] == [obs[0].object_id, obs[1].object_id, obs[3].object_id]
    fused = fusion.fuse(obs, {}, cluster_distance=0.5, identity_radius=0.3)
    assert sorted((f.object_id, f.views) for f in fused) == sorted([(obs[0].object_id, 2), (obs[3].object_id, 1)])
    # The summed confidence decides: B's single view outweighs A's two when they are weaker.
    kept, _ = fusion.resolve_identities([view(a, 0, 0.0, 0.3), view(a, 1, 0.02, 0.3), view(b, 2, 0.08, 0.9)], 0.3)
    assert [o.object_id for o in kept] == [obs[2].object_id]
    # Two chairs a metre apart are two objects whatever they are called; 0 turns the vote off.
    apart = [view(a, 0, 0.0, 0.6), view(b, 1, 1.0, 0.9)]
    assert fusion.resolve_identities(apart, 0.3) == (apart, 0)
    assert fusion.resolve_identities(obs, 0.0) == (obs, 0)
