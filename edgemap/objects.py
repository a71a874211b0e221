"""Object model folders (docs/formats/objects.md): load, validate, canonical frame, symmetry.

An object folder holds a mesh and an `object.json`. The mesh may be in any frame (scans,
dataset templates); `up` and the keypoints, given in the mesh's own coordinates, define the
canonical frame (origin at the footprint centre on the floor, +z up, +x forward).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from edgemap import geometry
from edgemap.fileio import FieldError, atomic_write_text, json_numbers
from edgemap.schema import CLASSES, SYMMETRIES, class_schema, symmetry_order

SURFACE_TOLERANCE_M = 0.01
# Plausible overall sizes of chairs and tables, in metres: catches millimetre or inch meshes.
SIZE_RANGE_M = (0.2, 4.0)


class ObjectModelError(FieldError):
    """A fault in an object folder; the message names the file and the field."""


@dataclass
class ObjectModel:
    """An object model as the runtime and trainer see it. Coordinates are the mesh's own."""

    folder: Path
    name: str
    cls: str
    mesh_file: str
    up: np.ndarray  # (3,) unit vector, mesh frame
    keypoints: np.ndarray  # (K, 3) metres, mesh frame, spec order
    symmetry: str = "none"
    source: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def json_path(self) -> Path:
        return self.folder / "object.json"

    @property
    def mesh_path(self) -> Path:
        return self.folder / self.mesh_file

    @cached_property
    def mesh(self):
        """The mesh as one trimesh.Trimesh (scenes are concatenated)."""
        import trimesh

        try:
            loaded = trimesh.load(self.mesh_path, force="mesh", process=False)
        except (ValueError, OSError, KeyError) as e:
            raise ObjectModelError(self.json_path, "mesh", f"{self.mesh_path} cannot be loaded ({e})") from None
        if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
            raise ObjectModelError(self.json_path, "mesh", f"{self.mesh_path} holds no triangles")
        return loaded

    @cached_property
    def T_mesh_canonical(self) -> np.ndarray:
        """(4, 4) transform from the canonical object frame to mesh coordinates."""
        return np.linalg.inv(self.T_canonical_mesh)

    @cached_property
    def T_canonical_mesh(self) -> np.ndarray:
        """(4, 4) transform from mesh coordinates to the canonical frame of the spec."""
        z = self.up / np.linalg.norm(self.up)
        fwd = self.forward_mesh()
        x = fwd - z * (fwd @ z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])  # rows: canonical axes expressed in mesh coordinates
        v = self.mesh.vertices @ R.T
        lo, hi = v.min(0), v.max(0)
        origin_c = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
        return geometry.make_T(R, -origin_c)

    def forward_mesh(self) -> np.ndarray:
        """Object forward (+x) direction in mesh coordinates, from the keypoints."""
        kp = self.keypoints
        front = kp[[0, 1]].mean(0)
        back = kp[[2, 3]].mean(0)
        return front - back

    @cached_property
    def keypoints_canonical(self) -> np.ndarray:
        return geometry.transform_points(self.T_canonical_mesh, self.keypoints)

    @cached_property
    def symmetry_axis(self) -> tuple[np.ndarray, np.ndarray]:
        """(point, direction) in mesh coordinates: `up` through the top keypoints' centroid."""
        top = self.keypoints[:4].mean(0)
        return top, self.up / np.linalg.norm(self.up)

    def symmetry_transforms(self) -> list[np.ndarray]:
        """The (4, 4) mesh-frame transforms S with T @ S equivalent to T, identity first."""
        n = symmetry_order(self.symmetry)
        point, axis = self.symmetry_axis
        return [geometry.rotation_about_axis(axis, 2 * np.pi * k / n, point) for k in range(n)]

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        """(N,) distance of (N, 3) mesh-frame points to the mesh surface, exact.

        Brute force over all triangles with trimesh.triangles.closest_point: object meshes are
        small, and it avoids trimesh's rtree index (libspatialindex), which is one more native
        library on a Jetson and was seen to crash in a process that had run Blender.
        """
        import trimesh

        tris = self.mesh.triangles
        best = np.full(len(points), np.inf)
        for p_i, p in enumerate(np.asarray(points, float)):
            closest = trimesh.triangles.closest_point(tris, np.repeat(p[None], len(tris), 0))
            best[p_i] = np.sqrt(((closest - p) ** 2).sum(1)).min()
        return best

    def sample_surface(self, count: int, rng: np.random.Generator) -> np.ndarray:
        """(count, 3) points on the mesh surface, drawn with the given generator."""
        import trimesh

        points, _ = trimesh.sample.sample_surface(self.mesh, count, seed=rng)
        return np.asarray(points)

    def to_json(self) -> dict:
        out = dict(self.extra)
        out.update(
            name=self.name,
            **{"class": self.cls},
            mesh=self.mesh_file,
            up=[float(c) for c in self.up],
            keypoints=[[round(float(c), 6) for c in p] for p in self.keypoints],
            symmetry=self.symmetry,
            source=self.source,
        )
        return out


