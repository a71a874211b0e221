"""The allocentric semantic map of the static scene (docs/backend.md, docs/formats/static_map.md).

Geometry: Open3D's voxel block grid (open3d.t.geometry.VoxelBlockGrid), a hashed TSDF; each
StaticPacket (a sensor's labelled low-resolution depth, objects and people cleared) is
integrated from its camera's pose. What this module adds to Open3D:

- Free-space carving: Open3D integrates only the blocks it is given, and its own block
  finder gives those near the measured surface. Here the blocks the sensor's rays pass through
  on their way to the surface are added where the grid already holds them, so a surface that
  is gone (a chair moved away) is overwritten with free space (TSDF +1) instead of staying.
- A weight cap: every voxel's TSDF weight is clipped to `weight_cap` after each integration,
  so fresh evidence outweighs old evidence within a few packets (no ghost lasts).
- Class evidence: Open3D's grid integrates TSDF and colour only, and has no label channel.
  The classes are carried in its colour channel instead: the integrated "colour" image is the
  one-hot code of floor, wall and ceiling (other: all zero), so each voxel holds the weighted
  share of its observations that saw each class, updated with the same weights (and cap) as
  its TSDF; the class is the largest share, "other" being one minus their sum. Every voxel
  a view updates gets the class of the pixel it projects into, as dense as the geometry.
- Occupied voxels: the voxels where the TSDF changes sign to a neighbour (the smaller |TSDF|
  of the pair), observed with at least `min_weight`; Open3D's extract_point_cloud refuses a
  grid with extra attributes and gives surface points, not voxels.
- Pixels inside the boxes of tracked objects (except floor pixels) are not integrated, and the
  occupied voxels inside them are left out of the map: no voxel of a tracked object.

open3d is imported here only, when a StaticMap is made.
"""
from __future__ import annotations

import io
import json
import logging
from pathlib import Path

import numpy as np

from edgemap import geometry
from edgemap.fileio import atomic_write_bytes, atomic_write_text
from runtime.transport import STATIC_LABELS

log = logging.getLogger(__name__)

DEFAULTS = dict(voxel_size=0.05, block_resolution=8, trunc_voxels=3.0, weight_cap=5.0, min_weight=1.0,
                depth_max=8.0, object_margin=0.05, views_per_frame_set=1, write_period_s=10.0,
                state_period_s=10.0)
FLOOR = STATIC_LABELS.index("floor")
# The one-hot "colour" of each class (other: none) and the class of each column of [other, code].
_CODED = ("floor", "wall", "ceiling")
CODES = np.zeros((len(STATIC_LABELS), 3), np.float32)
for _i, _name in enumerate(_CODED):
    CODES[STATIC_LABELS.index(_name), _i] = 1.0
CLASS_OF_CODE = np.array([STATIC_LABELS.index("other")] + [STATIC_LABELS.index(n) for n in _CODED], np.uint8)
_OFFSET = 1 << 20  # voxel indices are packed into one int64 (21 bits per axis, +- 52 km at 5 cm)


class StaticMapError(ValueError):
    pass


def _pack(idx: np.ndarray) -> np.ndarray:
    i = idx.astype(np.int64) + _OFFSET
    return (i[:, 0] << 42) | (i[:, 1] << 21) | i[:, 2]


