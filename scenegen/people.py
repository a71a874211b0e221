"""People as simple articulated figures (plain data, no bpy): occluders for the target objects.

A figure is a box torso, a sphere head and capsule limbs (upper/lower arms and legs), posed by
forward kinematics from a few joint angles. Person frame: origin on the floor between the
feet, +x the facing direction, +y left, +z up. Poses: stand, walk (a stride that advances with
the phase), sit (hips at a seat height), push (arms forward, hands on an object in front).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edgemap.geometry import make_T
from scenegen.materials import OBJECT_KINDS, sample_material

POSES = ("stand", "walk", "sit", "push")
# Segment lengths of a 1.75 m adult, in metres; scaled by height / 1.75.
REF_HEIGHT = 1.75
HIP_Z, THIGH, SHIN = 0.92, 0.45, 0.45
SHOULDER_Z, UPPER_ARM, FOREARM = 1.45, 0.30, 0.28
HIP_HALF, SHOULDER_HALF = 0.09, 0.19
HEAD_Z, HEAD_R = 1.63, 0.105


@dataclass
class PersonParams:
    height: float  # metres
    girth: float  # width factor, ~0.85-1.25
    skin: dict  # material of head and hands
    clothes_top: dict
    clothes_bottom: dict


def sample_person(rng: np.random.Generator) -> PersonParams:
    skin = sample_material(rng, "fabric")
    # Skin tones: warm hue, moderate saturation, wide range of brightness.
    from scenegen.materials import hsv_to_rgb

    skin["color"] = hsv_to_rgb(rng.uniform(0.03, 0.09), rng.uniform(0.3, 0.6), rng.uniform(0.25, 0.9))
    skin["roughness"] = 0.6
    return PersonParams(float(rng.uniform(1.5, 1.95)), float(rng.uniform(0.85, 1.25)), skin,
                        sample_material(rng, "fabric"), sample_material(rng, str(rng.choice(OBJECT_KINDS))))


def _dir(pitch: float, side: float = 0.0) -> np.ndarray:
    """Unit vector pointing down, pitched forward by `pitch` rad, tilted sideways by `side`."""
    v = np.array([np.sin(pitch), np.sin(side), -np.cos(pitch)])
    return v / np.linalg.norm(v)


def _angles(pose: str, phase: float) -> dict:
    """Joint angles (radians) for a pose; positive pitch moves a limb forward."""
    if pose == "stand":
        return dict(hip=(0.0, 0.0), knee=(0.0, 0.0), sh=(0.05, 0.05), el=(0.15, 0.15), lean=0.0, sit=False)
    if pose == "walk":
        s = np.sin(phase)
        return dict(hip=(0.4 * s, -0.4 * s), knee=(0.5 * max(0, -s), 0.5 * max(0, s)),
                    sh=(-0.35 * s, 0.35 * s), el=(0.3, 0.3), lean=0.05, sit=False)
    if pose == "sit":
        return dict(hip=(np.pi / 2, np.pi / 2), knee=(np.pi / 2, np.pi / 2), sh=(0.4, 0.4), el=(0.9, 0.9),
                    lean=-0.1, sit=True)
    if pose == "push":
        s = 0.5 * np.sin(phase)
        return dict(hip=(0.3 * s, -0.3 * s), knee=(0.3 * max(0, -s), 0.3 * max(0, s)), sh=(1.25, 1.25),
                    el=(0.1, 0.1), lean=0.25, sit=False)
    raise ValueError(f"unknown pose {pose!r}; expected one of {POSES}")


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def joints(params: PersonParams, pose: str, phase: float = 0.0, seat_height: float = 0.45) -> dict:
    """Joint positions (3,) in the person frame, metres."""
    k = params.height / REF_HEIGHT
    a = _angles(pose, phase)
    hip_z = (seat_height + 0.1) if a["sit"] else HIP_Z * k
    pelvis = np.array([0.0, 0.0, hip_z])
    j = {"pelvis": pelvis}
    for i, side in enumerate((1, -1)):  # left (+y), right (-y)
        hip = pelvis + [0, side * HIP_HALF * k * params.girth, 0]
        knee = hip + THIGH * k * _dir(a["hip"][i])
        ankle = knee + SHIN * k * _dir(a["hip"][i] - a["knee"][i])
        if a["sit"]:  # shins hang straight down from the knees, feet on the floor
            ankle = np.array([knee[0], knee[1], 0.08 * k])
        j[f"hip{i}"], j[f"knee{i}"], j[f"ankle{i}"] = hip, knee, ankle
    # Upper body relative to the pelvis, then leaned forward about the hip axis.
    R = _rot_y(a["lean"])
    up = lambda p: pelvis + R @ (np.asarray(p, float) - pelvis)  # noqa: E731
    torso_len = (SHOULDER_Z - HIP_Z) * k
    j["neck"] = up(pelvis + [0, 0, torso_len + 0.04 * k])
    j["head"] = up(pelvis + [0, 0, torso_len + (HEAD_Z - SHOULDER_Z) * k])
    for i, side in enumerate((1, -1)):
        sh = pelvis + [0, side * SHOULDER_HALF * k * params.girth, torso_len]
        el = sh + UPPER_ARM * k * _dir(a["sh"][i], side * 0.08)
        wr = el + FOREARM * k * _dir(a["sh"][i] + a["el"][i], side * 0.04)
        j[f"shoulder{i}"], j[f"elbow{i}"], j[f"wrist{i}"] = up(sh), up(el), up(wr)
    j["lean"] = a["lean"]
    return j


def hand_reach(params: PersonParams, pose: str = "push") -> tuple[float, float]:
    """(forward distance, height) of the hands in the person frame, for placing a pusher."""
    j = joints(params, pose)
    w = (j["wrist0"] + j["wrist1"]) / 2
    return float(w[0]), float(w[2])


def _segment(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(4, 4) pose of a z-aligned primitive centred between points a and b."""
    z = (b - a) / max(np.linalg.norm(b - a), 1e-9)
    helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], 1), (a + b) / 2)


