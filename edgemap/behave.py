"""Read and write recordings in the BEHAVE layout, plus the project's extensions (several
objects, keypoints, instance masks, floor plane): both specified in docs/formats/behave.md.

Every `load_*` has its `save_*` (the BOP toolkit's inout style). Readers raise BehaveError
naming the file and the field; writers are atomic (edgemap.fileio).

Layout, relative to the dataset root:
    calibs/intrinsics/<k>/calibration.json, pointcloud_table.npy
    calibs/<Date>/config/<k>/config.json           p_world = R @ p_cam + t
    calibs/<Date>/floor.json                       extension: floor plane, world frame
    sequences/<seq>/info.json
    sequences/<seq>/objects.json                   extension: the objects of the sequence
    sequences/<seq>/t{:08.3f}/k<k>.color.jpg, k<k>.depth.png (uint16 mm),
        k<k>.obj_rend_mask.{jpg,png} | k<k>.obj_mask.{jpg,png}, k<k>.person_mask.{jpg,png},
        k<k>.instance_mask.png (extension, uint16 instance ids, edgemap.masks; 0 = none),
        objects_gt.json (extension), <obj or category>/fit01/<obj or category>_fit.{pkl,ply}
"""
from __future__ import annotations

import io
import json
import pickle
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from edgemap import geometry
from edgemap.calibration import Camera  # the one camera type; re-exported as behave.Camera
from edgemap.fileio import FieldError, atomic_write_bytes, atomic_write_text, json_numbers
from edgemap.masks import STATIC_LABELS_KEY

FRAME_FORMAT = "t{:08.3f}"
MASK_STEMS = ("obj_rend_mask", "obj_mask")
MASK_EXTS = (".png", ".jpg")
# BEHAVE's own categories for its objects; the project's classes map onto chair/table.
CATEGORY_OF_OBJECT = {"chairblack": "chair", "chairwood": "chair", "tablesquare": "table",
                      "tablesmall": "table", "stool": "chair", "yogaball": "sports ball",
                      "basketball": "sports ball"}


def fit_category(object_name: str) -> str:
    """The folder BEHAVE's own tools look for a frame's object fit in: the detector category
    for chairs and balls (any name holding 'chair' or 'ball'), else the object name itself."""
    if "chair" in object_name:
        return "chair"
    if "ball" in object_name:
        return "sports ball"
    return object_name


class BehaveError(FieldError):
    """A fault in a BEHAVE recording; the message names the file and the field."""


# ----------------------------------------------------------------------------- data

@dataclass
class FramePaths:
    """The files of one frame folder, per camera id (None where a file is absent)."""

    name: str
    stamp: float
    folder: Path
    color: dict[int, Path]
    depth: dict[int, Path]
    object_mask: dict[int, Path | None]
    person_mask: dict[int, Path | None]
    instance_mask: dict[int, Path | None]
    fit: Path | None  # the pose pickle of the sequence's object
    objects_gt: Path | None  # extension file


@dataclass
class Sequence:
    folder: Path
    info: dict
    cameras: dict[int, Camera]
    frames: list[FramePaths]
    object_name: str
    objects: list[dict] = field(default_factory=list)  # extension: objects.json entries
    floor_world: np.ndarray | None = None  # (4,) plane n . p + d = 0, n up, world frame

    @property
    def root(self) -> Path:
        """The dataset root (the folder that holds calibs/ and sequences/)."""
        return self.folder.parent.parent


# ----------------------------------------------------------------------- restricted pickle