def load_object(folder: str | Path, check_mesh: bool = True) -> ObjectModel:
    """Load and validate an object folder; raises ObjectModelError naming file and field."""
    folder = Path(folder)
    path = folder / "object.json"
    if not path.is_file():
        raise ObjectModelError(path, "-", "no object.json in the object folder")
    try:
        data = json.loads(path.read_bytes())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ObjectModelError(path, "-", f"not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise ObjectModelError(path, "-", "top level must be a JSON object")
    model = _parse(path, data)
    if check_mesh:
        validate_geometry(model)
    return model


def _require(path, data, key, kind):
    if key not in data:
        raise ObjectModelError(path, key, "missing")
    if not isinstance(data[key], kind):
        raise ObjectModelError(path, key, f"must be {getattr(kind, '__name__', kind)}, got {type(data[key]).__name__}")
    return data[key]


def _vector(path, key, value, shape) -> np.ndarray:
    if not json_numbers(value):
        raise ObjectModelError(path, key, "must hold only JSON numbers (not strings or booleans)")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ObjectModelError(path, key, "must hold only numbers") from None
    if arr.shape != shape:
        raise ObjectModelError(path, key, f"must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ObjectModelError(path, key, "holds a non-finite number")
    return arr


def _parse(path: Path, data: dict) -> ObjectModel:
    name = _require(path, data, "name", str)
    cls = _require(path, data, "class", str)
    if cls not in CLASSES:
        raise ObjectModelError(path, "class", f"{cls!r} is not one of {CLASSES}")
    mesh_file = _require(path, data, "mesh", str)
    if not (path.parent / mesh_file).is_file():
        raise ObjectModelError(path, "mesh", f"file {mesh_file!r} not found in {path.parent}")
    up = _vector(path, "up", _require(path, data, "up", list), (3,))
    if abs(np.linalg.norm(up) - 1.0) > 1e-3:
        raise ObjectModelError(path, "up", f"must be a unit vector, has length {np.linalg.norm(up):.4f}")
    k = class_schema(cls).num_keypoints
    kps = _require(path, data, "keypoints", list)
    if len(kps) != k:
        raise ObjectModelError(path, "keypoints", f"class {cls} needs {k} keypoints, got {len(kps)}")
    kps = _vector(path, "keypoints", kps, (k, 3))
    symmetry = data.get("symmetry", "none")
    if symmetry not in SYMMETRIES:
        raise ObjectModelError(path, "symmetry", f"{symmetry!r} is not one of {SYMMETRIES}")
    if cls == "chair" and symmetry != "none":
        raise ObjectModelError(path, "symmetry", f"a chair has no rotational symmetry, got {symmetry!r}")
    source = data.get("source", "")
    known = {"name", "class", "mesh", "up", "keypoints", "symmetry", "source"}
    extra = {key: v for key, v in data.items() if key not in known}
    return ObjectModel(path.parent, name, cls, mesh_file, up, kps, symmetry, str(source), extra)


def validate_geometry(model: ObjectModel) -> None:
    """Check units, keypoint order and that keypoints lie on the mesh surface."""
    path = model.json_path
    extent = np.ptp(model.mesh.vertices, axis=0).max()
    if not SIZE_RANGE_M[0] <= extent <= SIZE_RANGE_M[1]:
        raise ObjectModelError(
            path, "mesh", f"largest extent {extent:.3f} is not a chair or table in metres "
            f"({SIZE_RANGE_M[0]}-{SIZE_RANGE_M[1]} m); wrong units?")
    if np.linalg.norm(model.forward_mesh() - model.up * (model.forward_mesh() @ model.up)) < 1e-3:
        raise ObjectModelError(path, "keypoints", "front and back keypoints coincide seen from above")
    kc = model.keypoints_canonical
    # Quadrant order: front-left (+x,+y), front-right (+x,-y), back-right, back-left.
    signs = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]])
    centre = kc[:4, :2].mean(0)
    groups = [(0, 4)] if model.cls == "chair" else [(0, 4), (4, 8)]
    names = class_schema(model.cls).keypoints
    for start, stop in groups:
        rel = kc[start:stop, :2] - centre
        for i, (sx, sy) in enumerate(signs):
            if np.sign(rel[i, 0]) != sx or np.sign(rel[i, 1]) != sy:
                raise ObjectModelError(
                    path, "keypoints", f"keypoint {start + i} ({names[start + i]}) is not in its "
                    f"quadrant (canonical x={rel[i, 0]:+.3f}, y={rel[i, 1]:+.3f}); order must be "
                    "front-left, front-right, back-right, back-left with 'up' as given")
    if model.cls == "chair":
        rel = kc[4:6, 1] - centre[1]
        if not (rel[0] > 0 > rel[1]):
            raise ObjectModelError(path, "keypoints", "back_top_left must be at +y (left), back_top_right at -y")
        if kc[4:6, 2].min() <= kc[:4, 2].max():
            raise ObjectModelError(path, "keypoints", "backrest top keypoints must lie above the seat")
    if model.cls == "table":
        _check_table(path, model.symmetry, kc)
    dist = model.surface_distance(model.keypoints)
    worst = int(np.argmax(dist))
    if dist[worst] > SURFACE_TOLERANCE_M:
        raise ObjectModelError(
            path, "keypoints", f"keypoint {worst} ({names[worst]}) is {dist[worst] * 100:.1f} cm "
            f"from the mesh surface (tolerance {SURFACE_TOLERANCE_M * 100:.0f} cm)")