def parts(params: PersonParams, pose: str, phase: float = 0.0, seat_height: float = 0.45) -> list[dict]:
    """The figure's rigid parts: [{"name", "shape", "material", "T": (4,4) person frame}]."""
    k = params.height / REF_HEIGHT
    j = joints(params, pose, phase, seat_height)
    out = []
    limb_r = {"thigh": 0.075, "shin": 0.055, "upper_arm": 0.048, "forearm": 0.04}
    for i in (0, 1):
        for name, a, b, mat in (("thigh", "hip", "knee", params.clothes_bottom),
                                ("shin", "knee", "ankle", params.clothes_bottom),
                                ("upper_arm", "shoulder", "elbow", params.clothes_top),
                                ("forearm", "elbow", "wrist", params.skin)):
            pa, pb = j[f"{a}{i}"], j[f"{b}{i}"]
            r = limb_r[name] * k * (params.girth if name == "thigh" else 1.0)
            out.append(dict(name=f"{name}{i}", material=mat, T=_segment(pa, pb),
                            shape={"kind": "capsule", "radius": r, "height": float(np.linalg.norm(pb - pa))}))
    torso_h = (SHOULDER_Z - HIP_Z) * k + 0.05 * k
    T_torso = make_T(_rot_y(j["lean"]), j["pelvis"] + _rot_y(j["lean"]) @ [0, 0, torso_h / 2])
    out.append(dict(name="torso", material=params.clothes_top, T=T_torso,
                    shape={"kind": "box", "size": [0.22 * k, 0.38 * k * params.girth, torso_h]}))
    out.append(dict(name="head", material=params.skin, T=make_T(np.eye(3), j["head"]),
                    shape={"kind": "sphere", "radius": HEAD_R * k}))
    return out


def footprint_radius(params: PersonParams, pose: str) -> float:
    """Radius (m) of a floor circle around the person-frame origin that holds the figure."""
    j = joints(params, pose)
    pts = np.array([v for key, v in j.items() if key != "lean"])
    return float(np.linalg.norm(pts[:, :2], axis=1).max() + 0.1)
