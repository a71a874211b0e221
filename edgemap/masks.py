"""The id ranges of the generator's per-pixel masks (docs/dataset_format.md, "Instance ids";
docs/formats/behave.md, instance masks), in one place that every writer and reader uses.

| ids | what |
|---|---|
| 0 | nothing labelled (in masks without static labels: everything that is not a target or a person) |
| 1 .. 999 | targets (objects of the dataset's class; in recordings every target object) |
| 1000 .. 1999 | persons |
| 2000 .. 2999 | not an object of the class: distractors (masks without static labels), objects of another class (datasets made from recordings) |
| 3000, 3001, 3002 | the room: floor, wall (walls, the L-shape's block, windows), ceiling |
| 3100 .. 3999 | furniture and clutter of the static scene (shelves, cabinets, boxes, plants), one id each |

An image's masks have static labels (the ids 3000 and up, and the room no longer 0) when its
record says so: `static_labels: true` in a dataset's image entry, in a recording frame's
objects_gt.json. Images rendered before the static classes have no such field; readers keep
their 0 and 2000+ pixels as "some static class, not known which" (training.segmentation).
"""
from __future__ import annotations

import numpy as np

TARGETS = (1, 1000)
PERSONS = (1000, 2000)
OTHERS = (2000, 3000)
FLOOR, WALL, CEILING = 3000, 3001, 3002
FURNITURE = (3100, 4000)
STATIC = (3000, 4000)
# The static scene's mask classes, their id ranges (end exclusive) and the segmentation class
# each is learned as (edgemap.schema.SEG_CLASSES): furniture and clutter are "background", the
# catch-all of whatever is not named.
STATIC_CLASSES = {"floor": ((FLOOR, FLOOR + 1), "floor"), "wall": ((WALL, WALL + 1), "wall"),
                  "ceiling": ((CEILING, CEILING + 1), "ceiling"), "furniture": (FURNITURE, "background")}
STATIC_LABELS_KEY = "static_labels"  # the image entry's / objects_gt.json's flag


def in_range(ids: np.ndarray, r: tuple[int, int]) -> np.ndarray:
    return (ids >= r[0]) & (ids < r[1])


def is_target(ids: np.ndarray) -> np.ndarray:
    return in_range(ids, TARGETS)


def is_person(ids: np.ndarray) -> np.ndarray:
    return in_range(ids, PERSONS)


def is_static(ids: np.ndarray) -> np.ndarray:
    return in_range(ids, STATIC)


def furniture_id(j: int) -> int:
    """The mask id of the j-th piece of furniture or clutter of a scene."""
    if not 0 <= j < FURNITURE[1] - FURNITURE[0]:
        raise ValueError(f"furniture index {j} outside the mask id range {FURNITURE}")
    return FURNITURE[0] + j


def has_static_labels(record: dict | None) -> bool:
    """Whether an image entry (or objects_gt.json document) says its masks carry the static ids."""
    return bool((record or {}).get(STATIC_LABELS_KEY, False))


def coco_mask_categories() -> list[dict]:
    """The `categories` entries, after the keypoint class's own, that name the other mask ids:
    persons and the static scene (`isthing` 0), each with the id range it covers (`mask_ids`,
    first and last) and the segmentation class it is learned as."""
    cats = [{"id": PERSONS[0], "name": "person", "supercategory": "person", "isthing": 1,
             "mask_ids": [PERSONS[0], PERSONS[1] - 1], "segmentation_class": "person"}]
    for name, ((lo, hi), seg) in STATIC_CLASSES.items():
        cats.append({"id": lo, "name": name, "supercategory": "static", "isthing": 0, "mask_ids": [lo, hi - 1],
                     "segmentation_class": seg})
    return cats