def _check_table(path: Path, symmetry: str, kc: np.ndarray) -> None:
    """Table rules of the spec: feet on the floor under the top, +x along the longer side."""
    worst = 4 + int(np.argmax(np.abs(kc[4:8, 2])))
    if abs(kc[worst, 2]) > SURFACE_TOLERANCE_M:
        raise ObjectModelError(path, "keypoints", f"leg keypoint {worst} must be the floor end of its leg "
                               f"(it is {kc[worst, 2]:.3f} m above the floor)")
    if kc[:4, 2].min() <= kc[4:8, 2].max():
        raise ObjectModelError(path, "keypoints", "top keypoints 0-3 must lie above the leg keypoints 4-7")
    length = np.linalg.norm(kc[0] - kc[3])  # front-left to back-left: along x
    width = np.linalg.norm(kc[0] - kc[1])  # front-left to front-right: along y
    if length < width - SURFACE_TOLERANCE_M:
        raise ObjectModelError(path, "keypoints", f"+x must run along the longer side of the top "
                               f"(x side {length:.3f} m, y side {width:.3f} m)")
    if symmetry == "yaw4" and abs(length - width) > 0.02:
        raise ObjectModelError(path, "symmetry", f"yaw4 needs a square top, sides are {length:.3f} and {width:.3f} m")


def write_object_json(model: ObjectModel, folder: str | Path | None = None) -> Path:
    """Write object.json atomically into `folder` (default: the model's folder)."""
    folder = Path(folder or model.folder)
    return atomic_write_text(folder / "object.json", json.dumps(model.to_json(), indent=1) + "\n")


def load_objects(folders) -> list[ObjectModel]:
    return [load_object(f) for f in folders]
