"""Recordings (BEHAVE layout, scenegen.recording) as a keypoint dataset of one class.

    python -m scenegen.dataset from-recordings --class chair --recordings cache/recordings_train \
        --out cache/datasets/chair_rec [--split train]

The recordings' corner-camera views (small, far, partly hidden objects, seated people) are
what the keypoint datasets' views lack; this writes them in docs/dataset_format.md's layout, so
the keypoint trainer takes them as one more root (`data.extra_roots`) and `validate` checks
them. Every camera frame with at least one labelled object of the class becomes an image (its
JPEG copied as it is); annotations follow scenegen.labels' rules (the same visible-pixel and
visible-keypoint minimums) from the recording's own labels: instance masks, objects_gt.json's
poses and 2D keypoints (labelled with the symmetry rule when the recording was made).
Masks (edgemap.masks): the class's objects keep their ids (1..999), persons are 1000, objects of
other classes 2000 + id, so that the other class never counts as this one; the static scene's
ids stay as recorded (images of frames whose objects_gt.json says `static_labels` say so too). Depth: the recording's
(with its simulated sensor noise; images say `depth_noise`). Writes are atomic and the
annotation file comes last, so a cut-off conversion is simply run again.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

import scenegen
from edgemap import behave, geometry, masks
from edgemap.fileio import atomic_write_bytes
from edgemap.objects import load_object
from scenegen import coco
from scenegen.labels import REF_PIXELS, annotation, labelled_pose

PERSON_ID, OTHER_CLASS_ID0 = masks.PERSONS[0], masks.OTHERS[0]


def frame_annotations(cls: str, seq: behave.Sequence, fp: behave.FramePaths, k: int, inst: np.ndarray,
                      models: dict, lab_cfg: dict) -> list[dict]:
    """Annotations (ids not yet assigned) of the objects of `cls` in camera k of one frame."""
    cam = seq.cameras[k]
    T_cam_world = geometry.invert_T(cam.T_world_cam)
    h, w = inst.shape
    min_px = lab_cfg["min_pixels"] * (h * w) / REF_PIXELS
    out = []
    for o in behave.load_objects_gt(fp.objects_gt)["objects"]:
        kp = o["keypoints_2d"].get(k)
        if o["class"] != cls or kp is None:
            continue
        own = inst == int(o["instance_id"])
        kp = np.asarray(kp, float)
        v = kp[:, 2].astype(int)
        area = int(own.sum())
        if area < min_px or int((v > 0).sum()) < int(lab_cfg["min_keypoints"]):
            continue
        model = models.setdefault(o["name"], load_object(seq.root / "object" / o["name"]))
        T_lab, kp_world, sym = labelled_pose(model, np.asarray(o["T_world_object"], float), cam.T_world_cam[:3, 3])
        out.append(annotation(model, own, kp[:, :2], v, T_cam_world, T_lab, kp_world, sym, int(o["instance_id"]),
                              str(model.folder.resolve())))
    return out


def class_mask(inst: np.ndarray, person: np.ndarray | None, keep: set[int]) -> np.ndarray:
    """Instance ids in the dataset's convention (edgemap.masks): `keep` ids and the static
    scene's as they are, persons 1000, every other object 2000 + id."""
    other = masks.is_target(inst) & ~np.isin(inst, list(keep))
    out = np.where(other, OTHER_CLASS_ID0 + inst.astype(np.int32), inst)
    if person is not None:
        out[person & (out == 0)] = PERSON_ID
    return out.astype(np.uint16)


def convert(cls: str, recordings: Path, out: Path, split: str, lab_cfg: dict) -> Path:
    """Write the dataset; returns the annotation file."""
    images, anns, models = [], [], {}
    seqs = behave.find_sequences(Path(recordings))
    todo = [(seq_dir, behave.load_sequence(seq_dir)) for seq_dir in seqs]
    total = sum(len(s.frames) * len(s.cameras) for _, s in todo)
    bar = tqdm(total=total, desc=f"from-recordings {cls}", unit="image")
    for seq_dir, seq in todo:
        for fp in seq.frames:
            for k in sorted(seq.cameras):
                bar.update(1)
                if fp.objects_gt is None or fp.instance_mask.get(k) is None:
                    continue
                inst = behave.load_instance_mask(fp.instance_mask[k])
                found = frame_annotations(cls, seq, fp, k, inst, models, lab_cfg)
                if not found:
                    continue
                img_id = len(images) + 1
                paths = coco.layer_paths(out, split, img_id)
                atomic_write_bytes(paths["rgb"], fp.color[k].read_bytes())  # the JPEG as recorded
                atomic_write_bytes(paths["depth"], fp.depth[k].read_bytes())  # uint16 mm PNG, the same encoding
                mask = class_mask(inst, behave.load_mask(fp.person_mask.get(k)), {a["instance_id"] for a in found})
                atomic_write_bytes(paths["mask"], coco.encode(".png", mask))
                cam = seq.cameras[k]
                entry = coco.image_entry(img_id, split, cam.width, cam.height, cam.K, cam.T_world_cam, -1, -1,
                                         len(images), k, "recording")
                entry.update(source=str(fp.color[k]), depth_noise=True)
                if behave.load_objects_gt(fp.objects_gt)[masks.STATIC_LABELS_KEY]:
                    entry[masks.STATIC_LABELS_KEY] = True
                images.append(entry)
                for a in found:
                    a.update(id=coco.annotation_id(img_id, a["instance_id"]), image_id=img_id)
                    anns.append(a)
    bar.close()
    info = {"description": f"edgemap {cls} keypoints from recordings ({split})", "generator": "scenegen.recording_coco",
            "generator_version": scenegen.__version__, "recordings": [str(s) for s in seqs], "split": split,
            "scenes": len(seqs)}
    path = coco.write_annotations(coco.annotations_path(out, split), cls, images, anns, info)
    print(f"{path}: {len(images)} images, {len(anns)} annotations from {len(seqs)} sequences")
    return path
