"""Frame sources for the edge node: a BEHAVE recording's camera, or a RealSense camera.

A Frame is what one sensor sees at one instant: colour, depth aligned to colour, the
camera's calibration and, from recordings, the ground truth the recording carries.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from edgemap import behave, geometry
from edgemap.fileio import FieldError
from edgemap.objects import ObjectModel

log = logging.getLogger(__name__)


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
        """The camera's frames; one whose colour or depth image is missing or unreadable is
        skipped (logged with its file, counted in `skipped`) and the recording goes on: the
        backend fuses that frame-set from the other cameras."""
        self.skipped: list[str] = []
        for i, fp in enumerate(self.sequence.frames[: len(self)]):
            try:
                frame = self.read(i, fp)
            except behave.BehaveError as e:
                self.skipped.append(str(e))
                log.warning("camera %d, frame %s skipped: %s", self.camera.sensor_id, fp.name, e)
                continue
            yield frame

    def read(self, index: int, fp: behave.FramePaths) -> Frame:
        cam, k = self.camera, self.camera.sensor_id
        for path in (fp.color[k], fp.depth[k]):
            if not path.is_file():
                raise behave.BehaveError(path, "-", "image missing")
        depth, color = behave.load_depth(fp.depth[k]), behave.load_color(fp.color[k])
        for path, img in ((fp.depth[k], depth), (fp.color[k], color)):
            if img.shape[:2] != (cam.height, cam.width):
                raise behave.BehaveError(path, "-", f"image is {img.shape[1]}x{img.shape[0]}, the calibration says "
                                                    f"{cam.width}x{cam.height}")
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


class RealSenseError(FieldError):
    """A fault in a RealSense calibration file, recording or camera; names the file and field."""


def load_realsense_calibration(path: str | Path) -> tuple[int, np.ndarray]:
    """(sensor_id, T_world_cam (4, 4)) from a YAML or JSON file (JSON is YAML).

    sensor_id: an integer 0-65535 (the u16 of the object messages); T_world_cam: 16 numbers,
    row-major or as 4 rows, the colour camera -> world rigid transform."""
    import yaml

    path = Path(path)
    try:
        calib = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise RealSenseError(path, "-", "calibration file not found") from None
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise RealSenseError(path, "-", f"cannot read the calibration ({e})") from None
    if not isinstance(calib, dict):
        raise RealSenseError(path, "-", "top level must be a mapping with sensor_id and T_world_cam")
    sid = calib.get("sensor_id")
    if isinstance(sid, bool) or not isinstance(sid, int) or not 0 <= sid <= 0xFFFF:
        raise RealSenseError(path, "sensor_id", f"missing or not an integer 0-65535 (got {sid!r})")
    try:
        T = behave._vec(path, "T_world_cam", calib.get("T_world_cam"), 16).reshape(4, 4)
    except behave.BehaveError as e:
        raise RealSenseError(path, e.field, e.problem) from None
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6) or not np.allclose(R @ R.T, np.eye(3), atol=1e-4) \
            or np.linalg.det(R) < 0:
        raise RealSenseError(path, "T_world_cam", "not a rigid transform (rotation must be orthonormal with "
                                                  "det +1, last row 0 0 0 1)")
    return sid, T


def _K_dist(intr, rs, where: str) -> tuple[np.ndarray, np.ndarray]:
    """(K (3, 3), dist (5,)) from rs.intrinsics.

    RealSense colour streams report Brown-Conrady, modified or "inverse" Brown-Conrady with
    the coefficients in OpenCV's order (k1 k2 p1 p2 k3); the RealSense ROS driver hands the
    same numbers on as plumb_bob, and so do we. Fisheye models have no OpenCV pinhole form."""
    K = np.array([[intr.fx, 0.0, intr.ppx], [0.0, intr.fy, intr.ppy], [0.0, 0.0, 1.0]])
    coeffs = np.asarray(intr.coeffs, float)
    pinhole = (rs.distortion.none, rs.distortion.brown_conrady, rs.distortion.modified_brown_conrady,
               rs.distortion.inverse_brown_conrady)
    if intr.model not in pinhole and np.any(coeffs != 0):
        raise RealSenseError(where, "color intrinsics", f"distortion model {intr.model} is not supported "
                                                        "(needs a Brown-Conrady or undistorted colour stream)")
    return K, (coeffs[:5] if intr.model != rs.distortion.none else np.zeros(5))


def _same_geometry(depth_profile, color_profile) -> bool:
    """True when depth is already in the colour camera's pixels (same intrinsics, identity extrinsics).

    rs.align maps every depth pixel's footprint into colour pixels; for identical geometry
    that mapping rounds some footprints to nothing and leaves whole rows and columns of
    holes (measured with pyrealsense2 2.59), so such depth is taken as it is."""
    di = depth_profile.as_video_stream_profile().intrinsics
    ci = color_profile.as_video_stream_profile().intrinsics
    same_k = (di.width, di.height, di.model) == (ci.width, ci.height, ci.model) and np.allclose(
        [di.fx, di.fy, di.ppx, di.ppy, *di.coeffs], [ci.fx, ci.fy, ci.ppx, ci.ppy, *ci.coeffs], atol=1e-6)
    ext = depth_profile.get_extrinsics_to(color_profile)
    return bool(same_k and np.allclose(ext.rotation, np.eye(3).ravel(), atol=1e-7)
                and np.allclose(ext.translation, 0.0, atol=1e-7))


def _rgb(color_frame, rs, where: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB copy of a colour frame (rgb8, bgr8, rgba8, bgra8 or yuyv)."""
    fmt = color_frame.profile.format()
    data = np.asanyarray(color_frame.get_data())
    if fmt == rs.format.rgb8:
        return data.copy()
    if fmt in (rs.format.bgr8, rs.format.bgra8):
        return np.ascontiguousarray(data[..., 2::-1])
    if fmt == rs.format.rgba8:
        return np.ascontiguousarray(data[..., :3])
    if fmt == rs.format.yuyv:
        return cv2.cvtColor(data.reshape(color_frame.get_height(), color_frame.get_width(), 2),
                            cv2.COLOR_YUV2RGB_YUYV)
    raise RealSenseError(where, "color format", f"{fmt} is not one of rgb8, bgr8, rgba8, bgra8, yuyv")


