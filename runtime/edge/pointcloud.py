"""Point clouds from depth: back-projection, voxel grid, outlier filter, Euclidean clustering,
floor plane. All points are (N, 3) float64 metres in the camera frame unless said otherwise.
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from edgemap import geometry


def depth_points(depth_m: np.ndarray, mask: np.ndarray, K: np.ndarray,
                 table: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame points of the masked pixels with depth > 0, in row-major pixel order.

    depth_m (H, W) metres; mask (H, W) bool; table (H, W, 2): BEHAVE's per-pixel ray table
    (used instead of K when given, since it includes the lens distortion).
    """
    return masked_points(mask, depth_m, K, table)[2]


def masked_points(mask: np.ndarray, depth_m: np.ndarray, K: np.ndarray, table: np.ndarray | None = None,
                  origin: tuple[int, int] = (0, 0)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(v, u, points) of the masked pixels with finite depth > 0 (masked_pixels' order): mask
    and depth_m may be a crop whose pixel (0, 0) is the frame's pixel `origin` (row, column);
    the points are those of the frame pixels (v + row, u + column) with the frame's K and ray
    table (pixel_points' arithmetic)."""
    v, u, z = _masked_pixels_depth(mask, depth_m)
    v0, u0 = v + origin[0], u + origin[1]
    return v, u, ray_points(v0, u0, z, K, None if table is None else table[v0, u0])


def masked_pixels(mask: np.ndarray, depth_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(v, u) of the masked pixels with finite depth > 0, row-major (np.nonzero's order).

    np.nonzero runs on the mask's bounding box only: an object covers a small part of the
    frame, and nonzero over a whole 640x480 image costs more than the rest of the stage."""
    return _masked_pixels_depth(mask, depth_m)[:2]


def _masked_pixels_depth(mask: np.ndarray, depth_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """masked_pixels and the (N,) depths there (read with the same boolean selection: no
    gather by index)."""
    rows = np.flatnonzero(mask.any(1))
    if len(rows) == 0:
        return np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0, depth_m.dtype)
    cols = np.flatnonzero(mask.any(0))
    r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    d = depth_m[r0:r1, c0:c1]
    sel = mask[r0:r1, c0:c1] & (d > 0) & np.isfinite(d)
    v, u = np.nonzero(sel)
    return v + r0, u + c0, d[sel]


def pixel_points(depth_m: np.ndarray, v: np.ndarray, u: np.ndarray, K: np.ndarray,
                 table: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) camera-frame points of pixels (v, u) (their depth must be valid)."""
    return ray_points(v, u, depth_m[v, u], K, None if table is None else table[v, u])


def ray_points(v: np.ndarray, u: np.ndarray, z: np.ndarray, K: np.ndarray,
               rays: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) camera-frame points of pixels (v, u) at depths z (N,): x = (u - cx) / fx * z and
    y = (v - cy) / fy * z, or rays (N, 2) (a ray table's entries at the pixels) times z. The
    same float64 operations as a stack of columns; each column is computed as one contiguous
    array (numpy's loops over an (N, 2) view run two elements at a time) and then written
    into the output."""
    z = np.asarray(z, np.float64)
    out = np.empty((len(z), 3))
    if rays is not None:
        x, y = np.multiply(rays[:, 0], z, dtype=np.float64), np.multiply(rays[:, 1], z, dtype=np.float64)
    else:
        x, y = np.subtract(u, K[0, 2]), np.subtract(v, K[1, 2])
        x /= K[0, 0]
        y /= K[1, 1]
        x *= z
        y *= z
    out[:, 0], out[:, 1], out[:, 2] = x, y, z
    return out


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
    # Column by column: numpy reduces an (N, 3) array along axis 0 one 3-element row at a
    # time, ten times slower than three 1-D passes (the same minima and maxima).
    x, y, z = (keys[:, i] - keys[:, i].min() for i in range(3))
    # One int64 per voxel: np.unique on a 1-D array is several times faster than on rows.
    flat = (x * (y.max() + 1) + y) * (z.max() + 1) + z
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    # bincount sums in the same order as np.add.at, an order of magnitude faster; each column
    # divided on its own (the same quotients as a broadcast over rows).
    out = np.empty((len(counts), 3))
    for i in range(3):
        np.divide(np.bincount(inverse, points[:, i], len(counts)), counts, out=out[:, i])
    return out


def statistical_outlier_filter(points: np.ndarray, k: int = 16, std_ratio: float = 2.0) -> np.ndarray:
    """Drop points whose mean distance to their k nearest neighbours exceeds
    mean + std_ratio * std over the cloud (PCL's StatisticalOutlierRemoval, on cKDTree)."""
    if len(points) <= k:
        return points
    return points[_outlier_test(points, k, std_ratio)[0]]


def _outlier_test(points: np.ndarray, k: int, std_ratio: float,
                  bound: float = np.inf) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """statistical_outlier_filter's (N,) keep mask, with the k + 1 nearest distances and
    indices (N, k + 1) it was computed from (column 0: the point itself); N > k.

    bound: a distance within which most points have their k neighbours: the search first
    looks no farther (it prunes sooner) and only the points it leaves short are searched
    again without one; the same distances (neighbours at exactly equal distances may come
    in another order)."""
    tree = kdtree(points)
    dist, idx = tree.query(points, k=k + 1, distance_upper_bound=bound)
    short = np.flatnonzero(~np.isfinite(dist[:, -1]))
    if len(short):
        dist[short], idx[short] = tree.query(points[short], k=k + 1)
    mean_d = dist[:, 1:].mean(1)
    return mean_d <= mean_d.mean() + std_ratio * mean_d.std(), dist, idx


def stereo_sigma_coefficient(fx: float, baseline_m: float, disparity_sigma_px: float) -> float:
    """a in sigma_z = a z^2: the depth noise (m, along the ray) of a stereo camera with focal
    length fx (px), baseline baseline_m and sub-pixel matching noise disparity_sigma_px, from
    z = f b / d (dz/dd = z^2 / (f b)); 0 when any is not positive (no noise model)."""
    if fx <= 0 or baseline_m <= 0 or disparity_sigma_px <= 0:
        return 0.0
    return disparity_sigma_px / (fx * baseline_m)


def range_compressed(points: np.ndarray, radius: float, sigma_a: float, sigmas: float) -> np.ndarray:
    """(N, 3) camera-frame points moved along their rays so that a clustering radius `radius`
    in the result spans `sigmas` standard deviations of stereo noise along the ray (sigma_z =
    sigma_a z^2) and, across it, about the radius it spans in the input. Unchanged (the same
    array) when sigma_a or sigmas is 0.

    Stereo depth is noisy along the ray only, by z^2: at 6 m a 320x240 D455-like camera has
    sigma_z near 0.19 m, four times a 5 cm clustering radius, while neighbouring pixels lie a
    few cm apart across the ray. An isotropic radius large enough for the depth noise also
    joins objects side by side; this map grows the reach along the ray only. Depth z becomes
    h(z) with dh/dz = min(1, radius / (sigmas sigma_z(z))): h = z up to z0, where sigmas
    sigma_z(z0) = radius, and 2 z0 - z0^2 / z beyond (continuous, increasing). A point moves
    along its own ray (p h(z) / z), so pixels keep their directions; across the ray distances
    shrink by h / z (0.73 at 2 z0), a reach of radius z / h there, much less than along it
    (radius (z / z0)^2). Written here: no point-cloud library has an along-ray noise metric."""
    if sigma_a <= 0 or sigmas <= 0 or len(points) == 0:
        return points
    z0 = float(np.sqrt(radius / (sigmas * sigma_a)))
    z = points[:, 2]
    if float(z.max()) <= z0:
        return points
    scale = np.ones(len(z))
    far = z > z0
    scale[far] = (2 * z0 - z0 * z0 / z[far]) / z[far]
    return points * scale[:, None]


KNOWN_NEIGHBOURS = 3  # neighbours per point that filtered_clusters gives the clustering (measured: 3 to 4 fastest)


def filtered_clusters(points: np.ndarray, k: int, std_ratio: float, radius: float,
                      min_points: int = 1, metric: np.ndarray | None = None) -> tuple[np.ndarray, list[np.ndarray]]:
    """(kept points, their clusters): statistical_outlier_filter, then euclidean_clusters of
    what it keeps, the same figures. The filter's nearest-neighbour search already found the
    closest pairs: the first KNOWN_NEIGHBOURS of each kept point that are kept too and closer
    than the radius are edges of the radius graph, and cluster_labels uses them to skip the
    pair search inside the large parts they connect (about 40 % of the clustering's time).
    metric: (N, 3) coordinates of the same points (e.g. range_compressed) in which the filter
    and the clustering measure distances; the kept points are still those of `points`."""
    space = points if metric is None else metric
    if len(points) <= k:
        return points, euclidean_clusters(space, radius, min_points)
    keep, dist, idx = _outlier_test(space, k, std_ratio, radius)
    m = min(k, KNOWN_NEIGHBOURS)
    a = np.repeat(np.arange(len(points)), m)
    b, d = idx[:, 1:m + 1].ravel(), dist[:, 1:m + 1].ravel()
    # A margin below the radius: these pairs are within it whatever the rounding of the
    # pair search's own distance test.
    ok = keep[a] & keep[b] & (d < radius * (1 - 1e-9))
    renumber = np.cumsum(keep) - 1  # index among the kept points
    return points[keep], euclidean_clusters(space[keep], radius, min_points, (renumber[a[ok]], renumber[b[ok]]))


def cluster_labels(points: np.ndarray, radius: float, known_pairs: tuple[np.ndarray, np.ndarray] | None = None,
                   tree: cKDTree | None = None) -> tuple[int, np.ndarray]:
    """(count, (N,) label) of the connected components of the radius graph (pairs <= radius).

    The graph goes to connected_components as a one-sided CSR matrix with connection="weak":
    the same components as directed=False without building the symmetric copy, numbered by
    their lowest point index (the traversal starts at each unlabelled point in turn), so the
    order of the pairs and of each row's columns does not matter, nor which edges of the
    graph are given as long as they connect the same points. known_pairs (i, j): index pairs
    known to be within the radius (a subset of the graph), see _labels_with_known_pairs;
    tree: a cKDTree of the points already built (the pairs do not depend on its layout)."""
    n = len(points)
    if known_pairs is not None and len(known_pairs[0]):
        found = _labels_with_known_pairs(points, radius, *known_pairs)
        if found is not None:
            return found
    i, j = (kdtree(points) if tree is None else tree).query_pairs(radius, output_type="ndarray").T
    return _components(n, i, j)


def _components(n: int, i: np.ndarray, j: np.ndarray) -> tuple[int, np.ndarray]:
    """connected_components of the graph on n points with edges (i, j), numbered by lowest index."""
    # The CSR arrays directly (rows grouped by a stable sort of the first index, which numpy
    # does as a linear radix sort on 16-bit keys): csr_matrix((data, (i, j))) would sort every
    # row's columns too, which the components do not need. float64 data: no conversion there.
    order = np.argsort(i.astype(np.uint16) if n <= 1 << 16 else i, kind="stable")
    indptr = np.concatenate([[0], np.cumsum(np.bincount(i, minlength=n))])
    graph = csr_matrix((np.ones(len(i)), j[order], indptr), shape=(n, n))
    return connected_components(graph, directed=True, connection="weak")


def _labels_with_known_pairs(points: np.ndarray, radius: float, i: np.ndarray,
                             j: np.ndarray) -> tuple[int, np.ndarray] | None:
    """cluster_labels from known radius-graph edges (i, j) plus the searches that find every
    other edge that can matter; None when the known edges leave no large part.

    The known edges split the points into parts, each connected in the radius graph. Inside
    a large part (at least a tenth of the points) more edges change nothing, so the searches
    skip them: all pairs among the points outside the large parts (query_pairs), whether each
    of those points has a point of a large part within the radius (query_ball_point counts;
    one edge to that part stands for all of them), and whether two large parts have a pair
    within the radius (count_neighbors). Every edge of the radius graph lies inside a large
    part or is found, so the components are the same; the same <= radius test as query_pairs."""
    n = len(points)
    count, labels = _components(n, i, j)
    sizes = np.bincount(labels, minlength=count)
    large = np.flatnonzero(sizes >= max(50, n // 10))
    if len(large) == 0:
        return None
    in_large = np.zeros(count, bool)
    in_large[large] = True
    rest = np.flatnonzero(~in_large[labels])
    by_part = np.argsort(labels, kind="stable")
    starts = np.concatenate([[0], np.cumsum(sizes)])
    parts = [by_part[starts[c]:starts[c + 1]] for c in large]
    trees = [kdtree(points[p]) for p in parts]
    ii, jj = [i], [j]
    if len(rest) > 1:
        a, b = kdtree(points[rest]).query_pairs(radius, output_type="ndarray").T
        ii.append(rest[a])
        jj.append(rest[b])
    for tree, part in zip(trees, parts):
        if len(rest):
            near = rest[tree.query_ball_point(points[rest], radius, return_length=True) > 0]
            ii.append(near)
            jj.append(np.full(len(near), part[0]))
    for x in range(len(parts)):
        for y in range(x + 1, len(parts)):
            if trees[x].count_neighbors(trees[y], radius) > 0:
                ii.append(parts[x][:1])
                jj.append(parts[y][:1])
    return _components(n, np.concatenate(ii), np.concatenate(jj))


def euclidean_clusters(points: np.ndarray, radius: float, min_points: int = 1,
                       known_pairs: tuple[np.ndarray, np.ndarray] | None = None,
                       tree: cKDTree | None = None) -> list[np.ndarray]:
    """Connected components of the radius graph, largest first (ties: lowest label first);
    each an ascending index array. known_pairs, tree: see cluster_labels."""
    if len(points) == 0:
        return []
    count, labels = cluster_labels(points, radius, known_pairs, tree)
    sizes = np.bincount(labels, minlength=count)
    # One stable sort groups the members of every component (ascending indices), instead of a
    # pass over all points per component (thousands of single-point components in a crop).
    members = np.split(np.argsort(labels, kind="stable"), np.cumsum(sizes)[:-1])
    order = np.argsort(-sizes, kind="stable")
    return [members[c] for c in order if sizes[c] >= min_points]


def cluster_ranks(points: np.ndarray, radius: float, min_points: int = 1,
                  tree: cKDTree | None = None) -> tuple[int, np.ndarray]:
    """(count, (N,) label) of euclidean_clusters as one array: point i is in the label-th of
    its clusters (largest first, the same order), -1 in a cluster under min_points; without
    the per-cluster index arrays."""
    if len(points) == 0:
        return 0, np.zeros(0, np.intp)
    count, labels = cluster_labels(points, radius, None, tree)
    sizes = np.bincount(labels, minlength=count)
    rank = np.empty(count, np.intp)
    rank[np.argsort(-sizes, kind="stable")] = np.arange(count)
    kept = int(np.count_nonzero(sizes >= min_points))  # the largest: a prefix of the ranks
    out = rank[labels]
    out[out >= kept] = -1
    return kept, out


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
