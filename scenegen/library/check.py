"""Check object folders and draw them: mesh, numbered keypoints and skeleton from 4 views.

Validation is edgemap.objects.load_object (keypoint count and order, surface distance, up,
units) plus the spec rules below that it does not cover. The drawing works for any object
folder, also foreign meshes whose frame is not canonical: the views are posed in the
canonical frame given by ObjectModel.T_canonical_mesh.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

# pyrender picks its OpenGL platform at import time; OSMesa renders on the CPU, headless.
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from edgemap import geometry  # noqa: E402
from edgemap.fileio import atomic_write_bytes  # noqa: E402
from edgemap.objects import ObjectModel, ObjectModelError, load_object  # noqa: E402
from edgemap.schema import SKELETONS  # noqa: E402

VIEW_SIZE = 400
YFOV = math.radians(35.0)
# A depth-buffer hit this much nearer hides a keypoint. Generous, because a foot keypoint sits
# in the middle of a leg's floor face, up to half a leg thickness behind the visible side.
OCCLUSION_TOL_M = 0.035
FLOOR_TOL_M = 0.01
# (label, azimuth from +x toward +y in degrees, elevation in degrees)
VIEWS = (("front-left", 45.0, 25.0), ("front-right", -45.0, 25.0), ("back", 180.0, 25.0), ("top", 0.0, 90.0))
KP_COLOURS = [(0, 0, 255), (0, 160, 255), (0, 200, 0), (255, 160, 0), (255, 0, 160), (160, 0, 255), (0, 255, 255), (128, 128, 0)]


def spec_faults(model: ObjectModel) -> list[str]:
    """Faults against docs/formats/objects.md that load_object does not check (field: problem)."""
    faults = []
    kc = model.keypoints_canonical
    if model.cls == "chair" and model.symmetry != "none":
        faults.append(f"field 'symmetry': a chair has no rotational symmetry, got {model.symmetry!r}")
    if model.cls == "table":
        feet = kc[4:8, 2]
        if np.abs(feet).max() > FLOOR_TOL_M:
            i = int(np.argmax(np.abs(feet)))
            faults.append(f"field 'keypoints': leg keypoint {4 + i} is {feet[i] * 100:.1f} cm from the floor "
                          f"(the lowest point of the mesh along 'up'); it must be the leg's floor end")
        if kc[:4, 2].min() <= feet.max():
            faults.append("field 'keypoints': tabletop keypoints 0-3 must lie above the leg keypoints 4-7")
        length = np.linalg.norm(kc[0] - kc[3])  # along x (front-back)
        width = np.linalg.norm(kc[0] - kc[1])  # along y
        if length < width - FLOOR_TOL_M:
            faults.append(f"field 'keypoints': +x must run along the longer side of the top "
                          f"(front-back {length:.3f} m < left-right {width:.3f} m)")
        if model.symmetry == "yaw4" and abs(length - width) > 2 * FLOOR_TOL_M:
            faults.append(f"field 'symmetry': yaw4 needs a square top, got {length:.3f} x {width:.3f} m")
    return faults


def check_folder(folder: str | Path) -> tuple[ObjectModel | None, list[str]]:
    """(model or None, faults): every fault as one line naming the file and the field."""
    path = Path(folder) / "object.json"
    try:
        model = load_object(folder)
    except ObjectModelError as e:
        return None, [str(e)]
    except (OSError, ValueError) as e:  # a mesh trimesh cannot read
        return None, [f"{path}: field 'mesh': cannot be loaded ({e})"]
    return model, [f"{path}: {f}" for f in spec_faults(model)]


def _look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(4, 4) OpenGL camera pose (camera looks along its -z) at eye toward target."""
    z = eye - target
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    T[:3, 3] = eye
    return T


def _view_poses(lo: np.ndarray, hi: np.ndarray) -> list[tuple[str, np.ndarray]]:
    centre = (lo + hi) / 2
    radius = np.linalg.norm(hi - lo) / 2
    dist = 1.15 * radius / math.sin(YFOV / 2)
    out = []
    for label, az, el in VIEWS:
        a, e = math.radians(az), math.radians(el)
        direction = np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
        # Top view: object forward (+x) points up in the image.
        up = np.array([1.0, 0.0, 0.0]) if el >= 89.0 else np.array([0.0, 0.0, 1.0])
        out.append((label, _look_at(centre + dist * direction, centre, up)))
    return out


