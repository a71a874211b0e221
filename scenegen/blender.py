"""The only module of the project that imports bpy: turns a Scene (scenegen/scene.py) into
arrays with Cycles on the CPU.

    renderer = BlenderRenderer(RenderSettings(samples=16))
    out = renderer.render(scene, frame_index=0, camera_index=0)
    out["rgb"]       (H, W, 3) uint8
    out["depth"]     (H, W) float32, planar depth in metres (distance along the camera axis),
                     0 where no geometry
    out["instance"]  (H, W) int32 object index pass (scenegen.scene id ranges; 0 background)
    out["K"]         (3, 3) pinhole, OpenCV
    out["T_world_cam"] (4, 4) OpenCV axes (x right, y down, z forward)
    crop = renderer.render_view(scene, 0, 0, K, 144, 216)   # that camera with another K and size

The Blender scene is built once per Scene and only objects and the camera move per frame
(with render.persistent_data, Cycles keeps its scene data between these renders too).
Depth and the object index come back through a compositor File Output node as 32-bit EXR.
"""
from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")
import cv2  # noqa: E402  (after the EXR switch, which OpenCV reads at import)

try:
    import bpy
    from mathutils import Matrix
except ImportError as e:  # pragma: no cover - depends on the environment
    raise ImportError(
        "scenegen.blender needs Blender as a Python module: pip install 'bpy>=4.5,<4.6' "
        f"(Python 3.11, numpy<2). Import failed with: {e}") from e

from edgemap.objects import load_object  # noqa: E402
from scenegen.scene import Scene  # noqa: E402

# Blender cameras look down -Z with +Y up; OpenCV cameras look down +Z with +Y down.
CV_TO_BLENDER_CAM = np.diag([1.0, -1.0, -1.0, 1.0])
NO_HIT_DEPTH = 1e9  # Cycles writes ~1e10 where a ray leaves the scene


