"""Object representations for the map: the mesh at the track's pose, the keypoint skeleton
with the point-distribution ellipsoid, and an object-centric voxel sub-map.

The voxel sub-map lives in the object's own (mesh) frame: segment points are moved there with
the inverse track pose, so the map keeps growing as the object moves and is seen from new
sides. Each voxel counts the points that fell in it; a voxel is occupied above `tau_occ`.
"""
from __future__ import annotations

import numpy as np

from edgemap.geometry import invert_T, transform_points
from edgemap.schema import SKELETONS


class VoxelSubmap:
    """Sparse voxel occupancy counts in the object frame. Voxel index = floor(p / size)."""

    def __init__(self, voxel_size: float = 0.05, tau_occ: int = 3):
        self.voxel_size, self.tau_occ = float(voxel_size), int(tau_occ)
        self.keys = np.zeros((0, 3), np.int64)  # (M, 3) voxel indices
        self.counts = np.zeros(0, np.int64)  # (M,)

    def integrate(self, points_world: np.ndarray, T_world_object: np.ndarray) -> None:
        """Add (N, 3) world points seen on the object posed at T_world_object (4, 4)."""
        if points_world is None or len(points_world) == 0:
            return
        local = transform_points(invert_T(T_world_object), points_world)
        keys = np.floor(local / self.voxel_size).astype(np.int64)
        allk = np.concatenate([self.keys, keys])
        allc = np.concatenate([self.counts, np.ones(len(keys), np.int64)])
        self.keys, inv = np.unique(allk, axis=0, return_inverse=True)
        self.counts = np.bincount(inv.reshape(-1), weights=allc, minlength=len(self.keys)).astype(np.int64)

    def occupied(self) -> np.ndarray:
        """(M, 3) centres of occupied voxels, object frame."""
        return (self.keys[self.counts > self.tau_occ] + 0.5) * self.voxel_size

    def occupied_world(self, T_world_object: np.ndarray) -> np.ndarray:
        return transform_points(T_world_object, self.occupied())

    def to_dict(self) -> dict:
        return dict(voxel_size=self.voxel_size, tau_occ=self.tau_occ, keys=self.keys.tolist(),
                    counts=self.counts.tolist())

    @classmethod
    def from_dict(cls, d: dict) -> "VoxelSubmap":
        m = cls(d["voxel_size"], d["tau_occ"])
        m.keys = np.array(d["keys"], np.int64).reshape(-1, 3)
        m.counts = np.array(d["counts"], np.int64)
        return m


def ellipsoid(covariance: np.ndarray, n_sigma: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Point-distribution ellipsoid of a (3, 3) covariance: (3,) half-sizes (n_sigma standard
    deviations along the principal axes) and the (3, 3) rotation whose columns are the axes."""
    vals, vecs = np.linalg.eigh(0.5 * (covariance + covariance.T))
    if np.linalg.det(vecs) < 0:
        vecs[:, 0] = -vecs[:, 0]  # keep a proper rotation for the viewer
    return n_sigma * np.sqrt(np.clip(vals, 0.0, None)), vecs


def skeleton_world(model, T_world_object: np.ndarray) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """(K, 3) world keypoints and the class's skeleton edges."""
    return transform_points(T_world_object, model.keypoints), list(SKELETONS[model.cls])


def mesh_world(model, T_world_object: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) world vertices and (F, 3) faces of the object's mesh at the given pose."""
    return transform_points(T_world_object, model.mesh.vertices), np.asarray(model.mesh.faces)