class _RestrictedUnpickler(pickle.Unpickler):
    """Accepts only numpy arrays, dtypes and builtin containers: a pose pickle cannot run code."""

    _ALLOWED = {
        ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
        ("numpy", "ndarray"), ("numpy", "dtype"),
        ("builtins", "dict"), ("builtins", "list"), ("builtins", "tuple"), ("builtins", "set"),
        ("builtins", "frozenset"), ("builtins", "float"), ("builtins", "int"), ("builtins", "str"),
        ("builtins", "bytes"), ("builtins", "bool"), ("collections", "OrderedDict"),
    }

    def find_class(self, module, name):
        if (module, name) in self._ALLOWED:
            return super().find_class(module, name)
        if (module, name) == ("_codecs", "encode"):
            # Protocols 0-2 store an array's bytes as a latin-1 text and call codecs.encode on it.
            return _latin1_bytes
        if module in ("numpy.core.numeric", "numpy._core.numeric") and name == "_frombuffer":
            # Protocol 5 rebuilds an array from its raw bytes, dtype, shape and order.
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"global '{module}.{name}' is not allowed in a pose pickle")


def _latin1_bytes(text, encoding="latin1"):
    """codecs.encode as protocols 0-2 use it (text to bytes), and nothing else."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise pickle.UnpicklingError(f"codecs.encode({type(text).__name__}, {encoding!r}) is not a pickled array's bytes")
    return text.encode("latin1")


def load_pickle(path: str | Path):
    """Load a pickle with the restricted unpickler; BehaveError if it holds anything else."""
    path = Path(path)
    try:
        return _RestrictedUnpickler(io.BytesIO(path.read_bytes())).load()
    except (pickle.UnpicklingError, EOFError, AttributeError, ValueError, TypeError, OverflowError, IndexError,
            KeyError, MemoryError, RecursionError) as e:
        # Every way a truncated or hostile stream makes the unpickler give up (none runs code).
        raise BehaveError(path, "-", f"not a plain pickle of containers and arrays ({e})") from None


def load_fit_pkl(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """A `<name>_fit.pkl` -> (angle (3,) axis-angle, trans (3,))."""
    data = load_pickle(path)
    if not isinstance(data, dict):
        raise BehaveError(path, "-", "must hold a dict with 'angle' and 'trans'")
    return (_vec(path, "angle", data.get("angle"), 3), _vec(path, "trans", data.get("trans"), 3))


def save_fit_pkl(path: str | Path, angle: np.ndarray, trans: np.ndarray) -> Path:
    data = {"angle": np.asarray(angle, np.float64).reshape(3), "trans": np.asarray(trans, np.float64).reshape(3)}
    return atomic_write_bytes(path, pickle.dumps(data, protocol=4))


def posed_template(vertices: np.ndarray, angle: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """The fit mesh's vertices: the simplified template centred on its mean vertex, then posed
    by the fit, `R(angle) @ (v - mean) + trans` (BEHAVE's `<obj>_fit.ply`, vertex order kept)."""
    v = np.asarray(vertices, np.float64)
    R = Rotation.from_rotvec(np.asarray(angle, float)).as_matrix()
    return (v - v.mean(0)) @ R.T + np.asarray(trans, float)


def save_fit(frame_dir: str | Path, object_name: str, angle: np.ndarray, trans: np.ndarray,
             template=None) -> list[Path]:
    """A frame's object fit as BEHAVE stores it: `<obj>/fit01/<obj>_fit.pkl` and, given the
    simplified template (a trimesh), the posed template `<obj>_fit.ply` beside it; the same
    pair under the category folder too where that differs (`chair/fit01/chair_fit.*`), which
    is where BEHAVE's tools look for chairs. Returns the files written."""
    written = []
    for name in dict.fromkeys((object_name, fit_category(object_name))):
        folder = Path(frame_dir) / name / "fit01"
        written.append(save_fit_pkl(folder / f"{name}_fit.pkl", angle, trans))
        if template is not None:
            import trimesh

            mesh = trimesh.Trimesh(posed_template(template.vertices, angle, trans), np.asarray(template.faces),
                                   process=False)
            written.append(atomic_write_bytes(folder / f"{name}_fit.ply", mesh.export(file_type="ply")))
    return written


def fit_to_T_world_mesh(angle: np.ndarray, trans: np.ndarray, template_centre: np.ndarray) -> np.ndarray:
    """BEHAVE's fit (posing the template after centring it) as a (4, 4) mesh -> world transform."""
    R = Rotation.from_rotvec(np.asarray(angle, float)).as_matrix()
    return geometry.make_T(R, np.asarray(trans, float) - R @ np.asarray(template_centre, float))


def T_world_mesh_to_fit(T_world_mesh: np.ndarray, template_centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of fit_to_T_world_mesh: (angle (3,), trans (3,))."""
    R = T_world_mesh[:3, :3]
    return Rotation.from_matrix(R).as_rotvec(), geometry.transform_points(T_world_mesh, np.asarray(template_centre, float)[None])[0]


# ----------------------------------------------------------------------- helpers

def _vec(path, key, value, n) -> np.ndarray:
    # JSON lists must hold numbers, not numeric strings; a pickle's numpy array passes as it is.
    if isinstance(value, (str, bool)) or isinstance(value, (list, tuple)) and not json_numbers(value):
        raise BehaveError(path, key, "must hold only numbers")
    try:
        arr = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise BehaveError(path, key, "must hold only numbers") from None
    if value is None or arr.size != n:
        raise BehaveError(path, key, f"missing or not {n} numbers")
    if not np.all(np.isfinite(arr)):
        raise BehaveError(path, key, "holds a non-finite number")
    return arr


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise BehaveError(path, "-", "file not found")
    try:
        data = json.loads(path.read_bytes())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise BehaveError(path, "-", f"not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise BehaveError(path, "-", "top level must be a JSON object")
    return data


def _write_json(path: Path, data) -> Path:
    return atomic_write_text(path, json.dumps(data, indent=1) + "\n")


def frame_name(stamp: float) -> str:
    return FRAME_FORMAT.format(stamp)


# ----------------------------------------------------------------------- calibration

def load_intrinsics(path: str | Path) -> tuple[np.ndarray, np.ndarray, int, int]:
    """calibration.json -> colour (K (3, 3), dist (D,), width, height)."""
    path = Path(path)
    data = _read_json(path)
    color = data.get("color")
    if not isinstance(color, dict):
        raise BehaveError(path, "color", "missing or not an object")
    vals = {}
    for key in ("fx", "fy", "cx", "cy", "width", "height"):
        v = color.get(key)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not np.isfinite(v):
            raise BehaveError(path, f"color.{key}", "missing or not a number")
        vals[key] = float(v)
    if vals["fx"] <= 0 or vals["fy"] <= 0 or vals["width"] < 1 or vals["height"] < 1:
        raise BehaveError(path, "color", "focal lengths and size must be positive")
    opencv = color.get("opencv", [])
    if not isinstance(opencv, list):
        raise BehaveError(path, "color.opencv", "must be a list")
    dist = _vec(path, "color.opencv", opencv, len(opencv))[4:] if len(opencv) > 4 else np.zeros(0)
    K = np.array([[vals["fx"], 0, vals["cx"]], [0, vals["fy"], vals["cy"]], [0, 0, 1]])
    return K, dist, int(vals["width"]), int(vals["height"])


def load_extrinsics(path: str | Path) -> np.ndarray:
    """config.json -> (4, 4) T_world_cam."""
    path = Path(path)
    data = _read_json(path)
    R = _vec(path, "rotation", data.get("rotation"), 9).reshape(3, 3)
    t = _vec(path, "translation", data.get("translation"), 3)
    if abs(np.linalg.det(R) - 1.0) > 1e-3 or np.abs(R @ R.T - np.eye(3)).max() > 1e-3:
        raise BehaveError(path, "rotation", "is not a rotation matrix (orthonormal, det +1)")
    return geometry.make_T(R, t)


def save_calibration(root: str | Path, date: str, cameras: list[Camera]) -> None:
    """Write calibs/intrinsics/<k>/ and calibs/<date>/config/<k>/ for every camera."""
    root = Path(root)
    for cam in cameras:
        K = cam.K
        dist = np.zeros(8)
        dist[: len(cam.dist)] = cam.dist[:8]
        block = {"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
                 "width": int(cam.width), "height": int(cam.height),
                 "opencv": [float(K[0, 2]), float(K[1, 2]), float(K[0, 0]), float(K[1, 1]), *map(float, dist)]}
        ident = {"rotation": [1, 0, 0, 0, 1, 0, 0, 0, 1], "translation": [0, 0, 0]}
        intr = root / "calibs" / "intrinsics" / str(cam.sensor_id)
        _write_json(intr / "calibration.json", {"color": block, "depth": block,
                                                 "color_to_depth": ident, "depth_to_color": ident})
        if cam.pointcloud_table is not None:
            save_pointcloud_table(intr / "pointcloud_table.npy", cam.pointcloud_table)
        R, t = cam.T_world_cam[:3, :3], cam.T_world_cam[:3, 3]
        _write_json(root / "calibs" / date / "config" / str(cam.sensor_id) / "config.json",
                    {"rotation": [float(v) for v in R.reshape(-1)], "translation": [float(v) for v in t]})


def save_pointcloud_table(path: str | Path, table: np.ndarray) -> Path:
    """calibs/intrinsics/<k>/pointcloud_table.npy: (H, W, 2) float32 rays at depth 1."""
    buf = io.BytesIO()
    np.save(buf, np.asarray(table, np.float32))
    return atomic_write_bytes(path, buf.getvalue())


def save_floor(root: str | Path, date: str, plane_world: np.ndarray) -> Path:
    """Extension: calibs/<date>/floor.json, the plane n . p + d = 0 (n unit, pointing up)."""
    n, d = np.asarray(plane_world[:3], float), float(plane_world[3])
    s = np.linalg.norm(n)
    return _write_json(Path(root) / "calibs" / date / "floor.json",
                       {"frame": "world", "normal": [float(v) for v in n / s], "offset": d / s})


def load_floor(path: str | Path) -> np.ndarray:
    path = Path(path)
    data = _read_json(path)
    n = _vec(path, "normal", data.get("normal"), 3)
    if abs(np.linalg.norm(n) - 1) > 1e-3:
        raise BehaveError(path, "normal", "must be a unit vector")
    d = _vec(path, "offset", data.get("offset"), 1)[0]
    return np.array([*n, d])


def pointcloud_table_from_K(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W, 2) ray table of a pinhole camera without distortion, as BEHAVE stores it."""
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    return np.dstack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]]).astype(np.float32)


