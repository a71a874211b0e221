"""Constant-velocity multi-object tracking of the fused objects.

- Velocity: moving average over the last `velocity_window` observed positions
  ((p_last - p_first) / (t_last - t_first), the mean of the finite differences).
- Prediction: p + v * (t - t_last_seen), t the new frame-set's stamp.
- Association: gated Hungarian assignment (scipy.optimize.linear_sum_assignment) on the
  distance between fused objects and predictions, only within `tau_track` metres and for the
  same class and object model. Unassigned objects start tentative tracks.
  With `unique_objects`, every object model (object folder) is one physical object: the gate
  is lifted, so an object that was carried away while hidden keeps its track.
- Update: position and orientation are blended towards the observation (gains `position_gain`,
  `rotation_gain`; 1 = take the observation), orientation by slerp; symmetric equivalents are
  first aligned with the track's orientation. A turn larger than `rotation_snap_deg` between
  two frame-sets is taken as a real turn, not noise, and not smoothed (at BEHAVE's 1 frame a
  second, people turn chairs by tens of degrees between frames).
- Clean-up: tracks unseen for `t_lost` seconds are removed; a tentative track is confirmed with
  `n_min` hits within its first `n_window` frame-sets (or at once when `confirm_views` cameras
  saw it together), else removed as noise. Only confirmed tracks are reported.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.transform import Rotation

from edgemap.geometry import quat_multiply
from runtime.backend.fusion import FusedArrays, FusedObject, align_symmetric_quat, fused_arrays

DEFAULTS = dict(tau_track=0.75, velocity_window=4, t_lost=10.0, n_min=2, n_window=3, confirm_views=2,
                position_gain=1.0, rotation_gain=0.8, rotation_snap_deg=20.0, max_speed=2.0,
                unique_objects=False)

_BIG = 1e9


@dataclass
class Track:
    track_id: int
    class_id: int
    object_id: int
    T_world_object: np.ndarray  # (4, 4) latest estimate
    covariance: np.ndarray  # (3, 3) world frame
    last_seen: float
    born: float
    history: list = field(default_factory=list)  # [(stamp, x, y, z)] observed positions, newest last
    hits: int = 1
    age: int = 1  # frame-sets since birth, this one included
    confirmed: bool = False
    views: int = 0  # cameras that contributed in the latest frame-set (0 while predicted)
    # (the T_world_object it belongs to, its rotation's quaternion x y z w): kept by the tracker,
    # read back only while T_world_object is still that array (scipy's from_matrix costs 2 us a track)
    quat: tuple | None = field(default=None, repr=False, compare=False)

    @property
    def position(self) -> np.ndarray:
        return self.T_world_object[:3, 3]

    def velocity(self, window: int, max_speed: float) -> np.ndarray:
        h = np.array(self.history[-window:])
        if len(h) < 2 or h[-1, 0] <= h[0, 0]:
            return np.zeros(3)
        v = (h[-1, 1:] - h[0, 1:]) / (h[-1, 0] - h[0, 0])
        speed = np.linalg.norm(v)
        # A bad fusion in the window must not fling the track across the room.
        return v * (max_speed / speed) if speed > max_speed else v

    def predict(self, stamp: float, window: int, max_speed: float) -> np.ndarray:
        """(3,) predicted position at `stamp`."""
        return self.position + self.velocity(window, max_speed) * max(0.0, stamp - self.last_seen)

    def to_dict(self) -> dict:
        return dict(track_id=self.track_id, class_id=self.class_id, object_id=self.object_id,
                    T_world_object=self.T_world_object.tolist(), covariance=self.covariance.tolist(),
                    last_seen=self.last_seen, born=self.born, history=[list(h) for h in self.history],
                    hits=self.hits, age=self.age, confirmed=self.confirmed, views=self.views)

    @classmethod
    def from_dict(cls, d: dict) -> "Track":
        return cls(int(d["track_id"]), int(d["class_id"]), int(d["object_id"]), np.array(d["T_world_object"]),
                   np.array(d["covariance"]), float(d["last_seen"]), float(d["born"]),
                   [tuple(h) for h in d["history"]], int(d["hits"]), int(d["age"]), bool(d["confirmed"]),
                   int(d.get("views", 0)))


def _track_keys(tracks: list[Track]) -> np.ndarray:
    """(T,) class id << 32 | object id of each track: a track takes only objects of its key."""
    return np.array([t.class_id << 32 | t.object_id for t in tracks], np.int64)


def _track_quaternions(tracks: list[Track], T: np.ndarray) -> np.ndarray:
    """(T, 4) the tracks' orientations as quaternions (`T`: their poses): the kept ones where
    they still belong to the pose, the others from the matrices."""
    kept = [t.quat is not None and t.quat[0] is t.T_world_object for t in tracks]
    if all(kept):
        return np.array([t.quat[1] for t in tracks], float)
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    for i, t in enumerate(tracks):
        if kept[i]:
            q[i] = t.quat[1]
    return q


class Tracker:
    def __init__(self, params: dict | None = None, symmetries_of: dict | None = None):
        unknown = set(params or {}) - set(DEFAULTS)
        if unknown:
            raise ValueError(f"tracking parameters: unknown keys {sorted(unknown)}; known: {sorted(DEFAULTS)}")
        self.p = {**DEFAULTS, **(params or {})}
        self.symmetries_of = symmetries_of or {}
        self.tracks: list[Track] = []
        self.next_id = 1
        self.last_matches: dict[int, int] = {}

    def predictions(self, stamp: float, positions: np.ndarray | None = None) -> np.ndarray:
        """(T, 3) every track's predicted position at `stamp` (Track.predict, all tracks at once).
        `positions`: the tracks' current positions, when the caller has them as an array."""
        p = self.p
        if not self.tracks:
            return np.zeros((0, 3))
        window = p["velocity_window"]
        none = (0.0, 0.0, 0.0, 0.0)
        first = np.array([(t.history[-window] if len(t.history) >= window else t.history[0]) if t.history else none
                          for t in self.tracks], float)
        last = np.array([t.history[-1] if t.history else none for t in self.tracks], float)
        seen = np.array([t.last_seen for t in self.tracks], float)
        pos = np.array([t.position for t in self.tracks]) if positions is None else positions
        dt = last[:, 0] - first[:, 0]
        moving = dt > 0  # one position, or no time between the first and last: no velocity
        v = np.where(moving[:, None], (last[:, 1:] - first[:, 1:]) / np.where(moving, dt, 1.0)[:, None], 0.0)
        speed = np.linalg.norm(v, axis=1)
        # A bad fusion in the window must not fling the track across the room.
        fast = speed > p["max_speed"]
        v[fast] *= (p["max_speed"] / speed[fast])[:, None]
        return pos + v * np.maximum(0.0, stamp - seen)[:, None]

    def cost_matrix(self, objects: list[FusedObject], stamp: float, pred: np.ndarray | None = None) -> np.ndarray:
        """(T, O) distances prediction -> observation; _BIG where gated out. `pred`: the
        predictions at `stamp`, when the caller has them."""
        if not self.tracks or not objects:
            return np.full((len(self.tracks), len(objects)), _BIG)
        pred = self.predictions(stamp) if pred is None else pred
        return self._costs(pred, _track_keys(self.tracks), fused_arrays(objects))

    def _costs(self, pred: np.ndarray, keys: np.ndarray, obj: "FusedArrays") -> np.ndarray:
        """cost_matrix from the predictions and the tracks' keys (_track_keys): the distances
        are taken only for the pairs of one key (about one per track)."""
        C = np.full((len(pred), len(obj.keys)), _BIG)
        i, j = np.nonzero(keys[:, None] == obj.keys[None, :])
        D = np.linalg.norm(pred[i] - obj.T_world_object[j, :3, 3], axis=1)
        gate = np.inf if self.p["unique_objects"] else self.p["tau_track"]
        C[i, j] = np.where(D <= gate, D, _BIG)
        return C

    def update(self, stamp: float, objects: list[FusedObject]) -> list[Track]:
        """Advance to a frame-set: associate, update, start and clean up tracks. Returns the
        confirmed tracks. The tracks and objects go through as arrays (one gather of each
        field), the Python per track is the bookkeeping of its fields."""
        obj = fused_arrays(objects)
        T_track = np.array([t.T_world_object for t in self.tracks]) if self.tracks else np.zeros((0, 4, 4))
        pred = self.predictions(stamp, T_track[:, :3, 3])
        self.last_matches = {}  # track id -> index of the fused object it took this frame-set
        rows = cols = np.zeros(0, np.int64)
        if self.tracks and len(objects):
            C = self._costs(pred, _track_keys(self.tracks), obj)
            rows, cols = linear_sum_assignment(C)
            real = C[rows, cols] < _BIG
            rows, cols = rows[real], cols[real]
        rows_l, cols_l = rows.tolist(), cols.tolist()
        self._correct([self.tracks[i] for i in rows_l], obj.take(cols), stamp, pred[rows], T_track[rows])
        matched_o = set(cols_l)
        for i, j in zip(rows_l, cols_l):
            self.last_matches[self.tracks[i].track_id] = j
        unmatched = np.ones(len(self.tracks), bool)
        unmatched[rows] = False
        for i in np.flatnonzero(unmatched).tolist():
            t = self.tracks[i]
            t.age += 1
            t.views = 0
        for j, o in enumerate(objects):
            if j not in matched_o:
                self.last_matches[self._start(o, stamp, obj.quaternion[j]).track_id] = j
        self._clean(stamp)
        return self.confirmed()

    def confirmed(self) -> list[Track]:
        return [t for t in self.tracks if t.confirmed]

    def predicted_pose(self, t: Track, stamp: float) -> np.ndarray:
        """(4, 4) track pose moved to `stamp` with its velocity (orientation held)."""
        T = t.T_world_object.copy()
        T[:3, 3] = t.predict(stamp, self.p["velocity_window"], self.p["max_speed"])
        return T

    def _correct(self, tracks: list[Track], obj: "FusedArrays", stamp: float, pred: np.ndarray,
                 T_track: np.ndarray) -> None:
        """Update the matched tracks (`T_track`: their poses, `pred`: their predicted positions)
        with their observations `obj`, all in one batch: scipy's and numpy's per-call overhead
        dominates otherwise."""
        if not tracks:
            return
        p = self.p
        q_track = _track_quaternions(tracks, T_track)
        pos_obs, q_obs = align_symmetric_quat(obj.T_world_object[:, :3, 3], obj.quaternion, q_track, obj.object_id,
                                              self.symmetries_of)
        delta = Rotation.from_quat(quat_multiply(q_track * [-1.0, -1.0, -1.0, 1.0], q_obs)).as_rotvec()
        turn = np.degrees(np.linalg.norm(delta, axis=1))
        gain = np.where(turn <= p["rotation_snap_deg"], p["rotation_gain"], 1.0)
        # Slerp from the track's orientation towards the observation by `gain`.
        q_new = Rotation.from_quat(quat_multiply(q_track, Rotation.from_rotvec(delta * gain[:, None]).as_quat()))
        T_new = np.zeros((len(tracks), 4, 4))
        T_new[:, :3, :3] = q_new.as_matrix()
        T_new[:, :3, 3] = pred + p["position_gain"] * (pos_obs - pred)
        T_new[:, 3, 3] = 1.0
        q_new = q_new.as_quat()
        keep = max(p["velocity_window"], 2)
        seen = [(stamp, *xyz) for xyz in pos_obs.tolist()]
        n_min, n_window = p["n_min"], p["n_window"]
        for t, cov, views, Tn, qn, h in zip(tracks, obj.covariance, obj.views.tolist(), T_new, q_new, seen):
            t.T_world_object = Tn
            t.quat = (Tn, qn)
            t.covariance = cov
            t.history = (t.history + [h])[-keep:]
            t.last_seen = stamp
            t.hits += 1
            t.age += 1
            t.views = views
            if not t.confirmed and t.hits >= n_min and t.age <= n_window:
                t.confirmed = True

    def _start(self, o: FusedObject, stamp: float, quaternion: np.ndarray | None = None) -> Track:
        t = Track(self.next_id, o.class_id, o.object_id, o.T_world_object.copy(), o.covariance, stamp, stamp,
                  [(stamp, *o.position)], views=o.views)
        if quaternion is not None:
            t.quat = (t.T_world_object, quaternion)
        t.confirmed = o.views >= self.p["confirm_views"] or self.p["n_min"] <= 1
        self.next_id += 1
        self.tracks.append(t)
        return t

    def _clean(self, stamp: float) -> None:
        p = self.p
        keep = []
        for t in self.tracks:
            if stamp - t.last_seen > p["t_lost"]:
                continue  # lost
            if not t.confirmed and t.age >= p["n_window"] and t.hits < p["n_min"]:
                continue  # born from noise
            keep.append(t)
        self.tracks = keep

    def state(self) -> dict:
        return dict(next_id=self.next_id, tracks=[t.to_dict() for t in self.tracks])

    def restore(self, state: dict) -> None:
        self.next_id = int(state["next_id"])
        self.tracks = [Track.from_dict(d) for d in state["tracks"]]
