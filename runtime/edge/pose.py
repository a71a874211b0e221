"""Object pose from 2D keypoints (PnP-RANSAC), and putting a pose upright on the floor.

Poses are (4, 4) T_cam_object: mesh coordinates -> camera frame (OpenCV axes).
Floor planes are (4,) arrays (n, d) with n . p + d = 0, n unit and pointing up.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from edgemap import geometry
from edgemap.objects import ObjectModel
from edgemap.schema import class_schema, symmetry_order


@dataclass
class PnPResult:
    T_cam_object: np.ndarray  # (4, 4)
    reprojection_px: float  # mean reprojection error over the inliers
    inliers: np.ndarray  # (K,) bool over the keypoints
    model: ObjectModel | None = None
    labelling: int = 0  # which symmetric labelling fitted best


def solve_pnp(uv: np.ndarray, conf: np.ndarray, points_3d: np.ndarray, K: np.ndarray, dist: np.ndarray,
              min_confidence: float = 0.3, reproj_px: float = 8.0, iterations: int = 300) -> PnPResult | None:
    """PnP-RANSAC on keypoints with confidence >= min_confidence, refined by Levenberg-Marquardt.

    uv (K, 2) pixels, conf (K,), points_3d (K, 3) mesh frame. The RANSAC kernel is AP3P (four
    points a hypothesis, so 6 keypoints with 2 wrong still hold outlier-free samples); the
    inlier set is then solved with SQPnP and refined with solvePnPRefineLM.
    """
    return _Keypoints(uv, conf, dist, min_confidence).solve(points_3d, K, reproj_px, iterations)


class _Keypoints:
    """The image side of solve_pnp, prepared once for every model and labelling it is tried
    against: the keypoints used (confidence, finite) and OpenCV's arrays."""

    def __init__(self, uv: np.ndarray, conf: np.ndarray, dist: np.ndarray, min_confidence: float):
        self.count = len(uv)
        self.use = np.flatnonzero((conf >= min_confidence) & np.all(np.isfinite(uv), axis=1))
        self.img = np.ascontiguousarray(uv[self.use], np.float64)
        self.dist = np.asarray(dist, np.float64) if len(dist) else None

    def solve(self, points_3d: np.ndarray, K: np.ndarray, reproj_px: float, iterations: int) -> PnPResult | None:
        use, img, d = self.use, self.img, self.dist
        if len(use) < 4:
            return None
        obj = np.ascontiguousarray(points_3d[use], np.float64)
        ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, d, iterationsCount=iterations,
                                                  reprojectionError=reproj_px, confidence=0.999,
                                                  flags=cv2.SOLVEPNP_AP3P)
        if not ok or inl is None or len(inl) < 4:
            return None
        inl = inl.reshape(-1)
        try:
            ok, rvec, tvec = cv2.solvePnP(obj[inl], img[inl], K, d, flags=cv2.SOLVEPNP_SQPNP)
        except cv2.error:
            # SQPnP asserts on degenerate input: keypoints collapsed into a few pixels (seen
            # online on a tiny spurious instance), which RANSAC accepts as a very far pose.
            # No pose is the honest answer there.
            return None
        if not ok:
            return None
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, d, rvec, tvec)
        R, _ = cv2.Rodrigues(rvec)
        T = geometry.make_T(R, tvec.reshape(3))
        proj, _ = cv2.projectPoints(obj, rvec, tvec, K, d)
        err = np.linalg.norm(proj.reshape(-1, 2) - img, axis=1)
        inliers_sel = err < reproj_px
        if inliers_sel.sum() < 4 or geometry.transform_points(T, obj)[:, 2].min() <= 0:
            return None
        inliers = np.zeros(self.count, bool)
        inliers[use[inliers_sel]] = True
        return PnPResult(T, float(err[inliers_sel].mean()), inliers)