# ----------------------------------------------------------------------- sequence

def save_info(seq_dir: str | Path, date: str, object_name: str, kinects: list[int], **extra) -> Path:
    """Write info.json with the paths BEHAVE uses (relative to the sequence folder)."""
    info = {"config": f"../../calibs/{date}/config", "intrinsic": "../../calibs/intrinsics",
            "cat": object_name, "kinects": [int(k) for k in kinects],
            "gender": extra.pop("gender", None), "empty": extra.pop("empty", None),
            "beta": extra.pop("beta", None), **extra}
    return _write_json(Path(seq_dir) / "info.json", info)


def save_objects(seq_dir: str | Path, objects: list[dict]) -> Path:
    """Extension: sequences/<seq>/objects.json, `{"objects": [{"name", "class", "folder"}]}`.

    `folder` is the object model folder (docs/formats/objects.md), relative to the sequence folder.
    """
    for i, o in enumerate(objects):
        for key in ("name", "class", "folder"):
            if not isinstance(o.get(key), str):
                raise BehaveError(Path(seq_dir) / "objects.json", f"objects[{i}].{key}", "missing or not a string")
    return _write_json(Path(seq_dir) / "objects.json", {"objects": objects})


def _load_objects_json(path: Path) -> list[dict]:
    data = _read_json(path)
    objs = data.get("objects")
    if not isinstance(objs, list):
        raise BehaveError(path, "objects", "missing or not a list")
    for i, o in enumerate(objs):
        for key in ("name", "class", "folder"):
            if not isinstance(o, dict) or not isinstance(o.get(key), str):
                raise BehaveError(path, f"objects[{i}].{key}", "missing or not a string")
    return objs