@contextmanager
def _quiet_stdout():
    """Blender prints a line per render tile to the C-level stdout; keep progress bars readable."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


@dataclass
class RenderSettings:
    samples: int = 16
    denoiser: str = "none"  # none | oidn
    max_bounces: int = 3
    light_threshold: float = 0.01
    denoise_prefilter: str = "FAST"  # FAST | ACCURATE | NONE
    threads: int = 0  # 0: Blender picks (all cores)
    device: str = "CPU"  # CPU | CUDA | OPTIX (an NVIDIA GPU through Cycles' CUDA or OptiX backend)
    # Keep Cycles' scene data (geometry, BVH, shaders) between renders of one built scene, so
    # only what moved is synced again: the crop mode renders many small views per build.
    persistent_data: bool = False

    @classmethod
    def from_cfg(cls, cfg: dict) -> "RenderSettings":
        known = {k: cfg[k] for k in cls.__dataclass_fields__ if k in cfg}
        return cls(**known)


GPU_BACKENDS = ("CUDA", "OPTIX")


def _compute_device(device: str) -> str:
    """Cycles' scene device for render.device: CPU, or GPU with every GPU of that backend
    enabled in the Cycles preferences (read_factory_settings resets them, so after it)."""
    device = str(device).upper()
    if device == "CPU":
        return "CPU"
    if device not in GPU_BACKENDS:
        raise ValueError(f"render.device: {device!r} is not CPU, CUDA or OPTIX")
    prefs = bpy.context.preferences.addons["cycles"].preferences
    prefs.compute_device_type = device
    prefs.refresh_devices()
    gpus = [d for d in prefs.devices if d.type == device]
    if not gpus:
        raise RuntimeError(f"render.device: {device}: Cycles finds no {device} device on this machine "
                           f"(devices: {[(d.name, d.type) for d in prefs.devices]})")
    for d in prefs.devices:
        d.use = d.type == device
    return "GPU"


def _reset(settings: RenderSettings, width: int, height: int, tmp: Path) -> "bpy.types.Scene":
    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = bpy.context.scene
    sc.render.engine = "CYCLES"
    cy = sc.cycles
    cy.device = _compute_device(settings.device)
    cy.samples = int(settings.samples)
    cy.use_adaptive_sampling = False
    cy.use_denoising = settings.denoiser == "oidn"
    if cy.use_denoising:
        cy.denoiser = "OPENIMAGEDENOISE"
        # Albedo + normal guides keep edges sharp; the FAST prefilter saves most of the
        # guide-filtering time for little visible loss at these sample counts.
        cy.denoising_input_passes = "RGB_ALBEDO_NORMAL"
        cy.denoising_prefilter = settings.denoise_prefilter
    cy.max_bounces = int(settings.max_bounces)
    cy.diffuse_bounces = min(int(settings.max_bounces), 2)
    cy.glossy_bounces = min(int(settings.max_bounces), 2)
    cy.transmission_bounces = 0
    cy.volume_bounces = 0
    cy.transparent_max_bounces = 2
    cy.caustics_reflective = cy.caustics_refractive = False
    cy.light_sampling_threshold = float(settings.light_threshold)
    cy.seed = 0
    sc.render.use_persistent_data = bool(settings.persistent_data)
    if settings.threads:
        sc.render.threads_mode = "FIXED"
        sc.render.threads = int(settings.threads)
    sc.render.resolution_x, sc.render.resolution_y = int(width), int(height)
    sc.render.resolution_percentage = 100
    sc.render.pixel_aspect_x = sc.render.pixel_aspect_y = 1.0
    sc.render.image_settings.file_format = "PNG"
    sc.render.image_settings.color_mode = "RGB"
    sc.render.image_settings.color_depth = "8"
    sc.render.filepath = str(tmp / "rgb.png")
    sc.frame_current = 1
    vl = sc.view_layers[0]
    vl.use_pass_z = True
    vl.use_pass_object_index = True
    _compositor(sc, tmp)
    return sc


def _compositor(sc, tmp: Path) -> None:
    """Render Layers -> Composite (RGB) and -> a File Output node (depth, index as EXR)."""
    sc.use_nodes = True
    tree = sc.node_tree  # bpy 4.5; Blender 5 renamed this API
    tree.nodes.clear()
    rl = tree.nodes.new("CompositorNodeRLayers")
    comp = tree.nodes.new("CompositorNodeComposite")
    tree.links.new(rl.outputs["Image"], comp.inputs["Image"])
    fo = tree.nodes.new("CompositorNodeOutputFile")
    fo.base_path = str(tmp)
    fo.format.file_format = "OPEN_EXR"
    fo.format.color_depth = "32"
    fo.format.color_mode = "RGB"
    fo.format.exr_codec = "ZIP"
    fo.file_slots.clear()
    for name, socket in (("depth", "Depth"), ("index", "IndexOB")):
        fo.file_slots.new(name)
        tree.links.new(rl.outputs[socket], fo.inputs[name])


def _set_intrinsics(data, K: np.ndarray, width: int, height: int, name: str) -> None:
    """A Blender camera's lens and shift for an OpenCV pinhole K at width x height; the
    principal point may lie anywhere, also outside the image (zoomed views off the axis)."""
    if abs(K[0, 0] - K[1, 1]) > 1e-6 * K[0, 0]:
        raise ValueError(f"camera {name}: non-square pixels (fx != fy) are not supported")
    data.sensor_fit = "HORIZONTAL" if width >= height else "VERTICAL"
    data.sensor_width = data.sensor_height = 36.0
    side = max(width, height)
    data.lens = K[0, 0] * 36.0 / side
    # Principal point offset from the centre, in units of the larger image side.
    data.shift_x = -(K[0, 2] - (width / 2 - 0.5)) / side
    data.shift_y = (K[1, 2] - (height / 2 - 0.5)) / side
    data.clip_start, data.clip_end = 0.02, 100.0


def _trimesh_of(shape: dict):
    import trimesh

    kind = shape["kind"]
    if kind == "box":
        return trimesh.creation.box(extents=shape["size"])
    if kind == "capsule":
        return trimesh.creation.capsule(height=max(shape["height"], 1e-3), radius=shape["radius"], count=[10, 10])
    if kind == "sphere":
        return trimesh.creation.icosphere(subdivisions=2, radius=shape["radius"])
    if kind == "cylinder":
        return trimesh.creation.cylinder(radius=shape["radius"], height=shape["height"], sections=20)
    if kind == "object":
        return load_object(shape["folder"]).mesh
    raise ValueError(f"unknown shape kind {kind!r} in scene item")


def _mesh_object(name: str, tm, material, pass_index: int):
    me = bpy.data.meshes.new(name)
    v = np.asarray(tm.vertices, np.float32)
    f = np.asarray(tm.faces, np.int32)
    me.vertices.add(len(v))
    me.vertices.foreach_set("co", v.ravel())
    me.loops.add(f.size)
    me.loops.foreach_set("vertex_index", f.ravel())
    me.polygons.add(len(f))
    me.polygons.foreach_set("loop_start", np.arange(0, f.size, 3, dtype=np.int32))
    me.update()
    me.validate()
    ob = bpy.data.objects.new(name, me)
    ob.data.materials.append(material)
    ob.pass_index = int(pass_index)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def _material(spec: dict):
    """A Cycles node material for a scenegen.materials parameter dict."""
    mat = bpy.data.materials.new(spec.get("kind", "mat"))
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    if spec["kind"] == "emission":
        em = nt.nodes.new("ShaderNodeEmission")
        em.inputs["Color"].default_value = (*spec["color"], 1.0)
        em.inputs["Strength"].default_value = spec["strength"]
        nt.links.new(em.outputs[0], out.inputs["Surface"])
        return mat
    bsdf = nt.nodes.new("ShaderNodeBsdfPrincipled")
    bsdf.inputs["Roughness"].default_value = spec["roughness"]
    bsdf.inputs["Metallic"].default_value = spec["metallic"]
    nt.links.new(bsdf.outputs[0], out.inputs["Surface"])
    coord = nt.nodes.new("ShaderNodeTexCoord")
    mapping = nt.nodes.new("ShaderNodeMapping")
    nt.links.new(coord.outputs["Object"], mapping.inputs["Vector"])
    mapping.inputs["Rotation"].default_value = (0.0, 0.0, spec.get("rotation", 0.0))
    mix = nt.nodes.new("ShaderNodeMix")
    mix.data_type = "RGBA"
    mix.inputs[6].default_value = (*spec["color"], 1.0)
    mix.inputs[7].default_value = (*spec["color2"], 1.0)
    kind, scale = spec["kind"], 1.0 / max(spec["scale"], 1e-4)
    if kind == "wood":
        tex = nt.nodes.new("ShaderNodeTexWave")
        tex.inputs["Scale"].default_value = 1.0
        tex.inputs["Distortion"].default_value = 6.0
        tex.inputs["Detail"].default_value = 3.0
        mapping.inputs["Scale"].default_value = (scale * 0.2, scale, scale * 0.2)
        fac = tex.outputs["Fac"]
    elif kind == "tiles":
        tex = nt.nodes.new("ShaderNodeTexBrick")
        tex.inputs["Scale"].default_value = 1.0
        tex.inputs["Mortar Size"].default_value = 0.03
        tex.inputs["Color1"].default_value = (*spec["color"], 1.0)
        tex.inputs["Color2"].default_value = (*spec["color"], 1.0)
        tex.inputs["Mortar"].default_value = (*spec["color2"], 1.0)
        tex.offset = 0.0
        mapping.inputs["Scale"].default_value = (scale, scale * 2.0, scale)
        nt.links.new(mapping.outputs[0], tex.inputs["Vector"])
        nt.links.new(tex.outputs["Color"], bsdf.inputs["Base Color"])
        return mat
    else:  # carpet, concrete, plaster, plastic, metal, fabric: noise between two colours
        tex = nt.nodes.new("ShaderNodeTexNoise")
        tex.inputs["Scale"].default_value = 1.0
        tex.inputs["Detail"].default_value = 4.0 if kind in ("concrete", "carpet") else 1.0
        mapping.inputs["Scale"].default_value = (scale, scale, scale)
        fac = tex.outputs["Fac"]
        if kind in ("plaster", "plastic", "metal"):  # keep these nearly uniform
            ramp = nt.nodes.new("ShaderNodeMapRange")
            ramp.inputs["To Min"].default_value = 0.0
            ramp.inputs["To Max"].default_value = 0.25
            nt.links.new(fac, ramp.inputs["Value"])
            fac = ramp.outputs["Result"]
    nt.links.new(mapping.outputs[0], tex.inputs["Vector"])
    nt.links.new(fac, mix.inputs["Factor"])
    nt.links.new(mix.outputs[2], bsdf.inputs["Base Color"])
    return mat


class BlenderRenderer:
    """Holds one built Blender scene; `render` rebuilds only when given a different Scene."""

    def __init__(self, settings: RenderSettings | None = None):
        self.settings = settings or RenderSettings()
        self._tmp = Path(tempfile.mkdtemp(prefix="scenegen_bpy_"))
        self._key = None
        self._objects: list[tuple] = []  # (bpy object, scene Item) for items that move
        self._cams: list = []
        self.cycles_seconds = 0.0  # time spent inside bpy.ops.render.render, for bench.py

    def build(self, scene: Scene) -> None:
        cam0 = scene.cameras[0]
        self._bsc = _reset(self.settings, cam0.width, cam0.height, self._tmp)
        mats: dict[str, object] = {}
        meshes: dict[str, object] = {}
        self._objects = []
        for it in scene.items:
            mkey = json.dumps(it.material, sort_keys=True)
            if mkey not in mats:
                mats[mkey] = _material(it.material)
            skey = json.dumps(it.shape, sort_keys=True)
            if skey not in meshes:
                meshes[skey] = _trimesh_of(it.shape)
            ob = _mesh_object(it.name, meshes[skey], mats[mkey], it.instance_id)
            ob.matrix_world = Matrix(it.pose(0).tolist())
            if len(it.poses) > 1:
                self._objects.append((ob, it))
        for k, li in enumerate(scene.lights):
            data = bpy.data.lights.new(f"light{k}", type="AREA")
            data.energy = li["power"]
            data.size = li["size"]
            data.color = li["color"]
            ob = bpy.data.objects.new(f"light{k}", data)
            ob.location = li["position"]  # area lights emit along their local -Z: down
            self._bsc.collection.objects.link(ob)
        world = bpy.data.worlds.new("world")
        world.use_nodes = True
        bg = world.node_tree.nodes["Background"]
        bg.inputs["Color"].default_value = (*scene.world["color"], 1.0)
        bg.inputs["Strength"].default_value = scene.world["strength"]
        self._bsc.world = world
        self._cams = []
        for c in scene.cameras:
            data = bpy.data.cameras.new(c.name)
            _set_intrinsics(data, c.K_np, c.width, c.height, c.name)
            ob = bpy.data.objects.new(c.name, data)
            ob.matrix_world = Matrix((c.T_np @ CV_TO_BLENDER_CAM).tolist())
            self._bsc.collection.objects.link(ob)
            self._cams.append(ob)
        self._view = bpy.data.objects.new("view", bpy.data.cameras.new("view"))  # render_view's camera
        self._bsc.collection.objects.link(self._view)
        self._key = id(scene), scene.seed

    def render(self, scene: Scene, frame_index: int, camera_index: int = 0) -> dict:
        self._pose(scene, frame_index)
        cam = scene.cameras[camera_index]
        self._resolution(cam.width, cam.height)
        self._bsc.camera = self._cams[camera_index]
        self._render()
        return self._read(cam.K_np, cam.T_np)

    def render_view(self, scene: Scene, frame_index: int, camera_index: int, K, width: int, height: int) -> dict:
        """A camera of the scene at its pose with other intrinsics and size: a zoomed view of
        part of its image (the crop mode, scenegen/crops.py). Returns the layers of `render`,
        with this K."""
        self._pose(scene, frame_index)
        K = np.asarray(K, float)
        _set_intrinsics(self._view.data, K, width, height, "view")
        self._view.matrix_world = self._cams[camera_index].matrix_world.copy()
        self._resolution(width, height)
        self._bsc.camera = self._view
        self._render()
        return self._read(K, scene.cameras[camera_index].T_np)

    def _pose(self, scene: Scene, frame_index: int) -> None:
        if self._key != (id(scene), scene.seed):
            self.build(scene)
        for ob, it in self._objects:
            ob.matrix_world = Matrix(it.pose(frame_index).tolist())

    def _resolution(self, width: int, height: int) -> None:
        r = self._bsc.render
        if (r.resolution_x, r.resolution_y) != (int(width), int(height)):
            r.resolution_x, r.resolution_y = int(width), int(height)

    def _render(self) -> None:
        for f in self._tmp.glob("*"):
            f.unlink()
        t = time.perf_counter()
        with _quiet_stdout():
            bpy.ops.render.render(write_still=True)
        self.cycles_seconds += time.perf_counter() - t

    def _read(self, K: np.ndarray, T_world_cam: np.ndarray) -> dict:
        bgr = cv2.imread(str(self._tmp / "rgb.png"), cv2.IMREAD_COLOR)
        depth = cv2.imread(str(self._tmp / "depth0001.exr"), cv2.IMREAD_UNCHANGED)
        index = cv2.imread(str(self._tmp / "index0001.exr"), cv2.IMREAD_UNCHANGED)
        if bgr is None or depth is None or index is None:
            raise RuntimeError(f"Blender did not write the expected layers into {self._tmp}: "
                               f"{sorted(p.name for p in self._tmp.glob('*'))}")
        depth = (depth[..., 0] if depth.ndim == 3 else depth).astype(np.float32)
        depth[~np.isfinite(depth) | (depth > NO_HIT_DEPTH)] = 0.0
        index = index[..., 0] if index.ndim == 3 else index
        return {
            "rgb": np.ascontiguousarray(bgr[..., ::-1]),
            "depth": depth,
            "instance": np.rint(index).astype(np.int32),
            "K": np.array(K, float),
            "T_world_cam": np.array(T_world_cam, float),
        }


def render(scene: Scene, frame_index: int, settings: RenderSettings | None = None, camera_index: int = 0,
           renderer: BlenderRenderer | None = None) -> dict:
    """Render one camera of one frame; pass a BlenderRenderer to reuse its built scene."""
    return (renderer or BlenderRenderer(settings)).render(scene, frame_index, camera_index)