def labellings(model: ObjectModel) -> list[np.ndarray]:
    """The model's 3D keypoints under each labelling of its symmetry group, identity first."""
    n = symmetry_order(model.symmetry)
    schema = class_schema(model.cls)
    return [model.keypoints[schema.yaw_permutation(4 * k // n)] for k in range(n)]


def pnp_best_model(uv: np.ndarray, conf: np.ndarray, models: list[ObjectModel], K: np.ndarray,
                   dist: np.ndarray, min_confidence: float = 0.3, reproj_px: float = 8.0,
                   iterations: int = 300) -> PnPResult | None:
    """PnP (solve_pnp) against every model of the class and every symmetric labelling; the
    result with the lowest mean reprojection error wins (ties: more inliers)."""
    ranked = pnp_models(uv, conf, models, K, dist, min_confidence, reproj_px, iterations)
    return ranked[0] if ranked else None


def pnp_models(uv: np.ndarray, conf: np.ndarray, models: list[ObjectModel], K: np.ndarray,
               dist: np.ndarray, min_confidence: float = 0.3, reproj_px: float = 8.0,
               iterations: int = 300) -> list[PnPResult]:
    """The best PnP result (over its symmetric labellings) of every model that gives one,
    best first: lowest mean reprojection error, ties more inliers, then the models' order."""
    image = _Keypoints(uv, conf, dist, min_confidence)  # the same for every model
    found = []
    for order, model in enumerate(models):
        best = None
        for i, pts in enumerate(labellings(model)):
            r = image.solve(pts, K, reproj_px, iterations)
            if r is None:
                continue
            r.model, r.labelling = model, i
            if best is None or _pnp_key(r) < _pnp_key(best):
                best = r
        if best is not None:
            found.append((_pnp_key(best), order, best))
    return [r for _, _, r in sorted(found, key=lambda x: (x[0], x[1]))]


def _pnp_key(r: PnPResult) -> tuple[float, int]:
    return (r.reprojection_px, -int(r.inliers.sum()))


# ----------------------------------------------------------------------- floor

def floor_frame(plane_cam: np.ndarray) -> np.ndarray:
    """(4, 4) T_cam_floor: z along the floor normal, origin below the camera, x along the
    camera's viewing direction projected on the floor."""
    n = plane_cam[:3] / np.linalg.norm(plane_cam[:3])
    origin = -plane_cam[3] * n
    x = np.array([0.0, 0.0, 1.0]) - n * n[2]
    if np.linalg.norm(x) < 1e-6:  # camera looking straight down
        x = np.array([1.0, 0.0, 0.0]) - n * n[0]
    x /= np.linalg.norm(x)
    return geometry.make_T(np.column_stack([x, np.cross(n, x), n]), origin)


def yaw_rotation(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def pose_on_floor(model: ObjectModel, T_cam_floor: np.ndarray, yaw: float, xy: np.ndarray) -> np.ndarray:
    """T_cam_object of the model standing on the floor at floor coordinates xy (2,), turned by
    yaw (radians about the floor normal). The canonical frame's origin is the footprint centre
    at the lowest point, so z = 0 puts the lowest point on the floor."""
    T_floor_canonical = geometry.make_T(yaw_rotation(yaw), [xy[0], xy[1], 0.0])
    return T_cam_floor @ T_floor_canonical @ model.T_canonical_mesh


def floor_coordinates(model: ObjectModel, T_cam_floor: np.ndarray, T_cam_object: np.ndarray) -> tuple[float, np.ndarray]:
    """(yaw, xy (2,)) of a pose in the floor frame: the inverse of pose_on_floor for upright poses."""
    T = geometry.invert_T(T_cam_floor) @ T_cam_object @ model.T_mesh_canonical
    fwd = T[:3, 0]
    if np.hypot(fwd[0], fwd[1]) < 1e-6:  # lying on its back: use the up axis instead
        fwd = -T[:3, 2]
    return float(np.arctan2(fwd[1], fwd[0])), T[:2, 3].copy()


def make_upright(model: ObjectModel, T_cam_object: np.ndarray, plane_cam: np.ndarray) -> np.ndarray:
    """Rotate a pose so the model's up axis is the floor normal (keeping its yaw) and set its
    height so the model's lowest point lies on the floor."""
    T_cam_floor = floor_frame(plane_cam)
    yaw, xy = floor_coordinates(model, T_cam_floor, T_cam_object)
    return pose_on_floor(model, T_cam_floor, yaw, xy)


def fit_on_floor(model: ObjectModel, T_cam_object: np.ndarray, plane_cam: np.ndarray, uv: np.ndarray,
                 inliers: np.ndarray, labelling: int, K: np.ndarray, dist: np.ndarray,
                 scale_px: float = 2.0) -> tuple[np.ndarray, float]:
    """An upright pose refined to its keypoints with the floor as a constraint: the yaw and the
    floor position (3 degrees of freedom) that minimise the reprojection error of the PnP
    inliers uv (K, 2) (robust soft-L1 loss at scale_px), from the pose's own yaw and position;
    returns (pose, RMS reprojection error in px).

    PnP's six degrees of freedom from a small crop get the range worst (a few pixels of
    keypoint error move a chair 4 m away by tens of centimetres along the ray, and a chair
    under a sitter shows few keypoints); made upright afterwards, that error stays. With the
    object standing on a known floor the image rows of its keypoints fix the range, so the
    same keypoints give a far better-conditioned pose. scipy's least_squares does the fit."""
    from scipy.optimize import least_squares

    T_cam_floor = floor_frame(plane_cam)
    yaw0, xy0 = floor_coordinates(model, T_cam_floor, T_cam_object)
    pts = labellings(model)[labelling][inliers]
    img = np.asarray(uv, float)[inliers]
    d = np.asarray(dist, np.float64) if len(dist) else None

    def residuals(p):
        P = geometry.transform_points(pose_on_floor(model, T_cam_floor, p[0], p[1:]), pts)
        if P[:, 2].min() <= 1e-3:
            return np.full(2 * len(img), 1e3)
        proj, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, d)
        return (proj.reshape(-1, 2) - img).ravel()

    fit = least_squares(residuals, np.r_[yaw0, xy0], loss="soft_l1", f_scale=scale_px, x_scale=[0.1, 0.1, 0.1])
    rms = float(np.sqrt(np.mean(np.sum(fit.fun.reshape(-1, 2) ** 2, axis=1))))
    return pose_on_floor(model, T_cam_floor, fit.x[0], fit.x[1:]), rms


def slide_to_segment(model: ObjectModel, T_cam_object: np.ndarray, plane_cam: np.ndarray, segment_tree,
                     search_m: float = 1.0, step_m: float = 0.05, min_range_m: float = 0.3) -> tuple[np.ndarray, float]:
    """An upright pose moved along the floor, on the line from the camera's foot through the
    object, to where its keypoints lie closest to the object's segment (the mean distance of
    eq. 1), within +-search_m; returns (pose, the shift in m).

    Depth is what PnP from a small, far crop gets worst (a few pixels of keypoint error move a
    chair 4 m away by tens of centimetres along the ray), and it is what the RGB-D segment
    measures; the other degrees of freedom stay PnP's. A grid of step_m, then one of step_m / 5
    around the best. Written here: no library searches a pose along one line against a cloud."""
    T_cam_floor = floor_frame(plane_cam)
    yaw, xy = floor_coordinates(model, T_cam_floor, T_cam_object)
    r = float(np.hypot(xy[0], xy[1]))
    if r < 1e-6:
        return T_cam_object, 0.0
    upright = pose_on_floor(model, T_cam_floor, yaw, xy)
    kp = geometry.transform_points(upright, model.keypoints)  # (K, 3) camera frame
    along = T_cam_floor[:3, :3] @ np.array([xy[0] / r, xy[1] / r, 0.0])  # floor direction, camera frame

    def best(shifts: np.ndarray) -> float:
        shifts = shifts[r + shifts >= min_range_m]
        d, _ = segment_tree.query((kp[None] + shifts[:, None, None] * along).reshape(-1, 3))
        return float(shifts[np.argmin(d.reshape(len(shifts), -1).mean(1))])

    s = best(np.arange(-search_m, search_m + 1e-9, step_m)) if search_m > 0 else 0.0
    fine = step_m / 5
    s = best(s + np.arange(-step_m, step_m + 1e-9, fine))
    return pose_on_floor(model, T_cam_floor, yaw, xy + s * np.array([xy[0] / r, xy[1] / r])), s
