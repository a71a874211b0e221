"""Procedural chairs: one parameter dataclass per style, sampled from a seeded Generator.

Every chair is built in the canonical frame (z = 0 floor, +z up, +x the direction a seated
person faces, +y their left). Keypoints follow docs/formats/objects.md (chair, K = 6):
the seat's top corners front-left, front-right, back-right, back-left, then the backrest's
top-left and top-right corners. Rounded corners use the bounding-rectangle corner moved onto
the outline (`parts.rounded_corner_point`); backrest corners are taken at the middle of the
backrest's thickness on its top edge, after the backrest has been tilted.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from scenegen.library import parts as P
from scenegen.library.parts import Furniture, choice, uniform

SEAT_CORNERS = ((1, 1), (1, -1), (-1, -1), (-1, 1))  # spec quadrant order (sign x, sign y)


def _seat_keypoints(cx: float, d: float, w: float, h: float, radius: float) -> list[np.ndarray]:
    """Seat top corners (4, 3) of a (rounded) seat of depth d, width w, top at z = h."""
    out = []
    for sx, sy in SEAT_CORNERS:
        x, y = P.rounded_corner_point(d / 2, w / 2, radius, sx, sy)
        out.append(np.array([cx + x, y, h]))
    return out


def _back_keypoints(T_tilt: np.ndarray, x_mid: float, half_w: float, z_bottom: float, z_top: float,
                    radius: float = 0.0) -> list[np.ndarray]:
    """Backrest top-left (+y) then top-right (-y) corners (2 x (3,)), through the tilt.

    Taken at mid thickness x_mid on the top edge of a backrest outline spanning
    y in [-half_w, half_w], z in [z_bottom, z_top], with corner radius `radius` in (y, z).
    """
    out = []
    zc, hh = (z_bottom + z_top) / 2, (z_top - z_bottom) / 2
    for sy in (1, -1):
        y, dz = P.rounded_corner_point(half_w, hh, radius, sy, 1)
        out.append(P.transform_point(T_tilt, [x_mid, y, zc + dz]))
    return out


@dataclass
class FourLegChair:
    """Wooden four-leg chair: shared by the slat-back, panel-back and arm chairs."""

    seat_height: float  # top of the seat, m
    seat_width: float  # along y
    seat_depth: float  # along x
    seat_thickness: float
    seat_corner_radius: float
    leg_thickness: float
    leg_shape: str
    leg_taper: float
    front_leg_inset: float
    back_height: float  # backrest top above the seat top, before tilting
    back_tilt_deg: float
    apron_height: float  # 0: no apron under the seat
    stretcher_height: float  # 0: no side stretchers

    @staticmethod
    def sample_frame(rng: np.random.Generator, width=(0.40, 0.50)) -> dict:
        return dict(
            seat_height=uniform(rng, 0.40, 0.50),
            seat_width=uniform(rng, *width),
            seat_depth=uniform(rng, 0.38, 0.48),
            seat_thickness=uniform(rng, 0.018, 0.045),
            seat_corner_radius=choice(rng, (0.0, uniform(rng, 0.005, 0.025))),
            leg_thickness=uniform(rng, 0.028, 0.045),
            leg_shape=choice(rng, ("square", "round", "tapered", "tapered_round")),
            leg_taper=uniform(rng, 0.6, 0.85, 2),
            front_leg_inset=uniform(rng, 0.0, 0.02),
            back_height=uniform(rng, 0.34, 0.48),
            back_tilt_deg=uniform(rng, 3.0, 13.0, 1),
            apron_height=choice(rng, (0.0, uniform(rng, 0.04, 0.08))),
            stretcher_height=choice(rng, (0.0, uniform(rng, 0.12, 0.22))),
        )

    @property
    def tilt(self) -> np.ndarray:
        """(4, 4) backrest tilt about the y axis through the rear posts at the seat's bottom."""
        t = self.leg_thickness
        pivot = [-self.seat_depth / 2 + t / 2, 0.0, self.seat_height - self.seat_thickness]
        return P.rotation_y(-math.radians(self.back_tilt_deg), pivot)

    def leg_centres(self) -> list[tuple[float, float]]:
        """(x, y) of the legs in spec quadrant order; rear legs flush with the seat's back corners."""
        t, d, w, i = self.leg_thickness, self.seat_depth, self.seat_width, self.front_leg_inset
        out = []
        for sx, sy in SEAT_CORNERS:
            inset = i if sx > 0 else 0.0
            out.append((sx * (d / 2 - inset - t / 2), sy * (w / 2 - inset - t / 2)))
        return out

    def frame_parts(self, front_leg_top: float | None = None, colour=P.WOOD) -> list:
        """Seat, legs, rear posts up to the backrest top, apron and stretchers."""
        h, ts, t = self.seat_height, self.seat_thickness, self.leg_thickness
        d, w = self.seat_depth, self.seat_width
        z_under = h - ts
        out = [P.slab(0.0, 0.0, d, w, z_under, h, self.seat_corner_radius, colour)]
        legs = self.leg_centres()
        for k, (cx, cy) in enumerate(legs):
            top = front_leg_top if (front_leg_top and k < 2) else z_under
            shape = self.leg_shape
            if top != z_under:  # arm posts run straight up: no taper
                shape = "round" if shape in ("round", "tapered_round") else "square"
            out.append(P.leg(cx, cy, 0.0, top, t, shape, self.leg_taper, colour))
        x_post = -d / 2 + t / 2
        for sy in (1, -1):
            cy = sy * (w / 2 - t / 2)
            post = P.box([x_post - t / 2, cy - t / 2, z_under], [x_post + t / 2, cy + t / 2, h + self.back_height], colour)
            out.append(post.apply_transform(self.tilt))
        if self.apron_height > 0:
            out += self._apron(legs, z_under, colour)
        if self.stretcher_height > 0:
            r = t * 0.3
            for a, b in ((legs[0], legs[3]), (legs[1], legs[2])):
                out.append(P.rod([a[0], a[1], self.stretcher_height], [b[0], b[1], self.stretcher_height], r, colour))
        return out

    def _apron(self, legs, z_under: float, colour) -> list:
        """Boards between the legs just under the seat (front, sides, back)."""
        t, a = self.leg_thickness, self.apron_height
        thick = 0.4 * t
        out = []
        for i, j in ((0, 1), (1, 2), (2, 3), (3, 0)):
            (x0, y0), (x1, y1) = legs[i], legs[j]
            if abs(x0 - x1) < 1e-9:  # board along y
                lo, hi = [x0 - thick / 2, min(y0, y1), z_under - a], [x0 + thick / 2, max(y0, y1), z_under]
            else:  # board along x, set flush with the legs' outer faces
                ys = y0 - np.sign(y0) * (t / 2 - thick / 2)
                lo, hi = [min(x0, x1), ys - thick / 2, z_under - a], [max(x0, x1), ys + thick / 2, z_under]
            out.append(P.box(lo, hi, colour))
        return out

    def seat_keypoints(self) -> list:
        return _seat_keypoints(0.0, self.seat_depth, self.seat_width, self.seat_height, self.seat_corner_radius)


