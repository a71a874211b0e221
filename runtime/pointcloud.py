"""Point clouds from depth: back-projection, voxel grid, outlier filter, Euclidean clustering,
floor plane. All points are (N, 3) float64 metres in the camera frame unless said otherwise.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from runtime import geometry


def depth_points(depth_m: np.ndarray, mask: np.ndarray, K: np.ndarray,
                 table: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame points of the masked pixels with depth > 0, in row-major pixel order.

    depth_m (H, W) metres; mask (H, W) bool; table (H, W, 2): BEHAVE's per-pixel ray table
    (used instead of K when given, since it includes the lens distortion).
    """
    v, u = masked_pixels(mask, depth_m)
    return pixel_points(depth_m, v, u, K, table)


def masked_pixels(mask: np.ndarray, depth_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(v, u) of the masked pixels with finite depth > 0, row-major (np.nonzero's order).

    np.nonzero runs on the mask's bounding box only: an object covers a small part of the
    frame, and nonzero over a whole 640x480 image costs more than the rest of the stage."""
    rows = np.flatnonzero(mask.any(1))
    if len(rows) == 0:
        return np.zeros(0, np.intp), np.zeros(0, np.intp)
    cols = np.flatnonzero(mask.any(0))
    r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    d = depth_m[r0:r1, c0:c1]
    v, u = np.nonzero(mask[r0:r1, c0:c1] & (d > 0) & np.isfinite(d))
    return v + r0, u + c0


def pixel_points(depth_m: np.ndarray, v: np.ndarray, u: np.ndarray, K: np.ndarray,
                 table: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) camera-frame points of pixels (v, u) (their depth must be valid)."""
    z = depth_m[v, u].astype(np.float64)
    if table is not None:
        rays = table[v, u].astype(np.float64)
    else:
        rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]], axis=1)
    return np.column_stack([rays * z[:, None], z])