def render_views(model: ObjectModel) -> np.ndarray:
    """(2H, 2W, 3) uint8 BGR: the four views with keypoints and skeleton drawn."""
    import pyrender
    import trimesh

    mesh = model.mesh.copy()
    mesh.apply_transform(model.T_canonical_mesh)
    kps = model.keypoints_canonical
    scene = pyrender.Scene(bg_color=[255, 255, 255, 255], ambient_light=[0.35, 0.35, 0.35])
    has_colour = isinstance(mesh.visual, trimesh.visual.ColorVisuals) and mesh.visual.kind == "vertex"
    material = None if has_colour else pyrender.MetallicRoughnessMaterial(baseColorFactor=[0.7, 0.7, 0.72, 1.0])
    scene.add(pyrender.Mesh.from_trimesh(mesh, material=material, smooth=False))
    camera = pyrender.PerspectiveCamera(yfov=YFOV, aspectRatio=1.0)
    cam_node = scene.add(camera)
    light_node = scene.add(pyrender.DirectionalLight(intensity=3.0))
    f = (VIEW_SIZE / 2) / math.tan(YFOV / 2)
    K = np.array([[f, 0, VIEW_SIZE / 2], [0, f, VIEW_SIZE / 2], [0, 0, 1.0]])
    renderer = pyrender.OffscreenRenderer(VIEW_SIZE, VIEW_SIZE)
    tiles = []
    try:
        for label, pose in _view_poses(*mesh.bounds):
            scene.set_pose(cam_node, pose)
            scene.set_pose(light_node, pose)
            colour, depth = renderer.render(scene)
            # OpenGL camera (-z forward, y up) -> OpenCV camera (z forward, y down).
            T_cam_world = geometry.invert_T(pose @ np.diag([1.0, -1.0, -1.0, 1.0]))
            uv, z = geometry.project(K, T_cam_world, kps)
            tile = cv2.cvtColor(np.ascontiguousarray(colour), cv2.COLOR_RGB2BGR)
            _draw_keypoints(tile, model.cls, uv, _visible(depth, uv, z))
            cv2.putText(tile, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (40, 40, 40), 1, cv2.LINE_AA)
            tiles.append(tile)
    finally:
        renderer.delete()
    grid = np.vstack([np.hstack(tiles[:2]), np.hstack(tiles[2:])])
    title = f"{model.name} ({model.cls}, symmetry {model.symmetry})"
    cv2.putText(grid, title, (8, grid.shape[0] - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    return grid


def _visible(depth: np.ndarray, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(K,) bool: a keypoint is visible unless every mesh pixel around it is nearer."""
    out = np.zeros(len(uv), bool)
    h, w = depth.shape
    for i, ((u, v), zi) in enumerate(zip(uv, z)):
        c, r = int(round(u)), int(round(v))
        win = depth[max(r - 2, 0):min(r + 3, h), max(c - 2, 0):min(c + 3, w)]
        # Background (depth 0) around the point hides nothing: the point is on a silhouette.
        out[i] = win.size > 0 and bool(np.any((win == 0) | (win >= zi - OCCLUSION_TOL_M)))
    return out


def _draw_keypoints(img: np.ndarray, cls: str, uv: np.ndarray, visible: np.ndarray) -> None:
    """Skeleton lines, then keypoints: filled when visible, hollow when occluded, numbered."""
    pts = [tuple(int(round(c)) for c in p) for p in uv]
    for a, b in SKELETONS[cls]:
        cv2.line(img, pts[a], pts[b], (90, 90, 90), 1, cv2.LINE_AA)
    for i, p in enumerate(pts):
        colour = KP_COLOURS[i % len(KP_COLOURS)]
        cv2.circle(img, p, 5, colour, -1 if visible[i] else 2, cv2.LINE_AA)
        cv2.putText(img, str(i), (p[0] + 6, p[1] - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA)


def write_png(model: ObjectModel, out_png: str | Path) -> Path:
    ok, data = cv2.imencode(".png", render_views(model))
    if not ok:
        raise RuntimeError(f"could not encode {out_png}")
    return atomic_write_bytes(out_png, data.tobytes())


def surface_distance_mm(model: ObjectModel) -> float:
    return float(model.surface_distance(model.keypoints).max() * 1000)


def png_path(folder: Path, png: str | None, several: bool) -> Path:
    """Where the drawing of `folder` goes: --png as given, with the name added for several."""
    if png is None:
        return folder / "check.png"
    png = Path(png)
    return png.with_name(f"{png.stem}-{folder.name}{png.suffix}") if several else png


def run_check(folders: list[str], png: str | None = None) -> int:
    """Check every folder; print one line per fault or one OK line; 0 only if all are fine."""
    faults_total = 0
    for folder in map(Path, folders):
        model, faults = check_folder(folder)
        for line in faults:
            print(f"FAULT {line}")
        faults_total += len(faults)
        if faults:
            continue
        out = write_png(model, png_path(folder, png, len(folders) > 1))
        print(f"OK {folder}: {model.name} class={model.cls} K={len(model.keypoints)} symmetry={model.symmetry} "
              f"max keypoint-surface distance {surface_distance_mm(model):.1f} mm; wrote {out}")
    return 1 if faults_total else 0