@dataclass
class SlatBackChair(FourLegChair):
    """Four legs, a top rail and vertical or horizontal slats between the rear posts."""

    rail_height: float
    slat_count: int
    slat_direction: str  # 'vertical' or 'horizontal'
    slat_gap: float  # free height between the seat and the lowest back part

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "SlatBackChair":
        frame = cls.sample_frame(rng)
        return cls(**frame, rail_height=uniform(rng, 0.05, 0.10), slat_count=int(rng.integers(2, 6)),
                   slat_direction=choice(rng, ("vertical", "horizontal")), slat_gap=uniform(rng, 0.05, 0.12))

    def build(self) -> Furniture:
        h, t, w, d = self.seat_height, self.leg_thickness, self.seat_width, self.seat_depth
        x_mid = -d / 2 + t / 2
        top = h + self.back_height
        slat_t = 0.6 * t
        inner = w / 2 - t
        back = [P.box([x_mid - slat_t / 2, -inner, top - self.rail_height], [x_mid + slat_t / 2, inner, top])]
        z_low = h + self.slat_gap
        if self.slat_direction == "vertical":
            back.append(P.box([x_mid - slat_t / 2, -inner, z_low - 0.03], [x_mid + slat_t / 2, inner, z_low]))
            sw = min(0.05, 2 * inner / (2 * self.slat_count + 1))
            for y in np.linspace(-inner, inner, self.slat_count + 2)[1:-1]:
                back.append(P.box([x_mid - slat_t / 4, y - sw / 2, z_low], [x_mid + slat_t / 4, y + sw / 2, top - self.rail_height]))
        else:
            rail = min(0.05, (top - self.rail_height - z_low) / (2 * self.slat_count))
            for z in np.linspace(z_low, top - self.rail_height, self.slat_count + 1)[:-1]:
                back.append(P.box([x_mid - slat_t / 2, -inner, z], [x_mid + slat_t / 2, inner, z + rail]))
        back = [b.apply_transform(self.tilt) for b in back]
        kps = self.seat_keypoints() + _back_keypoints(self.tilt, x_mid, w / 2, z_low, top)
        return Furniture(self.frame_parts() + back, np.array(kps))


