"""ICP refinement of an object pose against its depth segment (the edge node) or against the
merged segments of all views (the backend, backend.icp): shared by both, so it lives outside
runtime.edge and runtime.backend.

Point-to-point ICP written here on scipy: cKDTree correspondences and the closed-form
rotation step (Kabsch, or a 2D Procrustes), because Open3D's registration_icp has no yaw-only
mode and keeps one correspondence set for all its iterations (here the visible model side and
the search radius change from one iteration to the next). Two choices make it work with
one-sided depth:
- correspondences go from each segment point to the nearest *visible* model point (model
  points whose surface normal faces the camera), so unseen model parts are not pulled in;
- with a floor plane the update is constrained to a yaw about the floor normal plus a
  translation along the floor (objects stand upright), solved in closed form in 2D.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from edgemap import geometry
from edgemap.objects import ObjectModel


@dataclass
class ModelCloud:
    """Points sampled on a model surface with their face normals, mesh frame."""

    points: np.ndarray  # (M, 3)
    normals: np.ndarray  # (M, 3)
    corners: np.ndarray = field(init=False, repr=False)  # (8, 3) of the points' box, for ICP's stop test

    def __post_init__(self):
        self.corners = _box_corners(self.points)

    def every(self, stride: int) -> "ModelCloud":
        """Every stride-th sample (kept: a model's cloud serves many ICP runs)."""
        if stride <= 1:
            return self
        kept = self.__dict__.setdefault("_every", {})  # not a field: no part of equality or repr
        if stride not in kept:
            kept[stride] = ModelCloud(self.points[::stride], self.normals[::stride])
        return kept[stride]


@dataclass
class IcpResult:
    T_cam_object: np.ndarray  # (4, 4)
    fitness: float  # fraction of segment points with a correspondence within max_dist_final
    rmse: float  # metres, over those points
    cost: float  # segment -> model plus model -> segment truncated means, m (lower is better)
    iterations: int
    cost_segment: float = 0.0  # the segment -> model part alone


def kdtree(points: np.ndarray) -> cKDTree:
    """cKDTree for one-shot use, as runtime.edge.pointcloud.kdtree builds it (an unbalanced
    tree with larger leaves: about twice as fast to build for these small clouds)."""
    return cKDTree(points, leafsize=32, balanced_tree=False, compact_nodes=False)


def sample_model(model: ObjectModel, count: int, rng: np.random.Generator) -> ModelCloud:
    """(count) surface samples with normals, drawn with the given generator."""
    import trimesh

    pts, faces = trimesh.sample.sample_surface(model.mesh, count, seed=rng)
    return ModelCloud(np.asarray(pts, float), np.asarray(model.mesh.face_normals[faces], float))


def visible_points(cloud: ModelCloud, T_cam_object: np.ndarray, min_points: int = 30) -> np.ndarray:
    """(V, 3) model points in the camera frame whose normals face the camera (at the origin):
    cos(normal, view ray) > 0.05; all points when fewer than min_points do."""
    # The facing test runs in the mesh frame (the camera centre moved there), see _visible_mask.
    sel = _visible_mask(cloud, geometry.invert_T(T_cam_object) @ np.array([0.0, 0.0, 0.0, 1.0]), min_points)
    return geometry.transform_points(T_cam_object, cloud.points if sel is None else cloud.points[sel])


def _visible_mask(cloud: ModelCloud, eye_h: np.ndarray, min_points: int = 30) -> np.ndarray | None:
    """Which model points face the camera centre eye_h (4,) (homogeneous, mesh frame): (M,) bool,
    or None for all points (fewer than min_points face it). The test n . (eye - p) > 0.05 |eye - p|
    does not depend on the frame, so it runs on the mesh's own points and normals: no
    per-iteration rotation of 2 x M vectors."""
    sel = _facing(cloud.points, cloud.normals, eye_h[:3])[0]
    return None if np.count_nonzero(sel) < min_points else sel


class _Visibility:
    """_visible_mask for a camera centre that moves a little at a time (ICP iterations), with
    the same result: n . (eye - p) - 0.05 |eye - p| changes by at most (|n| + 0.05) |shift|
    when the eye shifts, so a point whose margin at the last full test exceeds that (with a
    rounding allowance far above float64 error at metre scale) keeps its answer, and only
    the few near the limit (grazing surfaces) are tested again, with the same arithmetic."""

    def __init__(self, cloud: ModelCloud, min_points: int = 30):
        self.cloud, self.min_points = cloud, min_points
        self.slope = float(np.sqrt(np.einsum("ij,ij->i", cloud.normals, cloud.normals).max())) + 0.05
        self.eye = self.margin = self.facing = None

    def mask(self, eye_h: np.ndarray) -> np.ndarray | None:
        eye = eye_h[:3]
        if self.eye is not None:
            shift = float(np.sqrt(np.sum((eye - self.eye) ** 2)))
            near = np.flatnonzero(np.abs(self.margin) <= self.slope * shift * (1 + 1e-6) + 1e-9)
            if len(near) <= len(self.margin) // 8:
                sel = self.facing.copy()
                sel[near] = _facing(self.cloud.points[near], self.cloud.normals[near], eye)[0]
                return None if np.count_nonzero(sel) < self.min_points else sel
        sel, self.margin = _facing(self.cloud.points, self.cloud.normals, eye)
        self.eye, self.facing = eye.copy(), sel
        return None if np.count_nonzero(sel) < self.min_points else sel


def _facing(points: np.ndarray, normals: np.ndarray, eye: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M,) bool n . (eye - p) > 0.05 |eye - p| (_visible_mask's test, row by row the same
    figures for any subset of rows) and (M,) the margin, left minus right."""
    view = eye - points
    facing = np.einsum("ij,ij->i", normals, view)
    bound = np.einsum("ij,ij->i", view, view)
    np.sqrt(bound, out=bound)
    bound *= 0.05
    return facing > bound, np.subtract(facing, bound, out=facing)


def _step_free(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform taking src (N, 3) onto dst (N, 3), least squares (Kabsch)."""
    n = len(src)
    # Centroids column by column (numpy reduces an (N, 3) array along axis 0 one short row at
    # a time, several times slower than three 1-D sums).
    cs = np.array([np.add.reduce(src[:, i]) / n for i in range(3)])
    cd = np.array([np.add.reduce(dst[:, i]) / n for i in range(3)])
    # The SVD of the 3 x 3 cross-covariance, as scipy's Rotation.align_vectors solves it,
    # without that function's per-call checks (a large part of a free ICP iteration).
    U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    return geometry.make_T(R, cd - R @ cs)


def _step_planar(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(4, 4) rotation about z plus a translation in x, y that best takes src (N, 3) onto dst
    (2D Procrustes on the first two coordinates): the yaw + floor step in floor coordinates."""
    return _planar_step(src[:, 0], src[:, 1], dst[:, 0], dst[:, 1])


def _planar_step(sx: np.ndarray, sy: np.ndarray, dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """_step_planar on the coordinate columns (N,) of src and dst: 1-D arithmetic throughout
    (on (N, 2) arrays numpy's reductions and products run two elements a row, most of an
    ICP iteration's time besides the tree query)."""
    n = len(sx)
    csx, csy = np.add.reduce(sx) / n, np.add.reduce(sy) / n
    cdx, cdy = np.add.reduce(dx) / n, np.add.reduce(dy) / n
    ax, ay, bx, by = sx - csx, sy - csy, dx - cdx, dy - cdy
    theta = np.arctan2(np.add.reduce(ax * by - ay * bx), np.add.reduce(ax * bx + ay * by))
    c, si = np.cos(theta), np.sin(theta)
    step = np.eye(4)
    step[0, 0], step[0, 1], step[1, 0], step[1, 1] = c, -si, si, c
    step[0, 3], step[1, 3] = cdx - (c * csx - si * csy), cdy - (si * csx + c * csy)
    return step


def icp(cloud: ModelCloud, segment: np.ndarray, T_init: np.ndarray, iterations: int = 30,
        max_dist: float = 0.15, max_dist_final: float = 0.03, T_cam_floor: np.ndarray | None = None,
        visible_only: bool = True, tolerance: float = 1e-5, max_points: int = 0,
        coarse_stride: int = 1, relative_tolerance: float = 0.0, segment_tree: cKDTree | None = None,
        figures: bool = True, from_model: int = 0, eyes: np.ndarray | None = None,
        coarse_model_stride: int = 1) -> IcpResult:
    """Refine T_init (4, 4) so the model cloud matches the segment (N, 3), camera frame.

    The correspondence distance shrinks linearly from max_dist to max_dist_final, so a start
    10 cm off is caught and the end is not biased by clutter. With T_cam_floor the update is
    yaw + floor translation only. max_points > 0: the iterations use an even subset of that
    many segment points (the final fitness and cost use all of them); measured on a chair
    segment of 1500 points: 20 ms -> 9 ms, pose within 0.1 mm / 0.05 degrees of the full fit.
    (A tree of the model built once, in the mesh frame, with the nearest visible of k
    neighbours, was slower: k-nearest queries cost more than rebuilding the small tree.)
    Cost is iterations x one tree query of the subset, so two choices keep iterations cheap
    and few (measured on 317 ICP runs of the project's recordings, configs/runtime.yaml: 12.8
    -> 5.5 ms per run, mean errors against the ground truth no worse; docs/benchmarks.md):
    - coarse_stride: while the radius shrinks (the first half), every coarse_stride-th point of
      the subset: those iterations only rough the pose in, the last ones fit it;
    - coarse_model_stride: in those iterations also only every coarse_model_stride-th model
      sample (segment -> model correspondences): a smaller tree of the visible side to build
      each iteration, samples still closer together than the radius being searched (3000
      samples on a chair: about 2 cm apart; a third of them about 3.5 cm, against a radius
      of 15 cm shrinking to 3), while the final iterations fit against every sample;
    - tolerance: stop once a step moves no corner of the model's bounding box by `tolerance`
      metres, or, once the radius is final, the mean truncated correspondence distance changes
      by less than relative_tolerance of itself: the fit has settled, and later steps only
      jitter between neighbouring model samples (they do not converge to below a millimetre).
    With a floor the iterations run in floor coordinates: the segment is moved there once and
    each yaw step is a plain 2D Procrustes, instead of two changes of frame per iteration.
    segment_tree: a cKDTree of the segment for the final figures, when the caller keeps one
    (several ICP runs on one segment). figures=False: fitness, rmse and costs are left NaN (two
    tree searches of the whole segment saved); evaluate(cloud, segment, result.T_cam_object,
    max_dist_final, visible_only, result.iterations) gives them, the same figures, when needed.

    from_model > 0: correspondences the other way, from an even subset of that many visible
    model points to their nearest segment point, searched in one tree of the whole segment
    (segment_tree, else built once) that no iteration rebuilds; the segment -> model way
    rebuilds the tree of the visible model points whenever the visible side changes (most
    iterations). max_points does not apply then (the tree holds every segment point).
    eyes: (E, 3) the viewpoints the segment was seen from, in its frame (default: the origin,
    the camera): the visible model side is what faces any of them (the backend's merged views).
    """
    F = np.eye(4) if T_cam_floor is None else geometry.invert_T(T_cam_floor)  # camera -> work frame
    eyes = np.zeros((1, 3)) if eyes is None else np.asarray(eyes, float).reshape(-1, 3)
    work = _Work(cloud, F, F @ np.asarray(T_init, float), geometry.transform_points(F, eyes),
                 [_Visibility(cloud) for _ in eyes] if visible_only else None, T_cam_floor is not None,
                 iterations, max_dist, max_dist_final, tolerance, coarse_stride, relative_tolerance,
                 max(1, int(coarse_model_stride)))
    if from_model > 0:
        tree = kdtree(segment) if segment_tree is None else segment_tree
        T, it = _from_model(work, segment, tree, from_model)
    else:
        sub = segment
        if max_points and len(segment) > max_points:
            sub = segment[np.linspace(0, len(segment) - 1, max_points).astype(int)]
        T, it = _from_segment(work, geometry.transform_points(F, sub))
    T = T if T_cam_floor is None else T_cam_floor @ T
    if not figures:
        return IcpResult(T, np.nan, np.nan, np.nan, it, np.nan)
    return evaluate(cloud, segment, T, max_dist_final, visible_only, it, segment_tree, eyes)


@dataclass
class _Work:
    """One ICP run's fixed inputs in its work frame (the floor frame with a floor, else the
    segment's own): the model cloud, camera -> work (4, 4), the pose being refined (mesh ->
    work), the viewpoints (E, 3) and the schedule."""

    cloud: ModelCloud
    F: np.ndarray
    T: np.ndarray
    eyes: np.ndarray
    visibility: "list[_Visibility] | None"  # one per viewpoint
    planar: bool
    iterations: int
    max_dist: float
    max_dist_final: float
    tolerance: float
    coarse_stride: int
    relative_tolerance: float
    coarse_model_stride: int = 1

    def radius(self, it: int) -> float:
        return self.max_dist + (self.max_dist_final - self.max_dist) * min(1.0, (it - 1) / max(1, self.iterations // 2))

    def visible(self, T: np.ndarray, T_inv: np.ndarray | None = None) -> np.ndarray | None:
        """The model points facing a viewpoint at pose T (mesh -> work), None: all of them;
        T_inv: T's inverse where the caller has it."""
        if self.visibility is None:
            return None
        T_inv = geometry.invert_T(T) if T_inv is None else T_inv
        if len(self.eyes) == 1:
            return self.visibility[0].mask(np.append(self.eyes[0], 1.0) @ T_inv.T)
        sel = np.zeros(len(self.cloud.points), bool)
        for v, e in zip(self.visibility, geometry.transform_points(T_inv, self.eyes)):
            m = v.mask(np.append(e, 1.0))
            if m is not None:  # None: that viewpoint faces too few points to count
                sel |= m
        return None if np.count_nonzero(sel) < 30 else sel

    def thinned(self) -> "_Work":
        """This run on every coarse_model_stride-th model sample (itself for a stride of 1)."""
        if self.coarse_model_stride <= 1:
            return self
        cloud = self.cloud.every(self.coarse_model_stride)
        return dataclasses.replace(self, cloud=cloud, visibility=None if self.visibility is None else
                                   [_Visibility(cloud) for _ in self.eyes], coarse_model_stride=1)

    def step(self, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
        return _step_planar(src, dst) if self.planar else _step_free(src, dst)

    def settled(self, step: np.ndarray, T: np.ndarray) -> bool:
        """The step moved no corner of the model's box by tolerance metres or more."""
        before = geometry.transform_points(T, self.cloud.corners)
        return bool(np.abs(geometry.transform_points(step, before) - before).max() < self.tolerance)


def _from_segment(w: _Work, seg: np.ndarray) -> tuple[np.ndarray, int]:
    """The iterations with segment -> visible model correspondences; seg (N, 3) work frame."""
    T, cloud = w.T, w.cloud
    it, cost = 0, np.inf
    sel, tree = False, None  # the visible selection the tree was built on
    # The coarse iterations' model samples (coarse_model_stride), with their own visibility.
    thin = w.thinned()
    # While the radius shrinks the pose is only roughed in: every coarse_stride-th point (one
    # contiguous copy for all those iterations: the same points).
    seg_coarse = np.ascontiguousarray(seg[::w.coarse_stride])
    # The planar step reads x and y only: contiguous columns, gathered per iteration.
    columns = {id(a): (np.ascontiguousarray(a[:, 0]), np.ascontiguousarray(a[:, 1])) for a in (seg, seg_coarse)}
    for it in range(1, w.iterations + 1):
        radius = w.radius(it)
        coarse = it <= w.iterations // 2
        pts = seg_coarse if coarse else seg
        # Correspondences in the mesh frame: the visible model points stay where they are and
        # only the segment subset (fewer points) is moved; distances do not change.
        T_inv = geometry.invert_T(T)
        phase = thin if coarse else w
        visible = phase.visible(T, T_inv)
        # Near convergence the visible selection stops changing: the same points give the
        # same tree, so it is kept.
        if tree is None or cloud is not phase.cloud or not _same_selection(visible, sel):
            cloud = phase.cloud
            sel, model = visible, cloud.points if visible is None else cloud.points[visible]
            tree = kdtree(model)
        d, idx = tree.query(geometry.transform_points(T_inv, pts), distance_upper_bound=radius)
        ok = np.isfinite(d)
        if np.count_nonzero(ok) < 6:
            break
        matched = model[idx[ok]]
        if w.planar:  # x and y of the matched model points at pose T (transform_points' rows 0, 1)
            px, py = columns[id(pts)]
            step = _planar_step(matched @ T[0, :3] + T[0, 3], matched @ T[1, :3] + T[1, 3], px[ok], py[ok])
        else:
            step = _step_free(geometry.transform_points(T, matched), pts[ok])
        settled = w.settled(step, T)
        T = step @ T
        # Converged: the step moved no corner of the model's box by tolerance metres or more,
        # or, at the final radius, the mean truncated distance changed by less than
        # relative_tolerance of itself (PCL's euclidean fitness epsilon, relative).
        if settled:
            break
        if it > w.iterations // 2:
            cost, last = float(np.minimum(d, radius).mean()), cost
            if abs(cost - last) < w.relative_tolerance * last:
                break
    return T, it


def _from_model(w: _Work, segment: np.ndarray, tree: cKDTree, count: int) -> tuple[np.ndarray, int]:
    """The iterations with visible model -> segment correspondences: an even subset of `count`
    visible model points per iteration, their nearest segment points from `tree` (of segment,
    its own frame, never rebuilt)."""
    T, cloud = w.T, w.cloud
    seg = geometry.transform_points(w.F, segment)  # the matched points, work frame
    to_segment = geometry.invert_T(w.F)  # work -> the tree's frame
    it, cost = 0, np.inf
    for it in range(1, w.iterations + 1):
        radius = w.radius(it)
        visible = w.visible(T)
        idx = np.arange(len(cloud.points)) if visible is None else np.flatnonzero(visible)
        if len(idx) > count:
            idx = idx[np.linspace(0, len(idx) - 1, count).astype(int)]
        if it <= w.iterations // 2:  # roughing in, as in _from_segment
            idx = idx[::w.coarse_stride]
        src = geometry.transform_points(T, cloud.points[idx])
        d, j = tree.query(geometry.transform_points(to_segment, src), distance_upper_bound=radius)
        ok = np.isfinite(d)
        if np.count_nonzero(ok) < 6:
            break
        step = w.step(src[ok], seg[j[ok]])
        settled = w.settled(step, T)
        T = step @ T
        if settled:
            break
        if it > w.iterations // 2:
            cost, previous = float(np.minimum(d, radius).mean()), cost
            if abs(cost - previous) < w.relative_tolerance * previous:
                break
    return T, it


def _visible_union(cloud: ModelCloud, eyes: np.ndarray, min_points: int = 30) -> np.ndarray | None:
    """(M,) bool: the model points facing any of the viewpoints eyes (E, 3), mesh frame; None
    for all points when fewer than min_points do."""
    sel = np.zeros(len(cloud.points), bool)
    for e in eyes:
        sel |= _facing(cloud.points, cloud.normals, e)[0]
    return None if np.count_nonzero(sel) < min_points else sel


def _same_selection(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    return a is None and b is None or a is not None and b is not None and np.array_equal(a, b)


def _box_corners(points: np.ndarray) -> np.ndarray:
    """(8, 3) corners of the axis-aligned bounding box of points (N, 3)."""
    lo, hi = points.min(0), points.max(0)
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def evaluate(cloud: ModelCloud, segment: np.ndarray, T: np.ndarray, max_dist: float,
             visible_only: bool = True, iterations: int = 0, segment_tree: cKDTree | None = None,
             eyes: np.ndarray | None = None) -> IcpResult:
    """Fitness, RMSE and cost of a pose against a segment.

    cost = mean truncated distance segment -> model plus visible model -> segment: the second
    term tells apart poses that explain the segment equally but put model parts where the
    camera sees nothing (wrong yaw hypotheses). eyes: as in icp (default: the camera)."""
    if not visible_only:
        model_pts = geometry.transform_points(T, cloud.points)
    elif eyes is None or len(eyes) == 1 and not np.any(eyes):
        model_pts = visible_points(cloud, T)
    else:
        sel = _visible_union(cloud, geometry.transform_points(geometry.invert_T(T), np.asarray(eyes, float)))
        model_pts = geometry.transform_points(T, cloud.points if sel is None else cloud.points[sel])
    # Every distance is used truncated at max_dist: bounded queries (inf beyond) give the same
    # figures and skip the long searches for far points.
    d, _ = kdtree(model_pts).query(segment, distance_upper_bound=max_dist)
    # Distances only: any tree of the segment (a caller's) gives the same figures.
    tree = kdtree(segment) if segment_tree is None else segment_tree
    back, _ = tree.query(model_pts, distance_upper_bound=max_dist)
    inl = d < max_dist
    rmse = float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float("inf")
    seg = float(np.minimum(d, max_dist).mean())
    cost = seg + float(np.minimum(back, max_dist).mean())
    return IcpResult(T, float(inl.mean()) if len(d) else 0.0, rmse, cost, iterations, seg)
