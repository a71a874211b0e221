"""Multi-view fusion: the object observations of one frame-set, from all sensors, become one
world-frame estimate per physical object.

1. Each observation is moved to the world with its camera's pose T_world_cam (pose, and the
   segment point covariance rotated: C_w = R C_c R^T).
2. Observations of the same class and object model are clustered by distance (complete
   linkage, so every pair in a group is within `cluster_distance`): one group per object.
   Before that, with `identity_radius` > 0, views of one class that lie that close together
   but name different models (a far chair that one camera's keypoints take for another chair
   model) are one physical object: the model whose views have the larger summed confidence
   keeps them and the others' views are dropped, rather than making a second object there.
3. Symmetric equivalents are brought to one labelling: for every view, the equivalent pose
   T @ S_k whose rotation is closest to the reference view's (the most confident one) is used.
4. Weighted interpolation with weights w_i = 1 / d_i (d_i the association distance of the
   view): weighted mean of positions, weighted quaternion mean (Markley, scipy's
   Rotation.mean(weights)) of orientations, weighted mean of the world-frame covariances.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.cluster.hierarchy import fcluster, linkage
from scipy.spatial.transform import Rotation

from edgemap.geometry import make_T, rotation_angle_deg, transform_points

MIN_DISTANCE_M = 1e-3  # floor on association distances so one perfect view cannot take all weight


@dataclass
class Observation:
    """One sensor's view of one object, in the world frame."""

    sensor_id: int
    class_id: int
    object_id: int
    T_world_object: np.ndarray  # (4, 4) mesh -> world
    assoc_distance: float
    covariance: np.ndarray  # (3, 3) world frame, m^2
    detection: int = 0
    confidence: float = 1.0
    points: np.ndarray | None = None  # (N, 3) world-frame segment points, if sent


@dataclass
class FusedObject:
    class_id: int
    object_id: int
    T_world_object: np.ndarray  # (4, 4)
    covariance: np.ndarray  # (3, 3) world frame
    assoc_distance: float  # weighted mean of the views'
    sensors: list = field(default_factory=list)
    points: np.ndarray | None = None  # (N, 3) merged world-frame segment points

    @property
    def views(self) -> int:
        return len(set(self.sensors))

    @property
    def position(self) -> np.ndarray:
        return self.T_world_object[:3, 3]


def message_pose(position, quaternion) -> np.ndarray:
    """(4, 4) T_cam_object from a message's position (3,) and quaternion x, y, z, w (4,)."""
    return make_T(Rotation.from_quat(np.asarray(quaternion, float)).as_matrix(), np.asarray(position, float))


def to_world(msg, T_world_cam: np.ndarray, points_cam: np.ndarray | None = None,
             R_cam_object: np.ndarray | None = None) -> Observation:
    """An ObjectMessage (camera frame) -> Observation (world frame). `R_cam_object` (3, 3): the
    message's rotation when the caller converted a batch of quaternions at once."""
    T_cam = (message_pose(msg.position, msg.quaternion) if R_cam_object is None
             else make_T(R_cam_object, np.asarray(msg.position, float)))
    T = T_world_cam @ T_cam
    R = T_world_cam[:3, :3]
    cov = R @ np.asarray(msg.covariance, float) @ R.T
    pts = None if points_cam is None else transform_points(T_world_cam, points_cam)
    return Observation(msg.sensor_id, msg.class_id, msg.object_id, T, float(msg.assoc_distance), cov,
                       msg.detection, float(msg.confidence), pts)


def weights(obs: list[Observation]) -> np.ndarray:
    """(N,) unnormalised fusion weights 1 / association distance (floored)."""
    return 1.0 / np.array([max(o.assoc_distance, MIN_DISTANCE_M) for o in obs])


