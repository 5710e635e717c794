"""Procedural street scenes from a seed.

A :class:`StreetScene` is an infinite street along world +x whose static content (sidewalks with kerbs, buildings with
windows, yards, walls and hedges, street lights, signs, trees, bins, bollards, pedestrians, parked cars) is generated
lazily in blocks of ``SceneConfig.block_m`` metres, each block from its own seed-derived generator, so that the
content of a block does not depend on how far the drive goes or in which order blocks are asked for. Moving cars
live in traffic lanes as "slots" of a lane-fixed moving frame (cars in one lane share its speed, so they never
overlap), and a lead / follow car keeps a varying gap to the ego in its own lane. The road surface itself (asphalt,
lane markings, parking bays, crosswalks, verges) is a texture of the ground plane ``z = 0``.

Lateral positions are offsets ``s`` from the centreline, ``y = y_c(x) + s``; right-hand traffic, so the ego drives
in +x at ``s < 0``.

:class:`StaticScene` wraps explicit primitives over a plain ground, for tests and custom set-ups.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from calibbev.sim.config import SceneConfig
from calibbev.sim.primitives import BOX, CYLINDER, ELLIPSOID, PrimitiveBuilder, Primitives, rot_x
from calibbev.sim.textures import Lighting, Material, fbm2, hash01, value_noise2
from calibbev.sim.trajectory import Trajectory

PARK_W = 2.3  # parking lane width (m)
KERB_H = 0.15  # sidewalk height above the road (m)
TRAFFIC_SLOT_M = 22.0  # length of one traffic slot of a lane (m)
CROSSWALK_BLOCK_M = 60.0  # at most one crosswalk per this many metres
LOD_SMALL_M = 60.0  # small details (wheels, lights, bins) are not drawn beyond this distance

FACADE_COLOURS = np.array([
    (0.76, 0.68, 0.55), (0.55, 0.28, 0.20), (0.60, 0.60, 0.60), (0.85, 0.84, 0.80), (0.85, 0.78, 0.50),
    (0.55, 0.65, 0.75), (0.38, 0.28, 0.22), (0.50, 0.50, 0.48), (0.80, 0.55, 0.45), (0.50, 0.60, 0.50),
    (0.70, 0.40, 0.30), (0.90, 0.88, 0.70),
])
CAR_COLOURS = np.array([
    (0.85, 0.85, 0.85), (0.06, 0.06, 0.07), (0.55, 0.56, 0.58), (0.35, 0.36, 0.38), (0.60, 0.06, 0.05),
    (0.08, 0.18, 0.50), (0.05, 0.08, 0.25), (0.10, 0.30, 0.15), (0.85, 0.70, 0.10), (0.70, 0.62, 0.50),
    (0.85, 0.40, 0.08), (0.90, 0.90, 0.92),
])
CLOTHES = np.array([(0.1, 0.1, 0.12), (0.2, 0.25, 0.5), (0.6, 0.1, 0.1), (0.8, 0.8, 0.75), (0.3, 0.4, 0.2),
                    (0.5, 0.45, 0.35), (0.9, 0.6, 0.1)])
SKIN = np.array([(0.85, 0.67, 0.55), (0.6, 0.42, 0.3), (0.36, 0.24, 0.17)])


class Scene(Protocol):
    """What the renderers need from a scene."""

    seed: int
    lighting: Lighting

    def primitives_near(self, xy: np.ndarray, radius: float, time_s: float) -> Primitives:
        """Primitives (at time ``time_s``) that may lie within ``radius`` metres (horizontally) of ``xy (2,)``."""
        ...

    def ground_shade(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Albedo ``(n, 3)`` and LiDAR reflectivity ``(n,)`` of the ground plane at world points ``p (n, 3)``."""
        ...


def _pick(rng: np.random.Generator, palette: np.ndarray, jitter: float = 0.04) -> np.ndarray:
    c = palette[rng.integers(len(palette))] * rng.uniform(0.85, 1.1) + rng.normal(0, jitter, 3)
    return np.clip(c, 0.02, 0.98)


def default_lighting() -> Lighting:
    s = np.array([0.4, 0.3, 0.8])
    return Lighting(sun_dir=tuple(s / np.linalg.norm(s)), sun_color=(0.75, 0.72, 0.66), ambient=(0.42, 0.45, 0.5),
                    sky_zenith=(0.3, 0.5, 0.85), sky_horizon=(0.78, 0.84, 0.9), fog_m=300.0, clouds=0.2)