class StaticMap:
    def __init__(self, voxel_size: float = 0.05, block_resolution: int = 8, trunc_voxels: float = 3.0,
                 weight_cap: float = 5.0, min_weight: float = 1.0, depth_max: float = 8.0,
                 object_margin: float = 0.05, block_count: int = 1000, grid=None, **_scheduling):
        """The backend.static_map settings; the scheduling ones (views_per_frame_set, write and
        state periods) are the Backend's and are ignored here. grid: a loaded grid (load)."""
        import open3d as o3d
        import open3d.core as o3c

        self._o3d, self._o3c = o3d, o3c
        self.voxel_size, self.res = float(voxel_size), int(block_resolution)
        self.trunc, self.weight_cap, self.min_weight = float(trunc_voxels), float(weight_cap), float(min_weight)
        self.depth_max, self.object_margin = float(depth_max), float(object_margin)
        self.grid = grid if grid is not None else o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=((1), (1), (3)), voxel_size=self.voxel_size,
            block_resolution=self.res, block_count=block_count, device=o3c.Device("CPU:0"))
        self.packets = 0  # views integrated
        self.last_blocks = 0  # blocks the last view integrated

    # ----- integration
    def integrate(self, depth_m: np.ndarray, labels: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
                  boxes=()) -> None:
        """One sensor view: (H, W) depth in metres (0: unknown), (H, W) labels, its K and pose.
        boxes: (T_world_object, lo, hi) of tracked objects; their pixels (but floor) are left out."""
        o3c = self._o3c
        depth = np.where(np.isfinite(depth_m) & (depth_m > 0) & (depth_m <= self.depth_max), depth_m, 0)
        v, u = np.nonzero(depth > 0)
        pts = geometry.transform_points(T_world_cam, _rays(u, v, depth[v, u], K))
        inside = self.in_boxes(pts, boxes) & (labels[v, u] != FLOOR)
        if inside.any():
            depth[v[inside], u[inside]] = 0
            v, u, pts = v[~inside], u[~inside], pts[~inside]
        if not len(pts):
            return
        image = self._o3d.t.geometry.Image(o3c.Tensor(depth.astype(np.float32)))  # metres, float with a float "colour"
        Kt, Et = o3c.Tensor(np.asarray(K, np.float64)), o3c.Tensor(geometry.invert_T(T_world_cam))
        blocks = self.grid.compute_unique_block_coordinates(image, Kt, Et, 1.0, self.depth_max, self.trunc)
        blocks = np.concatenate([blocks.numpy(), self._free_blocks(depth, K, T_world_cam)])
        blocks = blocks[np.unique(_pack(blocks), return_index=True)[1]].astype(np.int32)
        self.last_blocks = len(blocks)
        onehot = self._o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(CODES[labels])))
        self.grid.integrate(o3c.Tensor(blocks), image, onehot, Kt, Kt, Et, 1.0, self.depth_max, self.trunc)
        w = self.grid.attribute("weight").numpy()  # a view: the clip writes into the grid
        np.minimum(w, self.weight_cap, out=w)
        self.packets += 1

    def _free_blocks(self, depth: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
        """The grid's existing blocks that lie (partly) in front of the measured surface in
        this view: the only blocks where a surface that has gone can still be. Each block's
        centre is projected into the depth image; a block whose nearest corner is closer
        than the depth there is in the rays' way."""
        hm = self.grid.hashmap()
        keys = hm.key_tensor().numpy()[hm.active_buf_indices().numpy().astype(np.int64)]
        if not len(keys):
            return np.zeros((0, 3), np.int32)
        size = self.voxel_size * self.res
        # Voxel samples sit at (block * res + local) * voxel_size: the block spans [b, b + size).
        centres = (keys + 0.5) * size - 0.5 * self.voxel_size
        p = geometry.transform_points(geometry.invert_T(T_world_cam), centres)
        z = p[:, 2]
        front = z > 1e-3
        u = np.full(len(p), -1, np.int64)
        v = np.full(len(p), -1, np.int64)
        u[front] = np.round(p[front, 0] / z[front] * K[0, 0] + K[0, 2]).astype(np.int64)
        v[front] = np.round(p[front, 1] / z[front] * K[1, 1] + K[1, 2]).astype(np.int64)
        h, w = depth.shape
        ok = front & (u >= 0) & (v >= 0) & (u < w) & (v < h)
        d = np.zeros(len(p))
        d[ok] = depth[v[ok], u[ok]]
        ok &= (d > 0) & (z - size * 0.87 < d)
        return keys[ok].astype(np.int32)

    # ----- the map
    def snapshot(self) -> "GridSnapshot":
        """A copy of the grid's active blocks (TSDF, weights, class shares): what the occupied
        voxels are found from, safe to read in another thread while the grid takes new views."""
        hm = self.grid.hashmap()
        buf = hm.active_buf_indices().numpy().astype(np.int64)
        keys = hm.key_tensor().numpy()[buf].astype(np.int64)

        def copy(name):  # fancy indexing copies the active blocks out of Open3D's buffer
            return self.grid.attribute(name).numpy()[buf]

        return GridSnapshot(keys, copy("tsdf")[..., 0], copy("weight")[..., 0], copy("color"), self.voxel_size,
                            self.res, self.min_weight, self.object_margin)

    def occupied(self, boxes=()) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) world centres of the occupied voxels and their (N,) labels (uint8)."""
        return self.snapshot().occupied(boxes)

    def in_boxes(self, pts: np.ndarray, boxes) -> np.ndarray:
        """Which world points lie inside any (T_world_object, lo, hi) box grown by object_margin."""
        return in_boxes(pts, boxes, self.object_margin)

    def write(self, path: str | Path, boxes=()) -> tuple[Path, int]:
        """MAP.ply (x, y, z float, label uchar per occupied voxel) and MAP.json beside it,
        both atomically; returns (path, voxel count)."""
        return self.snapshot().write(path, boxes)[:2]

    # ----- restart
    def save(self, path: str | Path) -> Path:
        """The grid (TSDF, weights, class shares) in Open3D's .npz, written atomically (what
        the backend's state writer does with a snapshot, GridSnapshot.save)."""
        return self.snapshot().save(path)

    @classmethod
    def load(cls, path: str | Path, **cfg) -> "StaticMap":
        import open3d as o3d

        path = Path(path)
        try:
            grid = o3d.t.geometry.VoxelBlockGrid.load(str(path))
            names = set(np.load(path).keys())
        except Exception as e:  # Open3D raises RuntimeError, numpy ValueError/OSError
            raise StaticMapError(f"{path}: not a static map state file ({e}); delete it to start fresh") from None
        if "attr_name_color" not in names:
            raise StaticMapError(f"{path}: field 'color' (the class shares) is missing: not a static map state file")
        want = float(cfg.get("voxel_size", DEFAULTS["voxel_size"]))
        have = float(np.asarray(np.load(path)["voxel_size"]).reshape(-1)[0])
        if abs(have - want) > 1e-9:
            raise StaticMapError(f"{path}: field 'voxel_size' is {have}, the config asks for {want}; "
                                 "delete the file or use its voxel size")
        return cls(**cfg, grid=grid)


