"""Low-poly mesh parts for the procedural furniture library, built on trimesh.creation.

All parts are made directly in the canonical object frame (metres, z = 0 floor, +z up,
+x forward, +y left). Each part carries one plain RGBA vertex colour so that renders show
which material a part is (wood, metal, fabric); the dataset renderer may replace it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely.geometry
import trimesh

# Low-poly on purpose: the committed catalogue stays small and renders stay quick.
ROUND_SECTIONS = 16
TUBE_SECTIONS = 12
BEND_SEGMENTS = 5

WOOD = (150, 105, 62, 255)
DARK_WOOD = (95, 62, 38, 255)
METAL = (175, 178, 185, 255)
BLACK = (35, 35, 38, 255)
FABRIC = (60, 85, 120, 255)
PLASTIC = (200, 70, 55, 255)


def _painted(mesh: trimesh.Trimesh, colour) -> trimesh.Trimesh:
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.tile(np.asarray(colour, np.uint8), (len(mesh.vertices), 1)))
    return mesh


def box(lo, hi, colour=WOOD) -> trimesh.Trimesh:
    """Axis-aligned box between corners lo (3,) and hi (3,)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    mesh = trimesh.creation.box(extents=hi - lo, transform=trimesh.transformations.translation_matrix((lo + hi) / 2))
    return _painted(mesh, colour)


def tilted_box(lo, hi, pivot, angle_rad: float, colour=WOOD) -> trimesh.Trimesh:
    """Box lo..hi rotated by angle_rad about the y axis through pivot (3,).

    A positive angle tips the top of the box toward -x (backward), as a backrest leans.
    """
    mesh = box(lo, hi, colour)
    mesh.apply_transform(rotation_y(-angle_rad, pivot))
    return mesh


def rotation_y(angle_rad: float, pivot) -> np.ndarray:
    """(4, 4) rotation about the y axis through pivot (3,)."""
    return trimesh.transformations.rotation_matrix(angle_rad, [0, 1, 0], np.asarray(pivot, float))


def rod(p0, p1, radius: float, colour=METAL, sections: int = ROUND_SECTIONS) -> trimesh.Trimesh:
    """Round cylinder from point p0 (3,) to point p1 (3,)."""
    mesh = trimesh.creation.cylinder(radius=radius, segment=np.array([p0, p1], float), sections=sections)
    return _painted(mesh, colour)


def frustum(p0, p1, r0: float, r1: float, square: bool, colour=WOOD) -> trimesh.Trimesh:
    """Tapered leg from p0 (3,) with half-width r0 to p1 (3,) with half-width r1.

    square=True gives a tapered square leg (edges along x and y), else a round cone frustum.
    Built as the convex hull of its two end sections (trimesh has no frustum primitive).
    """
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    if square:
        ring = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], float)
    else:
        a = np.linspace(0, 2 * np.pi, ROUND_SECTIONS, endpoint=False)
        ring = np.stack([np.cos(a), np.sin(a)], 1)
    ends = [np.column_stack([ring * r + p[:2], np.full(len(ring), p[2])]) for p, r in ((p0, r0), (p1, r1))]
    mesh = trimesh.convex.convex_hull(np.vstack(ends))
    return _painted(mesh, colour)


def sphere(centre, radius: float, colour=BLACK) -> trimesh.Trimesh:
    mesh = trimesh.creation.icosphere(subdivisions=1, radius=radius)
    mesh.apply_translation(np.asarray(centre, float))
    return _painted(mesh, colour)


def rounded_rect(cx: float, cy: float, length: float, width: float, radius: float) -> shapely.geometry.Polygon:
    """Rectangle length (x) by width (y) centred at (cx, cy) with corner radius `radius`."""
    r = min(radius, 0.49 * min(length, width))
    inner = shapely.geometry.box(cx - length / 2 + r, cy - width / 2 + r, cx + length / 2 - r, cy + width / 2 - r)
    # 4 segments per quarter circle: low-poly, and the keypoint on the diagonal stays a vertex.
    return inner.buffer(r, quad_segs=4) if r > 0 else inner


def slab(cx: float, cy: float, length: float, width: float, z0: float, z1: float, radius: float = 0.0,
         colour=WOOD) -> trimesh.Trimesh:
    """Horizontal plate from z0 to z1 with rounded corners (seat boards, tabletops)."""
    mesh = trimesh.creation.extrude_polygon(rounded_rect(cx, cy, length, width, radius), z1 - z0)
    mesh.apply_translation([0, 0, z0])
    return _painted(mesh, colour)


def rounded_corner_point(hx: float, hy: float, radius: float, sx: float, sy: float) -> np.ndarray:
    """(2,) corner of a rounded rectangle of half sizes hx, hy moved onto its outline.

    The spec's rule: the bounding-rectangle corner (sx*hx, sy*hy), moved onto the surface
    along the diagonal of the corner arc, i.e. the arc point nearest to that corner.
    """
    r = min(radius, 0.49 * 2 * min(hx, hy))
    c = np.array([sx * (hx - r), sy * (hy - r)])
    return c + r * np.array([sx, sy]) / np.sqrt(2.0)