def random_lighting(rng: np.random.Generator) -> Lighting:
    clouds = float(np.clip(rng.choice([rng.uniform(0, 0.3), rng.uniform(0.3, 0.7), rng.uniform(0.7, 1.0)]), 0, 1))
    elev = math.radians(rng.uniform(12, 70))
    az = rng.uniform(0, 2 * math.pi)
    sun = (math.cos(elev) * math.cos(az), math.cos(elev) * math.sin(az), math.sin(elev))
    low = max(0.0, 1.0 - math.degrees(elev) / 30.0)
    inten = (1.0 - 0.7 * clouds) * rng.uniform(0.7, 0.95)
    sun_col = tuple(inten * np.array([1.0, 0.95 - 0.1 * low, 0.88 - 0.22 * low]))
    amb = 0.34 + 0.25 * clouds + rng.uniform(-0.04, 0.04)
    ambient = tuple(amb * np.array([0.92, 0.96, 1.05]))
    zen = (1 - clouds) * np.array([0.25, 0.45, 0.82]) + clouds * np.array([0.68, 0.7, 0.74])
    hor = (1 - clouds) * np.array([0.75, 0.82, 0.92]) + clouds * np.array([0.8, 0.8, 0.8])
    return Lighting(sun_dir=sun, sun_color=sun_col, ambient=ambient, sky_zenith=tuple(zen), sky_horizon=tuple(hor),
                    fog_m=float(rng.uniform(180, 420) * (1 - 0.4 * clouds)), clouds=clouds)


