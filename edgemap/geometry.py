"""Small pure geometry functions shared by every stage. Shapes are in the docstrings.

Conventions: 4x4 homogeneous transforms `T_a_b` map points from frame b to frame a
(`p_a = T_a_b @ p_b`); cameras use OpenCV axes (x right, y down, z forward).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(3, 3) rotation and (3,) translation -> (4, 4) transform."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def invert_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform."""
    R, t = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ t)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to (N, 3) points."""
    points = np.asarray(points, dtype=float)
    return points @ T[:3, :3].T + T[:3, 3]


def rotation_about_axis(axis: np.ndarray, angle: float, point: np.ndarray | None = None) -> np.ndarray:
    """(4, 4) rotation by `angle` radians about the line through `point` along `axis`."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    R = Rotation.from_rotvec(axis * angle).as_matrix()
    p = np.zeros(3) if point is None else np.asarray(point, float)
    return make_T(R, p - R @ p)


def project(K: np.ndarray, T_cam_world: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project (N, 3) world points with pinhole K (3, 3).

    Returns (N, 2) pixel coordinates and (N,) depths along the camera axis.
    """
    pc = transform_points(T_cam_world, points)
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (pc[:, :2] / z[:, None]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return uv, z


def backproject(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) planar depth in metres -> (H, W, 3) points in the camera frame (0 stays 0)."""
    h, w = depth_m.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    x = (u - K[0, 2]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return np.dstack([x * depth_m, y * depth_m, depth_m])


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic angle in degrees between two (3, 3) rotations."""
    cos = (np.trace(R_a.T @ R_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def symmetric_pose_error(T_est: np.ndarray, T_gt: np.ndarray, symmetries: list[np.ndarray],
                         centre: np.ndarray | None = None) -> tuple[float, float]:
    """(translation error in m, rotation error in deg), minimum over the symmetry group.

    `symmetries` are mesh-frame transforms S (identity included) with T_gt @ S equivalent to
    T_gt. Translation is measured at `centre` (mesh frame; default the mesh origin), so that
    it does not depend on how the mesh file places its origin.
    """
    c = np.zeros(3) if centre is None else np.asarray(centre, float)
    best = (np.inf, np.inf)
    for S in symmetries:
        T = T_gt @ S
        dt = float(np.linalg.norm(transform_points(T_est, c[None])[0] - transform_points(T, c[None])[0]))
        dr = rotation_angle_deg(T_est[:3, :3], T[:3, :3])
        if dr < best[1] or (dr == best[1] and dt < best[0]):
            best = (dt, dr)
    return best


def canonical_label_index(T_world_mesh: np.ndarray, symmetries: list[np.ndarray], forward_mesh: np.ndarray,
                          cam_position_world: np.ndarray, up_world: np.ndarray) -> int:
    """The symmetry rule of the spec: index k of the equivalent labelling T @ S_k whose object
    +x axis, projected on the floor, points most directly toward the camera.

    forward_mesh: (3,) the object's +x axis in mesh coordinates. up_world: (3,) floor normal.
    """
    up = np.asarray(up_world, float) / np.linalg.norm(up_world)

    def flat(v):
        v = v - up * (v @ up)
        n = np.linalg.norm(v)
        return v / n if n > 1e-9 else v

    to_cam = flat(np.asarray(cam_position_world, float) - T_world_mesh[:3, 3])
    scores = [flat((T_world_mesh @ S)[:3, :3] @ forward_mesh) @ to_cam for S in symmetries]
    return int(np.argmax(scores))


def _hamilton() -> np.ndarray:
    """(16, 4): row 4 i + j holds the signs with which a_i b_j enters each component of the
    Hamilton product a * b (x, y, z, w)."""
    H = np.zeros((4, 4, 4))
    terms = {0: [(3, 0, 1), (0, 3, 1), (1, 2, 1), (2, 1, -1)], 1: [(3, 1, 1), (0, 2, -1), (1, 3, 1), (2, 0, 1)],
             2: [(3, 2, 1), (0, 1, 1), (1, 0, -1), (2, 3, 1)], 3: [(3, 3, 1), (0, 0, -1), (1, 1, -1), (2, 2, -1)]}
    for k, ts in terms.items():
        for i, j, sign in ts:
            H[i, j, k] = sign
    return H.reshape(16, 4)


_HAMILTON = _hamilton()


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 4) Hamilton products a * b of x, y, z, w quaternions (the rotation a after b, as
    scipy's Rotation(a) * Rotation(b)). Written out because scipy's composition costs about
    1 us per rotation, which a backend fusing thousands of views per frame-set cannot pay:
    the 16 products a_i b_j times their signs, two numpy calls whatever N."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    outer = a[..., :, None] * b[..., None, :]
    return outer.reshape(*outer.shape[:-2], 16) @ _HAMILTON
