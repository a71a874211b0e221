"""The edge sensor node: one RGB-D frame in, 84-byte object messages out.

Stages (docs/edge.md): detection and instance masks -> 2D keypoints (ONNX model, or the
recording's ground truth) -> PnP pose, made upright on the floor -> depth segments
(back-projection, floor removal, voxel grid, outlier filter, Euclidean clustering) of the
detections that still need one -> association of skeletons with segments (paper eqs. 1, 2) ->
ICP refinement -> ObjectMessage in the camera frame.

Pose modes, written to Detection3D.debug["mode"] and to the message confidence:
- "keypoints": a keypoint network; confidence = mean heatmap maximum of the PnP inliers.
- "gt_keypoints": the recording's ground-truth 2D keypoints; confidence = 1.0.
- "segment": no keypoints for the class; pose from the segment alone (centroid on the floor,
  yaw hypotheses from PCA, ICP each); confidence = ICP fitness, capped at 0.5 so a backend can
  tell this mode from the others by confidence alone.
"""
from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Mapping, MutableMapping
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from edgemap import geometry
from runtime import icp
from runtime.edge import association, pointcloud, pose
from edgemap.config import ConfigError
from runtime.edge.keypoints import KeypointModel
from edgemap.messages import ObjectMessage, SegmentMessage, object_id
from edgemap.objects import ObjectModel
from runtime.edge.orientation import TurnModel
from runtime.edge.staticcloud import StaticCloud, StaticCloudConfig, scene_labels
from edgemap.schema import CATEGORY_IDS
from runtime.edge.segmentation import Detection2D, Detector, detector_person_mask, mask_box
from runtime.sources import Frame
from runtime.transport import StaticPacket

SEGMENT_MODE_MAX_CONFIDENCE = 0.5
_NO_POINTS = np.zeros((0, 3))  # a candidate's points before its segment is computed (EdgeNode._segment)


@dataclass
class EdgeConfig:
    """The `edge:` section of configs/runtime.yaml (metres, pixels, counts)."""

    tau_dist: float = 0.15  # eq. 2 threshold on the skeleton-to-segment distance (the paper's: 0.25 with keep 1)
    association_keep: float = 0.5  # eq. 1 over this fraction of the keypoints, the nearest (1: the paper's)
    mask_erode_px: int = 0  # shrink masks by this; 1 px removed thin legs (docs/edge.md)
    mask_fill: bool = True  # fill the outer contour of masks (wire-frame or holed masks)
    min_depth_m: float = 0.2
    max_depth_m: float = 8.0
    floor_margin: float = 0.02  # drop segment points this close to the floor
    voxel_size: float = 0.015
    outlier_k: int = 12
    outlier_std: float = 2.0
    cluster_radius: float = 0.05
    cluster_merge_m: float = 0.25  # clusters this close (nearest points) to the largest join it
    min_points: int = 40  # segment points after the voxel grid
    # Stereo depth noise along the ray, sigma_z = z^2 disparity_sigma / (fx baseline): the
    # clustering's reach along the ray grows to cluster_noise_sigmas of it where that exceeds
    # cluster_radius (pointcloud.range_compressed; 0: off).
    cluster_noise_sigmas: float = 2.0
    stereo_baseline_m: float = 0.095
    stereo_disparity_sigma_px: float = 0.08
    # The fit figures' radius (icp_fitness, the fitness gate, the view cost's mean distance and
    # its see-through margin) grows to icp_noise_sigmas stereo-noise sigmas at the segment's
    # median range where that exceeds icp_max_dist_final (0: off); ICP's own radii stay.
    icp_noise_sigmas: float = 1.0
    floor_threshold: float = 0.02
    floor_iterations: int = 200
    floor_max_angle_deg: float = 50.0
    floor_stride: int = 4
    floor_refresh_frames: int = 30  # re-estimate the floor every N frames (cameras are static)
    upright: bool = True
    keypoint_flip_test: bool = True  # also run mirrored crops and average (2x network time)
    # Use the turn model beside a keypoint model file (turn_<class>_fp32.onnx, as the zoo has it):
    # a box it finds lying is cropped turned upright, and its pose is not made upright on the floor.
    turn_models: bool = True
    pnp_min_confidence: float = 0.3
    # Refit the upright PnP pose to its keypoints standing on the floor (yaw + floor position,
    # pose.fit_on_floor); off: on the demo recording it took the fused rotation error up (docs/edge.md).
    pnp_floor_fit: bool = False
    pnp_slide_m: float = 0.0  # slide the upright PnP pose along the camera's line of sight to the segment, +- m (0: off)
    pnp_reproj_px: float = 8.0
    pnp_iterations: int = 300
    model_candidates: int = 3  # keypoint poses: ICP the N models of the class PnP fits best, keep the lowest view cost
    icp_iterations: int = 30
    icp_max_dist: float = 0.15
    icp_max_dist_final: float = 0.03
    icp_model_points: int = 3000
    icp_constrain_floor: bool = True
    icp_visible_only: bool = True
    icp_max_points: int = 600  # segment points the ICP iterations use (0: all)
    icp_tolerance: float = 0.0005  # m, ICP stops once a step moves the model's box less
    icp_coarse_stride: int = 2  # every n-th subset point while the ICP radius shrinks
    icp_coarse_model_stride: int = 1  # ... and every n-th model sample (1: all)
    icp_relative_tolerance: float = 0.01  # ICP stops once its mean distance changes less (final radius)
    icp_from_model: int = 0  # > 0: ICP correspondences from this many visible model points to the segment's one tree (0: segment -> model)
    icp_min_fitness: float = 0.3  # poses whose ICP fitness (segment points within icp_max_dist_final) is lower are dropped
    segment_yaw_hypotheses: int = 8
    segment_screen_iterations: int = 6  # > 0: hypotheses screened by this many ICP iterations, the best refined (0: full ICP each)
    segment_screen_points: int = 200  # segment points a screening ICP uses
    segment_fallback: bool = False  # segment mode also when a keypoint model found no pose
    segment_fallback_unassociated: bool = True  # segment mode also for segments eq. 2 gives no skeleton
    segment_fallback_max_models: int = 1  # ... where the class has at most this many models (0: any)
    # ... and, for segments whose keypoints gave no PnP pose, where person pixels beside the
    # mask are at least this fraction of its pixels (a person hides the keypoints; 0: any segment)
    segment_fallback_person_ratio: float = 0.2
    segment_fallback_unposed_min_score: float = 0.8  # ... and where the detector's score is at least this
    max_segment_points: int = 2000  # points sent in a SegmentMessage
    send_segments: bool = True
    # The static scene (runtime/edge/staticcloud.py): a labelled low-resolution depth image,
    # objects and people cleared, looked at every static_period_s of stamps and sent when it
    # changed (static_change_fraction of its pixels by static_change_m) or every static_keepalive_s.
    send_static: bool = True
    static_period_s: float = 1.0
    static_keepalive_s: float = 10.0
    static_change_fraction: float = 0.02
    static_change_m: float = 0.05
    static_stride: int = 4
    static_mask_margin_px: int = 4
    static_floor_margin: float = 0.05
    static_ceiling_min_height: float = 1.9
    static_wall_min_height: float = 1.8
    seed: int = 0

    @classmethod
    def from_dict(cls, cfg: dict | None) -> "EdgeConfig":
        """From the whole runtime config (its `edge:` section) or the section itself."""
        cfg = dict(cfg or {})
        section = cfg.get("edge", cfg)
        if not isinstance(section, dict):
            raise ConfigError("runtime config: section 'edge' must be a mapping")
        known = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(section) - set(known))
        if unknown:
            raise ConfigError(f"runtime config: section 'edge' has unknown keys {unknown}; known: {sorted(known)}")
        values = {}
        for key, v in section.items():
            kind = type(known[key].default)
            if kind is bool and not isinstance(v, bool) or kind is not bool and not isinstance(v, (int, float)):
                raise ConfigError(f"runtime config: field 'edge.{key}' must be {kind.__name__}, got {v!r}")
            values[key] = kind(v)
            if key in _AT_LEAST and values[key] < _AT_LEAST[key]:
                raise ConfigError(f"runtime config: field 'edge.{key}' must be >= {_AT_LEAST[key]}, got {v!r}")
        return cls(**values)