def tube(points, radius: float, bend_radius: float, colour=METAL) -> trimesh.Trimesh:
    """Round tube swept along a polyline (N, 3) whose corners are rounded with bend_radius.

    Used for tubular frames (cantilever, sled). trimesh.creation.sweep_polygon does the sweep.
    """
    path = round_polyline(np.asarray(points, float), bend_radius)
    a = np.linspace(0, 2 * np.pi, TUBE_SECTIONS, endpoint=False)
    circle = shapely.geometry.Polygon(np.stack([np.cos(a), np.sin(a)], 1) * radius)
    mesh = trimesh.creation.sweep_polygon(circle, path, cap=True)
    return _painted(mesh, colour)


def round_polyline(points: np.ndarray, bend_radius: float) -> np.ndarray:
    """Replace each inner corner of a (N, 3) polyline by a circular arc (M, 3).

    Each arc is tangent to both segments; the radius shrinks where segments are too short.
    Written by hand: trimesh has no polyline filleting.
    """
    out = [points[0]]
    for i in range(1, len(points) - 1):
        p_prev, p, p_next = points[i - 1], points[i], points[i + 1]
        a, b = p_prev - p, p_next - p
        la, lb = np.linalg.norm(a), np.linalg.norm(b)
        a, b = a / la, b / lb
        cos_t = np.clip(a @ b, -1.0, 1.0)
        theta = np.arccos(cos_t)  # inner angle between the segments
        if np.pi - theta < 1e-6:
            out.append(p)
            continue
        # Tangent distance from the corner for a fillet of radius r: r / tan(theta / 2).
        d = min(bend_radius / np.tan(theta / 2), 0.45 * la, 0.45 * lb)
        r = d * np.tan(theta / 2)
        t0, t1 = p + a * d, p + b * d
        bis = (a + b) / np.linalg.norm(a + b)
        centre = p + bis * (r / np.sin(theta / 2))
        u0, u1 = t0 - centre, t1 - centre
        sweep = np.arccos(np.clip(u0 @ u1 / (r * r), -1.0, 1.0))
        for s in np.linspace(0, 1, BEND_SEGMENTS + 1):
            # Spherical interpolation between u0 and u1 keeps the arc at radius r.
            w0 = np.sin((1 - s) * sweep) / np.sin(sweep)
            w1 = np.sin(s * sweep) / np.sin(sweep)
            out.append(centre + w0 * u0 + w1 * u1)
    out.append(points[-1])
    return np.asarray(out)


def merge(parts: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    """Concatenate parts into one mesh (no booleans: overlapping parts are fine for rendering)."""
    mesh = trimesh.util.concatenate(parts)
    # Snap rounding noise at the floor so that the lowest vertex is exactly z = 0.
    v = mesh.vertices.copy()
    v[np.abs(v[:, 2]) < 1e-9, 2] = 0.0
    mesh.vertices = v
    return mesh


def vertical_panel(x0: float, x1: float, width: float, z0: float, z1: float, radius: float = 0.0,
                   colour=FABRIC) -> trimesh.Trimesh:
    """Upright plate (backrests): x0..x1 thick, centred on y = 0, z0..z1 high.

    `radius` rounds its corners in the y-z plane (the plane a person leans against).
    """
    poly = rounded_rect(0.0, (z0 + z1) / 2, width, z1 - z0, radius)  # polygon in (y, z)
    mesh = trimesh.creation.extrude_polygon(poly, x1 - x0)
    # Local (u, v, n) = (y, z, x): a cyclic axis permutation, a proper rotation.
    T = np.eye(4)
    T[:3, :3] = [[0, 0, 1], [1, 0, 0], [0, 1, 0]]
    T[0, 3] = x0
    mesh.apply_transform(T)
    return _painted(mesh, colour)


def transform_point(T: np.ndarray, p) -> np.ndarray:
    """(3,) point mapped by a (4, 4) transform."""
    return T[:3, :3] @ np.asarray(p, float) + T[:3, 3]


@dataclass
class Furniture:
    """What a style's build() returns, in the canonical frame before recentring."""

    parts: list  # trimesh.Trimesh parts
    keypoints: np.ndarray  # (K, 3) spec order
    symmetry: str = "none"


def uniform(rng: np.random.Generator, lo: float, hi: float, ndigits: int = 3) -> float:
    """A draw from U(lo, hi), rounded (millimetres for lengths) so parameters read cleanly."""
    return round(float(rng.uniform(lo, hi)), ndigits)


def choice(rng: np.random.Generator, options):
    """One of `options`, drawn with rng; returned as the option itself (JSON-friendly)."""
    return options[int(rng.integers(len(options)))]


def leg(cx: float, cy: float, z0: float, z1: float, thickness: float, shape: str, taper: float = 0.7,
        colour=WOOD) -> trimesh.Trimesh:
    """Vertical leg centred at (cx, cy) from z0 (foot) to z1.

    shape: 'square' (box), 'round' (cylinder), 'tapered' (square, foot = taper x top),
    'tapered_round' (cone frustum).
    """
    h = thickness / 2
    if shape == "square":
        return box([cx - h, cy - h, z0], [cx + h, cy + h, z1], colour)
    if shape == "round":
        return rod([cx, cy, z0], [cx, cy, z1], h, colour)
    if shape in ("tapered", "tapered_round"):
        return frustum([cx, cy, z0], [cx, cy, z1], h * taper, h, shape == "tapered", colour)
    raise ValueError(f"unknown leg shape {shape!r}")