# ----------------------------------------------------------------------------------------------------------------------
# Street layout and road texture
# ----------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StreetLayout:
    """Cross-section and centreline of one street."""

    seed: int
    lane_w: float  # lane width (m)
    n_right: int  # driving lanes in +x (s < 0)
    n_left: int  # driving lanes in -x (s > 0)
    park_right: bool  # parking lane on the right (outermost)
    park_left: bool
    sidewalk_right: float  # sidewalk widths (m)
    sidewalk_left: float
    centre_marking: str  # "double_yellow" | "dashed_white" | "solid_white"
    curve: tuple[tuple[float, float, float], ...]  # centreline terms (amplitude m, wavelength m, phase rad)
    urban: bool  # urban: buildings at the sidewalk; suburban: set back behind yards
    asphalt: tuple[float, float, float]
    verge: tuple[float, float, float]  # ground colour beyond the sidewalks
    crosswalk_prob: float

    @classmethod
    def random(cls, seed: int, rng: np.random.Generator, cfg: SceneConfig) -> StreetLayout:
        amp = cfg.max_curve_amplitude_m
        curve = []
        if amp > 0 and rng.random() < 0.75:
            curve.append((float(rng.uniform(0.2, 1.0) * amp), float(rng.uniform(160, 360)), float(rng.uniform(0, 6.3))))
        if amp > 0 and rng.random() < 0.5:
            curve.append((float(rng.uniform(0.0, 0.25) * amp), float(rng.uniform(60, 130)), float(rng.uniform(0, 6.3))))
        grey = rng.uniform(0.22, 0.34)
        verges = [(0.30, 0.42, 0.20), (0.45, 0.42, 0.38), (0.42, 0.34, 0.25), (0.35, 0.45, 0.25)]
        return cls(
            seed=seed, lane_w=float(rng.uniform(3.1, 3.7)), n_right=int(rng.integers(1, 3)),
            n_left=int(rng.integers(1, 3)), park_right=bool(rng.random() < 0.6), park_left=bool(rng.random() < 0.6),
            sidewalk_right=float(rng.uniform(2.0, 4.5)), sidewalk_left=float(rng.uniform(2.0, 4.5)),
            centre_marking=str(rng.choice(["double_yellow", "dashed_white", "solid_white"])), curve=tuple(curve),
            urban=bool(rng.random() < 0.6), asphalt=(grey, grey, grey * rng.uniform(0.97, 1.05)),
            verge=verges[int(rng.integers(len(verges)))], crosswalk_prob=float(rng.uniform(0.2, 0.6)),
        )

    @property
    def right_edge(self) -> float:
        """``s`` of the right kerb (negative)."""
        return -(self.n_right * self.lane_w + (PARK_W if self.park_right else 0.0))

    @property
    def left_edge(self) -> float:
        return self.n_left * self.lane_w + (PARK_W if self.park_left else 0.0)

    def edge(self, side: int) -> float:
        """``|s|`` of the kerb on side -1 (right) or +1 (left)."""
        return -self.right_edge if side < 0 else self.left_edge

    def sidewalk(self, side: int) -> float:
        return self.sidewalk_right if side < 0 else self.sidewalk_left

    def yc(self, x):
        out = np.zeros_like(x, dtype=np.float64) if isinstance(x, np.ndarray) else 0.0
        for a, lam, ph in self.curve:
            out = out + a * np.sin(2 * np.pi * x / lam + ph)
        return out

    def slope(self, x):
        out = np.zeros_like(x, dtype=np.float64) if isinstance(x, np.ndarray) else 0.0
        for a, lam, ph in self.curve:
            out = out + a * 2 * np.pi / lam * np.cos(2 * np.pi * x / lam + ph)
        return out

    def heading(self, x: float) -> float:
        return math.atan(float(self.slope(x)))

    def lanes(self) -> list[tuple[float, int]]:
        """Driving lanes as (s of the centre, direction +1 / -1), right lanes first (nearest the centre first)."""
        out = [(-(i + 0.5) * self.lane_w, 1) for i in range(self.n_right)]
        out += [((i + 0.5) * self.lane_w, -1) for i in range(self.n_left)]
        return out

    def ground_shade(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Road texture: asphalt with markings between the kerbs, verge beyond. ``p (n, 3)`` world points."""
        x = p[:, 0].astype(np.float64)
        y = p[:, 1].astype(np.float64)
        s = (y - self.yc(x)).astype(np.float32)
        x32 = x.astype(np.float32)
        n = len(x)
        albedo = np.empty((n, 3), np.float32)
        refl = np.empty(n, np.float32)
        road = (s > self.right_edge) & (s < self.left_edge)
        # Asphalt: two octaves of noise, fine speckle, darker tyre tracks.
        v = 0.78 + 0.3 * fbm2(x32 * 0.35, s * 0.35, 2, self.seed) + 0.1 * hash01(np.floor(x32 * 25), np.floor(s * 25))
        w = self.lane_w
        track = np.abs(np.abs(_frac(s / w) - 0.5) - 0.25) < 0.06
        v = v * np.where(track, 0.92, 1.0)
        albedo[:] = np.asarray(self.asphalt, np.float32) * v[:, None]
        refl[:] = 0.12
        paint = np.zeros(n, bool)
        yellow = np.zeros(n, bool)
        half = 0.07
        dash = _frac((x32 + 1.3) / 9.0) < 1.0 / 3.0
        if self.centre_marking == "double_yellow":
            yellow |= (np.abs(np.abs(s) - 0.12) < 0.055) & road
        elif self.centre_marking == "dashed_white":
            paint |= (np.abs(s) < half) & dash
        else:
            paint |= np.abs(s) < half
        for i in range(1, self.n_right):
            paint |= (np.abs(s + i * w) < half) & dash
        for i in range(1, self.n_left):
            paint |= (np.abs(s - i * w) < half) & dash
        # Edge lines between the last driving lane and the parking lane (or the gutter).
        r_line = -self.n_right * w + (0.0 if self.park_right else 0.35)
        l_line = self.n_left * w - (0.0 if self.park_left else 0.35)
        paint |= (np.abs(s - r_line) < 0.06) | (np.abs(s - l_line) < 0.06)
        # Parking bay ticks every 6 m.
        in_park = ((s < -self.n_right * w) & self.park_right) | ((s > self.n_left * w) & self.park_left)
        paint |= in_park & road & (_frac(x32 / 6.0) < 0.02)
        # Crosswalks: zebra stripes across the road, at most one per CROSSWALK_BLOCK_M.
        b = np.floor(x32 / CROSSWALK_BLOCK_M)
        has = hash01(b, 3, 0, self.seed) < self.crosswalk_prob
        x_cw = b * CROSSWALK_BLOCK_M + 8.0 + 40.0 * hash01(b, 4, 0, self.seed)
        in_cw = has & (x32 >= x_cw) & (x32 < x_cw + 3.5) & (_frac(s / 1.1) < 0.5) & road
        stop = has & (np.abs(x32 - (x_cw - 1.5)) < 0.2) & (s < 0) & (s > -self.n_right * w)
        paint |= in_cw | stop
        wear = 0.8 + 0.25 * value_noise2(x32 * 2.0, s * 2.0, self.seed + 1)
        paint &= road
        albedo[paint] = (np.array([0.86, 0.86, 0.84], np.float32) * wear[paint, None])
        albedo[yellow] = (np.array([0.85, 0.68, 0.12], np.float32) * wear[yellow, None])
        refl[paint | yellow] = 0.65
        off = ~road
        if off.any():
            g = 0.7 + 0.5 * fbm2(x32[off] * 0.6, s[off] * 0.6, 2, self.seed + 2)
            albedo[off] = np.asarray(self.verge, np.float32) * g[:, None]
            refl[off] = 0.35
        return albedo, refl


def _frac(x: np.ndarray) -> np.ndarray:
    return x - np.floor(x)


class PlainGround:
    """A checkerboard ground (2 m squares) for test scenes."""

    def __init__(self, square_m: float = 2.0, colours: tuple[tuple[float, ...], tuple[float, ...]] = (
            (0.35, 0.35, 0.35), (0.55, 0.55, 0.55)), reflectivity: float = 0.2) -> None:
        self.square_m = square_m
        self.colours = np.asarray(colours, np.float32)
        self.reflectivity = reflectivity

    def ground_shade(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ix = np.floor(p[:, 0] / self.square_m).astype(np.int64)
        iy = np.floor(p[:, 1] / self.square_m).astype(np.int64)
        return self.colours[(ix + iy) & 1], np.full(len(p), self.reflectivity, np.float32)


def _within(prims: Primitives, xy: np.ndarray, radius: float) -> Primitives:
    """The primitives whose bounding sphere reaches within ``radius`` (horizontally) of ``xy``."""
    if not len(prims):
        return prims
    d = np.hypot(prims.center[:, 0] - xy[0], prims.center[:, 1] - xy[1]) - prims.bounding_radius()
    return prims.subset(np.flatnonzero(d < radius))


class StaticScene:
    """Explicit primitives over a plain (or given) ground: for tests and hand-made set-ups. Time has no effect."""

    def __init__(self, prims: Primitives, *, seed: int = 0, lighting: Lighting | None = None,
                 ground: PlainGround | StreetLayout | None = None) -> None:
        self.prims = prims
        self.seed = seed
        self.lighting = lighting or default_lighting()
        self.ground = ground or PlainGround()

    def primitives_near(self, xy: np.ndarray, radius: float, time_s: float) -> Primitives:
        return self.prims

    def static_near(self, xy: np.ndarray, radius: float) -> Primitives:
        return self.prims

    def moving_near(self, xy: np.ndarray, radius: float, time_s: float) -> Primitives:
        return Primitives.empty()

    def ground_shade(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.ground.ground_shade(p)


# ----------------------------------------------------------------------------------------------------------------------
# Object templates (local frame: x forward, y left, z up, origin on the ground)
# ----------------------------------------------------------------------------------------------------------------------


def car_template(rng: np.random.Generator) -> Primitives:
    """A car as boxes + wheel cylinders + lights, in its own frame (x forward, origin on the ground at its centre)."""
    b = PrimitiveBuilder()
    style = rng.choice(["sedan", "hatch", "suv", "van"], p=[0.4, 0.25, 0.2, 0.15])
    L = {"sedan": rng.uniform(4.3, 4.9), "hatch": rng.uniform(3.7, 4.2), "suv": rng.uniform(4.4, 4.9),
         "van": rng.uniform(4.8, 5.6)}[style]
    W = rng.uniform(1.7, 1.95)
    body_h = {"sedan": 0.62, "hatch": 0.65, "suv": 0.8, "van": 1.1}[style]
    cabin_h = {"sedan": 0.48, "hatch": 0.52, "suv": 0.6, "van": 0.7}[style]
    cabin_l = {"sedan": 0.5, "hatch": 0.55, "suv": 0.6, "van": 0.75}[style] * L
    cabin_x = {"sedan": -0.05, "hatch": -0.12, "suv": -0.1, "van": -0.08}[style] * L
    col = _pick(rng, CAR_COLOURS, 0.02)
    z0 = 0.28
    refl_body = 0.3 + 0.4 * float(col.mean())
    b.add(BOX, (0, 0, z0 + body_h / 2), (L / 2, W / 2, body_h / 2), Material.CAR_BODY, col, reflectivity=refl_body)
    glass = np.array([0.08, 0.1, 0.13]) * rng.uniform(0.8, 1.4)
    b.add(BOX, (cabin_x, 0, z0 + body_h + cabin_h / 2), (cabin_l / 2, W / 2 * 0.9, cabin_h / 2), Material.CAR_GLASS,
          glass, color2=col, reflectivity=refl_body)
    r = rng.uniform(0.3, 0.36)
    wx = L / 2 - max(0.7, 0.17 * L)
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.add(CYLINDER, (sx * wx, sy * (W / 2 - 0.12), r), (r, r, 0.11), Material.TYRE, (0.04, 0.04, 0.04),
                  rot=rot_x(math.pi / 2), color2=(0.5, 0.5, 0.52), reflectivity=0.08, max_dist=LOD_SMALL_M)
    for sy in (-1, 1):
        b.add(BOX, (L / 2, sy * (W / 2 - 0.25), z0 + body_h * 0.7), (0.03, 0.16, 0.06), Material.LAMP,
              (0.95, 0.93, 0.85), reflectivity=0.6, max_dist=LOD_SMALL_M)
        b.add(BOX, (-L / 2, sy * (W / 2 - 0.22), z0 + body_h * 0.72), (0.03, 0.14, 0.07), Material.LAMP,
              (0.75, 0.05, 0.04), reflectivity=0.6, max_dist=LOD_SMALL_M)
    return b.build()


def _pose2d(x: float, y: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = (x, y)
    return T


# ----------------------------------------------------------------------------------------------------------------------
# Block generation
# ----------------------------------------------------------------------------------------------------------------------


class _BlockGen:
    """Static content of one block ``[x0, x0 + block_m)`` of a street."""

    def __init__(self, layout: StreetLayout, cfg: SceneConfig, rng: np.random.Generator, x0: float) -> None:
        self.L, self.cfg, self.rng, self.x0 = layout, cfg, rng, x0
        self.x1 = x0 + cfg.block_m
        self.b = PrimitiveBuilder()
        self.cars: list[Primitives] = []

    def xy(self, x: float, s: float) -> tuple[float, float]:
        return x, float(self.L.yc(x)) + s

    def run(self) -> Primitives:
        for side in (-1, 1):
            self.sidewalk(side)
            self.lots(side)
            self.street_lights(side)
            self.trees(side)
            self.signs(side)
            self.furniture(side)
            self.parked_cars(side)
        return Primitives.concat([self.b.build(), *self.cars])

    def sidewalk(self, side: int) -> None:
        e, w = self.L.edge(side), self.L.sidewalk(side)
        grey = self.rng.uniform(0.55, 0.72)
        col = np.array([grey, grey * 0.98, grey * 0.95])
        kerb = np.array([0.72, 0.71, 0.68]) * self.rng.uniform(0.9, 1.05)
        tile = float(self.rng.choice([0.4, 0.5, 0.6, 1.0]))
        seg = 10.0
        n = round(self.cfg.block_m / seg)
        for i in range(n):
            xm = self.x0 + (i + 0.5) * (self.cfg.block_m / n)
            x, y = self.xy(xm, side * (e + w / 2))
            self.b.add(BOX, (x, y, KERB_H / 2), (self.cfg.block_m / n / 2 + 0.3, w / 2, KERB_H / 2), Material.PAVEMENT,
                       col, yaw=self.L.heading(xm), color2=kerb, param=(tile,), reflectivity=0.3)

    def lots(self, side: int) -> None:
        rng, L = self.rng, self.L
        front = L.edge(side) + L.sidewalk(side)  # |s| of the sidewalk's outer edge
        x = self.x0 + rng.uniform(0, 2)
        while x < self.x1 - 4:
            width = min(rng.uniform(7, 22), self.x1 - x)
            if width < 4:
                break
            xm = x + width / 2
            yaw = L.heading(xm)
            setback = rng.uniform(0, 0.8) if L.urban else rng.uniform(2.0, 7.0)
            u = rng.random()
            if u < self.cfg.building_prob:
                self.building(side, xm, width, front + setback, yaw)
                if setback > 1.5:
                    self.yard(side, xm, width, front, setback, yaw)
            elif u < self.cfg.building_prob + (1 - self.cfg.building_prob) / 2:
                self.wall(side, xm, width, front + 0.3, yaw)
            else:
                # Empty lot: a tree or two, maybe a hedge further back.
                for _ in range(int(rng.integers(0, 3))):
                    self.tree(xm + rng.uniform(-width / 2, width / 2), side * (front + rng.uniform(2, 10)))
            gap = 0.0 if (L.urban and rng.random() < 0.6) else rng.uniform(1.0, 6.0)
            x += width + gap

    def building(self, side: int, xm: float, width: float, s_face: float, yaw: float) -> None:
        rng = self.rng
        depth = rng.uniform(8, 16)
        h = rng.uniform(8, 28) if self.L.urban else rng.uniform(5, 11)
        col = _pick(rng, FACADE_COLOURS)
        glass = np.array([0.14, 0.18, 0.25]) * rng.uniform(0.7, 1.3) + rng.normal(0, 0.02, 3)
        floor_h = rng.uniform(2.8, 3.6)
        h = max(floor_h * 1.9, round(h / floor_h) * floor_h + rng.uniform(0.3, 1.2))
        param = (rng.uniform(2.0, 3.8), floor_h, rng.uniform(0.35, 0.7), rng.uniform(0.35, 0.5))
        x, y = self.xy(xm, side * (s_face + depth / 2))
        self.b.add(BOX, (x, y, h / 2), (width / 2, depth / 2, h / 2), Material.FACADE, col, yaw=yaw, color2=glass,
                   param=param, reflectivity=float(rng.uniform(0.25, 0.45)))
        if h > 12 and rng.random() < 0.3:  # set-back upper storey for a varied skyline
            h2 = rng.uniform(3, 8)
            x, y = self.xy(xm, side * (s_face + depth / 2 + 2))
            self.b.add(BOX, (x, y, h + h2 / 2), (width / 2 * 0.7, depth / 2 - 1.5, h2 / 2), Material.FACADE,
                       col * 0.9, yaw=yaw, color2=glass, param=param, reflectivity=0.35)

    def yard(self, side: int, xm: float, width: float, front: float, setback: float, yaw: float) -> None:
        rng = self.rng
        u = rng.random()
        if u < 0.35:
            x, y = self.xy(xm, side * (front + 0.5))
            hh = rng.uniform(0.8, 1.6)
            self.b.add(BOX, (x, y, hh / 2), (width / 2 - 0.5, 0.45, hh / 2), Material.FOLIAGE,
                       np.array([0.15, 0.35, 0.12]) * rng.uniform(0.7, 1.2), yaw=yaw, color2=(0.3, 0.4, 0.15),
                       reflectivity=0.45)
        elif u < 0.6:
            self.wall(side, xm, width - 1.0, front + 0.2, yaw, height=rng.uniform(0.8, 1.5))
        if rng.random() < 0.5:
            self.tree(xm + rng.uniform(-width / 3, width / 3), side * (front + setback * rng.uniform(0.4, 0.7)))

    def wall(self, side: int, xm: float, width: float, s: float, yaw: float, height: float | None = None) -> None:
        rng = self.rng
        h = height if height is not None else rng.uniform(1.5, 2.6)
        x, y = self.xy(xm, side * (s + 0.15))
        col = _pick(rng, FACADE_COLOURS[[1, 2, 7, 10]])
        self.b.add(BOX, (x, y, h / 2), (width / 2, 0.15, h / 2), Material.PLAIN, col, yaw=yaw, reflectivity=0.35)

    def street_lights(self, side: int) -> None:
        rng, L = self.rng, self.L
        spacing = rng.uniform(20, 35)
        x = self.x0 + rng.uniform(0, spacing)
        e = L.edge(side)
        while x < self.x1:
            H = rng.uniform(6.0, 9.0)
            yaw = L.heading(x)
            s_pole = side * (e + 0.45)
            px, py = self.xy(x, s_pole)
            self.b.add(CYLINDER, (px, py, H / 2), (0.1, 0.1, H / 2), Material.METAL, (0.42, 0.43, 0.45), yaw=yaw,
                       reflectivity=0.5)
            arm = rng.uniform(1.2, 2.2)
            ax, ay = self.xy(x, s_pole - side * arm / 2)
            self.b.add(BOX, (ax, ay, H - 0.1), (0.05, arm / 2, 0.05), Material.METAL, (0.42, 0.43, 0.45), yaw=yaw,
                       reflectivity=0.5)
            lx, ly = self.xy(x, s_pole - side * arm)
            self.b.add(BOX, (lx, ly, H - 0.22), (0.3, 0.14, 0.07), Material.LAMP, (0.95, 0.92, 0.8), yaw=yaw,
                       reflectivity=0.4, max_dist=LOD_SMALL_M * 1.5)
            x += spacing * rng.uniform(0.9, 1.1)

    def trees(self, side: int) -> None:
        rng = self.rng
        if hash01(int(self.L.seed), side, 77) >= self.cfg.tree_prob:  # a whole side either has a tree row or not
            return
        spacing = rng.uniform(8, 18)
        x = self.x0 + rng.uniform(0, spacing)
        while x < self.x1:
            self.tree(x, side * (self.L.edge(side) + min(1.2, self.L.sidewalk(side) / 2)), on_sidewalk=True)
            x += spacing * rng.uniform(0.8, 1.25)

    def tree(self, x: float, s: float, on_sidewalk: bool = False) -> None:
        rng = self.rng
        z0 = KERB_H if on_sidewalk else 0.0
        th = rng.uniform(1.8, 3.2)
        tr = rng.uniform(0.1, 0.22)
        px, py = self.xy(x, s)
        bark = np.array([0.33, 0.25, 0.18]) * rng.uniform(0.7, 1.2)
        self.b.add(CYLINDER, (px, py, z0 + th / 2 + 0.3), (tr, tr, th / 2 + 0.3), Material.BARK, bark,
                   reflectivity=0.25)
        rx, rz = rng.uniform(1.3, 2.8), rng.uniform(1.5, 3.2)
        ry = rx * rng.uniform(0.8, 1.2)
        green = np.array([0.16, 0.34, 0.1]) * rng.uniform(0.7, 1.3) + rng.normal(0, 0.03, 3)
        self.b.add(ELLIPSOID, (px, py, z0 + th + rz * 0.8), (rx, ry, rz), Material.FOLIAGE, green,
                   yaw=rng.uniform(0, math.pi), color2=(0.35, 0.42, 0.12), reflectivity=0.45)
        if rng.random() < 0.4:  # a second lobe makes the crown less regular
            self.b.add(ELLIPSOID, (px + rng.uniform(-0.8, 0.8), py + rng.uniform(-0.8, 0.8), z0 + th + rz * 1.3),
                       (rx * 0.7, ry * 0.7, rz * 0.6), Material.FOLIAGE, green * 1.1, color2=(0.35, 0.42, 0.12),
                       reflectivity=0.45)

    def signs(self, side: int) -> None:
        rng, L = self.rng, self.L
        for _ in range(int(rng.poisson(self.cfg.sign_rate))):
            x = rng.uniform(self.x0, self.x1)
            s = side * (L.edge(side) + 0.35)
            H = rng.uniform(2.0, 2.7)
            px, py = self.xy(x, s)
            self.b.add(CYLINDER, (px, py, H / 2), (0.035, 0.035, H / 2), Material.METAL, (0.6, 0.6, 0.62),
                       reflectivity=0.5)
            yaw = L.heading(x)
            t = np.array([math.cos(yaw), math.sin(yaw), 0.0])
            z_l = -t if side < 0 else t  # the face looks at the traffic of its side
            y_l = np.array([0.0, 0.0, 1.0])
            x_l = np.cross(y_l, z_l)
            R = np.stack([x_l, y_l, z_l], axis=1)
            style = int(rng.integers(0, 4))
            back = (0.55, 0.55, 0.57)
            if style in (0, 1):
                r = rng.uniform(0.3, 0.42)
                col = (0.75, 0.06, 0.06) if style == 0 else (0.05, 0.2, 0.62)
                self.b.add(CYLINDER, (px, py, H + r), (r, r, 0.015), Material.SIGN, col, rot=R, color2=back,
                           param=(style,), reflectivity=0.95)
            elif style == 2:
                h = rng.uniform(0.3, 0.42)
                R45 = R @ np.array([[math.cos(math.pi / 4), -math.sin(math.pi / 4), 0],
                                    [math.sin(math.pi / 4), math.cos(math.pi / 4), 0], [0, 0, 1]])
                self.b.add(BOX, (px, py, H + h * 1.42), (h, h, 0.015), Material.SIGN, (0.9, 0.72, 0.1), rot=R45,
                           color2=back, param=(style,), reflectivity=0.95)
            else:
                w, h = rng.uniform(0.4, 0.9), rng.uniform(0.3, 0.6)
                col = (0.05, 0.35, 0.15) if rng.random() < 0.5 else (0.06, 0.2, 0.55)
                self.b.add(BOX, (px, py, H + h), (w, h, 0.015), Material.SIGN, col, rot=R, color2=back,
                           param=(style,), reflectivity=0.95)

    def furniture(self, side: int) -> None:
        rng, L = self.rng, self.L
        e, w = L.edge(side), L.sidewalk(side)
        for _ in range(int(rng.poisson(0.8))):  # bins
            x = rng.uniform(self.x0, self.x1)
            px, py = self.xy(x, side * (e + rng.uniform(0.4, w - 0.4)))
            col = (0.15, 0.3, 0.15) if rng.random() < 0.5 else (0.3, 0.3, 0.32)
            self.b.add(BOX, (px, py, KERB_H + 0.5), (0.3, 0.3, 0.5), Material.PLAIN, col, yaw=rng.uniform(0, 3),
                       reflectivity=0.3, max_dist=LOD_SMALL_M)
        if rng.random() < 0.3:  # a row of bollards
            x = rng.uniform(self.x0, self.x1 - 8)
            for i in range(int(rng.integers(3, 7))):
                px, py = self.xy(x + 1.5 * i, side * (e + 0.3))
                self.b.add(CYLINDER, (px, py, KERB_H + 0.45), (0.08, 0.08, 0.45), Material.METAL, (0.3, 0.3, 0.3),
                           reflectivity=0.5, max_dist=LOD_SMALL_M)
        for _ in range(int(rng.poisson(self.cfg.pedestrian_rate))):
            x = rng.uniform(self.x0, self.x1)
            px, py = self.xy(x, side * (e + rng.uniform(0.5, w - 0.3)))
            hgt = rng.uniform(1.5, 1.9)
            body = hgt - 0.28
            self.b.add(CYLINDER, (px, py, KERB_H + body / 2), (0.2, 0.2, body / 2), Material.PLAIN,
                       _pick(rng, CLOTHES), reflectivity=0.3, max_dist=LOD_SMALL_M * 1.5)
            self.b.add(ELLIPSOID, (px, py, KERB_H + body + 0.13), (0.11, 0.11, 0.13), Material.PLAIN,
                       SKIN[rng.integers(len(SKIN))], reflectivity=0.3, max_dist=LOD_SMALL_M)

    def parked_cars(self, side: int) -> None:
        L, rng = self.L, self.rng
        if not (L.park_right if side < 0 else L.park_left):
            return
        n_lanes = L.n_right if side < 0 else L.n_left
        s = side * (n_lanes * L.lane_w + PARK_W / 2 + 0.05)
        slot = 6.0
        for i in range(int(self.cfg.block_m // slot)):
            if rng.random() >= self.cfg.parked_car_prob:
                continue
            x = self.x0 + (i + 0.5) * slot + rng.uniform(-0.4, 0.4)
            yaw = L.heading(x) + (0.0 if side < 0 else math.pi) + rng.normal(0, 0.02)
            px, py = self.xy(x, s + rng.uniform(-0.1, 0.1))
            self.cars.append(car_template(rng).transformed(_pose2d(px, py, yaw)))


# ----------------------------------------------------------------------------------------------------------------------
# The street scene
# ----------------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Lane:
    s: float
    speed: float  # signed (m/s along +x)
    index: int


class StreetScene:
    """An infinite procedural street (see the module docstring). The same seed gives the same street, lighting,
    traffic and ego trajectory (:attr:`trajectory`)."""

    def __init__(self, seed: int, config: SceneConfig | None = None,
                 speed_mps: tuple[float, float] = (5.0, 12.0), max_cached_blocks: int = 64) -> None:
        self.seed = int(seed)
        self.config = config or SceneConfig()
        rng = np.random.default_rng([self.seed, 0])
        self.layout = StreetLayout.random(self.seed, rng, self.config)
        self.lighting = random_lighting(rng)
        right = [i for i, (_, d) in enumerate(self.layout.lanes()) if d > 0]
        # The ego keeps to the rightmost lane more often than not.
        self.ego_lane = right[-1] if (len(right) == 1 or rng.random() < 0.6) else right[int(rng.integers(len(right)))]
        lanes = self.layout.lanes()
        self.trajectory = Trajectory.random(self.layout, lanes[self.ego_lane][0], speed_mps,
                                            np.random.default_rng([self.seed, 1]))
        v_ego = self.trajectory.v_mean
        self.lanes: list[_Lane] = []
        for i, (s, d) in enumerate(lanes):
            if i == self.ego_lane:
                continue
            if d > 0:  # same direction: keep a relative speed so that cars overtake or are overtaken
                v = v_ego + float(rng.choice([-1, 1])) * rng.uniform(2.5, 5.0)
                v = max(v, 2.0)
            else:
                v = -rng.uniform(6.0, 14.0)
            self.lanes.append(_Lane(s=s, speed=float(v), index=i))
        self._lead = self._follow_params(rng)
        self._follow = self._follow_params(rng)
        self._lead_car = car_template(np.random.default_rng([self.seed, 2]))
        self._follow_car = car_template(np.random.default_rng([self.seed, 3]))
        self._blocks: OrderedDict[int, Primitives] = OrderedDict()
        self._slots: OrderedDict[tuple[int, int], tuple[Primitives, float] | None] = OrderedDict()
        self._max_blocks = max_cached_blocks

    def _follow_params(self, rng: np.random.Generator) -> tuple[bool, float, float, float, float]:
        present = bool(rng.random() < self.config.lead_car_prob)
        return present, rng.uniform(10, 28), rng.uniform(0, 4), 2 * math.pi / rng.uniform(8, 20), rng.uniform(0, 6.3)

    # -- static content ------------------------------------------------------------------------------------------------

    def block(self, b: int) -> Primitives:
        """The static primitives of block ``b`` (x in ``[b, b + 1) * block_m``), generated once and cached."""
        if b in self._blocks:
            self._blocks.move_to_end(b)
            return self._blocks[b]
        rng = np.random.default_rng([self.seed, 100, b + (1 << 40)])
        prims = _BlockGen(self.layout, self.config, rng, b * self.config.block_m).run()
        self._blocks[b] = prims
        if len(self._blocks) > self._max_blocks:
            self._blocks.popitem(last=False)
        return prims

    # -- moving content ------------------------------------------------------------------------------------------------

    def _slot_car(self, lane: _Lane, j: int) -> tuple[Primitives, float] | None:
        """The car of slot ``j`` of a lane (in the car's frame) and its offset inside the slot, or None."""
        key = (lane.index, j)
        if key in self._slots:
            return self._slots[key]
        rng = np.random.default_rng([self.seed, 200, lane.index, j + (1 << 40)])
        car = None
        if rng.random() < self.config.traffic_density:
            car = (car_template(rng), float(rng.uniform(3.5, TRAFFIC_SLOT_M - 3.5)))
        self._slots[key] = car
        if len(self._slots) > 4096:
            self._slots.popitem(last=False)
        return car

    def moving_cars(self, time_s: float, x_lo: float, x_hi: float) -> Primitives:
        """Moving cars (traffic lanes plus lead / follow cars) whose position at ``time_s`` is in ``[x_lo, x_hi]``."""
        parts = []
        L = self.layout
        for lane in self.lanes:
            shift = lane.speed * time_s
            for j in range(math.floor((x_lo - shift) / TRAFFIC_SLOT_M) - 1,
                           math.floor((x_hi - shift) / TRAFFIC_SLOT_M) + 1):
                slot = self._slot_car(lane, j)
                if slot is None:
                    continue
                car, offset = slot
                x = j * TRAFFIC_SLOT_M + offset + shift
                if not x_lo - 5 <= x <= x_hi + 5:
                    continue
                yaw = L.heading(x) + (0.0 if lane.speed > 0 else math.pi)
                parts.append(car.transformed(_pose2d(x, float(L.yc(x)) + lane.s, yaw)))
        traj = self.trajectory
        pairs = ((self._lead, self._lead_car, 1), (self._follow, self._follow_car, -1))
        for (present, g0, amp, om, ph), car, sign in pairs:
            if not present:
                continue
            x = traj.x(time_s) + sign * (g0 + amp * math.sin(om * time_s + ph))
            if x_lo - 5 <= x <= x_hi + 5:
                parts.append(car.transformed(_pose2d(x, float(L.yc(x)) + traj.lane_s, L.heading(x))))
        return Primitives.concat(parts)

    # -- Scene protocol ------------------------------------------------------------------------------------------------

    def static_near(self, xy: np.ndarray, radius: float) -> Primitives:
        """The static primitives of :meth:`primitives_near` (the same at every time)."""
        x = float(xy[0])
        bm = self.config.block_m
        pad = 30.0
        prims = Primitives.concat([self.block(b) for b in range(math.floor((x - radius - pad) / bm),
                                                                math.floor((x + radius + pad) / bm) + 1)])
        return _within(prims, xy, radius)

    def moving_near(self, xy: np.ndarray, radius: float, time_s: float) -> Primitives:
        """The moving primitives of :meth:`primitives_near` at ``time_s``."""
        x = float(xy[0])
        pad = 30.0
        return _within(self.moving_cars(time_s, x - radius - pad, x + radius + pad), xy, radius)

    def primitives_near(self, xy: np.ndarray, radius: float, time_s: float) -> Primitives:
        x = float(xy[0])
        bm = self.config.block_m
        pad = 30.0  # buildings and car templates stick out of their block by less than this
        b0, b1 = math.floor((x - radius - pad) / bm), math.floor((x + radius + pad) / bm)
        blocks = [self.block(b) for b in range(b0, b1 + 1)]
        prims = Primitives.concat([*blocks, self.moving_cars(time_s, x - radius - pad, x + radius + pad)])
        if not len(prims):
            return prims
        d = np.hypot(prims.center[:, 0] - xy[0], prims.center[:, 1] - xy[1]) - prims.bounding_radius()
        return prims.subset(np.flatnonzero(d < radius))

    def ground_shade(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.layout.ground_shade(p)