# Lower bounds of the counts that would otherwise fail deep inside a frame (0 keeps its
# documented meaning where it has one: segment_screen_iterations, segment_fallback_max_models).
_AT_LEAST = {"static_stride": 1, "icp_coarse_model_stride": 1, "static_period_s": 0, "static_keepalive_s": 0,
             "static_change_fraction": 0, "static_change_m": 0, "static_mask_margin_px": 0, "model_candidates": 1,
             "segment_yaw_hypotheses": 1, "segment_screen_iterations": 0,
             "segment_screen_points": 10, "segment_fallback_max_models": 0}


def detector_scene_labels(detector, frame: Frame) -> np.ndarray | None:
    """(H, W) STATIC_LABELS indices from the detector's per-pixel classes (its frame_classes,
    a segmenter's) when it has static classes; None otherwise (geometry labels the view)."""
    fn = getattr(detector, "frame_classes", None)
    got = fn(frame) if callable(fn) else None
    return None if got is None else scene_labels(*got)


def person_beside(mask: np.ndarray, person: np.ndarray | None) -> float:
    """Person pixels within a ring around `mask` (1 % of the image width, at least 2 px, and
    under it) as a fraction of the mask's pixels; 0 without a person mask. Masks exclude the
    person pixels that cover them, so a chair under a sitter has the person beside it."""
    if person is None or not mask.any():
        return 0.0
    box = mask_box(mask)
    h, w = mask.shape
    r = max(2, int(round(0.01 * w)))
    x0, y0 = max(0, int(box[0]) - r), max(0, int(box[1]) - r)
    x1, y1 = min(w, int(box[0] + box[2]) + r), min(h, int(box[1] + box[3]) + r)
    m = mask[y0:y1, x0:x1].astype(np.uint8)
    ring = cv2.dilate(m, np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0
    return float(np.count_nonzero(ring & person[y0:y1, x0:x1])) / float(np.count_nonzero(m))


@dataclass
class EdgeStats:
    """What each stage of EdgeNode.process kept, summed over the frames (detections, not
    frames, from `detections` on): where the node loses an object shows as the first count
    that falls. Printed by `runtime edge` at the end of its stream."""

    frames: int = 0
    detections: int = 0  # detector instances of the node's classes
    # ... with a depth segment of at least min_points, of those that go on to one (a PnP pose,
    # no keypoints, or the segment-mode fallback: the keypoint stage runs first)
    segmented: int = 0
    keypoints: int = 0  # detections given 2D keypoints (a network or the recording's)
    keypoints_confident: int = 0  # ... with at least 4 of them at pnp_min_confidence
    pnp: int = 0  # ... with a PnP pose
    pnp_inliers: int = 0  # PnP inlier keypoints, summed over those poses
    associated: int = 0  # skeletons eq. 2 gave a segment
    segment_mode: int = 0  # segments posed from their points alone (no keypoints, the fallbacks)
    icp_dropped: int = 0  # poses under icp_min_fitness
    sent: int = 0  # object messages

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class Detection3D:
    message: ObjectMessage
    points: np.ndarray  # (N, 3) segment points, camera frame
    model: ObjectModel
    T_cam_object: np.ndarray  # (4, 4) final pose, mesh -> camera
    debug: Mapping = field(default_factory=dict)  # mode, pnp/icp poses, keypoints, fit figures


ICP_FIGURES = ("icp_fitness", "icp_rmse", "icp_cost")


def _fit_figures(r: icp.IcpResult) -> dict:
    """The ICP_FIGURES of an IcpResult."""
    return {"icp_fitness": r.fitness, "icp_rmse": r.rmse, "icp_cost": r.cost}


class _Debug(MutableMapping):
    """Detection3D.debug of a keypoint-mode detection: a mapping whose ICP fit figures
    (ICP_FIGURES) are computed when first read. Nothing on the node's path reads them in that
    mode (only segment mode scores hypotheses by them, and computes them anyway), and they
    take two tree searches of the whole segment, about a millisecond per detection. The
    values are those of icp.evaluate, as before; a copy or pickle is a plain dict."""

    def __init__(self, items: dict, figures):
        self._items, self._figures = dict(items), figures  # figures: () -> {key: value}

    def _resolve(self) -> dict:
        if self._figures is not None:
            self._items.update(self._figures())
            self._figures = None
        return self._items

    def __getitem__(self, key):
        return (self._resolve() if key in ICP_FIGURES else self._items)[key]

    def __contains__(self, key) -> bool:
        return key in self._items or (self._figures is not None and key in ICP_FIGURES)

    def __iter__(self):
        return iter(self._resolve())

    def __len__(self) -> int:
        return len(self._resolve())

    def __setitem__(self, key, value):
        self._resolve()[key] = value

    def __delitem__(self, key):
        del self._resolve()[key]

    def __repr__(self) -> str:
        return repr(self._resolve())

    def __reduce__(self):
        return dict, (self._resolve(),)


@dataclass
class _Candidate:
    """One detection on its way through the stages."""

    index: int
    det: Detection2D
    points: np.ndarray
    mode: str = "segment"
    pnp: pose.PnPResult | None = None
    keypoints: np.ndarray | None = None  # (K, 2)
    confidences: np.ndarray | None = None  # (K,)
    T_init: np.ndarray | None = None
    # Other models of the class PnP also fitted, next best first: (PnPResult, T_init) each.
    alternatives: list = dataclasses.field(default_factory=list)
    # Segment mode: the models to try (None: every model of the detection's class).
    segment_models: list | None = None
    # Segment mode: extra starts (model, T_cam_object), the upright PnP poses eq. 2 refused.
    segment_seeds: list = dataclasses.field(default_factory=list)
    segment_inliers: np.ndarray | None = None  # (K,) bool: keypoints segment mode also scores by (PnP's inliers)
    tree: cKDTree | None = None  # of `points`, built once for association and every ICP run
    final_radius: float = 0.03  # the fit figures' radius for this segment (EdgeNode._final_radius)
    turn: int = 0  # the quarter turn the turn model cropped it with (0: standing)

    def segment_tree(self) -> cKDTree:
        if self.tree is None:
            self.tree = pointcloud.kdtree(self.points)
        return self.tree


class EdgeNode:
    def __init__(self, config: dict | EdgeConfig | None, objects: list[ObjectModel],
                 keypoint_models: dict[str, str | Path | KeypointModel] | None, detector: Detector,
                 turn_models: dict[str, str | Path | TurnModel] | None = None):
        self.cfg = config if isinstance(config, EdgeConfig) else EdgeConfig.from_dict(config)
        self.objects = list(objects)
        self.by_class: dict[str, list[ObjectModel]] = {}
        for m in self.objects:
            self.by_class.setdefault(m.cls, []).append(m)
        self.keypoint_models = {c: (m if isinstance(m, KeypointModel) else KeypointModel(m))
                                for c, m in (keypoint_models or {}).items()}
        if self.cfg.keypoint_flip_test:
            for m in self.keypoint_models.values():
                if m.flip_permutation is None:
                    warnings.warn(f"edge.keypoint_flip_test: {m.path} has no output.flip_pairs in its card (not "
                                  "trained on mirrored crops); its keypoints are predicted without the flip test")
        self.turn_models = self._turn_models(turn_models)
        self.detector = detector
        self.rng = np.random.default_rng(self.cfg.seed)
        self._clouds: dict[str, icp.ModelCloud] = {}
        self._floor: np.ndarray | None = None  # camera frame, cached (static cameras)
        self._floor_age = 0
        c = self.cfg
        self.static_cloud = StaticCloud(StaticCloudConfig(
            period_s=c.static_period_s, keepalive_s=c.static_keepalive_s, change_fraction=c.static_change_fraction,
            change_m=c.static_change_m, stride=c.static_stride, mask_margin_px=c.static_mask_margin_px,
            floor_margin=c.static_floor_margin, ceiling_min_height=c.static_ceiling_min_height,
            wall_min_height=c.static_wall_min_height), c.seed) if c.send_static else None
        self._static_view = None  # (frame, detections) of the last process(), for static_packet
        self.stats = EdgeStats()

    def _turn_models(self, given) -> dict[str, TurnModel]:
        """The given turn models, else (edge.turn_models) each keypoint model's zoo neighbour."""
        if given is not None:
            return {c: (m if isinstance(m, TurnModel) else TurnModel(m)) for c, m in given.items()}
        if not self.cfg.turn_models:
            return {}
        # On as many threads as the keypoint model it serves (a one-core edge runs both on one).
        paths = {cls: (Path(m.path).parent / f"turn_{cls}_fp32.onnx", getattr(m, "threads", 0))
                 for cls, m in self.keypoint_models.items()}
        return {cls: TurnModel(p, threads=n) for cls, (p, n) in paths.items() if p.is_file()}

    # ------------------------------------------------------------------ main entry

    def process(self, frame: Frame) -> list[Detection3D]:
        """All objects of one frame; an empty list for a frame without depth or objects."""
        self._static_view = None
        depth = np.where((frame.depth_m >= self.cfg.min_depth_m) & (frame.depth_m <= self.cfg.max_depth_m),
                         frame.depth_m, 0).astype(np.float32, copy=False)
        if not np.any(depth > 0):
            return []
        frame = dataclasses.replace(frame, depth_m=depth)
        self.stats.frames += 1
        found = self.detector.detect(frame)
        dets = [d for d in found if d.cls in self.by_class]
        self.stats.detections += len(dets)
        # People's pixels leave segments, the floor fit and the static scene out: the
        # detector's (the network's person class online, the recording's mask with
        # ground-truth masks), never a recording's mask behind an online detector's back.
        wants_static = self.static_cloud is not None and self.static_cloud.due(frame.stamp)
        if not dets and not wants_static:
            return []
        frame = dataclasses.replace(frame, person_mask=detector_person_mask(self.detector, frame))
        self._static_view = (frame, found, None)
        if not dets:
            return []
        plane = self.floor_plane(frame, dets)
        self._static_view = (frame, found, plane)
        # Keypoints and PnP come before the segments: a detection whose keypoints give no pose
        # and no segment-mode fallback is dropped there, and its segment (the outlier filter and
        # the clustering, the stage's cost) is never computed.
        cands = [_Candidate(i, d, _NO_POINTS) for i, d in enumerate(dets)]
        self._keypoints(cands, frame, plane)
        self._count_keypoints(cands)
        cands = [c for c in (self._segment(k, frame, plane) for k in cands if self._needs_segment(k, frame))
                 if c is not None]
        self.stats.segmented += len(cands)
        self._slide_to_segments(cands, plane)
        out = []
        for cand, dist in self._associate(cands, frame):
            self.stats.associated += cand.mode != "segment"
            self.stats.segment_mode += cand.mode == "segment"
            det3 = self._refine(cand, dist, frame, plane)
            if det3 is not None:
                out.append(det3)
        self.stats.sent += len(out)
        return out

    def _count_keypoints(self, cands: list["_Candidate"]) -> None:
        s, c = self.stats, self.cfg
        for k in cands:
            if k.keypoints is None:
                continue
            s.keypoints += 1
            s.keypoints_confident += int(np.sum(k.confidences >= c.pnp_min_confidence)) >= 4
            if k.pnp is not None:
                s.pnp += 1
                s.pnp_inliers += int(k.pnp.inliers.sum())

    def encode(self, detections: list[Detection3D]) -> list[tuple[bytes, bytes | None]]:
        """(ObjectMessage bytes, SegmentMessage bytes or None) per detection."""
        out = []
        for d in detections:
            seg = None
            if self.cfg.send_segments:
                step = max(1, int(np.ceil(len(d.points) / self.cfg.max_segment_points)))
                m = d.message
                seg = SegmentMessage(m.sensor_id, m.seq, m.stamp, m.detection, d.points[::step]).encode()
            out.append((d.message.encode(), seg))
        return out

    def static_packet(self) -> StaticPacket | None:
        """The static scene of the frame the last process() saw (runtime/edge/staticcloud.py),
        when one is due and changed or the keepalive has passed (edge.static_period_s,
        static_keepalive_s, static_change_*); None otherwise or with send_static off. Labelled
        by the segmenter where it has static classes, else by geometry."""
        if self.static_cloud is None or self._static_view is None:
            return None
        frame, dets, plane = self._static_view
        self._static_view = None
        exclude = np.zeros(frame.depth_m.shape, bool)
        for d in dets:  # every detection, of a loaded class or not: chairs and tables are no static scene
            exclude |= self._fill(d.mask)
        if frame.person_mask is not None:
            exclude |= frame.person_mask
        if plane is None:
            plane = self.floor_plane(frame, dets)
        return self.static_cloud.make(frame, exclude, plane, detector_scene_labels(self.detector, frame))

    # ------------------------------------------------------------------ stages

    def floor_plane(self, frame: Frame, dets: list[Detection2D]) -> np.ndarray | None:
        """(4,) floor plane in the camera frame: from the recording's calibration when it has
        one, else RANSAC on the depth (objects and people masked out), cached for
        floor_refresh_frames frames."""
        if frame.floor_world is not None:
            return pointcloud.transform_plane(frame.T_cam_world, frame.floor_world)
        if self._floor is not None and self._floor_age < self.cfg.floor_refresh_frames:
            self._floor_age += 1
            return self._floor
        exclude = np.zeros(frame.depth_m.shape, bool)
        for d in dets:
            exclude |= cv2.dilate(self._fill(d.mask).astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
        if frame.person_mask is not None:
            exclude |= frame.person_mask
        c = self.cfg
        plane = pointcloud.floor_from_depth(frame.depth_m, frame.K, self.rng, exclude, frame.pointcloud_table,
                                            c.floor_stride, c.floor_threshold, c.floor_iterations,
                                            c.floor_max_angle_deg)
        if plane is not None:
            self._floor, self._floor_age = plane, 0
        return plane if plane is not None else self._floor

    def _fill(self, mask: np.ndarray) -> np.ndarray:
        if not self.cfg.mask_fill:
            return mask
        contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        filled = np.zeros(mask.shape, np.uint8)
        cv2.drawContours(filled, contours, -1, 1, thickness=cv2.FILLED)
        return filled > 0

    def segment_points(self, mask: np.ndarray, frame: Frame, plane: np.ndarray | None) -> np.ndarray:
        """(N, 3) camera-frame points of one instance mask, cleaned; empty if too few."""
        return self._segment_points(mask, frame, plane)[0]

    def _segment_points(self, mask: np.ndarray, frame: Frame,
                        plane: np.ndarray | None) -> tuple[np.ndarray, cKDTree | None]:
        """segment_points and, where the largest cluster alone is the segment and the merge test
        built one, its pointcloud.kdtree (the tree _Candidate.segment_tree would build: the
        same points, the same layout), else None."""
        c = self.cfg
        box = mask_box(mask)
        if box is None:
            return np.zeros((0, 3)), None
        # Fill, erosion and back-projection run in the mask's box with a margin wider than the
        # erosion (zeros around the mask, or the image border as before): the same pixels at
        # the object's cost rather than the frame's.
        pad = c.mask_erode_px + 1
        h, w = mask.shape
        x0, y0 = max(0, int(box[0]) - pad), max(0, int(box[1]) - pad)
        x1, y1 = min(w, int(box[0] + box[2]) + pad), min(h, int(box[1] + box[3]) + pad)
        m = self._fill(mask[y0:y1, x0:x1])
        if frame.person_mask is not None:
            m &= ~frame.person_mask[y0:y1, x0:x1]
        if c.mask_erode_px > 0:
            k = 2 * c.mask_erode_px + 1
            m = cv2.erode(m.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
        pts = pointcloud.masked_points(m, frame.depth_m[y0:y1, x0:x1], frame.K, frame.pointcloud_table, (y0, x0))[2]
        if plane is not None and len(pts):
            pts = pts[pointcloud.plane_distance(plane, pts) > c.floor_margin]
        pts = pointcloud.voxel_downsample(pts, c.voxel_size)
        if len(pts) < c.min_points:  # no cluster can reach min_points: decided before the filter
            return np.zeros((0, 3)), None
        a = pointcloud.stereo_sigma_coefficient(float(frame.K[0, 0]), c.stereo_baseline_m, c.stereo_disparity_sigma_px)
        metric = pointcloud.range_compressed(pts, c.cluster_radius, a, c.cluster_noise_sigmas)
        pts, clusters = pointcloud.filtered_clusters(pts, c.outlier_k, c.outlier_std, c.cluster_radius, c.min_points,
                                                     metric)
        if not clusters:
            return np.zeros((0, 3)), None
        # The largest cluster is the object; other big clusters close to it are parts split off
        # by occlusion (a person's arm across a chair), far ones are background seen through.
        largest = pts[clusters[0]]
        if len(clusters) == 1:
            return largest, None
        keep = [clusters[0]]
        tree = pointcloud.kdtree(largest)
        for cl in clusters[1:]:
            if np.isfinite(tree.query(pts[cl], distance_upper_bound=c.cluster_merge_m)[0]).any():
                keep.append(cl)
        return (largest, tree) if len(keep) == 1 else (pts[np.concatenate(keep)], None)

    def _needs_segment(self, k: _Candidate, frame: Frame) -> bool:
        """Whether a candidate goes on to its segment: a PnP pose (eq. 2 and ICP), no keypoints
        (segment mode), or keypoints without a pose that get the segment-mode fallback
        (_unposed_fallback); the rest are decided without one."""
        return k.keypoints is None or k.pnp is not None or self._unposed_fallback(k, frame)

    def _segment(self, cand: _Candidate, frame: Frame, plane) -> _Candidate | None:
        """The candidate with its segment points and fit radius; None under min_points."""
        pts, tree = self._segment_points(cand.det.mask, frame, plane)
        if len(pts) < self.cfg.min_points:
            return None
        cand.points, cand.tree, cand.final_radius = pts, tree, self._final_radius(pts, frame)
        return cand

    def _final_radius(self, pts: np.ndarray, frame: Frame) -> float:
        """icp_max_dist_final, or icp_noise_sigmas stereo-noise sigmas at the segment's median
        depth where that is larger: at 6 m a 320x240 camera's sigma_z is near 0.19 m, so a 3 cm
        radius keeps a few of a right pose's points and its fitness falls under icp_min_fitness."""
        c = self.cfg
        a = pointcloud.stereo_sigma_coefficient(float(frame.K[0, 0]), c.stereo_baseline_m, c.stereo_disparity_sigma_px)
        z = float(np.median(pts[:, 2]))
        return max(c.icp_max_dist_final, c.icp_noise_sigmas * a * z * z)

    def _models_for(self, det: Detection2D) -> list[ObjectModel]:
        models = self.by_class.get(det.cls, [])
        named = [m for m in models if det.object_name and m.name == det.object_name]
        return named or models

    def _keypoints(self, cands: list[_Candidate], frame: Frame, plane) -> None:
        """2D keypoints and PnP poses for the candidates whose class has a source of keypoints."""
        c = self.cfg
        for cls, model in self.keypoint_models.items():
            group = [k for k in cands if k.det.cls == cls]
            if group:
                boxes = np.stack([k.det.box for k in group])
                turns = (self.turn_models[cls].predict(frame.color, boxes)[0] if cls in self.turn_models
                         else np.zeros(len(group), int))
                uv, conf = model.predict(frame.color, boxes, flip_test=c.keypoint_flip_test, turns=turns)
                for k, u, cf, t in zip(group, uv, conf, turns):
                    k.mode, k.keypoints, k.confidences, k.turn = "keypoints", u, cf, int(t)
        for k in cands:
            if k.mode == "segment" and k.det.keypoints_2d is not None and k.det.cls not in self.keypoint_models:
                kp = np.asarray(k.det.keypoints_2d, float)
                k.mode, k.keypoints, k.confidences = "gt_keypoints", kp[:, :2], (kp[:, 2] > 0).astype(float)
            if k.keypoints is None:
                continue
            ranked = pose.pnp_models(k.keypoints, k.confidences, self._models_for(k.det), frame.K, frame.dist,
                                     min_confidence=c.pnp_min_confidence, reproj_px=c.pnp_reproj_px,
                                     iterations=c.pnp_iterations)[:max(1, c.model_candidates)]
            inits = [(r, self._initial_pose(r, k, plane, frame)) for r in ranked]
            if inits:
                (k.pnp, k.T_init), k.alternatives = inits[0], inits[1:]

    def _initial_pose(self, r: pose.PnPResult, k: _Candidate, plane, frame: Frame) -> np.ndarray:
        """ICP's start from a PnP pose: made upright on the floor, with pnp_floor_fit refit to its
        keypoints there (_slide_to_segments then slides it onto the segment, which comes later)."""
        if plane is None or not self.cfg.upright or k.turn:  # a lying object does not stand on the floor
            return r.T_cam_object
        T = pose.make_upright(r.model, r.T_cam_object, plane)
        if self.cfg.pnp_floor_fit:
            T, _ = pose.fit_on_floor(r.model, T, plane, k.keypoints, r.inliers, r.labelling, frame.K, frame.dist)
        return T

    def _slide_to_segments(self, cands: list[_Candidate], plane) -> None:
        """edge.pnp_slide_m: each upright PnP start slid along the line of sight onto its segment."""
        c = self.cfg
        if c.pnp_slide_m <= 0 or plane is None or not c.upright:
            return
        for k in cands:
            if k.T_init is None or k.turn or not len(k.points):
                continue
            slid = [(r, pose.slide_to_segment(r.model, T, plane, k.segment_tree(), c.pnp_slide_m)[0])
                    for r, T in [(k.pnp, k.T_init)] + list(k.alternatives)]
            (k.pnp, k.T_init), k.alternatives = slid[0], slid[1:]

    def _associate(self, cands: list[_Candidate], frame: Frame) -> list[tuple[_Candidate, float]]:
        """Eq. 2 for candidates with a keypoint pose; segment-mode candidates pass through."""
        with_pose = [k for k in cands if k.T_init is not None]
        skeletons = [geometry.transform_points(k.T_init, k.pnp.model.keypoints) for k in with_pose]
        segments = [k.points for k in with_pose]
        allowed = np.array([[a.det.cls == b.det.cls for b in with_pose] for a in with_pose], bool)
        allowed = allowed.reshape(len(with_pose), len(with_pose))
        trees = [k.segment_tree() for k in with_pose]
        out = []
        matched = set()
        for a in association.associate(skeletons, segments, self.cfg.tau_dist, allowed, trees,
                                       self.cfg.association_keep):
            seg, skel = with_pose[a.segment], with_pose[a.skeleton]
            # The segment carries the points; the skeleton carries the pose and keypoints.
            merged = dataclasses.replace(skel, points=seg.points, index=seg.index, det=seg.det, tree=seg.tree)
            out.append((merged, a.distance))
            matched.add(a.segment)
        if self.cfg.segment_fallback_unassociated:
            # Beyond the paper, which drops them: a segment whose skeleton (and every other)
            # lies too far from it gets a pose from its points alone (a chair under a seated
            # person: the keypoints of what shows of it put PnP half a metre off). Only where
            # the class has few models: the depth fit of a far segment tells a class's models
            # apart poorly (in the rooms with five chair models, 28 of 54 such poses named
            # another chair), and a right place under a wrong name is a false object.
            limit = self.cfg.segment_fallback_max_models
            for i, k in enumerate(with_pose):
                if i in matched or (limit > 0 and len(self._models_for(k.det)) > limit):
                    continue
                # The models PnP ranked for its keypoints (model_candidates of them), and their
                # upright PnP poses as starts beside the segment's own: under occlusion the
                # skeleton can sit farther than tau_dist from what is left of the segment while
                # the pose is right (a seated person's thighs take the points around the seat
                # keypoints), and the view cost decides between it and the segment's hypotheses.
                ranked = [(k.pnp, k.T_init)] + list(k.alternatives)
                out.append((dataclasses.replace(k, mode="segment", pnp=None, T_init=None, alternatives=[],
                                                segment_models=[r.model for r, _ in ranked],
                                                segment_seeds=[(r.model, T) for r, T in ranked],
                                                segment_inliers=k.pnp.inliers), np.nan))
        for k in cands:
            # Keypoints without a PnP pose reach here only with the fallback (_needs_segment).
            if k.keypoints is None or k.pnp is None:
                k.mode = "segment"
                out.append((k, np.nan))
        return sorted(out, key=lambda x: x[0].index)

    def _unposed_fallback(self, k: _Candidate, frame: Frame) -> bool:
        """Whether a segment whose keypoints gave no PnP pose gets a segment-mode pose: always
        with segment_fallback; with segment_fallback_unassociated where its class has few
        models, as for a segment eq. 2 leaves without a skeleton, and where a person borders
        its mask (segment_fallback_person_ratio). A person sitting on a chair hides the seat
        and its front keypoints, so fewer than four of them reach pnp_min_confidence, while the
        legs and back still give a segment the depth fits. Online, most instances without a
        PnP pose are clutter the segmenter called a chair, with nobody beside them, or parts of
        a person it called a chair, with a low score (segment_fallback_unposed_min_score):
        posed from their segments both were false objects (docs/edge.md)."""
        c = self.cfg
        if c.segment_fallback:
            return True
        limit = c.segment_fallback_max_models
        if not c.segment_fallback_unassociated or (limit > 0 and len(self._models_for(k.det)) > limit):
            return False
        if k.det.score < c.segment_fallback_unposed_min_score:
            return False  # online, people's parts called chair (mean class probability 0.59-0.70)
        return c.segment_fallback_person_ratio <= 0 or person_beside(k.det.mask, frame.person_mask) >= c.segment_fallback_person_ratio

    def _cloud(self, model: ObjectModel) -> icp.ModelCloud:
        if model.name not in self._clouds:
            self._clouds[model.name] = icp.sample_model(model, self.cfg.icp_model_points, self.rng)
        return self._clouds[model.name]

    def _screen_cloud(self, model: ObjectModel) -> icp.ModelCloud:
        """Every third sample of the model cloud: segment mode's screening of its starts."""
        key = ("screen", model.name)
        if key not in self._clouds:
            full = self._cloud(model)
            self._clouds[key] = icp.ModelCloud(full.points[::3], full.normals[::3])
        return self._clouds[key]

    def _icp(self, model, cand: _Candidate, T0, T_cam_floor, figures: bool = True) -> icp.IcpResult:
        c = self.cfg
        # Far segments: the figures at the segment's own radius (_with_figures), not ICP's.
        figures = figures and cand.final_radius <= c.icp_max_dist_final
        return icp.icp(self._cloud(model), cand.points, T0, c.icp_iterations, c.icp_max_dist, c.icp_max_dist_final,
                       T_cam_floor, c.icp_visible_only, c.icp_tolerance, c.icp_max_points,
                       c.icp_coarse_stride, c.icp_relative_tolerance, segment_tree=cand.segment_tree(),
                       figures=figures, from_model=c.icp_from_model, coarse_model_stride=c.icp_coarse_model_stride)

    def _screen_icp(self, model, points: np.ndarray, T0, T_cam_floor, final: float) -> icp.IcpResult:
        """A short ICP (segment_screen_iterations) of a third of the model samples against
        `points` (a subset of a segment), its figures on the same points at the segment's
        radius `final`."""
        c, cloud = self.cfg, self._screen_cloud(model)
        r = icp.icp(cloud, points, T0, c.segment_screen_iterations, c.icp_max_dist, c.icp_max_dist_final,
                    T_cam_floor, c.icp_visible_only, c.icp_tolerance, 0, c.icp_coarse_stride,
                    c.icp_relative_tolerance, figures=False)
        return icp.evaluate(cloud, points, r.T_cam_object, final, c.icp_visible_only, r.iterations)

    def _figures(self, model: ObjectModel, cand: _Candidate, r: icp.IcpResult) -> dict:
        """The debug fit figures of a pose (icp.evaluate's where ICP ran without them)."""
        return _fit_figures(self._with_figures(model, cand, r))

    def _segment_pose(self, cand: _Candidate, plane, frame: Frame) -> tuple[ObjectModel, icp.IcpResult] | None:
        """Pose from the segment alone: footprint under the segment centroid, yaw hypotheses
        from the principal axis of the segment seen from above, ICP each, lowest cost wins."""
        if plane is None:
            return None
        T_cam_floor = pose.floor_frame(plane)
        flat = geometry.transform_points(geometry.invert_T(T_cam_floor), cand.points)[:, :2]
        centre = flat.mean(0)
        evals, evecs = np.linalg.eigh(np.cov((flat - centre).T))
        major = np.arctan2(evecs[1, -1], evecs[0, -1])
        # One-sided depth sees the near side: the object's centre lies beyond the centroid.
        away = centre / max(np.linalg.norm(centre), 1e-9)
        n = max(1, self.cfg.segment_yaw_hypotheses)
        starts = []
        for model in cand.segment_models or self._models_for(cand.det):
            ext = np.ptp(model.keypoints_canonical[:, :2], axis=0)
            start = centre + away * 0.25 * float(np.min(ext))
            starts += [(model, pose.pose_on_floor(model, T_cam_floor, yaw, start))
                       for yaw in major + 2 * np.pi * np.arange(n) / n]
        starts += cand.segment_seeds
        best = self._best_hypothesis(starts, cand, T_cam_floor, frame)
        # ICP with a yaw right can still stop a leg's width off: try the winner shifted along
        # the floor by a third of the object's footprint in four directions.
        model, r = best
        yaw, xy = pose.floor_coordinates(model, T_cam_floor, r.T_cam_object)
        step = float(np.min(np.ptp(model.keypoints_canonical[:, :2], axis=0))) / 3
        shifted = [(model, pose.pose_on_floor(model, T_cam_floor, yaw,
                                              xy + pose.yaw_rotation(yaw)[:2, :2] @ np.array([dx, dy]) * step))
                   for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))]
        found = self._best_hypothesis(shifted, cand, T_cam_floor, frame)
        return found if found[1].cost < best[1].cost else best

    def _best_hypothesis(self, starts: list[tuple[ObjectModel, np.ndarray]], cand: _Candidate, T_cam_floor,
                         frame: Frame) -> tuple[ObjectModel, icp.IcpResult]:
        """The (model, ICP result) of the lowest view cost over the starting poses. With
        segment_screen_iterations every start first gets a short ICP on a few points, and only
        the best of those is refined fully (measured in docs/edge.md: the segment-mode fallback
        runs 12 hypotheses per model, most of its time); else every start gets the full ICP."""
        c = self.cfg
        if c.segment_screen_iterations <= 0:
            best = None
            for model, T0 in starts:
                best = self._better(best, model, self._icp(model, cand, T0, T_cam_floor), frame, cand)
            return best
        pts = cand.points
        if len(pts) > c.segment_screen_points:  # the same even subset ICP's max_points takes
            pts = pts[np.linspace(0, len(pts) - 1, c.segment_screen_points).astype(int)]
        screened = None
        for model, T0 in starts:
            screened = self._better(screened, model, self._screen_icp(model, pts, T0, T_cam_floor, cand.final_radius),
                                    frame, cand)
        model, r = screened
        return self._better(None, model, self._icp(model, cand, r.T_cam_object, T_cam_floor), frame, cand)

    def _better(self, best, model, r: icp.IcpResult, frame: Frame, cand: _Candidate | None = None):
        if cand is not None:
            r = self._with_figures(model, cand, r)
        margin = self.cfg.icp_max_dist_final if cand is None else cand.final_radius
        r.cost = self._view_cost(model, r, frame, margin) + (0.0 if cand is None else
                                                             self._keypoint_cost(model, r, cand, frame))
        return (model, r) if best is None or r.cost < best[1].cost else best

    def _keypoint_cost(self, model: ObjectModel, r: icp.IcpResult, cand: _Candidate, frame: Frame) -> float:
        """Segment mode's term for the keypoints of a PnP pose eq. 2 refused: the mean distance
        (m, at the keypoint's depth, truncated at icp_max_dist) between the pose's projected
        model keypoints and the PnP inliers, the lowest over the model's symmetric labellings;
        0 without such keypoints. PnP's inliers agree with one another, while a small segment
        under an occluder fits several yaws and places about equally."""
        if cand.segment_inliers is None or not cand.segment_inliers.any():
            return 0.0
        c, inl = self.cfg, cand.segment_inliers
        uv = cand.keypoints[inl]
        best = np.inf
        for pts in pose.labellings(model):
            P = geometry.transform_points(r.T_cam_object, pts[inl])
            z = np.maximum(P[:, 2], 1e-3)
            proj = P[:, :2] / z[:, None] * [frame.K[0, 0], frame.K[1, 1]] + [frame.K[0, 2], frame.K[1, 2]]
            d = np.linalg.norm(proj - uv, axis=1) * z / frame.K[0, 0]
            best = min(best, float(np.minimum(d, c.icp_max_dist).mean()))
        return best

    def _view_cost(self, model: ObjectModel, r: icp.IcpResult, frame: Frame, margin: float) -> float:
        """Hypothesis score (lower is better): mean truncated segment-to-model distance plus
        a free-space term, the fraction of visible model points where the camera sees
        farther than the model surface by more than `margin` (the segment's fit radius,
        _final_radius: it looks through where the object would be), times icp_max_dist. Model points behind
        nearer surfaces (occluders) are not counted."""
        c = self.cfg
        P = icp.visible_points(self._cloud(model), r.T_cam_object)
        P = P[P[:, 2] > 0.05]
        uv = np.round(P[:, :2] / P[:, 2:3] * [frame.K[0, 0], frame.K[1, 1]] + [frame.K[0, 2], frame.K[1, 2]]).astype(int)
        w, h = frame.size
        inside = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < w) & (uv[:, 1] < h)
        observed = np.zeros(len(P))
        observed[inside] = frame.depth_m[uv[inside, 1], uv[inside, 0]]
        known = observed > 0
        through = known & (observed > P[:, 2] + margin)
        violation = through.sum() / max(1, known.sum())
        return r.cost_segment + c.icp_max_dist * float(violation)

    def _choose_model(self, cand: _Candidate, model: ObjectModel, r: icp.IcpResult, frame: Frame,
                      T_cam_floor) -> tuple[_Candidate, ObjectModel, icp.IcpResult]:
        """Among PnP's best model and its alternatives, the one whose ICP pose has the lowest
        view cost (_view_cost): PnP's reprojection error tells models of one class apart
        poorly on small crops (on the tuning recordings, 5 of 64 online poses were on the right
        chair under another chair's name), the depth fit of the whole surface better."""
        r = self._with_figures(model, cand, r)
        best = (self._view_cost(model, r, frame, cand.final_radius), cand, model, r)
        for pnp_r, T_init in cand.alternatives:
            alt = dataclasses.replace(cand, pnp=pnp_r, T_init=T_init, alternatives=[])
            r_alt = self._with_figures(pnp_r.model, alt, self._icp(pnp_r.model, alt, T_init, T_cam_floor, figures=False))
            cost = self._view_cost(pnp_r.model, r_alt, frame, cand.final_radius)
            if cost < best[0]:
                best = (cost, alt, pnp_r.model, r_alt)
        return best[1:]

    def _with_figures(self, model: ObjectModel, cand: _Candidate, r: icp.IcpResult) -> icp.IcpResult:
        """An ICP result with its fit figures: as it is when ICP computed them, else icp.evaluate's."""
        if np.isfinite(r.cost_segment):
            return r
        c = self.cfg
        return icp.evaluate(self._cloud(model), cand.points, r.T_cam_object, cand.final_radius,
                            c.icp_visible_only, r.iterations, cand.segment_tree())

    def _refine(self, cand: _Candidate, dist: float, frame: Frame, plane) -> Detection3D | None:
        c = self.cfg
        # A lying object (turned) gets the free ICP: the floor constraint keeps objects standing.
        T_cam_floor = (pose.floor_frame(plane) if (plane is not None and c.icp_constrain_floor and not cand.turn)
                       else None)
        if cand.mode == "segment":
            found = self._segment_pose(cand, plane, frame)
            if found is None:
                return None
            model, r = found
            confidence = min(SEGMENT_MODE_MAX_CONFIDENCE, r.fitness)
        else:
            model = cand.pnp.model
            r = self._icp(model, cand, cand.T_init, T_cam_floor, figures=False)  # fit figures: when read
            if cand.alternatives:
                cand, model, r = self._choose_model(cand, model, r, frame, T_cam_floor)
            inl = cand.pnp.inliers
            confidence = float(np.mean(cand.confidences[inl])) if cand.mode == "keypoints" else 1.0
        # Segment mode (and the model choice) has the fit figures already; keypoint modes
        # compute them only for the gate (else lazily, when read).
        figures = (self._figures(model, cand, r) if cand.mode == "segment" or np.isfinite(r.fitness)
                   or c.icp_min_fitness > 0 else None)
        if figures is not None and figures["icp_fitness"] < c.icp_min_fitness:
            self.stats.icp_dropped += 1
            # A pose that explains few of its segment's points is off (seen on the tuning
            # recordings: the two worst online poses, 27-33 cm off, had the two lowest fitness).
            return None
        T = r.T_cam_object
        if not np.isfinite(dist):  # segment mode: eq. 1 distance of the final pose's keypoints
            skel = geometry.transform_points(T, model.keypoints)
            dist = association.distance_matrix([skel], [cand.points], [cand.segment_tree()])[0, 0]
        msg = ObjectMessage(
            sensor_id=int(frame.sensor_id), seq=int(frame.seq), stamp=float(frame.stamp),
            class_id=CATEGORY_IDS[model.cls], object_id=object_id(model.name), position=T[:3, 3].copy(),
            quaternion=Rotation.from_matrix(T[:3, :3]).as_quat(), assoc_distance=float(dist),
            covariance=pointcloud.covariance(cand.points), confidence=float(np.clip(confidence, 0, 1)),
            num_points=len(cand.points), detection=cand.index & 0xFF)
        debug = {"mode": cand.mode, "object": model.name, "detection": cand.index, "turn": cand.turn,
                 "pnp_pose": None if cand.pnp is None else cand.pnp.T_cam_object,
                 "upright_pose": cand.T_init, "icp_pose": T, "keypoints_2d": cand.keypoints,
                 "keypoint_confidences": cand.confidences,
                 "pnp_reprojection_px": None if cand.pnp is None else cand.pnp.reprojection_px,
                 "floor_plane": plane}
        if figures is not None:
            debug.update(figures)
        if cand.mode != "segment":
            debug = _Debug(debug, None if figures is not None else (lambda: self._figures(model, cand, r)))
        return Detection3D(msg, cand.points, model, T, debug)