class GridSnapshot:
    """The active blocks of a StaticMap's grid, copied (StaticMap.snapshot): keys (B, 3) block
    coordinates, tsdf and weight (B, res, res, res), share (B, res, res, res, 3) the class
    shares x 255 (Open3D's colour scale). Open3D's voxel order inside a block is z, y, x
    (voxel_coordinates_and_flattened_indices gives the same centres: test_staticmap)."""

    def __init__(self, keys, tsdf, weight, share, voxel_size, res, min_weight, object_margin):
        self.keys, self.tsdf, self.weight, self.share = keys, tsdf, weight, share
        self.voxel_size, self.res, self.min_weight, self.object_margin = voxel_size, res, min_weight, object_margin

    def voxel_indices(self) -> np.ndarray:
        """(B * res^3, 3) integer voxel coordinates (centre = index * voxel_size), in the order
        of the flattened tsdf / weight / share."""
        r = np.arange(self.res)
        zz, yy, xx = np.meshgrid(r, r, r, indexing="ij")
        local = np.stack([xx, yy, zz], -1).reshape(1, -1, 3)
        return (self.keys[:, None, :] * self.res + local).reshape(-1, 3)

    def occupied(self, boxes=()) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) world centres of the occupied voxels and their (N,) labels (uint8): voxels
        where the TSDF changes sign to a neighbour (the one of the pair nearer the surface),
        both seen with at least min_weight; those inside the boxes (floor excepted) left out."""
        idx = self.voxel_indices()
        keys = _pack(idx)
        order = np.argsort(keys)
        keys, idx = keys[order], idx[order]
        tsdf = self.tsdf.reshape(-1)[order]
        seen = self.weight.reshape(-1)[order] >= self.min_weight
        occ = np.zeros(len(keys), bool)
        for step in np.eye(3, dtype=np.int64):
            j, has = _lookup(keys, idx + step)
            a = np.flatnonzero(has & seen & seen[j] & (np.sign(tsdf) != np.sign(tsdf[j])))
            b = j[a]
            nearer = np.abs(tsdf[a]) <= np.abs(tsdf[b])
            occ[a[nearer]] = True
            occ[b[~nearer]] = True
        share = self.share.reshape(-1, 3)[order[occ]] / 255.0
        centres, labels = idx[occ] * self.voxel_size, _labels(share)
        keep = ~(in_boxes(centres, boxes, self.object_margin) & (labels != FLOOR))
        return centres[keep], labels[keep]

    def write(self, path: str | Path, boxes=()) -> tuple[Path, int, tuple[np.ndarray, np.ndarray]]:
        """MAP.ply and MAP.json of the occupied voxels, atomically: (path, voxel count, (centres, labels))."""
        centres, labels = self.occupied(boxes)
        path = Path(path)
        write_map(path, centres, labels, self.voxel_size)
        return path, len(centres), (centres, labels)

    def save(self, path: str | Path) -> Path:
        """The blocks as the .npz that Open3D's VoxelBlockGrid.save writes and .load reads
        (block keys, one value array per attribute in attr_names order, each attribute's
        index, the device, block resolution and voxel size; test_staticmap checks it against
        Open3D's own file), written with an atomic, fsynced write. Written here, not by Open3D:
        Open3D saves a live grid only, which the loop would have to stop integrating into while
        it is written; this saves the snapshot, in any thread."""
        buf = io.BytesIO()
        np.savez(buf, value_000=self.tsdf[..., None], value_001=self.weight[..., None], value_002=self.share,
                 key=self.keys.astype(np.int32), attr_name_tsdf=np.array([0], np.int32),
                 attr_name_weight=np.array([1], np.int32), attr_name_color=np.array([2], np.int32),
                 **{"CPU:0": np.array(0, np.uint8)}, block_resolution=np.array([self.res], np.int64),
                 voxel_size=np.array([self.voxel_size], np.float32))
        return atomic_write_bytes(path, buf.getbuffer())


def _labels(share: np.ndarray) -> np.ndarray:
    """The class of each voxel: the largest of its class shares (the one-hot colour channel),
    "other" being the rest."""
    full = np.concatenate([1.0 - share.sum(1, keepdims=True), share], axis=1)
    return CLASS_OF_CODE[np.argmax(full, axis=1)]


def in_boxes(pts: np.ndarray, boxes, margin: float) -> np.ndarray:
    """Which world points lie inside any (T_world_object, lo, hi) box grown by `margin`."""
    inside = np.zeros(len(pts), bool)
    for T, lo, hi in boxes:
        p = geometry.transform_points(geometry.invert_T(T), pts)
        inside |= np.all((p >= np.asarray(lo) - margin) & (p <= np.asarray(hi) + margin), axis=1)
    return inside


def _lookup(keys: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions in the sorted `keys` of the voxels `idx` (clipped) and whether each is there."""
    want = _pack(idx)
    j = np.minimum(np.searchsorted(keys, want), max(len(keys) - 1, 0))
    return j, (keys[j] == want) if len(keys) else np.zeros(len(idx), bool)


def _rays(u, v, z, K) -> np.ndarray:
    return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)