@dataclass
class PanelBackChair(FourLegChair):
    """Four legs, an upholstered seat and a solid backrest panel across the rear posts."""

    panel_thickness: float
    panel_gap: float
    panel_corner_radius: float

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "PanelBackChair":
        frame = cls.sample_frame(rng)
        frame["seat_thickness"] = uniform(rng, 0.04, 0.08)  # cushioned seat
        return cls(**frame, panel_thickness=uniform(rng, 0.02, 0.05), panel_gap=uniform(rng, 0.03, 0.15),
                   panel_corner_radius=choice(rng, (0.0, uniform(rng, 0.01, 0.05))))

    def build(self) -> Furniture:
        h, t, w, d = self.seat_height, self.leg_thickness, self.seat_width, self.seat_depth
        x_mid = -d / 2 + t / 2
        top = h + self.back_height
        pt = max(self.panel_thickness, t + 0.004)  # the panel wraps the posts
        panel = P.vertical_panel(x_mid - pt / 2, x_mid + pt / 2, w, h + self.panel_gap, top, self.panel_corner_radius)
        frame = self.frame_parts(colour=P.DARK_WOOD)
        frame[0] = P.slab(0.0, 0.0, d, w, h - self.seat_thickness, h, self.seat_corner_radius, P.FABRIC)
        kps = self.seat_keypoints() + _back_keypoints(self.tilt, x_mid, w / 2, h + self.panel_gap, top, self.panel_corner_radius)
        return Furniture(frame + [panel.apply_transform(self.tilt)], np.array(kps))


@dataclass
class ArmChair(FourLegChair):
    """Wider four-leg chair whose front legs rise to armrests that run back to the rear posts."""

    arm_height: float  # armrest top above the seat top
    arm_width: float
    arm_thickness: float
    arm_overhang: float
    panel_thickness: float
    panel_gap: float

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "ArmChair":
        frame = cls.sample_frame(rng, width=(0.48, 0.60))
        frame["seat_thickness"] = uniform(rng, 0.04, 0.09)
        frame["front_leg_inset"] = 0.0
        return cls(**frame, arm_height=uniform(rng, 0.17, 0.25), arm_width=uniform(rng, 0.05, 0.09),
                   arm_thickness=uniform(rng, 0.02, 0.04), arm_overhang=uniform(rng, 0.0, 0.04),
                   panel_thickness=uniform(rng, 0.03, 0.06), panel_gap=uniform(rng, 0.0, 0.08))

    def build(self) -> Furniture:
        h, t, w, d = self.seat_height, self.leg_thickness, self.seat_width, self.seat_depth
        z_arm = h + self.arm_height
        frame = self.frame_parts(front_leg_top=z_arm - self.arm_thickness, colour=P.WOOD)
        frame[0] = P.slab(0.0, 0.0, d, w, h - self.seat_thickness, h, self.seat_corner_radius, P.FABRIC)
        x_mid = -d / 2 + t / 2
        top = h + self.back_height
        pt = max(self.panel_thickness, t + 0.004)
        panel = P.vertical_panel(x_mid - pt / 2, x_mid + pt / 2, w, h + self.panel_gap, top, 0.0)
        arms = []
        for sy in (1, -1):
            cy = sy * (w / 2 - t / 2)
            aw = max(self.arm_width, t)
            arms.append(P.box([-d / 2 + t / 2, cy - aw / 2, z_arm - self.arm_thickness],
                              [d / 2 + self.arm_overhang, cy + aw / 2, z_arm], P.WOOD))
        kps = self.seat_keypoints() + _back_keypoints(self.tilt, x_mid, w / 2, h + self.panel_gap, top)
        return Furniture(frame + arms + [panel.apply_transform(self.tilt)], np.array(kps))


