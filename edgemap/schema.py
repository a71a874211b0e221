"""The keypoint schema of docs/formats/objects.md, in one place that every stage reads.

Nothing here may be hard-coded elsewhere: flip permutations, skeletons, sigmas and the
symmetry groups are all derived from the tables below.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SCHEMA_VERSION = "1.0"

# Quadrant order shared by both classes: front-left (+x,+y), front-right (+x,-y),
# back-right (-x,-y), back-left (-x,+y).
KEYPOINT_NAMES: dict[str, tuple[str, ...]] = {
    "chair": (
        "seat_front_left",
        "seat_front_right",
        "seat_back_right",
        "seat_back_left",
        "back_top_left",
        "back_top_right",
    ),
    "table": (
        "top_front_left",
        "top_front_right",
        "top_back_right",
        "top_back_left",
        "leg_front_left",
        "leg_front_right",
        "leg_back_right",
        "leg_back_left",
    ),
}

# Skeleton edges for drawing, 0-based, as the spec lists them.
SKELETONS: dict[str, tuple[tuple[int, int], ...]] = {
    "chair": ((0, 1), (1, 2), (2, 3), (3, 0), (3, 4), (2, 5), (4, 5)),
    "table": ((0, 1), (1, 2), (2, 3), (3, 0), (0, 4), (1, 5), (2, 6), (3, 7)),
}

# A horizontal image flip swaps these pairs.
FLIP_PAIRS: dict[str, tuple[tuple[int, int], ...]] = {
    "chair": ((0, 1), (2, 3), (4, 5)),
    "table": ((0, 1), (2, 3), (4, 5), (6, 7)),
}

OKS_SIGMA = 0.05
SYMMETRIES = ("none", "yaw2", "yaw4")
CLASSES = tuple(KEYPOINT_NAMES)
# Category ids used in the project's COCO files and in object messages.
CATEGORY_IDS = {"chair": 1, "table": 2}
# Semantic segmentation classes (per-pixel labels), background first: every name a segmenter's
# card may list. A segmenter trained without static labels has the first four (the object
# classes); one trained with them (edgemap.masks) has the static scene's floor, wall and ceiling
# too, its "background" then being furniture, clutter and whatever else is not named.
SEG_CLASSES = ("background", "chair", "table", "person", "floor", "wall", "ceiling")
OBJECT_SEG_CLASSES = SEG_CLASSES[:4]
STATIC_SEG_CLASSES = ("floor", "wall", "ceiling")


@dataclass(frozen=True)
class ClassSchema:
    name: str
    keypoints: tuple[str, ...]
    skeleton: tuple[tuple[int, int], ...]
    flip_pairs: tuple[tuple[int, int], ...]

    @property
    def num_keypoints(self) -> int:
        return len(self.keypoints)

    @property
    def category_id(self) -> int:
        return CATEGORY_IDS[self.name]

    @property
    def sigmas(self) -> np.ndarray:
        return np.full(self.num_keypoints, OKS_SIGMA)

    def flip_permutation(self) -> np.ndarray:
        """Index array `perm` with `flipped[i] = original[perm[i]]`, from the flip pairs."""
        return pair_permutation(self.num_keypoints, self.flip_pairs)

    def yaw_permutation(self, quarter_turns: int) -> np.ndarray:
        """Where keypoints go when the object turns by `quarter_turns` x 90 degrees about up.

        Returns `perm`: the rotation (counter-clockwise seen from above, right-hand rule about
        +z) carries keypoint i onto the rest position of keypoint perm[i]. So for the
        equivalent pose T @ S, label i sits where label perm[i] sits under T. Both classes keep
        their keypoints in groups of four quadrants in clockwise order seen from above (tables:
        top, legs; chairs: the seat; the backrest pair has no 90 degree equivalent).
        """
        k = self.num_keypoints
        perm = np.arange(k)
        for start in range(0, k - k % 4, 4):
            for i in range(4):
                perm[start + i] = start + (i - quarter_turns) % 4
        return perm

    def symmetry_permutations(self, symmetry: str, pad_to: int = 4) -> np.ndarray:
        """(pad_to, K) the labellings a symmetry makes equivalent: row g is the yaw permutation
        of the group's g-th turn (`keypoints[perm]` is the labelling of the turned pose), rows
        repeated cyclically up to `pad_to` so that objects of every symmetry stack in one batch
        (a minimum or maximum over the rows is the one over the group)."""
        n = symmetry_order(symmetry)
        if pad_to % n:
            raise ValueError(f"pad_to {pad_to} is not a multiple of the {symmetry} group's order {n}")
        group = [self.yaw_permutation(g * 4 // n) for g in range(n)]
        return np.stack([group[g % n] for g in range(pad_to)])

    def coco_category(self) -> dict:
        """The COCO `categories` entry: keypoint names and a 1-based skeleton."""
        return {
            "id": self.category_id,
            "name": self.name,
            "supercategory": "furniture",
            "keypoints": list(self.keypoints),
            "skeleton": [[a + 1, b + 1] for a, b in self.skeleton],
        }


def pair_permutation(k: int, pairs) -> np.ndarray:
    """Index array of k keypoints with each (a, b) of `pairs` swapped (a flip permutation)."""
    perm = np.arange(k)
    for a, b in pairs:
        perm[a], perm[b] = b, a
    return perm


def class_schema(name: str) -> ClassSchema:
    if name not in KEYPOINT_NAMES:
        raise ValueError(f"unknown object class {name!r}; expected one of {CLASSES}")
    return ClassSchema(name, KEYPOINT_NAMES[name], SKELETONS[name], FLIP_PAIRS[name])


def symmetry_order(symmetry: str) -> int:
    """Number of equivalent yaw rotations: none 1, yaw2 2, yaw4 4."""
    try:
        return {"none": 1, "yaw2": 2, "yaw4": 4}[symmetry]
    except KeyError:
        raise ValueError(f"unknown symmetry {symmetry!r}; expected one of {SYMMETRIES}") from None
