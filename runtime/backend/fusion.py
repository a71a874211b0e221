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

Everything runs on arrays over all views of a frame-set at once (`Observations`): a backend
with 64 sensors and 100 objects fuses 6,400 views per frame-set, and per-view Python objects
and per-group scipy calls would cost far more than the arithmetic.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy.cluster.hierarchy import fcluster, linkage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial.transform import Rotation

from edgemap.geometry import make_T, quat_multiply, rotation_angle_deg, transform_points
from edgemap.messages import OBJECT_MESSAGE_SIZE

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


@dataclass
class FusedArrays:
    """The fields the tracker reads of a frame-set's fused objects, one row per object."""

    T_world_object: np.ndarray  # (O, 4, 4)
    covariance: np.ndarray  # (O, 3, 3)
    class_id: np.ndarray  # (O,) int
    object_id: np.ndarray  # (O,) int
    views: np.ndarray  # (O,) int, FusedObject.views
    quaternion: np.ndarray  # (O, 4) x y z w of T_world_object's rotation

    @property
    def keys(self) -> np.ndarray:
        """(O,) class id << 32 | object id."""
        return self.class_id << 32 | self.object_id

    def take(self, idx: np.ndarray) -> "FusedArrays":
        return FusedArrays(self.T_world_object[idx], self.covariance[idx], self.class_id[idx], self.object_id[idx],
                           self.views[idx], self.quaternion[idx])


class FusedList(list):
    """fuse_ordered's list of FusedObject, with the same fields as FusedArrays: each object's
    pose and covariance are rows of them, so the tracker reads the arrays instead of
    gathering every object's (fused_arrays)."""

    def __init__(self, objects: list, arrays: FusedArrays):
        super().__init__(objects)
        self.arrays = arrays
        self._items = tuple(objects)


def fused_arrays(objects: list) -> FusedArrays:
    """The FusedArrays of a list of FusedObject: a FusedList's own while its objects and their
    poses and covariances are the ones it was made with, else gathered."""
    a = getattr(objects, "arrays", None)
    if a is not None and len(objects) == len(objects._items) and all(
            o is m and o.T_world_object.base is a.T_world_object and o.covariance.base is a.covariance
            for o, m in zip(objects, objects._items)):
        return a
    if not len(objects):
        i = np.zeros(0, np.int64)
        return FusedArrays(np.zeros((0, 4, 4)), np.zeros((0, 3, 3)), i, i, i, np.zeros((0, 4)))
    T = np.array([o.T_world_object for o in objects], float)
    return FusedArrays(T, np.array([o.covariance for o in objects], float),
                       np.array([o.class_id for o in objects], np.int64), np.array([o.object_id for o in objects], np.int64),
                       np.array([o.views for o in objects], np.int64), Rotation.from_matrix(T[:, :3, :3]).as_quat())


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