@dataclass
class OfficeChair:
    """Swivel chair: five-star base with casters, gas column, cushion, tilted back, optional arms."""

    seat_height: float
    seat_width: float
    seat_depth: float
    cushion_thickness: float
    seat_corner_radius: float
    seat_offset: float  # seat centre ahead of the column, m
    base_radius: float
    base_angle_deg: float  # direction of the first base arm
    caster_radius: float
    column_radius: float
    back_width: float
    back_height: float  # panel height
    back_gap: float  # panel bottom above the seat top
    back_thickness: float
    back_corner_radius: float
    back_tilt_deg: float
    arm_height: float  # 0: no armrests

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "OfficeChair":
        w = uniform(rng, 0.44, 0.52)
        return cls(
            seat_height=uniform(rng, 0.42, 0.50), seat_width=w, seat_depth=uniform(rng, 0.42, 0.50),
            cushion_thickness=uniform(rng, 0.05, 0.09), seat_corner_radius=uniform(rng, 0.03, 0.07),
            seat_offset=uniform(rng, 0.0, 0.04), base_radius=uniform(rng, 0.28, 0.34),
            base_angle_deg=uniform(rng, 0.0, 72.0, 1), caster_radius=uniform(rng, 0.022, 0.03),
            column_radius=uniform(rng, 0.022, 0.03), back_width=round(w * uniform(rng, 0.80, 0.98, 2), 3),
            back_height=uniform(rng, 0.38, 0.55), back_gap=uniform(rng, 0.05, 0.12),
            back_thickness=uniform(rng, 0.04, 0.07), back_corner_radius=uniform(rng, 0.03, 0.08),
            back_tilt_deg=uniform(rng, 5.0, 15.0, 1), arm_height=choice(rng, (0.0, uniform(rng, 0.18, 0.25))),
        )

    def build(self) -> Furniture:
        h, w, d, ct = self.seat_height, self.seat_width, self.seat_depth, self.cushion_thickness
        rc, R = self.caster_radius, self.base_radius
        z_arm = 2 * rc + 0.025
        out = [P.rod([0, 0, z_arm - 0.03], [0, 0, z_arm + 0.03], 0.045, P.BLACK),
               P.rod([0, 0, z_arm], [0, 0, h - ct - 0.03], self.column_radius, P.METAL),
               P.box([self.seat_offset - 0.11, -0.11, h - ct - 0.04], [self.seat_offset + 0.11, 0.11, h - ct], P.BLACK)]
        for k in range(5):
            a = math.radians(self.base_angle_deg) + 2 * math.pi * k / 5
            u, v = math.cos(a), math.sin(a)
            out.append(P.rod([0.04 * u, 0.04 * v, z_arm], [R * u, R * v, z_arm - 0.01], 0.018, P.BLACK))
            out.append(P.rod([R * u, R * v, z_arm - 0.01], [R * u, R * v, 1.5 * rc], 0.008, P.METAL))
            # Twin-wheel caster: a short wheel with its axle across the arm.
            out.append(P.rod([R * u - 0.02 * v, R * v + 0.02 * u, rc], [R * u + 0.02 * v, R * v - 0.02 * u, rc], rc, P.BLACK))
        xs = self.seat_offset
        out.append(P.slab(xs, 0.0, d, w, h - ct, h, self.seat_corner_radius, P.BLACK))
        # Backrest: panel behind the seat, carried by a bar from under the seat.
        x_back = xs - d / 2
        pivot = [x_back, 0.0, h - ct]
        T = P.rotation_y(-math.radians(self.back_tilt_deg), pivot)
        bt = self.back_thickness
        x_mid = x_back - bt / 2 - 0.01
        top = h + self.back_gap + self.back_height
        panel = P.vertical_panel(x_mid - bt / 2, x_mid + bt / 2, self.back_width, h + self.back_gap, top,
                                 self.back_corner_radius, P.BLACK)
        out.append(panel.apply_transform(T))
        out.append(P.box([x_back - 0.04, -0.03, h - ct - 0.04], [xs - 0.05, 0.03, h - ct - 0.01], P.METAL))
        bar = P.box([x_mid - bt / 2 - 0.015, -0.03, h - ct - 0.04], [x_mid - bt / 2, 0.03, h + self.back_gap + 0.6 * self.back_height], P.METAL)
        out.append(bar.apply_transform(T))
        if self.arm_height > 0:
            for sy in (1, -1):
                y = sy * (w / 2 + 0.02)
                out.append(P.box([xs - 0.04, y - 0.012, h - ct - 0.03], [xs + 0.0, y + 0.012, h + self.arm_height - 0.025], P.BLACK))
                out.append(P.slab(xs - 0.04, y, 0.26, 0.07, h + self.arm_height - 0.025, h + self.arm_height, 0.02, P.BLACK))
        kps = _seat_keypoints(xs, d, w, h, self.seat_corner_radius)
        kps += _back_keypoints(T, x_mid, self.back_width / 2, h + self.back_gap, top, self.back_corner_radius)
        return Furniture(out, np.array(kps))