def _find_mask(folder: Path, cam: int, stems) -> Path | None:
    for stem in stems:
        for ext in MASK_EXTS:
            p = folder / f"k{cam}.{stem}{ext}"
            if p.is_file():
                return p
    return None


def _find_fit(folder: Path, object_name: str) -> Path | None:
    """The object folder inside a frame: the object name first, then its category."""
    for name in dict.fromkeys((object_name, fit_category(object_name), CATEGORY_OF_OBJECT.get(object_name))):
        if name:
            p = folder / name / "fit01" / f"{name}_fit.pkl"
            if p.is_file():
                return p
    return None


def _parse_stamp(folder: Path) -> float | None:
    if not folder.name.startswith("t"):
        return None
    try:
        return float(folder.name[1:])
    except ValueError:
        return None


def find_sequences(root: str | Path) -> list[Path]:
    """The sequence folders (info.json) at root: root itself, root/sequences/* (a dataset or
    recording root), or root/*/sequences/* (a folder of recordings)."""
    root = Path(root)
    for pattern in ("", "sequences/*", "*/sequences/*"):
        seqs = sorted(q for q in (root.glob(pattern) if pattern else [root]) if (q / "info.json").is_file())
        if seqs:
            return seqs
    raise BehaveError(root, "info.json", "no BEHAVE sequence here (a sequence, a root with sequences/, or a folder of roots)")


