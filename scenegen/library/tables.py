"""Procedural tables: one parameter dataclass per style, sampled from a seeded Generator.

Built in the canonical frame: z = 0 floor, +z up, +x along the longer side of the top.
Keypoints follow docs/formats/objects.md (table, K = 8): the tabletop's upper corners in
quadrant order (front-left +x+y, front-right +x-y, back-right, back-left), then the feet of
the legs under those corners, at z = 0 in the centre of each leg's floor face.

Trestle tables have no corner legs: their leg keypoints are the floor ends of the two
trestle feet (the runners across the table at each end), i.e. the midpoint of the runner's
bottom edge at its end, on the side of the corresponding top corner.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scenegen.library import parts as P
from scenegen.library.parts import Furniture, choice, uniform

QUADRANTS = ((1, 1), (1, -1), (-1, -1), (-1, 1))


@dataclass
class LegTable:
    """Top on four legs near its corners: square, rectangular, apron and tapered styles."""

    height: float  # top surface above the floor, m
    length: float  # along x (the longer side)
    width: float  # along y
    top_thickness: float
    corner_radius: float
    leg_thickness: float
    leg_shape: str
    leg_taper: float
    leg_inset: float  # leg centre to top edge, minus half the leg thickness
    apron_height: float  # 0: none
    stretcher_height: float  # 0: none

    @property
    def symmetry(self) -> str:
        return "yaw4" if self.length == self.width else "yaw2"

    def leg_centres(self) -> list[tuple[float, float]]:
        off = self.leg_inset + self.leg_thickness / 2
        return [(sx * (self.length / 2 - off), sy * (self.width / 2 - off)) for sx, sy in QUADRANTS]

    def build(self) -> Furniture:
        H, L, W, tt = self.height, self.length, self.width, self.top_thickness
        out = [P.slab(0.0, 0.0, L, W, H - tt, H, self.corner_radius, P.WOOD)]
        legs = self.leg_centres()
        for cx, cy in legs:
            out.append(P.leg(cx, cy, 0.0, H - tt, self.leg_thickness, self.leg_shape, self.leg_taper, P.DARK_WOOD))
        z_under = H - tt
        if self.apron_height > 0:
            thick = 0.022
            for i, j in ((0, 1), (1, 2), (2, 3), (3, 0)):
                (x0, y0), (x1, y1) = legs[i], legs[j]
                if abs(x0 - x1) < 1e-9:
                    lo, hi = [x0 - thick / 2, min(y0, y1), z_under - self.apron_height], [x0 + thick / 2, max(y0, y1), z_under]
                else:
                    lo, hi = [min(x0, x1), y0 - thick / 2, z_under - self.apron_height], [max(x0, x1), y0 + thick / 2, z_under]
                out.append(P.box(lo, hi, P.DARK_WOOD))
        if self.stretcher_height > 0:
            z = self.stretcher_height
            r = 0.3 * self.leg_thickness
            for a, b in ((legs[0], legs[3]), (legs[1], legs[2])):
                out.append(P.rod([a[0], a[1], z], [b[0], b[1], z], r, P.DARK_WOOD))
            out.append(P.rod([0.0, legs[1][1], z], [0.0, legs[0][1], z], r, P.DARK_WOOD))
        kps = []
        for sx, sy in QUADRANTS:
            x, y = P.rounded_corner_point(L / 2, W / 2, self.corner_radius, sx, sy)
            kps.append([x, y, H])
        kps += [[cx, cy, 0.0] for cx, cy in legs]
        return Furniture(out, np.array(kps, float), self.symmetry)


def _common(rng: np.random.Generator, length, width) -> dict:
    return dict(
        height=uniform(rng, 0.70, 0.78),
        length=length,
        width=width,
        top_thickness=uniform(rng, 0.02, 0.05),
        corner_radius=choice(rng, (0.0, uniform(rng, 0.005, 0.03))),
        leg_thickness=uniform(rng, 0.04, 0.075),
        leg_shape=choice(rng, ("square", "round")),
        leg_taper=1.0,
        leg_inset=uniform(rng, 0.02, 0.08),
        apron_height=0.0,
        stretcher_height=0.0,
    )


@dataclass
class SquareTable(LegTable):
    """Square top on four straight legs (symmetry yaw4)."""

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "SquareTable":
        side = uniform(rng, 0.70, 1.00)
        return cls(**_common(rng, side, side))


@dataclass
class RectangularTable(LegTable):
    """Rectangular top on four straight legs (symmetry yaw2)."""

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "RectangularTable":
        length = uniform(rng, 1.10, 1.80)
        width = uniform(rng, 0.65, min(0.95, length - 0.25))
        p = _common(rng, length, width)
        p["stretcher_height"] = choice(rng, (0.0, 0.0, uniform(rng, 0.10, 0.20)))
        return cls(**p)


@dataclass
class ApronTable(LegTable):
    """Square legs joined under the top by an apron (square or rectangular top)."""

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "ApronTable":
        length = uniform(rng, 0.80, 1.80)
        square = rng.uniform() < 0.3
        width = length if square else uniform(rng, 0.65, min(0.95, length - 0.15))
        p = _common(rng, length, width)
        p.update(leg_shape="square", apron_height=uniform(rng, 0.06, 0.11), leg_inset=uniform(rng, 0.03, 0.07))
        return cls(**p)


@dataclass
class TaperedTable(LegTable):
    """Rectangular top, often rounded, on legs that taper toward the floor."""

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "TaperedTable":
        length = uniform(rng, 1.00, 1.70)
        width = uniform(rng, 0.65, min(0.95, length - 0.2))
        p = _common(rng, length, width)
        p.update(leg_shape=choice(rng, ("tapered", "tapered_round")), leg_taper=uniform(rng, 0.45, 0.7, 2),
                 corner_radius=uniform(rng, 0.02, 0.12), leg_thickness=uniform(rng, 0.05, 0.075))
        return cls(**p)


@dataclass
class TrestleTable:
    """Rectangular top on two trestles (upright post on a floor runner), joined by a beam."""

    height: float
    length: float
    width: float
    top_thickness: float
    corner_radius: float
    trestle_inset: float  # trestle centre from the top's short edge
    foot_length: float  # runner length along y
    foot_height: float
    foot_width: float  # along x
    post_width: float  # along y
    post_thickness: float  # along x
    beam_height: float  # stretcher beam centre height

    symmetry = "yaw2"

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "TrestleTable":
        length = uniform(rng, 1.20, 2.00)
        width = uniform(rng, 0.70, min(0.95, length - 0.3))
        return cls(
            height=uniform(rng, 0.70, 0.78), length=length, width=width, top_thickness=uniform(rng, 0.03, 0.06),
            corner_radius=choice(rng, (0.0, uniform(rng, 0.005, 0.04))), trestle_inset=uniform(rng, 0.15, 0.30),
            foot_length=round(width * uniform(rng, 0.75, 0.92, 2), 3), foot_height=uniform(rng, 0.04, 0.08),
            foot_width=uniform(rng, 0.06, 0.10), post_width=uniform(rng, 0.10, 0.25),
            post_thickness=uniform(rng, 0.04, 0.07), beam_height=uniform(rng, 0.15, 0.35),
        )

    def build(self) -> Furniture:
        H, L, W, tt = self.height, self.length, self.width, self.top_thickness
        out = [P.slab(0.0, 0.0, L, W, H - tt, H, self.corner_radius, P.WOOD)]
        xt = L / 2 - self.trestle_inset
        fl, fh, fw = self.foot_length, self.foot_height, self.foot_width
        for sx in (1, -1):
            x = sx * xt
            out.append(P.box([x - fw / 2, -fl / 2, 0.0], [x + fw / 2, fl / 2, fh], P.DARK_WOOD))
            pw, pt = self.post_width, self.post_thickness
            out.append(P.box([x - pt / 2, -pw / 2, fh], [x + pt / 2, pw / 2, H - tt - 0.04], P.DARK_WOOD))
            # Cross-bearer under the top, as long as the runner.
            out.append(P.box([x - fw / 2, -fl / 2, H - tt - 0.04], [x + fw / 2, fl / 2, H - tt], P.DARK_WOOD))
        bh = 0.06
        out.append(P.box([-xt, -0.02, self.beam_height - bh / 2], [xt, 0.02, self.beam_height + bh / 2], P.DARK_WOOD))
        kps = []
        for sx, sy in QUADRANTS:
            x, y = P.rounded_corner_point(L / 2, W / 2, self.corner_radius, sx, sy)
            kps.append([x, y, H])
        kps += [[sx * xt, sy * fl / 2, 0.0] for sx, sy in QUADRANTS]
        return Furniture(out, np.array(kps, float), self.symmetry)


TABLE_STYLES = {
    "square": SquareTable,
    "rectangular": RectangularTable,
    "apron": ApronTable,
    "tapered": TaperedTable,
    "trestle": TrestleTable,
}