@dataclass
class CantileverChair:
    """Tubular cantilever chair: each side one bent tube, floor runner, front bend, seat, back."""

    seat_height: float
    seat_width: float
    seat_depth: float
    seat_thickness: float
    tube_radius: float
    bend_radius: float
    runner_forward: float  # front bend ahead of the seat front
    front_lean: float  # how far the front upright leans back toward its top
    back_height: float
    back_tilt_deg: float
    back_gap: float
    panel_thickness: float

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "CantileverChair":
        return cls(
            seat_height=uniform(rng, 0.42, 0.48), seat_width=uniform(rng, 0.42, 0.50),
            seat_depth=uniform(rng, 0.40, 0.47), seat_thickness=uniform(rng, 0.015, 0.05),
            tube_radius=uniform(rng, 0.010, 0.0135, 4), bend_radius=uniform(rng, 0.04, 0.08),
            runner_forward=uniform(rng, 0.0, 0.06), front_lean=uniform(rng, 0.0, 0.05),
            back_height=uniform(rng, 0.36, 0.48), back_tilt_deg=uniform(rng, 4.0, 14.0, 1),
            back_gap=uniform(rng, 0.06, 0.16), panel_thickness=uniform(rng, 0.012, 0.03),
        )

    def build(self) -> Furniture:
        h, w, d, ts, r = self.seat_height, self.seat_width, self.seat_depth, self.seat_thickness, self.tube_radius
        z_tube = h - ts - r
        x_front = d / 2 + self.runner_forward
        x_rear = -d / 2 + r
        pivot = [x_rear, 0.0, z_tube]
        T = P.rotation_y(-math.radians(self.back_tilt_deg), pivot)
        top = h + self.back_height
        x_back_floor = x_rear + 0.02
        out = []
        for sy in (1, -1):
            y = sy * (w / 2 - r)
            path = [[x_back_floor, y, r], [x_front, y, r], [x_front - self.front_lean, y, z_tube], [x_rear, y, z_tube],
                    P.transform_point(T, [x_rear, y, top - 0.01])]
            out.append(P.tube(path, r, self.bend_radius))
        out.append(P.rod([x_back_floor, -(w / 2 - r), r], [x_back_floor, w / 2 - r, r], r))
        out.append(P.slab(0.0, 0.0, d, w, h - ts, h, 0.01, P.BLACK))
        pt = self.panel_thickness
        x_mid = x_rear + r + pt / 2
        panel = P.vertical_panel(x_mid - pt / 2, x_mid + pt / 2, w, h + self.back_gap, top, 0.01, P.BLACK)
        out.append(panel.apply_transform(T))
        kps = _seat_keypoints(0.0, d, w, h, 0.01) + _back_keypoints(T, x_mid, w / 2, h + self.back_gap, top, 0.01)
        return Furniture(out, np.array(kps))