def load_sequence(seq_dir: str | Path) -> Sequence:
    """Read a sequence's info, calibration and frame list (images are read lazily)."""
    seq_dir = Path(seq_dir)
    info_path = seq_dir / "info.json"
    info = _read_json(info_path)
    for key in ("config", "intrinsic"):
        if not isinstance(info.get(key), str):
            raise BehaveError(info_path, key, "missing or not a path string")
    kinects = info.get("kinects", [0, 1, 2, 3])
    if not isinstance(kinects, list) or not kinects or not all(isinstance(k, int) for k in kinects):
        raise BehaveError(info_path, "kinects", "must be a non-empty list of camera ids")
    obj = info.get("cat")
    if not isinstance(obj, str):
        raise BehaveError(info_path, "cat", "missing or not an object name")
    cfg_dir, intr_dir = (seq_dir / info["config"]).resolve(), (seq_dir / info["intrinsic"]).resolve()
    cameras = {}
    for k in kinects:
        K, dist, w, h = load_intrinsics(intr_dir / str(k) / "calibration.json")
        table_path = intr_dir / str(k) / "pointcloud_table.npy"
        table = None
        if table_path.is_file():
            table = np.load(table_path, allow_pickle=False)
            if table.shape != (h, w, 2):
                raise BehaveError(table_path, "-", f"shape {table.shape}, expected {(h, w, 2)}")
        cameras[k] = Camera(k, K, load_extrinsics(cfg_dir / str(k) / "config.json"), w, h, dist, table)
    floor_path = cfg_dir.parent / "floor.json"
    floor = load_floor(floor_path) if floor_path.is_file() else None
    objects_path = seq_dir / "objects.json"
    objects = _load_objects_json(objects_path) if objects_path.is_file() else []
    frames = []
    for folder in sorted(p for p in seq_dir.iterdir() if p.is_dir() and _parse_stamp(p) is not None):
        frames.append(_frame_paths(folder, kinects, obj))
    frames.sort(key=lambda f: f.stamp)
    return Sequence(seq_dir, info, cameras, frames, obj, objects, floor)


