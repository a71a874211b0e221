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
  labelled wall the share on a wall (`wall_precision`);
- labels against the masks, where the recording's frames say `static_labels` (their instance
  masks carry the static scene's ids, edgemap/masks.py: floor, wall, ceiling, furniture and
  clutter): the same back-projected depth with each pixel's class, one class per voxel (the
  majority of its pixels, at least `--min-points` of them). Each map voxel within `--tolerance`
  of such a voxel is scored against the nearest one's class, each class against the map label
  it is learned as (floor, wall, ceiling; furniture and clutter: `other`): `label_confusion`
  (mask class -> map label -> map voxels), `label_accuracy` (the share of those voxels with
  their class's label), and per class in `class_figures`: `precision` (of the map voxels
  labelled with the class's label, the share on that class), `recall` (of the map voxels on
  the class, the share with its label), `coverage` (of the class's voxels, the share with a
  map voxel within `--tolerance`, any label), the class's voxels and the map voxels on it.
  Absent when no frame has static labels.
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


# The static scene's mask classes (edgemap.masks: floor, wall, ceiling, furniture), in order.
MASK_CLASSES = tuple(masks.STATIC_CLASSES)


def map_label_of(names: list[str]) -> list[int | None]:
    """The map label (index into MAP.json's `labels`) each mask class is scored against: the
    segmentation class it is learned as where the map has that name (floor, wall, ceiling),
    else `other` (furniture and clutter are no class of their own in the map); None when the
    map has neither."""
    out = []
    for cls in MASK_CLASSES:
        seg = masks.STATIC_CLASSES[cls][1]
        name = seg if seg in names else ("other" if "other" in names else None)
        out.append(None if name is None else names.index(name))
    return out


def mask_classes(ids: np.ndarray) -> np.ndarray:
    """Index into MASK_CLASSES of each static mask id, -1 for any other id."""
    out = np.full(ids.shape, -1, np.int64)
    for i, cls in enumerate(MASK_CLASSES):
        out[masks.in_range(ids, masks.STATIC_CLASSES[cls][0])] = i
    return out


def majority_voxels(keys: np.ndarray, classes: np.ndarray, min_points: int) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) voxel keys with at least min_points points and each one's most frequent class
    (ties: the lower class index)."""
    if not len(keys):
        return np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    rows, counts = np.unique(np.c_[keys, classes], axis=0, return_counts=True)  # sorted: voxel, then class
    _, voxel = np.unique(rows[:, :3], axis=0, return_inverse=True)
    voxel = voxel.reshape(-1)
    total = np.bincount(voxel, weights=counts)
    order = np.lexsort((-counts, voxel))  # by voxel, the largest count first (stable: lower class on ties)
    first = order[np.r_[True, voxel[order][1:] != voxel[order][:-1]]]
    keep = total[voxel[first]] >= min_points
    return rows[first[keep], :3], rows[first[keep], 3]


def _has_static_labels(fp) -> bool:
    from edgemap import behave

    return fp.objects_gt is not None and behave.load_objects_gt(fp.objects_gt)[masks.STATIC_LABELS_KEY]


def static_ground_truth(seq_dir: Path, objects, voxel: float, margin_px: int, min_points: int,
                        max_depth: float) -> tuple[np.ndarray, list, np.ndarray | None, tuple | None]:
    """(M, 3) world centres of the voxels where the cameras see the static scene, the objects'
    ground-truth poses per frame ({name: T} each), the floor plane, and the voxels labelled by
    the masks: ((L, 3) centres, (L,) index into MASK_CLASSES), None when no frame has static labels."""
    from edgemap import behave
    from runtime.sources import BehaveSource

    seq = behave.load_sequence(seq_dir)
    labelled = [_has_static_labels(fp) for fp in seq.frames]
    keys, poses, lkeys, lclasses = [], {}, [], []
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
            if labelled[f.seq] and f.instance_mask is not None:
                cls = mask_classes(f.instance_mask[v, u])
                lkeys.append(keys[-1][cls >= 0])
                lclasses.append(cls[cls >= 0])
    idx, counts = np.unique(np.concatenate(keys), axis=0, return_counts=True)
    by_class = None
    if lkeys:
        lidx, lcls = majority_voxels(np.concatenate(lkeys), np.concatenate(lclasses), min_points)
        by_class = (lidx * voxel, lcls)
    return idx[counts >= min_points] * voxel, [poses[s] for s in sorted(poses)], seq.floor_world, by_class


def evaluate(map_path: Path, seq_dir: Path, objects, tolerance: float = 0.10, margin_px: int = 2,
             min_points: int = 3, moved: float = 0.10, max_depth: float = 8.0) -> dict:
    centres, labels, names, voxel = read_map(map_path)
    gt, poses, floor, by_class = static_ground_truth(seq_dir, objects, voxel, margin_px, min_points, max_depth)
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
    if by_class is not None:
        out.update(label_figures(centres, labels, names, *by_class, tolerance))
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


def label_figures(centres: np.ndarray, labels: np.ndarray, names: list[str], gt_centres: np.ndarray,
                  gt_classes: np.ndarray, tolerance: float) -> dict:
    """The map's labels against the voxels the masks label (module docstring: label_confusion,
    label_accuracy, class_figures)."""
    target = map_label_of(names)
    want = np.array([-1 if t is None else t for t in target], np.int64)
    matched = np.zeros(len(centres), bool)
    g = np.zeros(0, np.int64)
    if len(centres) and len(gt_centres):
        d, j = cKDTree(gt_centres).query(centres, distance_upper_bound=tolerance)
        matched = np.isfinite(d)
        g = gt_classes[j[matched]]
    m = labels[matched]
    covered = np.zeros(len(gt_centres), bool)
    if len(centres) and len(gt_centres):
        covered = np.isfinite(cKDTree(centres).query(gt_centres, distance_upper_bound=tolerance)[0])
    confusion, figures = {}, {}
    for c, cls in enumerate(MASK_CLASSES):
        on = g == c
        confusion[cls] = {n: int((m[on] == k).sum()) for k, n in enumerate(names) if (m[on] == k).any()}
        t = target[c]
        labelled_t = m == t if t is not None else np.zeros(len(m), bool)
        ok = labelled_t & (want[g] == t) if t is not None else labelled_t
        mine = gt_classes == c
        figures[cls] = dict(map_label=None if t is None else names[t], gt_voxels=int(mine.sum()),
                            map_voxels=int(on.sum()),
                            precision=_share(ok.sum(), labelled_t.sum()), recall=_share((on & labelled_t).sum(), on.sum()),
                            coverage=_share(covered[mine].sum(), mine.sum()))
    return dict(labelled_gt_voxels=int(len(gt_centres)), label_matched_voxels=int(matched.sum()),
                label_accuracy=_share((m == want[g]).sum(), len(m)), label_confusion=confusion, class_figures=figures)


def _share(num, den) -> float | None:
    return float(num) / float(den) if den else None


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