def write_map(path: Path, centres: np.ndarray, labels: np.ndarray, voxel_size: float) -> None:
    """Binary PLY written here: the spec fixes `label` as uchar, and the PLY writers at hand
    (trimesh, Open3D) choose their own types for extra vertex properties."""
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(centres)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar label\nend_header\n").encode()
    rows = np.zeros(len(centres), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "u1")])
    rows["x"], rows["y"], rows["z"], rows["label"] = centres[:, 0], centres[:, 1], centres[:, 2], labels
    atomic_write_bytes(path, header + rows.tobytes())
    atomic_write_text(path.with_suffix(".json"), json.dumps({"voxel_size": voxel_size, "labels": list(STATIC_LABELS)}))


def read_map(path: str | Path) -> tuple[np.ndarray, np.ndarray, dict]:
    """(centres, labels, MAP.json) of a MAP.ply written by write_map (binary little endian,
    these four properties); a FieldError-style ValueError naming the file otherwise."""
    path = Path(path)
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise StaticMapError(f"{path}: not a PLY file")
    head = data[:end].decode("ascii", "replace").split("\n")
    n = next((int(h.split()[2]) for h in head if h.startswith("element vertex")), None)
    if n is None or "format binary_little_endian 1.0" not in head:
        raise StaticMapError(f"{path}: field 'element vertex' missing or not binary little endian")
    rows = np.frombuffer(data, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "u1")], count=n,
                         offset=end + len(b"end_header\n"))
    meta = json.loads(path.with_suffix(".json").read_text())
    return np.stack([rows["x"], rows["y"], rows["z"]], 1).astype(float), rows["label"].copy(), meta