class RealSenseSource:
    """Live Intel RealSense frames, or a recording (.db3 / .bag), depth aligned to colour.

    calibration: a YAML or JSON file with `sensor_id` and `T_world_cam` (16 numbers, row-major;
    see load_realsense_calibration); intrinsics, distortion and depth units come from the
    device or the recording. width, height, fps: the live streams (a recording has its own).
    Recordings play as fast as the consumer reads, every frame, once; stamps are the frames'
    own timestamps in seconds (global time on live D400 cameras, so sensors share a clock).
    timeout_s: how long to wait for a frame before a live camera counts as failed.
    """

    def __init__(self, calibration: str | Path, recording: str | Path | None = None,
                 width: int = 640, height: int = 480, fps: int = 30, max_frames: int | None = None,
                 timeout_s: float = 5.0):
        try:
            import pyrealsense2 as rs
        except ImportError as e:
            raise RuntimeError("RealSenseSource needs pyrealsense2 (pip install pyrealsense2; on Debian also "
                               f"apt-get install libusb-1.0-0): {e}") from None
        self.rs = rs
        self.calibration = Path(calibration)
        self.sensor_id, self.T_world_cam = load_realsense_calibration(self.calibration)
        if recording is not None and not Path(recording).is_file():
            raise RealSenseError(recording, "recording", "file not found")
        self.recording = None if recording is None else Path(recording)
        self.size, self.fps, self.max_frames, self.timeout_s = (width, height), fps, max_frames, timeout_s

    @property
    def _where(self) -> str:
        return str(self.recording) if self.recording is not None else "RealSense camera"

    def _start(self):
        """Start the pipeline: (pipeline, profile, playback device or None)."""
        rs = self.rs
        pipeline, config = rs.pipeline(rs.context()), rs.config()
        if self.recording is not None:
            config.enable_device_from_file(str(self.recording), repeat_playback=False)
            config.enable_stream(rs.stream.depth)
            config.enable_stream(rs.stream.color)
        else:
            config.enable_stream(rs.stream.depth, *self.size, rs.format.z16, self.fps)
            config.enable_stream(rs.stream.color, *self.size, rs.format.rgb8, self.fps)
        try:
            resolved = config.resolve(pipeline)
            playback = resolved.get_device().as_playback() if self.recording is not None else None
            if playback is not None:
                # Set on the resolved device, which pipeline.start() uses. Not in real time, the
                # reader hands each frame on and waits until the pipeline has taken it; the
                # pipeline holds one frameset, so the reader goes at the consumer's pace and
                # drops nothing however slow the consumer is.
                playback.set_real_time(False)
                # Paused until both sensors have started: pipeline.start() starts the depth and
                # the colour sensor one after the other, librealsense starts reading the file as
                # soon as the first one has started, and drops the frames of a sensor that has
                # not started yet (its debug log: "stream 1 is not longer active, frame
                # dropped!"). On a busy machine that lost a recording's first frames, up to all
                # but the last one.
                playback.pause()
            profile = pipeline.start(config)
        except RuntimeError as e:
            field = "recording" if self.recording is not None else "device"
            raise RealSenseError(self._where, field, f"cannot start depth + color streams ({e})") from None
        if playback is not None:
            playback = profile.get_device().as_playback()
            # From the file's start. resume() returns once the reader thread has run it, after
            # the sensors' start actions queued before it: the status reads "playing" from
            # here until the reader has handed on the file's last frame (_framesets).
            playback.resume()
        return pipeline, profile, playback

    def _framesets(self, pipeline, playback) -> Iterator:
        """Framesets with a new depth and a new colour frame each, until a recording ends.

        The pipeline hands out a frameset whenever either stream has a new frame, repeating
        the other stream's last one; a sensor frame is a (depth, colour) pair of new frames.
        A recording has ended when its reader has stopped and the pipeline holds no frameset:
        the reader stops at the end of the file only after the pipeline has taken the last
        frame (not in real time, _start), and it holds at most one frameset. A recording is
        waited on as long as it plays, however long the machine keeps the reader from running;
        timeout_s is for live cameras."""
        rs = self.rs
        last, waited = (None, None), 0.0
        while True:
            ok, frames = pipeline.try_wait_for_frames(250)
            if not ok:
                if playback is None:
                    waited += 0.25
                    if waited >= self.timeout_s:
                        raise RealSenseError(self._where, "frames", f"no frame for {self.timeout_s:g} s")
                    continue
                if playback.current_status() != rs.playback_status.stopped:
                    continue
                frames = pipeline.poll_for_frames()  # taken between the wait and the stop
                if not frames:
                    return
            waited = 0.0
            d, c = frames.get_depth_frame(), frames.get_color_frame()
            if not d or not c:
                continue
            key = (d.get_frame_number(), c.get_frame_number())
            if key[0] == last[0] or key[1] == last[1]:
                continue
            last = key
            yield frames

    def __iter__(self) -> Iterator[Frame]:
        """Each iteration starts the camera, or plays the recording from its start."""
        rs = self.rs
        pipeline, profile, playback = self._start()
        try:  # the pipeline stops when the caller stops early too
            depth_p, color_p = profile.get_stream(rs.stream.depth), profile.get_stream(rs.stream.color)
            align = None if _same_geometry(depth_p, color_p) else rs.align(rs.stream.color)
            K, dist = _K_dist(color_p.as_video_stream_profile().intrinsics, rs, self._where)
            for n, frames in enumerate(self._framesets(pipeline, playback)):
                if self.max_frames is not None and n >= self.max_frames:
                    return
                yield self._frame(frames if align is None else align.process(frames), K, dist, n)
        finally:
            pipeline.stop()

    def _frame(self, frames, K: np.ndarray, dist: np.ndarray, n: int) -> Frame:
        c, d = frames.get_color_frame(), frames.get_depth_frame()
        units = d.get_units()  # metres per z16 step: from the device or the recording
        if not units > 0:
            raise RealSenseError(self._where, "depth_units", f"depth units {units} are not positive")
        depth = np.asanyarray(d.get_data()).astype(np.float32) * np.float32(units)
        return Frame(self.sensor_id, c.get_timestamp() / 1000.0, _rgb(c, self.rs, self._where), depth, K.copy(),
                     dist.copy(), self.T_world_cam.copy(), n)
