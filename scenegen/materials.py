"""Procedural material parameters as plain data (no bpy).

A material is a JSON-able dict `{"kind", "color", "color2", "scale", "roughness", ...}`;
scenegen/blender.py turns each kind into a small Cycles node tree. Kinds:
- wood: wave-texture grain between two browns
- tiles: brick texture (tile colour, grout colour, tile size in metres)
- carpet: fine noise, very rough
- concrete: grey noise with large blotches
- plaster: almost uniform, fine noise
- plastic / metal / fabric: for objects and clutter
"""
from __future__ import annotations

import numpy as np

# Per kind: HSV ranges of the main colour, texture scale range (pattern size in metres),
# roughness range, metallic. Ranges chosen to look like ordinary rooms and furniture.
KINDS: dict[str, dict] = {
    "wood": dict(hue=(0.05, 0.11), sat=(0.35, 0.75), val=(0.15, 0.65), scale=(0.02, 0.12),
                 rough=(0.35, 0.7), metallic=0.0),
    "tiles": dict(hue=(0.0, 1.0), sat=(0.0, 0.35), val=(0.35, 0.95), scale=(0.15, 0.6),
                  rough=(0.1, 0.4), metallic=0.0),
    "carpet": dict(hue=(0.0, 1.0), sat=(0.1, 0.6), val=(0.1, 0.6), scale=(0.002, 0.01),
                   rough=(0.85, 1.0), metallic=0.0),
    "concrete": dict(hue=(0.05, 0.15), sat=(0.0, 0.1), val=(0.3, 0.7), scale=(0.2, 1.0),
                     rough=(0.6, 0.95), metallic=0.0),
    "plaster": dict(hue=(0.0, 1.0), sat=(0.0, 0.25), val=(0.55, 0.95), scale=(0.05, 0.3),
                    rough=(0.7, 0.95), metallic=0.0),
    "plastic": dict(hue=(0.0, 1.0), sat=(0.0, 0.9), val=(0.05, 0.95), scale=(0.05, 0.2),
                    rough=(0.2, 0.6), metallic=0.0),
    "metal": dict(hue=(0.0, 1.0), sat=(0.0, 0.15), val=(0.3, 0.9), scale=(0.05, 0.2),
                  rough=(0.15, 0.5), metallic=1.0),
    "fabric": dict(hue=(0.0, 1.0), sat=(0.1, 0.8), val=(0.05, 0.8), scale=(0.003, 0.02),
                   rough=(0.8, 1.0), metallic=0.0),
}
FLOOR_KINDS = ("wood", "tiles", "carpet", "concrete")
WALL_KINDS = ("plaster", "plaster", "concrete", "tiles", "wood")
CEILING_KINDS = ("plaster",)
OBJECT_KINDS = ("wood", "plastic", "metal", "fabric")


def hsv_to_rgb(h: float, s: float, v: float) -> list[float]:
    """HSV in [0, 1] -> linear-ish RGB list; colorsys would do, but this keeps floats plain."""
    import colorsys

    return [float(c) for c in colorsys.hsv_to_rgb(h % 1.0, s, v)]


def sample_material(rng: np.random.Generator, kind: str) -> dict:
    """Draw the parameters of one material of the given kind."""
    if kind not in KINDS:
        raise ValueError(f"unknown material kind {kind!r}; expected one of {sorted(KINDS)}")
    k = KINDS[kind]
    h, s, v = (rng.uniform(*k["hue"]), rng.uniform(*k["sat"]), rng.uniform(*k["val"]))
    # The second colour is a darker or lighter variant (grain, grout, blotches).
    v2 = float(np.clip(v * rng.uniform(0.45, 0.85) if kind != "tiles" else rng.uniform(0.1, 0.9), 0, 1))
    return {
        "kind": kind,
        "color": hsv_to_rgb(h, s, v),
        "color2": hsv_to_rgb(h + rng.uniform(-0.02, 0.02), s, v2),
        "scale": float(rng.uniform(*k["scale"])),
        "roughness": float(rng.uniform(*k["rough"])),
        "metallic": float(k["metallic"]),
        "rotation": float(rng.uniform(0, np.pi)),
    }


def sample_of(rng: np.random.Generator, kinds) -> dict:
    return sample_material(rng, str(kinds[rng.integers(len(kinds))]))


def blackbody_rgb(kelvin: float) -> list[float]:
    """Approximate RGB (0-1) of a black body at `kelvin` (1000-40000 K).

    Tanner Helland's fit to the CIE blackbody table, written out because neither numpy nor
    scipy ships one; Blender's Blackbody node is not reachable from plain-data code.
    """
    t = kelvin / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = 99.4708025861 * np.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
    if t >= 66:
        b = 255.0
    elif t <= 19:
        b = 0.0
    else:
        b = 138.5177312231 * np.log(t - 10) - 305.0447927307
    return [float(np.clip(c, 0, 255) / 255.0) for c in (r, g, b)]
