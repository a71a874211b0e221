"""Frame sources for the edge node: a BEHAVE recording's camera, or a RealSense camera.

A Frame is what one sensor sees at one instant: colour, depth aligned to colour, the
camera's calibration and, from recordings, the ground truth the recording carries.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from runtime import behave, geometry
from runtime.objects import ObjectModel


@dataclass
class GtObject:
    """Ground truth of one object in a frame (from fit pickles or objects_gt.json)."""

    name: str
    cls: str
    T_world_object: np.ndarray  # (4, 4) mesh -> world
    instance_id: int = 1
    keypoints_2d: np.ndarray | None = None  # (K, 3) u, v, COCO visibility, this camera


@dataclass
class Frame:
    sensor_id: int
    stamp: float
    color: np.ndarray  # (H, W, 3) uint8 RGB
    depth_m: np.ndarray  # (H, W) float32 metres, 0 = missing
    K: np.ndarray  # (3, 3)
    dist: np.ndarray  # (D,) OpenCV distortion
    T_world_cam: np.ndarray  # (4, 4)
    seq: int = 0
    name: str = ""
    pointcloud_table: np.ndarray | None = None  # (H, W, 2) ray table (BEHAVE)
    floor_world: np.ndarray | None = None  # (4,) plane n . p + d = 0 in world, n up
    object_mask: np.ndarray | None = None  # (H, W) bool, full silhouette of the sequence's object
    object_name: str | None = None  # the object that object_mask shows
    instance_mask: np.ndarray | None = None  # (H, W) uint16 ids, see gt_objects[].instance_id
    person_mask: np.ndarray | None = None  # (H, W) bool
    gt_objects: list[GtObject] = field(default_factory=list)

    @property
    def T_cam_world(self) -> np.ndarray:
        return geometry.invert_T(self.T_world_cam)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return self.depth_m.shape[1], self.depth_m.shape[0]


def project_points(K: np.ndarray, dist: np.ndarray, T_cam_obj: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 3) object points -> (N, 2) pixels with OpenCV's distortion model."""
    rvec, _ = cv2.Rodrigues(T_cam_obj[:3, :3])
    uv, _ = cv2.projectPoints(np.asarray(points, np.float64).reshape(-1, 1, 3), rvec, T_cam_obj[:3, 3],
                              K, np.asarray(dist, np.float64) if len(dist) else None)
    return uv.reshape(-1, 2)


def gt_keypoints_2d(model: ObjectModel, T_cam_obj: np.ndarray, K, dist, size) -> np.ndarray:
    """(K, 3) [u, v, v_flag] projections of the model keypoints; v = 2 inside the image, else 0.

    Occlusion is unknown here, so visible points get 2 (what a recording without keypoint
    files can offer)."""
    uv = project_points(K, dist, T_cam_obj, model.keypoints)
    z = geometry.transform_points(T_cam_obj, model.keypoints)[:, 2]
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < size[0]) & (uv[:, 1] < size[1])
    out = np.zeros((len(uv), 3))
    out[inside, :2] = uv[inside]
    out[inside, 2] = 2
    return out


