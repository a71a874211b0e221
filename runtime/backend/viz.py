"""Rerun view of the backend's map, saved to an .rrd file (open with `rerun FILE.rrd`).

Entities: `world/floor`, `world/cameras/<id>` (Transform3D + Pinhole frustum),
`world/observations` (the merged segment points of the frame-set), and per track
`world/tracks/<track id>/` with `object` (the track's Transform3D) holding `mesh` (Mesh3D in
the mesh frame) and `submap` (Boxes3D voxels, object frame), and, in world coordinates,
`skeleton` (LineStrips3D), `ellipsoid` (Ellipsoids3D) and `trajectory` (LineStrips3D of the
past positions). `world/static_map` (Points3D, one per occupied voxel of the static map,
coloured by class, logged each time the map is written) lies under the tracks. A track that
ends is cleared. Timeline: `stamp`,
the frame-set stamp in seconds.
"""
from __future__ import annotations

import colorsys
from pathlib import Path

import numpy as np
import rerun as rr
from scipy.spatial.transform import Rotation

from runtime.backend.submap import ellipsoid, skeleton_world

TIMELINE = "stamp"
STATIC_COLOURS = {"floor": (120, 110, 100), "wall": (170, 190, 210), "ceiling": (230, 230, 200), "other": (110, 160, 110)}


def track_colour(track_id: int) -> list[int]:
    """A distinct, stable RGB colour per track id (golden-ratio hue steps)."""
    r, g, b = colorsys.hsv_to_rgb((track_id * 0.618034) % 1.0, 0.75, 0.95)
    return [int(r * 255), int(g * 255), int(b * 255)]


class RerunRecorder:
    def __init__(self, path: str | Path, cameras: dict, floor: np.ndarray | None = None,
                 ellipsoid_sigma: float = 2.0, show_mesh: bool = True, show_submap: bool = True):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream("edgemap_backend")
        self.rec.save(str(self.path))
        self.sigma, self.show_mesh, self.show_submap = ellipsoid_sigma, show_mesh, show_submap
        self.floor = floor
        self._meshes_logged: set[int] = set()
        self._trajectories: dict[int, list] = {}
        # The recordings' world frame is right-handed with z up: said once, so the viewer's
        # camera and grid start the right way up instead of guessing.
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for cam in cameras.values():
            self._log_camera(cam)
        if floor is not None:  # plane n . p + d = 0 from the calibration; else from the first track
            n = np.asarray(floor[:3], float)
            self._log_floor(-floor[3] * n / (n @ n), n)

    def _log_camera(self, cam) -> None:
        path = f"world/cameras/{cam.sensor_id}"
        T = cam.T_world_cam
        self.rec.log(path, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), static=True)
        w, h = cam.width or int(2 * cam.K[0, 2]), cam.height or int(2 * cam.K[1, 2])
        self.rec.log(path, rr.Pinhole(image_from_camera=cam.K, resolution=[w, h],
                                      camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.3), static=True)

    def _log_floor(self, centre: np.ndarray, up: np.ndarray, size: float = 6.0) -> None:
        """A flat square through `centre` with normal `up` (the floor under the objects)."""
        up = up / np.linalg.norm(up)
        a = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
        a /= np.linalg.norm(a)
        b = np.cross(up, a)
        s = size / 2
        v = np.array([centre + s * (i * a + j * b) for i, j in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
        self.rec.log("world/floor", rr.Mesh3D(vertex_positions=v, triangle_indices=[[0, 1, 2], [0, 2, 3]],
                                              albedo_factor=[0.6, 0.6, 0.6, 0.5]), static=True)
        self.floor = np.append(up, -up @ centre)

    def log_frame(self, backend, result) -> None:
        """Log one processed frame-set (runtime.backend.node.FrameResult)."""
        self.rec.set_time(TIMELINE, duration=float(result.stamp))
        pts = [o.points for o in result.observations if o.points is not None and len(o.points)]
        self.rec.log("world/observations", rr.Points3D(np.concatenate(pts) if pts else np.zeros((0, 3)),
                                                       radii=0.005, colors=[200, 200, 200]))
        live = set()
        for t, T in result.tracks:
            model = backend.models[t.object_id]
            live.add(t.track_id)
            if self.floor is None:
                self._log_floor(T[:3, 3], T[:3, :3] @ model.up)
            self._log_track(t, T, model, backend.submaps.get(t.track_id))
        for tid in list(self._trajectories):
            if tid not in live:
                self.rec.log(f"world/tracks/{tid}", rr.Clear(recursive=True))
                self._trajectories.pop(tid)
                self._meshes_logged.discard(tid)

    def _log_track(self, t, T, model, submap) -> None:
        base = f"world/tracks/{t.track_id}"
        colour = track_colour(t.track_id)
        self.rec.log(f"{base}/object", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        if self.show_mesh and t.track_id not in self._meshes_logged:
            self.rec.log(f"{base}/object/mesh", rr.Mesh3D(vertex_positions=np.asarray(model.mesh.vertices),
                                                   triangle_indices=np.asarray(model.mesh.faces),
                                                   albedo_factor=[c / 255 for c in colour] + [0.6]))
            self._meshes_logged.add(t.track_id)
        if self.show_submap and submap is not None:
            occ = submap.occupied()
            self.rec.log(f"{base}/object/submap", rr.Boxes3D(centers=occ, half_sizes=np.full((len(occ), 3), submap.voxel_size / 2),
                                                      colors=colour))
        kp, edges = skeleton_world(model, T)
        strips = [[kp[a], kp[b]] for a, b in edges]
        self.rec.log(f"{base}/skeleton", rr.LineStrips3D(strips, colors=colour, radii=0.01))
        half, axes = ellipsoid(t.covariance, self.sigma)
        centre = T[:3, 3] if not len(kp) else kp.mean(0)
        self.rec.log(f"{base}/ellipsoid", rr.Ellipsoids3D(
            centers=[centre], half_sizes=[half], quaternions=Rotation.from_matrix(axes).as_quat()[None],  # (1, 4) xyzw
            colors=[colour]))
        traj = self._trajectories.setdefault(t.track_id, [])
        traj.append(T[:3, 3].copy())
        self.rec.log(f"{base}/trajectory", rr.LineStrips3D([np.array(traj)], colors=colour, radii=0.005))

    def log_static_map(self, centres: np.ndarray, labels: np.ndarray, voxel_size: float) -> None:
        """The static map's voxels, coloured by class (STATIC_COLOURS)."""
        from runtime.transport import STATIC_LABELS

        palette = np.array([STATIC_COLOURS.get(n, (150, 150, 150)) for n in STATIC_LABELS], np.uint8)
        self.rec.log("world/static_map", rr.Points3D(centres, colors=palette[labels], radii=voxel_size / 2))

    def close(self) -> None:
        self.rec.flush(blocking=True)
        self.rec.disconnect()
