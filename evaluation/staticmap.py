"""The static map (MAP.ply, docs/formats/static_map.md) against a recording's ground truth.

    python -m evaluation.staticmap --map MAP.ply --source SEQ [--object DIR ...] [--out FIGURES.json]

Ground truth: the recording's own depth with its ground-truth object, instance and person
masks removed (grown by `--mask-margin-px`), from every camera and frame, in the world frame
(what the cameras see of the static scene), kept where at least `--min-points` depth points
fall in a voxel (single noisy pixels are no surface). Figures:

- precision: the share of map voxels within `--tolerance` (10 cm) of a ground-truth point;
- recall: the share of ground-truth voxels with a map voxel within `--tolerance`;
- floor: of the map voxels within one voxel of the floor plane (floor.json), the share
  labelled floor (`floor_recall`); of those labelled floor, the share that lie there
  (`floor_precision`);
- ghosts: map voxels more than 1.5 voxels above the floor plane (without a floor plane: not
  labelled floor) inside the box of an object at its first pose, where the object has moved
  at least `--moved` m by the last frame and is not there any more;
- object_voxels: such voxels inside any object's box at the last frame;
- walls, with the generator's scene.json beside the recording: of the voxels on a wall (within
  one voxel of the room's side planes), the share labelled wall (`wall_recall`), and of those
  labelled wall the share on a wall (`wall_precision`).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

from edgemap import geometry, masks
from edgemap.fileio import atomic_write_text


def read_map(path: Path) -> tuple[np.ndarray, np.ndarray, list[str], float]:
    """(centres, labels, label names, voxel size) of MAP.ply and MAP.json, read with trimesh
    (any PLY reader will do: the format asks for no more)."""
    import trimesh

    cloud = trimesh.load(str(path), process=False)
    raw = cloud.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    if raw is None or "label" not in raw.dtype.names:
        raise ValueError(f"{path}: field 'label' missing from the PLY vertices")
    meta = json.loads(path.with_suffix(".json").read_text())
    if not isinstance(meta.get("labels"), list) or not isinstance(meta.get("voxel_size"), (int, float)):
        raise ValueError(f"{path.with_suffix('.json')}: fields 'labels' (list) and 'voxel_size' (number) are required")
    return np.asarray(cloud.vertices, float).reshape(-1, 3), raw["label"].reshape(-1).astype(int), meta["labels"], \
        float(meta["voxel_size"])


def static_ground_truth(seq_dir: Path, objects, voxel: float, margin_px: int, min_points: int,
                        max_depth: float) -> tuple[np.ndarray, list, np.ndarray | None]:
    """(M, 3) world centres of the voxels where the cameras see the static scene, the objects'
    ground-truth poses per frame ({name: T} each), and the floor plane."""
    from edgemap import behave
    from runtime.sources import BehaveSource

    seq = behave.load_sequence(seq_dir)
    keys, poses = [], {}
    for cam in sorted(seq.cameras):
        for f in BehaveSource(seq_dir, cam, objects):
            gone = np.zeros(f.depth_m.shape, bool)
            for m in (f.instance_mask is not None and masks.is_target(f.instance_mask), f.person_mask, f.object_mask):
                if m is not None and m is not False:
                    gone |= m
            gone = cv2.dilate(gone.astype(np.uint8), np.ones((2 * margin_px + 1,) * 2, np.uint8)) > 0
            ok = (f.depth_m > 0) & (f.depth_m <= max_depth) & ~gone
            v, u = np.nonzero(ok)
            z = f.depth_m[v, u].astype(float)
            if f.pointcloud_table is not None:
                rays = f.pointcloud_table[v, u]
                pc = np.stack([rays[:, 0] * z, rays[:, 1] * z, z], 1)
            else:
                pc = np.stack([(u - f.K[0, 2]) / f.K[0, 0] * z, (v - f.K[1, 2]) / f.K[1, 1] * z, z], 1)
            keys.append(np.round(geometry.transform_points(f.T_world_cam, pc) / voxel).astype(np.int64))
            poses.setdefault(f.stamp, {}).update({g.name: g.T_world_object for g in f.gt_objects})
    idx, counts = np.unique(np.concatenate(keys), axis=0, return_counts=True)
    return idx[counts >= min_points] * voxel, [poses[s] for s in sorted(poses)], seq.floor_world


def evaluate(map_path: Path, seq_dir: Path, objects, tolerance: float = 0.10, margin_px: int = 2,
             min_points: int = 3, moved: float = 0.10, max_depth: float = 8.0) -> dict:
    centres, labels, names, voxel = read_map(map_path)
    gt, poses, floor = static_ground_truth(seq_dir, objects, voxel, margin_px, min_points, max_depth)
    out = dict(map=str(map_path), source=str(seq_dir), voxels=len(centres), gt_voxels=len(gt), tolerance_m=tolerance)
    if len(centres) and len(gt):
        d_map, _ = cKDTree(gt).query(centres, distance_upper_bound=tolerance)
        d_gt, _ = cKDTree(centres).query(gt, distance_upper_bound=tolerance)
        out["precision"] = float(np.isfinite(d_map).mean())
        out["recall"] = float(np.isfinite(d_gt).mean())
    out["labels"] = {n: int((labels == i).sum()) for i, n in enumerate(names)}
    is_floor = labels == names.index("floor") if "floor" in names else np.zeros(len(labels), bool)
    if floor is not None and len(centres):
        h = centres @ floor[:3] + floor[3]
        near = np.abs(h) <= voxel
        out["floor_recall"] = float(is_floor[near].mean()) if near.any() else None
        out["floor_precision"] = float((np.abs(h[is_floor]) <= 2 * voxel).mean()) if is_floor.any() else None
    out.update(wall_figures(seq_dir, centres, labels, names, voxel))
    # Ghosts and object voxels by geometry: above the floor's voxel layers (whatever their label).
    above = (centres @ floor[:3] + floor[3] > 1.5 * voxel) if floor is not None else ~is_floor
    by_name = {m.name: m for m in objects}
    out["ghosts"], out["object_voxels"], out["moved_objects"] = 0, 0, []
    if poses:
        first, last = poses[0], poses[-1]
        for name, T_last in last.items():
            m = by_name.get(name)
            if m is None:
                continue
            lo, hi = m.mesh.bounds
            now = _in_box(centres, T_last, lo, hi) & above
            out["object_voxels"] += int(now.sum())
            T0 = first.get(name)
            if T0 is not None and np.linalg.norm(T0[:3, 3] - T_last[:3, 3]) >= moved:
                ghost = _in_box(centres, T0, lo, hi) & ~now & above
                out["ghosts"] += int(ghost.sum())
                out["moved_objects"].append(name)
    return out


def wall_figures(seq_dir: Path, centres, labels, names, voxel: float) -> dict:
    """With the generator's scene.json (the room spans [0, width] x [0, depth], walls on its
    four sides): of the voxels within one voxel of a wall plane (and clear of floor and
    ceiling), the share labelled wall (`wall_recall`); of those labelled wall, the share within
    two voxels of a wall plane (`wall_precision`). Empty without scene.json."""
    scene = Path(seq_dir).parent.parent / "scene.json"
    if not scene.is_file() or "wall" not in names:
        return {}
    room = json.loads(scene.read_text()).get("room", {})
    if not all(isinstance(room.get(k), (int, float)) for k in ("width", "depth", "height")):
        return {}
    x, y, z = centres.T
    d = np.min(np.abs(np.stack([x, room["width"] - x, y, room["depth"] - y])), axis=0)
    is_wall = labels == names.index("wall")
    near = (d <= voxel) & (z > 0.1) & (z < room["height"] - 0.1)
    return dict(wall_recall=float(is_wall[near].mean()) if near.any() else None,
                wall_precision=float((d[is_wall] <= 2 * voxel).mean()) if is_wall.any() else None)


def _in_box(points: np.ndarray, T: np.ndarray, lo, hi) -> np.ndarray:
    p = geometry.transform_points(geometry.invert_T(T), points)
    return np.all((p >= lo) & (p <= hi), axis=1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m evaluation.staticmap", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--map", required=True, type=Path, help="MAP.ply (MAP.json beside it)")
    ap.add_argument("--source", required=True, help="the recording's sequence folder")
    ap.add_argument("--object", dest="objects", action="append", default=[], metavar="DIR",
                    help="object folders (default: the sequence's objects.json)")
    ap.add_argument("--tolerance", type=float, default=0.10, help="m (default 0.10)")
    ap.add_argument("--mask-margin-px", type=int, default=2)
    ap.add_argument("--min-points", type=int, default=3)
    ap.add_argument("--moved", type=float, default=0.10, help="m an object must move to count its ghosts")
    ap.add_argument("--out", type=Path, default=None, help="write the figures as JSON")
    args = ap.parse_args(argv)
    from evaluation.evaluate import sequence_objects
    from runtime.launch import resolve_sequence

    seq = resolve_sequence(args.source)
    try:
        figures = evaluate(args.map, seq, sequence_objects(seq, args.objects), args.tolerance, args.mask_margin_px,
                           args.min_points, args.moved)
    except (ValueError, FileNotFoundError) as e:
        print(f"evaluation.staticmap: error: {e}", file=sys.stderr)
        return 2
    text = json.dumps(figures, indent=1)
    print(text)
    if args.out:
        atomic_write_text(args.out, text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
