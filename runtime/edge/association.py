"""Association of keypoint skeletons with point-cloud segments (the paper's eqs. 1 and 2).

Eq. 1: the distance of a skeleton to a segment is the mean, over the skeleton's 3D keypoints
(the posed model's keypoints in the camera frame), of the distance to the nearest segment
point. Eq. 2: segments are taken from the largest down; each takes the nearest skeleton not yet
used if its distance is below tau_dist; skeletons and segments left over are dropped.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass
class Association:
    segment: int  # index into the segment list
    skeleton: int  # index into the skeleton list
    distance: float  # eq. 1, metres


def skeleton_distance(keypoints_cam: np.ndarray, tree: cKDTree, keep: float = 1.0) -> float:
    """Eq. 1: mean over the (K, 3) keypoints of the distance to the nearest segment point.
    keep < 1: the mean over the ceil(keep * K) nearest keypoints only (a trimmed mean), so that
    parts the depth sensor lost (thin legs inside its edge band) do not count against a pose
    that the rest of the skeleton confirms; 1 is the paper's eq. 1."""
    d, _ = tree.query(np.asarray(keypoints_cam, float))
    if keep < 1.0:
        d = np.sort(d)[:max(1, int(np.ceil(keep * len(d))))]
    return float(np.mean(d))


def distance_matrix(skeletons: list[np.ndarray], segments: list[np.ndarray],
                    trees: list[cKDTree] | None = None, keep: float = 1.0) -> np.ndarray:
    """(S, K) eq. 1 distances, segments by skeletons (inf where a segment is empty). trees: a
    cKDTree per segment if the caller has them (any layout: nearest distances are the same);
    keep: see skeleton_distance."""
    out = np.full((len(segments), len(skeletons)), np.inf)
    for i, seg in enumerate(segments):
        if len(seg) == 0:
            continue
        tree = cKDTree(seg) if trees is None else trees[i]
        for j, skel in enumerate(skeletons):
            out[i, j] = skeleton_distance(skel, tree, keep)
    return out


def associate(skeletons: list[np.ndarray], segments: list[np.ndarray], tau_dist: float,
              allowed: np.ndarray | None = None, trees: list[cKDTree] | None = None,
              keep: float = 1.0) -> list[Association]:
    """Eq. 2, greedy from the largest segment. allowed (S, K) bool: pairs that may match at all
    (e.g. the same class); default all. trees, keep: see distance_matrix."""
    dist = distance_matrix(skeletons, segments, trees, keep)
    if allowed is not None:
        dist = np.where(allowed, dist, np.inf)
    used = np.zeros(len(skeletons), bool)
    out = []
    for i in sorted(range(len(segments)), key=lambda s: len(segments[s]), reverse=True):
        row = np.where(used, np.inf, dist[i]) if len(skeletons) else np.empty(0)
        if row.size == 0:
            break
        j = int(np.argmin(row))
        if row[j] < tau_dist:
            used[j] = True
            out.append(Association(i, j, float(row[j])))
    return out