@dataclass
class StackingChair:
    """Tubular stacking chair: splayed round-tube legs, thin plastic seat and back shells."""

    seat_height: float
    seat_width: float
    seat_depth: float
    seat_thickness: float
    seat_corner_radius: float
    tube_radius: float
    leg_inset: float
    leg_splay: float  # foot offset outward from the leg top, per axis
    back_height: float
    back_tilt_deg: float
    back_gap: float
    back_width_ratio: float
    back_corner_radius: float
    shell_thickness: float

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "StackingChair":
        return cls(
            seat_height=uniform(rng, 0.42, 0.48), seat_width=uniform(rng, 0.42, 0.50),
            seat_depth=uniform(rng, 0.40, 0.46), seat_thickness=uniform(rng, 0.012, 0.025),
            seat_corner_radius=uniform(rng, 0.03, 0.07), tube_radius=uniform(rng, 0.009, 0.0125, 4),
            leg_inset=uniform(rng, 0.02, 0.05), leg_splay=uniform(rng, 0.02, 0.05),
            back_height=uniform(rng, 0.34, 0.45), back_tilt_deg=uniform(rng, 6.0, 15.0, 1),
            back_gap=uniform(rng, 0.10, 0.20), back_width_ratio=uniform(rng, 0.85, 1.0, 2),
            back_corner_radius=uniform(rng, 0.02, 0.06), shell_thickness=uniform(rng, 0.012, 0.02),
        )

    def build(self) -> Furniture:
        h, w, d, ts, r = self.seat_height, self.seat_width, self.seat_depth, self.seat_thickness, self.tube_radius
        z_top = h - ts - r
        xi, yi, s = d / 2 - self.leg_inset, w / 2 - self.leg_inset, self.leg_splay
        pivot = [-xi, 0.0, z_top]
        T = P.rotation_y(-math.radians(self.back_tilt_deg), pivot)
        top = h + self.back_height
        out = [P.slab(0.0, 0.0, d, w, h - ts, h, self.seat_corner_radius, P.PLASTIC)]
        for sx, sy in SEAT_CORNERS:
            head = [sx * xi, sy * yi, z_top]
            foot = [sx * (xi + s), sy * (yi + s), 0.0]
            # Oblique cylinder with horizontal end faces: the foot stands flat on the floor.
            out.append(P.frustum(foot, head, r, r, False, P.METAL))
        for sy in (1, -1):
            out.append(P.rod([xi, sy * yi, z_top], [-xi, sy * yi, z_top], r))
            out.append(P.rod([-xi, sy * yi, z_top], P.transform_point(T, [-xi, sy * yi, top - 0.03]), r))
        out.append(P.rod([xi, -yi, z_top], [xi, yi, z_top], r))
        st = self.shell_thickness
        x_mid = -xi + r + st / 2
        bw = w * self.back_width_ratio
        panel = P.vertical_panel(x_mid - st / 2, x_mid + st / 2, bw, h + self.back_gap, top, self.back_corner_radius, P.PLASTIC)
        out.append(panel.apply_transform(T))
        kps = _seat_keypoints(0.0, d, w, h, self.seat_corner_radius)
        kps += _back_keypoints(T, x_mid, bw / 2, h + self.back_gap, top, self.back_corner_radius)
        return Furniture(out, np.array(kps))


CHAIR_STYLES = {
    "slatback": SlatBackChair,
    "panelback": PanelBackChair,
    "office": OfficeChair,
    "cantilever": CantileverChair,
    "armchair": ArmChair,
    "stacking": StackingChair,
}