def _frame_paths(folder: Path, kinects, obj: str) -> FramePaths:
    gt = folder / "objects_gt.json"
    return FramePaths(
        folder.name, _parse_stamp(folder), folder,
        {k: folder / f"k{k}.color.jpg" for k in kinects},
        {k: folder / f"k{k}.depth.png" for k in kinects},
        {k: _find_mask(folder, k, MASK_STEMS) for k in kinects},
        {k: _find_mask(folder, k, ("person_mask",)) for k in kinects},
        {k: (folder / f"k{k}.instance_mask.png") if (folder / f"k{k}.instance_mask.png").is_file() else None
         for k in kinects},
        _find_fit(folder, obj), gt if gt.is_file() else None)


# ----------------------------------------------------------------------- images

def load_color(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise BehaveError(path, "-", "cannot read the colour image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def load_depth(path: Path) -> np.ndarray:
    """(H, W) float32 metres, 0 = no measurement."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2 or img.dtype != np.uint16:
        raise BehaveError(path, "-", "cannot read a uint16 depth PNG (millimetres)")
    return img.astype(np.float32) / 1000.0


def load_mask(path: Path | None) -> np.ndarray | None:
    """(H, W) bool; JPEG masks are thresholded at half grey because compression blurs edges."""
    if path is None:
        return None
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise BehaveError(path, "-", "cannot read the mask image")
    return img > 127


def load_instance_mask(path: Path | None) -> np.ndarray | None:
    """(H, W) uint16 instance ids (extension): the objects' instance_id, the static scene's ids
    where objects_gt.json says static_labels (edgemap.masks), 0 = none of them."""
    if path is None:
        return None
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2 or img.dtype != np.uint16:
        raise BehaveError(path, "-", "cannot read a uint16 instance mask PNG")
    return img


def load_objects_gt(path: Path) -> dict:
    """Extension per frame: `{"stamp", "objects": [{"name", "class", "instance_id",
    "T_world_object": 16 numbers row-major, "keypoints_2d": {"<k>": [[u, v, vis] * K]}}],
    "static_labels": bool}` (static_labels false where the file has none: masks rendered before
    the static scene's ids, edgemap.masks)."""
    data = _read_json(path)
    objs = data.get("objects")
    if not isinstance(objs, list):
        raise BehaveError(path, "objects", "missing or not a list")
    out = []
    for i, o in enumerate(objs):
        if not isinstance(o, dict) or not isinstance(o.get("name"), str) or not isinstance(o.get("class"), str):
            raise BehaveError(path, f"objects[{i}]", "needs string fields 'name' and 'class'")
        T = _vec(path, f"objects[{i}].T_world_object", o.get("T_world_object"), 16).reshape(4, 4)
        kps = {}
        for cam, arr in (o.get("keypoints_2d") or {}).items():
            a = np.asarray(arr, float)
            if a.ndim != 2 or a.shape[1] != 3:
                raise BehaveError(path, f"objects[{i}].keypoints_2d.{cam}", "must be K rows of [u, v, visibility]")
            kps[int(cam)] = a
        out.append({"name": o["name"], "class": o["class"], "instance_id": int(o.get("instance_id", i + 1)),
                    "T_world_object": T, "keypoints_2d": kps})
    flag = data.get(STATIC_LABELS_KEY, False)
    if not isinstance(flag, bool):
        raise BehaveError(path, STATIC_LABELS_KEY, f"must be true or false, got {flag!r}")
    return {"stamp": data.get("stamp"), "objects": out, STATIC_LABELS_KEY: flag}


def save_frame(seq_dir: str | Path, stamp: float, camera_id: int, color: np.ndarray, depth_m: np.ndarray,
               object_mask: np.ndarray | None = None, person_mask: np.ndarray | None = None,
               instance_mask: np.ndarray | None = None, jpeg_quality: int = 95) -> Path:
    """Write one camera's images of a frame; returns the frame folder.

    color (H, W, 3) uint8 RGB; depth_m (H, W) metres (0 = missing), stored as uint16 mm;
    masks (H, W) bool, each stored twice, as JPEG 0/255 (what BEHAVE ships and its loader's
    get_person_mask reads) and as lossless PNG (exact edges, which this reader prefers);
    instance_mask (H, W) uint16 ids.
    """
    folder = Path(seq_dir) / frame_name(stamp)
    atomic_write_bytes(folder / f"k{camera_id}.color.jpg",
                       _jpeg(cv2.cvtColor(np.asarray(color, np.uint8), cv2.COLOR_RGB2BGR), jpeg_quality))
    mm = np.clip(np.round(np.nan_to_num(np.asarray(depth_m, float)) * 1000.0), 0, 65535).astype(np.uint16)
    atomic_write_bytes(folder / f"k{camera_id}.depth.png", cv2.imencode(".png", mm)[1].tobytes())
    for stem, mask in (("obj_rend_mask", object_mask), ("person_mask", person_mask)):
        if mask is not None:
            save_mask(folder / f"k{camera_id}.{stem}", mask, jpeg_quality)
    if instance_mask is not None:
        atomic_write_bytes(folder / f"k{camera_id}.instance_mask.png",
                           cv2.imencode(".png", np.asarray(instance_mask, np.uint16))[1].tobytes())
    return folder


def _jpeg(img: np.ndarray, quality: int) -> bytes:
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])[1].tobytes()


def save_mask(stem_path: str | Path, mask: np.ndarray, jpeg_quality: int = 95,
              exts: tuple[str, ...] = (".png", ".jpg")) -> list[Path]:
    """A bool mask as `<stem>.png` (lossless) and `<stem>.jpg` (BEHAVE's), both 0/255."""
    img = (np.asarray(mask, bool) * 255).astype(np.uint8)
    data = {".png": lambda: cv2.imencode(".png", img)[1].tobytes(), ".jpg": lambda: _jpeg(img, jpeg_quality)}
    return [atomic_write_bytes(f"{stem_path}{ext}", data[ext]()) for ext in exts]


def save_objects_gt(seq_dir: str | Path, stamp: float, objects: list[dict], static_labels: bool = False) -> Path:
    """Extension: t*/objects_gt.json. objects: dicts with name, class, instance_id,
    T_world_object (4, 4), keypoints_2d {camera_id: (K, 3) [u, v, visibility]}. static_labels:
    the frame's instance masks carry the static scene's ids too (edgemap.masks)."""
    out = []
    for o in objects:
        out.append({"name": o["name"], "class": o["class"], "instance_id": int(o["instance_id"]),
                    "T_world_object": [float(v) for v in np.asarray(o["T_world_object"]).reshape(-1)],
                    "keypoints_2d": {str(k): np.asarray(v, float).round(3).tolist()
                                     for k, v in (o.get("keypoints_2d") or {}).items()}})
    doc = {"stamp": float(stamp), "objects": out}
    if static_labels:
        doc[STATIC_LABELS_KEY] = True
    return _write_json(Path(seq_dir) / frame_name(stamp) / "objects_gt.json", doc)


def load_template(root: Path, object_name: str):
    """The simplified template objects/<obj>/<obj>_f*.ply that BEHAVE's fits pose (a trimesh,
    vertex order as stored), or None when the dataset has none for the object."""
    folder = Path(root) / "objects" / object_name
    candidates = sorted(folder.glob(f"{object_name}_f*.ply")) if folder.is_dir() else []
    if not candidates:
        return None
    import trimesh

    return trimesh.load(candidates[0], force="mesh", process=False)


def template_centre(root: Path, object_name: str) -> np.ndarray | None:
    """Mean vertex of the simplified template that BEHAVE's fits centre on (None without one)."""
    mesh = load_template(root, object_name)
    return None if mesh is None else np.asarray(mesh.vertices, float).mean(0)