class Observations:
    """A frame-set's views as arrays, one row per view (the batch form of Observation).
    Indexing or iterating gives Observation objects.

    Built from messages (world_observations), the views are kept as positions, quaternions and
    covariances as 6-vectors (xx xy xz yy yz zz): the (N, 4, 4) poses and (N, 3, 3) covariances
    are made from them only when asked for (`T_world_object`, `covariance`), because at 6,400
    views per frame-set building and gathering them costs more than the fusion that needs a
    few of their rows (`poses`)."""

    def __init__(self, sensor_id, class_id, object_id, T_world_object, assoc_distance, covariance, detection,
                 confidence, points, quaternion=None, *, positions=None, cov6=None, rows=None):
        self.sensor_id = sensor_id  # (N,) int
        self.class_id = class_id  # (N,) int
        self.object_id = object_id  # (N,) int
        self._T = T_world_object  # (N, 4, 4) or None: made from positions and quaternion when asked for
        self.assoc_distance = assoc_distance  # (N,)
        self._cov = covariance  # (N, 3, 3) world frame, m^2, or None: made from cov6 when asked for
        self.detection = detection  # (N,) int
        self.confidence = confidence  # (N,)
        self.points = points  # N entries, (M, 3) world-frame segment points or None; None: no view has points
        self.quaternion = quaternion  # (N, 4) x, y, z, w of T_world_object's rotation, if known
        self._pos = positions  # (N, 3), when T_world_object is not given
        self.cov6 = cov6  # (N, 6) world-frame covariances as xx xy xz yy yz zz, when covariance is not given
        self._by_model = None  # by_model(), once asked for
        self.rows = rows  # (N, 13) [positions, quaternion, cov6] when those three are its columns (world_observations)

    @property
    def T_world_object(self) -> np.ndarray:
        """(N, 4, 4) mesh -> world."""
        if self._T is None:
            self._T = _poses(self._pos, self.quaternion)
        return self._T

    @T_world_object.setter
    def T_world_object(self, T) -> None:
        self._T, self._pos, self._by_model, self.rows = T, None, None, None

    def by_model(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(order, starts, positions[order]): the views sorted by (class, model), stable, and
        where each model's run starts in that order. Kept once made: the identity vote and
        the grouping both read it."""
        if self._by_model is None:
            key = self.class_id.astype(np.int64) << 32 | self.object_id
            order = np.argsort(key, kind="stable")
            k = key[order]
            starts = np.flatnonzero(np.concatenate(([len(k) > 0], k[1:] != k[:-1])))
            self._by_model = (order, starts, self.positions[order])
        return self._by_model

    @property
    def covariance(self) -> np.ndarray:
        """(N, 3, 3) world frame, m^2."""
        if self._cov is None:
            self._cov = _cov_matrices(self.cov6)
        return self._cov

    @covariance.setter
    def covariance(self, C) -> None:
        self._cov, self.cov6, self.rows = C, None, None

    def __len__(self) -> int:
        return len(self.sensor_id)

    def __getitem__(self, i: int) -> Observation:
        return Observation(int(self.sensor_id[i]), int(self.class_id[i]), int(self.object_id[i]),
                           self.T_world_object[i], float(self.assoc_distance[i]), self.covariance[i],
                           int(self.detection[i]), float(self.confidence[i]), self.points_of(i))

    def __iter__(self):
        return (self[i] for i in range(len(self)))

    @property
    def positions(self) -> np.ndarray:
        return self._T[:, :3, 3] if self._T is not None else self._pos

    def poses(self, idx: np.ndarray) -> np.ndarray:
        """(len(idx), 4, 4) T_world_object of the rows idx, without making every row's."""
        if self._T is not None:
            return self._T[idx]
        return _poses(self._pos[idx], self.quaternion[idx])

    def covariances(self, idx: np.ndarray) -> np.ndarray:
        """(len(idx), 3, 3) world-frame covariances of the rows idx."""
        return self._cov[idx] if self._cov is not None else _cov_matrices(self.cov6[idx])

    def points_of(self, i: int) -> np.ndarray | None:
        return None if self.points is None else self.points[i]

    def take(self, idx: np.ndarray) -> "Observations":
        """The rows `idx` (indices or a boolean mask), in that order."""
        idx = np.flatnonzero(idx) if np.asarray(idx).dtype == bool else np.asarray(idx, np.int64)
        sub = lambda a: None if a is None else a[idx]  # noqa: E731
        if self.rows is not None and self._T is None and self._cov is None:
            rows = self.rows[idx]
            return Observations(self.sensor_id[idx], self.class_id[idx], self.object_id[idx], None,
                                self.assoc_distance[idx], None, self.detection[idx], self.confidence[idx],
                                None if self.points is None else [self.points[i] for i in idx], rows[:, 3:7],
                                positions=rows[:, :3], cov6=rows[:, 7:], rows=rows)
        return Observations(self.sensor_id[idx], self.class_id[idx], self.object_id[idx], sub(self._T),
                            self.assoc_distance[idx], sub(self._cov), self.detection[idx], self.confidence[idx],
                            None if self.points is None else [self.points[i] for i in idx], sub(self.quaternion),
                            positions=None if self._T is not None else sub(self._pos),
                            cov6=None if self._cov is not None else sub(self.cov6))

    @classmethod
    def from_list(cls, obs: list[Observation]) -> "Observations":
        if not obs:
            return cls.empty()
        col = lambda name, dtype: np.array([getattr(o, name) for o in obs], dtype)  # noqa: E731
        return cls(col("sensor_id", np.int64), col("class_id", np.int64), col("object_id", np.int64),
                   np.array([o.T_world_object for o in obs], float), col("assoc_distance", float),
                   np.array([o.covariance for o in obs], float), col("detection", np.int64),
                   col("confidence", float), [o.points for o in obs])

    @classmethod
    def empty(cls) -> "Observations":
        i = np.zeros(0, np.int64)
        return cls(i, i, i, np.zeros((0, 4, 4)), np.zeros(0), np.zeros((0, 3, 3)), i, np.zeros(0), None)


def world_observations(msgs: np.ndarray, T_world_cam: np.ndarray, camera: np.ndarray | None = None,
                       points_cam: list | None = None) -> Observations:
    """Decoded object messages (edgemap.messages.OBJECT_DTYPE rows, camera frames) -> world-frame
    Observations. `T_world_cam`: (C, 4, 4) camera poses, `camera`: (N,) each message's index
    into them (None: one camera, C = 1); `points_cam`: N entries, each (M, 3) camera-frame
    segment points or None.

    Position, orientation and covariance of a view are linear in the message's (position,
    quaternion, covariance 6-vector) for a given camera (R p + t, the quaternion product
    q_cam * q, R C R^T), so each run of one camera's views is moved by one matrix product
    (`_camera_maps`): at 6,400 views the (N, 3, 3) products R C R^T alone took longer than the
    whole fusion."""
    n = len(msgs)
    T_world_cam = np.asarray(T_world_cam, float).reshape(-1, 4, 4)
    camera = np.zeros(n, np.int64) if camera is None else np.asarray(camera, np.int64)
    # The 14 float32 words position (3), quaternion (4), distance, covariance (6) of every message, in one read.
    x = np.ascontiguousarray(msgs).view("<u4").reshape(n, OBJECT_MESSAGE_SIZE // 4)[:, 5:19].view("<f4").astype(float)
    q = x[:, 3:7]
    q /= np.sqrt(np.einsum("ij,ij->i", q, q))[:, None]  # unit, as scipy's from_quat makes it
    maps, shift = _camera_maps(T_world_cam.tobytes())
    y = _per_camera_product(x, camera, maps)
    y[:, :3] += shift[camera]
    pts = None
    if points_cam is not None:
        T_wc = T_world_cam[camera]
        pts = [None if p is None else transform_points(T_wc[i], p) for i, p in enumerate(points_cam)]
    return Observations(msgs["sensor_id"].astype(np.int64), msgs["class_id"].astype(np.int64),
                        msgs["object_id"].astype(np.int64), None, x[:, 7].copy(), None,
                        msgs["detection"].astype(np.int64), msgs["confidence"].astype(float), pts, y[:, 3:7],
                        positions=y[:, :3], cov6=y[:, 7:], rows=y)


_PAIRS = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]  # the 6-vector of a symmetric 3 x 3: xx xy xz yy yz zz
_SYM9 = [0, 1, 2, 1, 3, 4, 2, 4, 5]  # 6-vector -> row-major 3 x 3


@lru_cache(maxsize=64)
def _camera_maps(T_world_cam: bytes) -> tuple[np.ndarray, np.ndarray]:
    """(C, 14, 13) maps M and (C, 3) shifts t, one per camera pose of (C, 4, 4) float64 bytes:
    a message row [p, q, d, c] (camera-frame position, unit quaternion x y z w, association
    distance, covariance 6-vector) times M, plus t on its first three, is the world row [R p + t, q_cam * q,
    R C R^T as a 6-vector]. Cached: the cameras are the same frame-set after frame-set."""
    T = np.frombuffer(T_world_cam, float).reshape(-1, 4, 4)
    maps = np.zeros((len(T), 14, 13))  # row 7, the message's distance, maps to nothing
    for c, (R, (ax, ay, az, aw)) in enumerate(zip(T[:, :3, :3], _quaternions(T[:, :3, :3].tobytes()))):
        maps[c, :3, :3] = R.T
        # q_cam * q = L q (the Hamilton product of edgemap.geometry.quat_multiply, q_cam fixed)
        maps[c, 3:7, 3:7] = np.array([[aw, -az, ay, ax], [az, aw, -ax, ay], [-ay, ax, aw, az], [-ax, -ay, -az, aw]]).T
        for o, (i, j) in enumerate(_PAIRS):  # (R C R^T)_ij = sum_kl R_ik R_jl C_kl, C_kl = C_lk stored once
            for m, (k, l) in enumerate(_PAIRS):
                maps[c, 8 + m, 7 + o] = R[i, k] * R[j, l] + (R[i, l] * R[j, k] if k != l else 0.0)
    return maps, np.ascontiguousarray(T[:, :3, 3])


def _per_camera_product(x: np.ndarray, camera: np.ndarray, maps: np.ndarray) -> np.ndarray:
    """(N, 13) rows x[i] @ maps[camera[i]]: the runs of one camera (node.observations sends
    one per camera) laid out as a (runs, longest, 14) stack, padded where runs differ, for one
    batched matrix product."""
    n = len(x)
    if not n:
        return np.zeros((0, maps.shape[2]))
    starts = np.flatnonzero(np.concatenate(([True], camera[1:] != camera[:-1])))
    lengths = np.diff(np.append(starts, n))
    stack_maps = maps[camera[starts]]
    if (lengths == lengths[0]).all():
        return (x.reshape(len(starts), lengths[0], -1) @ stack_maps).reshape(n, -1)
    run = np.repeat(np.arange(len(starts)), lengths)
    at = np.arange(n) - starts[run]
    padded = np.zeros((len(starts), int(lengths.max()), x.shape[1]))
    padded[run, at] = x
    return (padded @ stack_maps)[run, at]


def _poses(positions: np.ndarray, quaternion: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses from (N, 3) positions and (N, 4) quaternions x, y, z, w."""
    T = np.zeros((len(positions), 4, 4))
    if len(T):
        T[:, :3, :3] = Rotation.from_quat(quaternion).as_matrix()
    T[:, :3, 3] = positions
    T[:, 3, 3] = 1.0
    return T


def _cov_matrices(cov6: np.ndarray) -> np.ndarray:
    """(N, 3, 3) symmetric matrices of (N, 6) xx xy xz yy yz zz."""
    return cov6[:, _SYM9].reshape(-1, 3, 3)


def known_objects(object_id: np.ndarray, class_id: np.ndarray, class_ids: dict[int, int]) -> np.ndarray:
    """(N,) bool: the view names a loaded object model (`class_ids`: object id -> class id)
    with that model's class."""
    ids, cls = _model_table(tuple(sorted(class_ids.items())))
    if not len(ids):
        return np.zeros(len(object_id), bool)
    object_id = np.asarray(object_id).astype(np.int64)  # one cast, not one per look-up
    j = np.minimum(np.searchsorted(ids, object_id), len(ids) - 1)
    return (ids[j] == object_id) & (cls[j] == class_id)


@lru_cache(maxsize=8)
def _model_table(items: tuple) -> tuple[np.ndarray, np.ndarray]:
    """(object ids ascending, their class ids) of (object id, class id) pairs."""
    return np.array([i for i, _ in items], np.int64), np.array([c for _, c in items], np.int64)


def weights(obs: list[Observation]) -> np.ndarray:
    """(N,) unnormalised fusion weights 1 / association distance (floored)."""
    return 1.0 / np.array([max(o.assoc_distance, MIN_DISTANCE_M) for o in obs])


def _as_batch(obs) -> Observations:
    return obs if isinstance(obs, Observations) else Observations.from_list(list(obs))


_CELL_BITS = 18  # bits per axis of a cell key; cells beyond +-2^17 merge at the edge (coarser parts, still right)
# Key offsets of the 13 neighbour cells (dx, dy, dz) > (0, 0, 0): half of them, the graph is undirected.
_HALF_NEIGHBOURHOOD = np.array([(dx << (2 * _CELL_BITS)) + (dy << _CELL_BITS) + dz for dx in (-1, 0, 1)
                                for dy in (-1, 0, 1) for dz in (-1, 0, 1) if (dx, dy, dz) > (0, 0, 0)], np.int64)


def neighbourhood_parts(pos: np.ndarray, class_id: np.ndarray, radius: float) -> np.ndarray:
    """(N,) part labels such that any two views of one class within `radius` share a part:
    connected components of the occupied cells (edge just over `radius`, per class) under
    26-neighbourhood. The parts may be coarser than that (views up to 2 cells apart share
    one), never finer, so exact clustering within each part equals clustering the whole set.
    A hand-written grid because a KD-tree's pair query lists every close pair (two thousand
    per object seen by 64 cameras), where the cells are a few per object."""
    cell = np.floor(pos / (radius * (1 + 1e-9)))  # margin: a pair at exactly `radius` stays in adjacent cells
    b = _CELL_BITS
    cell = np.clip(np.nan_to_num(cell), -(1 << (b - 1)) + 1, (1 << (b - 1)) - 2).astype(np.int64) + (1 << (b - 1))
    key = (class_id.astype(np.int64) << (3 * b)) | (cell[:, 0] << (2 * b)) | (cell[:, 1] << b) | cell[:, 2]
    cells, inverse = np.unique(key, return_inverse=True)
    nb = cells[:, None] + _HALF_NEIGHBOURHOOD  # (cells, 13)
    j = np.minimum(np.searchsorted(cells, nb), len(cells) - 1)
    hit = cells[j] == nb
    r, c = np.nonzero(hit)[0], j[hit]
    graph = coo_matrix((np.ones(len(r), bool), (r, c)), shape=(len(cells), len(cells)))
    _, labels = connected_components(graph, directed=False)
    return labels[inverse.ravel()]


def _models_apart(obs: Observations, radius: float, max_models: int = 2000) -> bool:
    """Whether no two models of one class have views within `radius` of each other, told by
    the models' bounding boxes grown by `radius` (the usual frame-set: every object's views
    tight around it, objects apart): then the identity vote changes nothing. False when it
    cannot tell cheaply (more than max_models models)."""
    order, starts, pos = obs.by_model()
    if len(starts) > max_models:
        return False
    margin = radius * (1 + 1e-9) + 1e-12  # a pair at exactly `radius` counts as near whatever the rounding
    lo, hi = np.minimum.reduceat(pos, starts) - margin, np.maximum.reduceat(pos, starts)
    cls = obs.class_id[order][starts]
    near = cls[:, None] == cls[None, :]
    for a in range(3):  # the boxes overlap on every axis (three (M, M) tests: numpy's all() over an axis of 3 is slow)
        near &= (lo[:, None, a] <= hi[None, :, a]) & (lo[None, :, a] <= hi[:, None, a])
    np.fill_diagonal(near, False)
    return not near.any()


def identity_keep(obs: Observations, identity_radius: float) -> np.ndarray:
    """(N,) bool, the views resolve_identities keeps. Only parts of neighbourhood_parts that
    hold two models or more need the complete-linkage clustering."""
    keep = np.ones(len(obs), bool)
    if identity_radius <= 0 or len(obs) < 2 or _models_apart(obs, identity_radius):
        return keep
    pos = obs.positions
    parts = neighbourhood_parts(pos, obs.class_id, identity_radius)
    order = np.argsort(parts, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(parts[order]) != 0])
    oid = obs.object_id[order]
    mixed = np.minimum.reduceat(oid, starts) != np.maximum.reduceat(oid, starts)
    ends = np.r_[starts[1:], len(order)]
    conf = obs.confidence
    for s, e in zip(starts[mixed], ends[mixed]):
        idx = order[s:e]  # ascending view order (stable sort), as the clustering of the whole class had them
        labels = fcluster(linkage(pos[idx], method="complete"), t=identity_radius, criterion="distance")
        for lab in np.unique(labels):
            members = idx[labels == lab]
            score: dict[int, float] = {}
            for i in members:
                score[int(obs.object_id[i])] = score.get(int(obs.object_id[i]), 0.0) + float(conf[i])
            if len(score) > 1:
                winner = min(score, key=lambda k: (-score[k], k))
                keep[members] = obs.object_id[members] == winner
    return keep


def resolve_identities(obs, identity_radius: float):
    """(kept observations, how many were dropped): within each class, views closer together
    than identity_radius (complete linkage, so every pair of a cluster is) are one physical
    object. Each model named there scores the summed confidence of its views; where more than
    one model scores, only the views of the best one are kept (ties: the lower object id), so
    a view that names another model than the other cameras makes no second object.
    identity_radius <= 0: unchanged. `obs`: Observations, or a list of Observation (a list
    comes back).

    Confidence, not fusion's 1 / association distance, is the vote: segment-mode poses have
    the small eq. 1 distance of an ICP-fitted pose whatever model they name, keypoint poses
    the larger one of their PnP start. On the seed-1001 tuning recordings, online, the
    distance vote gave 34 fused object-frames of 48 with 2 false, the confidence vote 38 with
    none."""
    if identity_radius <= 0 or not len(obs):
        return (obs if isinstance(obs, Observations) else list(obs)), 0
    keep = identity_keep(_as_batch(obs), identity_radius)
    if keep.all():
        return obs if isinstance(obs, Observations) else list(obs), 0
    kept = obs.take(keep) if isinstance(obs, Observations) else [o for o, k in zip(obs, keep) if k]
    return kept, int((~keep).sum())


def grouped_order(obs: Observations, cluster_distance: float) -> tuple[np.ndarray, np.ndarray]:
    """The groups of views of one physical object as (order, sizes): `order` lists the views
    group after group, `sizes` how many each group has. A group is one class and model with
    every pair of views within `cluster_distance` metres (complete-linkage clustering of the
    positions); groups in (class, model) order, views in their order. A model whose views all
    lie within cluster_distance / 2 of their centroid is one group without clustering (its
    complete-linkage tree's root, the largest pairwise distance, is within the cut)."""
    if not len(obs):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    order, starts, pos = obs.by_model()  # stable: views keep their order within a model
    sizes = np.diff(np.r_[starts, len(order)])
    centroid = np.add.reduceat(pos, starts) / sizes[:, None]
    radius = np.linalg.norm(pos - np.repeat(centroid, sizes, axis=0), axis=1)
    compact = (np.maximum.reduceat(radius, starts) <= cluster_distance / 2 * (1 - 1e-9)) | (sizes == 1)
    if compact.all():
        return order, sizes
    pieces, out_sizes = [], []
    for s, n, one in zip(starts.tolist(), sizes.tolist(), compact.tolist()):
        members = order[s:s + n]
        if one:
            pieces.append(members)
            out_sizes.append(n)
            continue
        labels = fcluster(linkage(pos[s:s + n], method="complete"), t=cluster_distance, criterion="distance")
        for lab in np.unique(labels):
            pieces.append(members[labels == lab])
            out_sizes.append(len(pieces[-1]))
    return np.concatenate(pieces), np.array(out_sizes, np.int64)


def group_indices(obs: Observations, cluster_distance: float) -> list[np.ndarray]:
    """grouped_order as one index array per group."""
    order, sizes = grouped_order(obs, cluster_distance)
    return np.split(order, np.cumsum(sizes)[:-1]) if len(sizes) else []


def group_observations(obs: list[Observation], cluster_distance: float) -> list[list[Observation]]:
    """group_indices for a list of Observation: lists of them."""
    return [[obs[i] for i in g] for g in group_indices(_as_batch(obs), cluster_distance)]


def align_symmetric(T: np.ndarray, T_ref: np.ndarray, symmetries: list[np.ndarray]) -> np.ndarray:
    """Among the equivalent poses T @ S_k, the one whose rotation is closest to T_ref's."""
    if len(symmetries) <= 1:
        return T
    candidates = [T @ S for S in symmetries]
    angles = [rotation_angle_deg(c[:3, :3], T_ref[:3, :3]) for c in candidates]
    return candidates[int(np.argmin(angles))]


@lru_cache(maxsize=64)
def _quaternions(rotations: bytes) -> np.ndarray:
    """(N, 4) quaternions of (N, 3, 3) float64 rotation matrices given as bytes: the cameras'
    and the models' symmetries, the same frame-set after frame-set, so scipy's from_matrix
    runs once for them."""
    return Rotation.from_matrix(np.frombuffer(rotations, float).reshape(-1, 3, 3)).as_quat()


def _by_order(object_id: np.ndarray, symmetries_of: dict) -> dict[int, list[int]]:
    """Symmetry order K > 1 -> the object ids (ascending) among object_id with K symmetries."""
    by_order: dict[int, list[int]] = {}
    for oid in np.unique(object_id).tolist():
        k = len(symmetries_of.get(oid) or ())
        if k > 1:
            by_order.setdefault(k, []).append(oid)
    return by_order


def align_symmetric_quat(position: np.ndarray, q: np.ndarray, q_ref: np.ndarray, object_id: np.ndarray,
                         symmetries_of: dict) -> tuple[np.ndarray, np.ndarray]:
    """align_symmetric for (N, 3) positions and (N, 4) quaternions against (N, 4) reference
    quaternions, row i with the symmetries of object_id[i] (symmetries_of: object id -> list
    of (4, 4), identity first): (aligned positions, aligned quaternions). The angle between R S_k
    and R_ref is 2 acos |<s_k, q^-1 q_ref>| (s_k the symmetry's quaternion), so the nearest
    equivalent is the one with the largest |<s_k, q^-1 q_ref>|: one quaternion product per
    view instead of 3 x 3 products per view and symmetry."""
    pos, q_out = np.array(position, float, copy=True), np.array(q, float, copy=True)
    for k, oids in _by_order(object_id, symmetries_of).items():
        j = np.minimum(np.searchsorted(oids, object_id), len(oids) - 1)  # oids ascending
        rows = np.flatnonzero(np.asarray(oids)[j] == object_id)
        table = np.array([symmetries_of[o] for o in oids], float)  # (M, K, 4, 4)
        q_sym = _quaternions(table[..., :3, :3].tobytes()).reshape(len(oids), k, 4)
        model = j[rows]
        rel = quat_multiply(q[rows] * [-1.0, -1.0, -1.0, 1.0], q_ref[rows])  # q^-1 q_ref
        best = np.argmax(np.abs(np.einsum("nkj,nj->nk", q_sym[model], rel)), axis=1)
        turned = best > 0  # S_0 is the identity: the other rows keep their pose
        r, m, b = rows[turned], model[turned], best[turned]
        q_out[r] = quat_multiply(q[r], q_sym[m, b])
        pos[r] = position[r] + Rotation.from_quat(q[r]).apply(table[m, b, :3, 3])
    return pos, q_out


def fuse_groups(obs: Observations, groups: list[np.ndarray], symmetries_of: dict) -> list[FusedObject]:
    """One FusedObject per group (index arrays into obs), in group order (fuse_ordered)."""
    if not groups:
        return []
    return fuse_ordered(obs, np.concatenate(groups), np.array([len(g) for g in groups]), symmetries_of)


_LOWER_I, _LOWER_J = np.tril_indices(4)  # the 10 entries of w q q^T that numpy's eigh reads (its lower triangle)


def fuse_ordered(obs: Observations, order: np.ndarray, sizes: np.ndarray, symmetries_of: dict) -> FusedList:
    """One FusedObject per group of grouped_order's (order, sizes), in group order: symmetric
    views aligned with the group's reference view (the smallest association distance),
    weights 1 / distance, weighted mean position and covariance, weighted quaternion mean
    (Markley: the principal eigenvector of the mean of w q q^T, as scipy's Rotation.mean); all
    groups at once. A group of one view is that view."""
    G = len(sizes)
    T_all, cov_all, assoc, q_all = np.zeros((G, 4, 4)), np.zeros((G, 3, 3)), np.zeros(G), np.zeros((G, 4))
    if not G:
        i = np.zeros(0, np.int64)
        return FusedList([], FusedArrays(T_all, cov_all, i, i, i, q_all))
    starts = np.r_[0, np.cumsum(sizes)[:-1]]
    first = order[starts]
    sid_sorted = obs.sensor_id[order]
    one = np.flatnonzero(sizes == 1)
    if len(one):
        rows = first[one]
        T_all[one], cov_all[one], assoc[one] = obs.poses(rows), obs.covariances(rows), obs.assoc_distance[rows]
        q_all[one] = obs.quaternion[rows] if obs.quaternion is not None else \
            Rotation.from_matrix(T_all[one, :3, :3]).as_quat()
    multi = np.flatnonzero(sizes > 1)
    if len(multi):
        T_all[multi], cov_all[multi], assoc[multi], q_all[multi] = _fuse_multi(obs, order[np.repeat(sizes > 1, sizes)], sizes[multi],
                                                                 obs.object_id[first[multi]], symmetries_of)
    arrays = FusedArrays(T_all, cov_all, obs.class_id[first], obs.object_id[first], _distinct_per_group(sid_sorted, sizes),
                         q_all)
    cls, oid, sid, assoc_l = arrays.class_id.tolist(), arrays.object_id.tolist(), sid_sorted.tolist(), assoc.tolist()
    out = []
    for j, (a, n) in enumerate(zip(starts.tolist(), sizes.tolist())):
        pts = None
        if obs.points is not None and n == 1:
            pts = obs.points[int(order[a])]  # a group of one view is that view
        elif obs.points is not None:
            pts = [p for p in (obs.points[i] for i in order[a:a + n].tolist()) if p is not None and len(p)]
            pts = np.concatenate(pts) if pts else None
        out.append(FusedObject(cls[j], oid[j], T_all[j], cov_all[j], assoc_l[j], sid[a:a + n], pts))
    return FusedList(out, arrays)


def _distinct_per_group(values: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """(G,) how many distinct values (small non-negative ints: sensor ids) each run of
    `sizes` holds: a (G, max + 1) table of flags where that is small, else a sort."""
    gid = np.repeat(np.arange(len(sizes)), sizes)
    m = int(values.max()) + 1
    if len(sizes) * m <= 1 << 22:
        flags = np.zeros((len(sizes), m), bool)
        flags[gid, values] = True
        return np.count_nonzero(flags, axis=1)
    return np.bincount(np.unique(gid * m + values) // m, minlength=len(sizes))


def _fuse_multi(obs: Observations, idx: np.ndarray, sizes: np.ndarray, object_id: np.ndarray,
                symmetries_of: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(G, 4, 4) poses, (G, 3, 3) covariances, (G,) association distances, (G, 4) quaternions
    of the groups of two views or more: `idx` their views group after group, `sizes` how many
    each, `object_id` each group's model."""
    starts = np.r_[0, np.cumsum(sizes)[:-1]]
    gid = np.repeat(np.arange(len(sizes)), sizes)
    d = np.maximum(obs.assoc_distance[idx], MIN_DISTANCE_M)
    w = 1.0 / d
    w /= np.add.reduceat(w, starts)[gid]
    ref = idx[np.minimum.reduceat(np.where(d == np.minimum.reduceat(d, starts)[gid], np.arange(len(d)), len(d)),
                                  starts)]
    six = obs.cov6 is not None
    # One row per view: w p (3), w c (6: the covariance 6-vector), w q_i q_j (10: eigh's lower triangle of w q q^T).
    z = np.empty((len(idx), 19 if six else 13))
    if obs.rows is not None:  # world_observations' rows [p, q, c]: one gather
        view = obs.rows[idx]
        position, q, c6 = view[:, :3], view[:, 3:7], view[:, 7:]
    else:
        position, c6 = obs.positions[idx], obs.cov6[idx] if six else None
        q = Rotation.from_matrix(obs.T_world_object[idx, :3, :3]).as_quat() if obs.quaternion is None \
            else obs.quaternion[idx]
    q_ref = obs.quaternion[ref] if obs.quaternion is not None else Rotation.from_matrix(obs.T_world_object[ref, :3, :3]).as_quat()
    _align_groups(position, q, q_ref, gid, object_id, symmetries_of)
    np.multiply(w[:, None], position, out=z[:, :3])
    wq = w[:, None] * q
    for i in range(4):  # row i of the lower triangle: w q_i q_0 .. w q_i q_i, in _LOWER_I/_LOWER_J's order
        np.multiply(wq[:, i:i + 1], q[:, :i + 1], out=z[:, 3 + i * (i + 1) // 2:3 + (i + 1) * (i + 2) // 2])
    if six:
        np.multiply(w[:, None], c6, out=z[:, 13:])
    sums = np.add.reduceat(z, starts)
    K = np.zeros((len(sizes), 4, 4))
    K[:, _LOWER_I, _LOWER_J] = K[:, _LOWER_J, _LOWER_I] = sums[:, 3:13] / sizes[:, None]
    T = np.zeros((len(sizes), 4, 4))
    r_mean = Rotation.from_quat(principal_eigenvectors(K, q[starts]))
    T[:, :3, :3] = r_mean.as_matrix()
    T[:, :3, 3] = sums[:, :3]
    T[:, 3, 3] = 1.0
    # the 6-vectors' weighted mean, then the matrices
    cov = _cov_matrices(sums[:, 13:]) if six else np.add.reduceat(w[:, None, None] * obs.covariance[idx], starts)
    return T, cov, np.add.reduceat(w * d, starts), r_mean.as_quat()


def principal_eigenvectors(K: np.ndarray, start: np.ndarray, tolerance: float = 1e-13) -> np.ndarray:
    """(G, 4) unit eigenvectors of the largest eigenvalue of the (G, 4, 4) symmetric positive
    semi-definite K (the Markley mean's w q q^T), as numpy's eigh gives them up to sign.
    Power iteration from `start` (a view of each group): where the views agree the second
    eigenvalue is a tiny fraction of the first and a few steps converge; a group is taken
    from eigh when its residual |K v - l v| does not bound the error of v, against the gap
    l - l_2 >= 2 l - trace(K), below `tolerance`. By hand because eigh's per-matrix LAPACK
    call costs more than the rest of a frame-set's rotation mean."""
    v = start / np.linalg.norm(start, axis=1, keepdims=True)
    for _ in range(4):
        v = np.einsum("gij,gj->gi", K, v)
        v /= np.linalg.norm(v, axis=1, keepdims=True)
    Kv = np.einsum("gij,gj->gi", K, v)
    lam = np.einsum("gi,gi->g", v, Kv)
    gap = 2 * lam - np.trace(K, axis1=1, axis2=2)
    bad = ~(np.linalg.norm(Kv - lam[:, None] * v, axis=1) <= tolerance * gap)  # NaN (no views' weight) too
    if bad.any():
        v[bad] = np.linalg.eigh(K[bad])[1][..., -1]
    return v


def _align_groups(position: np.ndarray, q: np.ndarray, q_ref: np.ndarray, gid: np.ndarray, object_id: np.ndarray,
                  symmetries_of: dict) -> None:
    """align_symmetric_quat in place for views grouped by object (`gid`: each view's group,
    `q_ref`: (G, 4) each group's reference, `object_id`: (G,) its model): the angle test
    |<s_k, q^-1 q_ref>| is |<q, q_ref s_k^-1>|, so the quaternion products are per group and
    symmetry, and per view only a dot product."""
    ks = np.array([len(symmetries_of.get(o) or ()) for o in object_id.tolist()])
    for k in np.unique(ks[ks > 1]).tolist():
        groups = np.flatnonzero(ks == k)
        table = np.array([symmetries_of[o] for o in object_id[groups].tolist()], float)  # (n, K, 4, 4)
        s = _quaternions(table[..., :3, :3].tobytes()).reshape(len(groups), k, 4)
        u = quat_multiply(np.repeat(q_ref[groups], k, axis=0), (s * [-1.0, -1.0, -1.0, 1.0]).reshape(-1, 4))
        at = np.full(len(ks), -1)
        at[groups] = np.arange(len(groups))
        g = at[gid]
        r = np.flatnonzero(g >= 0)
        best = np.argmax(np.abs(np.einsum("nj,nkj->nk", q[r], u.reshape(len(groups), k, 4)[g[r]])), axis=1)
        turned = best > 0  # S_0 is the identity: the other views keep their pose
        r, g, b = r[turned], g[r[turned]], best[turned]
        if len(r):
            position[r] += Rotation.from_quat(q[r]).apply(table[g, b, :3, 3])
            q[r] = quat_multiply(q[r], s[g, b])


def fuse_group(group: list[Observation], symmetries: list[np.ndarray] | None = None) -> FusedObject:
    """Weighted fusion of one object's views (weights 1 / association distance)."""
    obs = _as_batch(group)
    sym = {int(obs.object_id[0]): symmetries} if symmetries else {}
    return fuse_groups(obs, [np.arange(len(obs))], sym)[0]


def fuse(obs, symmetries_of: dict[int, list[np.ndarray]], cluster_distance: float = 0.5,
         identity_radius: float = 0.0) -> list[FusedObject]:
    """Fuse a frame-set's observations (after resolve_identities with identity_radius).
    `symmetries_of`: object id -> mesh-frame symmetry transforms (ObjectModel.symmetry_transforms())."""
    obs, _ = resolve_identities(_as_batch(obs), identity_radius)
    return fuse_resolved(obs, symmetries_of, cluster_distance)


def fuse_resolved(obs, symmetries_of: dict[int, list[np.ndarray]], cluster_distance: float = 0.5) -> list[FusedObject]:
    """fuse without the identity step. `obs`: Observations or a list of Observation."""
    obs = _as_batch(obs)
    return fuse_ordered(obs, *grouped_order(obs, cluster_distance), symmetries_of)