def resolve_identities(obs: list[Observation], identity_radius: float) -> tuple[list[Observation], int]:
    """(kept observations, how many were dropped): within each class, views closer together
    than identity_radius (complete linkage, so every pair of a cluster is) are one physical
    object. Each model named there scores the summed confidence of its views; where more than
    one model scores, only the views of the best one are kept (ties: the lower object id), so
    a view that names another model than the other cameras makes no second object.
    identity_radius <= 0: unchanged.

    Confidence, not fusion's 1 / association distance, is the vote: segment-mode poses have
    the small eq. 1 distance of an ICP-fitted pose whatever model they name, keypoint poses
    the larger one of their PnP start. On the seed-1001 tuning recordings, online, the
    distance vote gave 34 fused object-frames of 48 with 2 false, the confidence vote 38 with
    none."""
    if identity_radius <= 0 or not obs:
        return list(obs), 0
    keep = np.ones(len(obs), bool)
    by_class: dict[int, list[int]] = {}
    for i, o in enumerate(obs):
        by_class.setdefault(o.class_id, []).append(i)
    for idx in by_class.values():
        if len({obs[i].object_id for i in idx}) < 2:
            continue
        pos = np.array([obs[i].T_world_object[:3, 3] for i in idx])
        labels = fcluster(linkage(pos, method="complete"), t=identity_radius, criterion="distance")
        for lab in np.unique(labels):
            members = [i for i, l in zip(idx, labels) if l == lab]
            score: dict[int, float] = {}
            for i in members:
                score[obs[i].object_id] = score.get(obs[i].object_id, 0.0) + float(obs[i].confidence)
            if len(score) > 1:
                winner = min(score, key=lambda k: (-score[k], k))
                for i in members:
                    keep[i] = obs[i].object_id == winner
    return [o for o, k in zip(obs, keep) if k], int((~keep).sum())


def group_observations(obs: list[Observation], cluster_distance: float) -> list[list[Observation]]:
    """Groups of observations of one physical object: same class and model, and every pair
    within `cluster_distance` metres (complete-linkage clustering of the positions)."""
    groups, by_key = [], {}
    for o in obs:
        by_key.setdefault((o.class_id, o.object_id), []).append(o)
    for key in sorted(by_key):
        members = by_key[key]
        if len(members) == 1:
            groups.append(members)
            continue
        pos = np.array([o.T_world_object[:3, 3] for o in members])
        labels = fcluster(linkage(pos, method="complete"), t=cluster_distance, criterion="distance")
        for lab in np.unique(labels):
            groups.append([m for m, l in zip(members, labels) if l == lab])
    return groups


def align_symmetric(T: np.ndarray, T_ref: np.ndarray, symmetries: list[np.ndarray]) -> np.ndarray:
    """Among the equivalent poses T @ S_k, the one whose rotation is closest to T_ref's."""
    if len(symmetries) <= 1:
        return T
    candidates = [T @ S for S in symmetries]
    angles = [rotation_angle_deg(c[:3, :3], T_ref[:3, :3]) for c in candidates]
    return candidates[int(np.argmin(angles))]


def fuse_group(group: list[Observation], symmetries: list[np.ndarray] | None = None) -> FusedObject:
    """Weighted fusion of one object's views (weights 1 / association distance)."""
    if len(group) == 1:
        o = group[0]
        return FusedObject(o.class_id, o.object_id, o.T_world_object, o.covariance, o.assoc_distance,
                           [o.sensor_id], o.points)
    d = np.array([max(o.assoc_distance, MIN_DISTANCE_M) for o in group])
    w = weights(group)
    w /= w.sum()
    ref = group[int(np.argmin(d))].T_world_object
    sym = symmetries or [np.eye(4)]
    poses = [align_symmetric(o.T_world_object, ref, sym) for o in group]
    position = np.einsum("i,ij->j", w, np.array([T[:3, 3] for T in poses]))
    rot = Rotation.from_matrix(np.array([T[:3, :3] for T in poses])).mean(weights=w)
    cov = np.einsum("i,ijk->jk", w, np.array([o.covariance for o in group]))
    pts = [o.points for o in group if o.points is not None and len(o.points)]
    o0 = group[0]
    return FusedObject(o0.class_id, o0.object_id, make_T(rot.as_matrix(), position), cov, float(w @ d),
                       [o.sensor_id for o in group], np.concatenate(pts) if pts else None)


def fuse(obs: list[Observation], symmetries_of: dict[int, list[np.ndarray]], cluster_distance: float = 0.5,
         identity_radius: float = 0.0) -> list[FusedObject]:
    """Fuse a frame-set's observations (after resolve_identities with identity_radius).
    `symmetries_of`: object id -> mesh-frame symmetry transforms (ObjectModel.symmetry_transforms())."""
    obs, _ = resolve_identities(obs, identity_radius)
    return fuse_resolved(obs, symmetries_of, cluster_distance)


def fuse_resolved(obs: list[Observation], symmetries_of: dict[int, list[np.ndarray]],
                  cluster_distance: float = 0.5) -> list[FusedObject]:
    """fuse without the identity step."""
    return [fuse_group(g, symmetries_of.get(g[0].object_id)) for g in group_observations(obs, cluster_distance)]