class BehaveSource:
    """The frames of one camera of a BEHAVE sequence, in time order.

    objects: the object models of the recording; with them, ground-truth 2D keypoints are
    projected from the fit pickles when the recording has no objects_gt.json.
    """

    def __init__(self, seq_dir: str | Path, camera: int, objects: list[ObjectModel] = (),
                 max_frames: int | None = None):
        self.sequence = behave.load_sequence(seq_dir)
        if camera not in self.sequence.cameras:
            raise behave.BehaveError(self.sequence.folder / "info.json", "kinects",
                                     f"camera {camera} is not in {sorted(self.sequence.cameras)}")
        self.camera = self.sequence.cameras[camera]
        self.objects = {m.name: m for m in objects}
        self.max_frames = max_frames
        self._centre = behave.template_centre(self.sequence.root, self.sequence.object_name)

    def __len__(self) -> int:
        n = len(self.sequence.frames)
        return n if self.max_frames is None else min(n, self.max_frames)

    def __iter__(self) -> Iterator[Frame]:
        for i, fp in enumerate(self.sequence.frames[: len(self)]):
            yield self.read(i, fp)

    def read(self, index: int, fp: behave.FramePaths) -> Frame:
        cam, k = self.camera, self.camera.camera_id
        depth = behave.load_depth(fp.depth[k]) if fp.depth[k].is_file() else np.zeros((cam.height, cam.width), np.float32)
        color = behave.load_color(fp.color[k]) if fp.color[k].is_file() else np.zeros((cam.height, cam.width, 3), np.uint8)
        frame = Frame(k, fp.stamp, color, depth, cam.K, cam.dist, cam.T_world_cam, index, fp.name,
                      cam.pointcloud_table, self.sequence.floor_world,
                      behave.load_mask(fp.object_mask[k]), self.sequence.object_name,
                      behave.load_instance_mask(fp.instance_mask[k]), behave.load_mask(fp.person_mask[k]))
        frame.gt_objects = self._gt(fp, frame)
        return frame

    def _gt(self, fp: behave.FramePaths, frame: Frame) -> list[GtObject]:
        out = []
        if fp.objects_gt is not None:
            for o in behave.load_objects_gt(fp.objects_gt)["objects"]:
                kp = o["keypoints_2d"].get(frame.sensor_id)
                out.append(GtObject(o["name"], o["class"], o["T_world_object"], o["instance_id"], kp))
        elif fp.fit is not None:
            name = self.sequence.object_name
            model = self.objects.get(name)
            centre = self._centre
            if centre is None and model is not None:
                centre = np.asarray(model.mesh.vertices, float).mean(0)
            if centre is None:
                return out
            T = behave.fit_to_T_world_mesh(*behave.load_fit_pkl(fp.fit), centre)
            cls = model.cls if model else behave.CATEGORY_OF_OBJECT.get(name, name)
            out.append(GtObject(name, cls, T))
        for g in out:
            model = self.objects.get(g.name)
            if g.keypoints_2d is None and model is not None:
                g.keypoints_2d = gt_keypoints_2d(model, frame.T_cam_world @ g.T_world_object, frame.K,
                                                 frame.dist, frame.size)
        return out


class RealSenseSource:
    """Live Intel RealSense frames, or a recording (.bag / .db3), depth aligned to colour.

    calibration: a YAML or JSON file with `sensor_id` and `T_world_cam` (16 numbers, row-major);
    intrinsics come from the device or recording itself.
    """

    def __init__(self, calibration: str | Path, recording: str | Path | None = None,
                 width: int = 640, height: int = 480, fps: int = 30, max_frames: int | None = None):
        try:
            import pyrealsense2 as rs
        except ImportError as e:
            raise RuntimeError("RealSenseSource needs pyrealsense2 (pip install pyrealsense2; on Debian also "
                               f"apt-get install libusb-1.0-0): {e}") from None
        import yaml

        self.rs = rs
        path = Path(calibration)
        try:
            calib = yaml.safe_load(path.read_text())
        except (OSError, yaml.YAMLError) as e:
            raise behave.BehaveError(path, "-", f"cannot read the calibration ({e})") from None
        if not isinstance(calib, dict):
            raise behave.BehaveError(path, "-", "top level must be a mapping")
        self.sensor_id = int(calib.get("sensor_id", 0))
        self.T_world_cam = behave._vec(path, "T_world_cam", calib.get("T_world_cam"), 16).reshape(4, 4)
        self.recording, self.size, self.fps, self.max_frames = recording, (width, height), fps, max_frames

    def __iter__(self) -> Iterator[Frame]:
        rs = self.rs
        pipeline, config = rs.pipeline(), rs.config()
        if self.recording is not None:
            config.enable_device_from_file(str(self.recording), repeat_playback=False)
        else:
            config.enable_stream(rs.stream.depth, *self.size, rs.format.z16, self.fps)
            config.enable_stream(rs.stream.color, *self.size, rs.format.rgb8, self.fps)
        profile = pipeline.start(config)
        if self.recording is not None:
            profile.get_device().as_playback().set_real_time(False)
        scale = profile.get_device().first_depth_sensor().get_depth_scale()
        align = rs.align(rs.stream.color)
        try:
            n = 0
            while self.max_frames is None or n < self.max_frames:
                ok, frames = pipeline.try_wait_for_frames(5000)
                if not ok:
                    break
                frames = align.process(frames)
                c, d = frames.get_color_frame(), frames.get_depth_frame()
                if not c or not d:
                    continue
                intr = c.profile.as_video_stream_profile().intrinsics
                K = np.array([[intr.fx, 0, intr.ppx], [0, intr.fy, intr.ppy], [0, 0, 1]])
                color = np.asanyarray(c.get_data()).copy()
                if c.profile.format() == rs.format.bgr8:
                    color = color[..., ::-1].copy()
                depth = np.asanyarray(d.get_data()).astype(np.float32) * scale
                yield Frame(self.sensor_id, c.get_timestamp() / 1000.0, color, depth, K,
                            np.asarray(intr.coeffs, float), self.T_world_cam, n)
                n += 1
        finally:
            pipeline.stop()
