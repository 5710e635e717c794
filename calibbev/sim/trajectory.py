"""The ego's drive along the street: a smooth, seeded function of time.

The street runs along world +x with a gently curving centreline ``y = y_c(x)`` (see :class:`StreetLayout`); lateral
positions are offsets ``s`` from it, ``y = y_c(x) + s`` (right-hand traffic: the ego drives in +x in a lane with
``s < 0``). The ego's longitudinal position integrates a speed that oscillates around its mean, its lateral offset
wobbles around the lane centre by a few decimetres, and its yaw follows the velocity direction, so consecutive frames
move forward and turn slightly with the road. Small pitch and roll oscillations stand in for suspension motion. The
rig's base frame sits on the ground (z = 0), as nuScenes' ego frame does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from calibbev.geometry import euler_zyx_to_matrix, make_se3


class Centreline(Protocol):
    def yc(self, x: np.ndarray | float) -> np.ndarray | float: ...

    def slope(self, x: np.ndarray | float) -> np.ndarray | float: ...


@dataclass(frozen=True)
class Trajectory:
    """``world_T_rig(t)`` for t in seconds since the first frame."""

    line: Centreline
    lane_s: float  # lateral offset of the lane centre (m)
    v_mean: float  # mean speed (m/s)
    v_amp: float  # speed oscillation amplitude (m/s), < v_mean
    v_omega: float  # rad/s
    v_phase: float
    wobble_m: float  # lateral wobble amplitude (m)
    wobble_omega: float
    wobble_phase: float
    pitch_amp: float  # rad
    roll_amp: float  # rad
    att_omega: float
    x0: float = 0.0

    @classmethod
    def random(cls, line: Centreline, lane_s: float, speed: tuple[float, float],
               rng: np.random.Generator) -> Trajectory:
        v_mean = float(rng.uniform(*speed))
        return cls(
            line=line, lane_s=lane_s, v_mean=v_mean, v_amp=float(rng.uniform(0.0, 0.25)) * v_mean,
            v_omega=2 * math.pi / float(rng.uniform(6.0, 16.0)), v_phase=float(rng.uniform(0, 2 * math.pi)),
            wobble_m=float(rng.uniform(0.05, 0.35)), wobble_omega=2 * math.pi / float(rng.uniform(5.0, 12.0)),
            wobble_phase=float(rng.uniform(0, 2 * math.pi)), pitch_amp=math.radians(float(rng.uniform(0.05, 0.4))),
            roll_amp=math.radians(float(rng.uniform(0.05, 0.3))), att_omega=2 * math.pi / float(rng.uniform(1.0, 3.0)),
        )

    def x(self, t: float) -> float:
        """Distance along the street at time t (m)."""
        w, p = self.v_omega, self.v_phase
        return self.x0 + self.v_mean * t + self.v_amp / w * (math.sin(w * t + p) - math.sin(p))

    def speed(self, t: float) -> float:
        return self.v_mean + self.v_amp * math.cos(self.v_omega * t + self.v_phase)

    def s(self, t: float) -> float:
        return self.lane_s + self.wobble_m * math.sin(self.wobble_omega * t + self.wobble_phase)

    def position(self, t: float) -> np.ndarray:
        """World position ``(3,)`` of the rig's base frame."""
        x = self.x(t)
        return np.array([x, float(self.line.yc(x)) + self.s(t), 0.0])

    def yaw(self, t: float) -> float:
        x = self.x(t)
        vx = self.speed(t)
        ds = self.wobble_m * self.wobble_omega * math.cos(self.wobble_omega * t + self.wobble_phase)
        vy = float(self.line.slope(x)) * vx + ds
        return math.atan2(vy, vx)

    def pose(self, t: float) -> np.ndarray:
        """``world_T_rig`` (4x4 float64) at time t (s)."""
        roll = self.roll_amp * math.sin(self.att_omega * t)
        pitch = self.pitch_amp * math.sin(self.att_omega * t * 0.77 + 1.0)
        R = euler_zyx_to_matrix(np.array([roll, pitch, self.yaw(t)]))
        return make_se3(R, self.position(t))