def kdtree(points: np.ndarray) -> cKDTree:
    """cKDTree for one-shot use: an unbalanced tree (sliding-midpoint splits) builds about
    twice as fast and finds neighbours at the same distances; the larger leaves suit these
    small clouds (measured on 600-3000 point object clouds: build + query about 30 % faster).
    Between exactly equidistant points it may pick another one than the default tree."""
    return cKDTree(points, leafsize=32, balanced_tree=False, compact_nodes=False)


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Mean point per occupied voxel of edge `voxel` m (voxel <= 0: unchanged)."""
    if voxel <= 0 or len(points) == 0:
        return points
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(0)
    # One int64 per voxel: np.unique on a 1-D array is several times faster than on rows.
    span = keys.max(0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    # bincount sums in the same order as np.add.at, an order of magnitude faster.
    sums = np.column_stack([np.bincount(inverse, points[:, i], len(counts)) for i in range(3)])
    return sums / counts[:, None]


def statistical_outlier_filter(points: np.ndarray, k: int = 16, std_ratio: float = 2.0) -> np.ndarray:
    """Drop points whose mean distance to their k nearest neighbours exceeds
    mean + std_ratio * std over the cloud (PCL's StatisticalOutlierRemoval, on cKDTree)."""
    if len(points) <= k:
        return points
    dist, _ = kdtree(points).query(points, k=k + 1)
    mean_d = dist[:, 1:].mean(1)
    keep = mean_d <= mean_d.mean() + std_ratio * mean_d.std()
    return points[keep]


def cluster_labels(points: np.ndarray, radius: float) -> tuple[int, np.ndarray]:
    """(count, (N,) label) of the connected components of the radius graph (pairs <= radius).

    The graph goes to connected_components as a one-sided CSR matrix with connection="weak":
    the same components as directed=False without building the symmetric copy, numbered by
    their lowest point index (the traversal starts at each unlabelled point in turn), so the
    order of the pairs and of each row's columns does not matter."""
    n = len(points)
    i, j = kdtree(points).query_pairs(radius, output_type="ndarray").T
    # The CSR arrays directly (rows grouped by a stable sort of the first index, which numpy
    # does as a linear radix sort on 16-bit keys): csr_matrix((data, (i, j))) would sort every
    # row's columns too, which the components do not need. float64 data: no conversion there.
    order = np.argsort(i.astype(np.uint16) if n <= 1 << 16 else i, kind="stable")
    indptr = np.concatenate([[0], np.cumsum(np.bincount(i, minlength=n))])
    graph = csr_matrix((np.ones(len(i)), j[order], indptr), shape=(n, n))
    return connected_components(graph, directed=True, connection="weak")


def euclidean_clusters(points: np.ndarray, radius: float, min_points: int = 1) -> list[np.ndarray]:
    """Connected components of the radius graph, largest first (ties: lowest label first);
    each an ascending index array."""
    if len(points) == 0:
        return []
    count, labels = cluster_labels(points, radius)
    sizes = np.bincount(labels, minlength=count)
    # One stable sort groups the members of every component (ascending indices), instead of a
    # pass over all points per component (thousands of single-point components in a crop).
    members = np.split(np.argsort(labels, kind="stable"), np.cumsum(sizes)[:-1])
    order = np.argsort(-sizes, kind="stable")
    return [members[c] for c in order if sizes[c] >= min_points]


def covariance(points: np.ndarray) -> np.ndarray:
    """(3, 3) covariance of (N, 3) points (zeros for fewer than 2)."""
    if len(points) < 2:
        return np.zeros((3, 3))
    return np.cov(points.T)


def plane_distance(plane: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Signed distances of (N, 3) points to plane (4,) n . p + d = 0 (positive above)."""
    return points @ plane[:3] + plane[3]


def transform_plane(T_b_a: np.ndarray, plane_a: np.ndarray) -> np.ndarray:
    """Plane (4,) in frame a -> the same plane in frame b."""
    n = T_b_a[:3, :3] @ plane_a[:3]
    point_a = -plane_a[3] * plane_a[:3]
    point_b = geometry.transform_points(T_b_a, point_a[None])[0]
    return np.array([*n, -n @ point_b])


def fit_plane_ransac(points: np.ndarray, rng: np.random.Generator, threshold: float = 0.02,
                     iterations: int = 200, up_hint: np.ndarray | None = None,
                     max_angle_deg: float = 45.0) -> tuple[np.ndarray, np.ndarray] | None:
    """Largest plane (4,) with inlier mask, or None.

    Written by hand (a few lines of numpy RANSAC: no maintained library in the runtime's
    dependencies fits a constrained plane). With `up_hint`, only planes whose normal is within
    `max_angle_deg` of it count (the floor rather than a wall), and the normal is flipped to
    point along the hint. The winner is refined by least squares on its inliers.
    """
    if len(points) < 3:
        return None
    hint = None if up_hint is None else np.asarray(up_hint, float) / np.linalg.norm(up_hint)
    cos_max = np.cos(np.radians(max_angle_deg))
    idx = rng.integers(0, len(points), size=(iterations, 3))
    best, best_count = None, 0
    for a, b, c in idx:
        n = np.cross(points[b] - points[a], points[c] - points[a])
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n /= norm
        if hint is not None:
            if abs(n @ hint) < cos_max:
                continue
            n = n if n @ hint > 0 else -n
        count = int((np.abs(points @ n - n @ points[a]) < threshold).sum())
        if count > best_count:
            best, best_count = np.array([*n, -n @ points[a]]), count
    if best is None:
        return None
    inliers = np.abs(plane_distance(best, points)) < threshold
    centroid = points[inliers].mean(0)
    _, _, vt = np.linalg.svd(points[inliers] - centroid, full_matrices=False)
    n = vt[2] if vt[2] @ best[:3] > 0 else -vt[2]
    plane = np.array([*n, -n @ centroid])
    return plane, np.abs(plane_distance(plane, points)) < threshold


def floor_from_depth(depth_m: np.ndarray, K: np.ndarray, rng: np.random.Generator,
                     exclude: np.ndarray | None = None, table: np.ndarray | None = None,
                     stride: int = 4, threshold: float = 0.02, iterations: int = 200,
                     max_angle_deg: float = 45.0) -> np.ndarray | None:
    """Floor plane (4,) in the camera frame from one depth image, or None.

    Cameras stand upright, so the floor normal is near the image's up direction (-y in OpenCV
    axes); `exclude` (H, W) bool masks objects and people out.
    """
    mask = np.zeros(depth_m.shape, bool)
    mask[::stride, ::stride] = True
    if exclude is not None:
        mask &= ~exclude
    pts = depth_points(depth_m, mask, K, table)
    found = fit_plane_ransac(pts, rng, threshold, iterations, np.array([0.0, -1.0, 0.0]), max_angle_deg)
    return None if found is None else found[0]
