"""The edge node's shortcuts give the same figures as the plain formulations they replace:
known-pair clustering, the outlier filter with its bounded search, back-projection, the
incremental ICP visibility test, off-grid labels, cached trees, PnP over several models."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from runtime import icp
from runtime.edge import association, pointcloud, pose, segmentation


def blobs(rng, n_blobs=4, per=400, noise=30):
    """Points on a few noisy planar patches plus scattered outliers, voxel-grid-like."""
    parts = []
    for b in range(n_blobs):
        centre = rng.uniform(-1, 1, 3) * [1.0, 1.0, 0.3] + [0, 0, 2.5]
        uv = rng.uniform(-0.15, 0.15, (per, 2))
        normal = rng.normal(size=3)
        normal /= np.linalg.norm(normal)
        e1 = np.cross(normal, [1.0, 0, 0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(normal, e1)
        parts.append(centre + uv[:, :1] * e1 + uv[:, 1:] * e2 + 0.003 * rng.normal(size=(per, 3)))
    parts.append(rng.uniform(-1.2, 1.2, (noise, 3)) + [0, 0, 2.5])
    return pointcloud.voxel_downsample(np.concatenate(parts), 0.015)


@pytest.mark.parametrize("seed", range(6))
def test_filtered_clusters_equal_filter_then_clusters(seed):
    rng = np.random.default_rng(seed)
    pts = blobs(rng, n_blobs=1 + seed % 4)
    for k, radius, min_points in ((12, 0.05, 40), (8, 0.03, 1), (3, 0.05, 10)):
        kept, clusters = pointcloud.filtered_clusters(pts, k, 2.0, radius, min_points)
        ref = pointcloud.statistical_outlier_filter(pts, k, 2.0)
        assert np.array_equal(kept, ref)
        ref_clusters = pointcloud.euclidean_clusters(ref, radius, min_points)
        assert len(clusters) == len(ref_clusters)
        assert all(np.array_equal(a, b) for a, b in zip(clusters, ref_clusters))
    few = pts[:5]
    assert np.array_equal(pointcloud.filtered_clusters(few, 12, 2.0, 0.05, 1)[0], few)


def test_cluster_labels_with_known_pairs_and_ranks():
    rng = np.random.default_rng(7)
    pts = blobs(rng, n_blobs=5, noise=80)
    ref = pointcloud.cluster_labels(pts, 0.05)
    i, j = cKDTree(pts).query_pairs(0.02, output_type="ndarray").T  # a subset of the graph
    got = pointcloud.cluster_labels(pts, 0.05, (i, j))
    assert got[0] == ref[0] and np.array_equal(got[1], ref[1])
    for min_points in (1, 30):
        clusters = pointcloud.euclidean_clusters(pts, 0.05, min_points)
        count, ranks = pointcloud.cluster_ranks(pts, 0.05, min_points)
        assert count == len(clusters)
        expect = np.full(len(pts), -1)
        for r, members in enumerate(clusters):
            expect[members] = r
        assert np.array_equal(ranks, expect)


def test_outlier_bound_keeps_the_distances():
    rng = np.random.default_rng(1)
    pts = blobs(rng, noise=200)
    keep, dist, idx = pointcloud._outlier_test(pts, 12, 2.0, 0.02)  # many points searched again
    ref = cKDTree(pts).query(pts, k=13)[0]
    assert np.array_equal(dist, ref)
    assert np.array_equal(pts[keep], pointcloud.statistical_outlier_filter(pts, 12, 2.0))


@pytest.mark.parametrize("table", [False, True])
def test_masked_points_equal_pixel_points(table):
    rng = np.random.default_rng(2)
    h, w = 60, 80
    depth = rng.uniform(0.5, 4.0, (h, w)).astype(np.float32)
    depth[rng.random((h, w)) < 0.2] = 0
    depth[3, 4] = np.nan
    K = np.array([[301.7, 0, 39.3], [0, 299.1, 30.8], [0, 0, 1]])
    rays = rng.normal(size=(h, w, 2)).astype(np.float32) if table else None
    mask = rng.random((h, w)) < 0.5
    v, u = pointcloud.masked_pixels(mask, depth)
    z = depth[v, u].astype(np.float64)
    plain = np.column_stack([rays[v, u].astype(np.float64) * z[:, None], z]) if table else \
        np.column_stack([np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]], 1) * z[:, None], z])
    assert np.array_equal(pointcloud.pixel_points(depth, v, u, K, rays), plain)
    assert np.array_equal(pointcloud.depth_points(depth, mask, K, rays), plain)
    y0, x0 = 7, 11
    vv, uu, pts = pointcloud.masked_points(mask[y0:, x0:], depth[y0:, x0:], K, rays, (y0, x0))
    sel = (v >= y0) & (u >= x0)
    assert np.array_equal(vv + y0, v[sel]) and np.array_equal(uu + x0, u[sel]) and np.array_equal(pts, plain[sel])


def test_incremental_visibility_matches_full_test():
    rng = np.random.default_rng(4)
    pts = rng.normal(size=(3000, 3)) * [0.3, 0.3, 0.5]
    normals = rng.normal(size=(3000, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    cloud = icp.ModelCloud(pts, normals)
    vis = icp._Visibility(cloud)
    eye = np.array([0.5, -2.0, 1.0, 1.0])
    for step in range(200):  # small steps (ICP iterations) and a few jumps (refreshes)
        eye[:3] += rng.normal(size=3) * (0.5 if step % 50 == 49 else 0.005)
        got, ref = vis.mask(eye), icp._visible_mask(cloud, eye)
        assert (got is None and ref is None) or np.array_equal(got, ref)


def test_nearest_labels_follow_the_balanced_tree_on_ties():
    # A pixel-like grid: points between grid points are exactly as far from two of them.
    g = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0), [0.0]), -1).reshape(-1, 3) * 0.01
    labels = np.arange(len(g)) % 3
    query = np.concatenate([g[:-1] + [0.005, 0, 0], g + [0.002, 0.001, 0], [[5.0, 5.0, 5.0]]])
    _, nn = cKDTree(g).query(query, distance_upper_bound=0.02)
    ref = np.where(nn < len(g), labels[np.minimum(nn, len(g) - 1)], -1)
    assert np.array_equal(segmentation._nearest_labels(g, labels, query, 0.02), ref)
    assert np.array_equal(segmentation._nearest_labels(g, labels, query, 0.02, pointcloud.kdtree(g)), ref)


def test_grid_radius_and_cross():
    rng = np.random.default_rng(5)
    for _ in range(200):
        z = rng.uniform(0.3, 12.0, rng.integers(1, 50))
        fx, stride = rng.uniform(200, 700), int(rng.integers(1, 5))
        ref = max(0.05, 1.5 * (stride * float(np.percentile(z, 90)) / fx))
        assert segmentation._grid_radius(z, fx, 0.05, stride) == ref
        a, b = rng.normal(size=3), rng.normal(size=3)
        assert np.array_equal(segmentation._cross(a, b), np.cross(a, b))


def test_association_with_given_trees():
    rng = np.random.default_rng(6)
    segments = [rng.normal(size=(300, 3)) + [i, 0, 3] for i in range(3)]
    skeletons = [rng.normal(size=(6, 3)) * 0.1 + [i, 0, 3] for i in (2, 0, 1)]
    trees = [pointcloud.kdtree(s) for s in segments]
    assert np.array_equal(association.distance_matrix(skeletons, segments, trees),
                          association.distance_matrix(skeletons, segments))
    with_trees = association.associate(skeletons, segments, 1.0, trees=trees)
    assert with_trees == association.associate(skeletons, segments, 1.0)


def test_segment_tree_gives_the_same_icp_figures():
    rng = np.random.default_rng(8)
    pts = rng.normal(size=(2000, 3)) * 0.2
    normals = rng.normal(size=(2000, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    cloud = icp.ModelCloud(pts, normals)
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 2.5]
    segment = pts[:800] + [0.01, 0.0, 2.5]
    a = icp.evaluate(cloud, segment, T, 0.03)
    b = icp.evaluate(cloud, segment, T, 0.03, segment_tree=cKDTree(segment))
    assert (a.fitness, a.rmse, a.cost, a.cost_segment) == (b.fitness, b.rmse, b.cost, b.cost_segment)


def test_pnp_best_model_is_the_best_single_solve(tmp_path):
    from edge_helpers import make_chair_folder

    chair = make_chair_folder(tmp_path / "c")
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, 3.0]
    cam = chair.keypoints @ T[:3, :3].T + T[:3, 3]
    uv = cam[:, :2] / cam[:, 2:] * 500 + [320, 240]
    uv[1] += [25.0, -10.0]  # one outlier
    conf = np.array([1.0, 0.9, 0.2, 1.0, 1.0, 0.8])[:len(uv)]
    best = pose.pnp_best_model(uv, conf, [chair], K, np.zeros(5), min_confidence=0.3, reproj_px=8.0, iterations=300)
    single = pose.solve_pnp(uv, conf, pose.labellings(chair)[0], K, np.zeros(5), 0.3, 8.0, 300)
    assert best is not None and single is not None
    assert np.array_equal(best.T_cam_object, single.T_cam_object) and np.array_equal(best.inliers, single.inliers)
