"""Trapezoidal (constant-acceleration) moves on a cartesian gantry, as Klipper's toolhead plans them."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Move:
    start: tuple[float, float, float]
    end: tuple[float, float, float]
    t0: float  # simulated start time
    v: float  # cruise speed, mm/s
    a: float  # acceleration, mm/s^2

    @property
    def distance(self) -> float:
        return math.dist(self.start, self.end)

    def _profile(self) -> tuple[float, float, float]:
        """(t_accel, t_cruise, v_peak)."""
        d = self.distance
        if d == 0:
            return 0.0, 0.0, 0.0
        t_acc = self.v / self.a
        d_acc = 0.5 * self.a * t_acc**2
        if 2 * d_acc >= d:  # triangle: never reaches cruise speed
            v_peak = math.sqrt(d * self.a)
            return v_peak / self.a, 0.0, v_peak
        return t_acc, (d - 2 * d_acc) / self.v, self.v

    @property
    def duration(self) -> float:
        ta, tc, _ = self._profile()
        return 2 * ta + tc

    @property
    def t_end(self) -> float:
        return self.t0 + self.duration

    def travelled(self, t: float) -> float:
        ta, tc, vp = self._profile()
        d = self.distance
        s = max(0.0, t - self.t0)
        if s >= 2 * ta + tc:
            return d
        if s < ta:
            return 0.5 * self.a * s**2
        d_acc = 0.5 * self.a * ta**2
        if s < ta + tc:
            return d_acc + vp * (s - ta)
        r = s - ta - tc
        return d_acc + vp * tc + vp * r - 0.5 * self.a * r**2

    def time_at(self, distance: float) -> float:
        """When the move has covered `distance` mm (the inverse of travelled)."""
        ta, tc, vp = self._profile()
        d = self.distance
        x = min(max(distance, 0.0), d)
        if d == 0:
            return self.t0
        d_acc = 0.5 * self.a * ta**2
        if x <= d_acc:
            return self.t0 + math.sqrt(2 * x / self.a)
        if x <= d_acc + vp * tc:
            return self.t0 + ta + (x - d_acc) / vp
        r = d - x  # left to go, decelerating
        return self.t_end - math.sqrt(max(0.0, 2 * r / self.a))

    def point_at(self, distance: float) -> tuple[float, float, float]:
        d = self.distance
        f = 1.0 if d == 0 else min(1.0, max(0.0, distance / d))
        return tuple(a + (b - a) * f for a, b in zip(self.start, self.end, strict=True))  # type: ignore[return-value]

    def position(self, t: float) -> tuple[float, float, float]:
        d = self.distance
        if d == 0:
            return self.end
        f = min(1.0, self.travelled(t) / d)
        return tuple(a + (b - a) * f for a, b in zip(self.start, self.end, strict=True))  # type: ignore[return-value]


def plan(start: tuple[float, float, float], end: tuple[float, float, float], t0: float, speed: float,
         max_v: float, max_a: float, max_z_v: float, max_z_a: float) -> Move:
    """Klipper's limits: speed clamped to max_velocity; the Z share of a move limits its speed and accel."""
    d = math.dist(start, end)
    v = min(speed, max_v)
    a = max_a
    dz = abs(end[2] - start[2])
    if d > 0 and dz > 0:
        ratio = d / dz
        v = min(v, max_z_v * ratio)
        a = min(a, max_z_a * ratio)
    return Move(start, end, t0, v, a)
