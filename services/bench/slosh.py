"""Liquid on a moving printer: what sloshes out of an open vessel, and when a tip's hanging drop falls.

On a bed slinger (the Neptune 4) a Y move accelerates the bed and every open vessel on it; X and Z
moves accelerate the carriage and the tip. Each vessel's liquid is its first sloshing mode, a damped
oscillator driven by the bed's Y acceleration (Abramson's linear theory, NASA SP-106):

    eta'' + 2 zeta w eta' + w^2 eta = w^2 (L / g) a(t),   w^2 = g (k) tanh(k h)

with eta the surface's rise at the wall, L the half-length along Y (a round vessel's radius, a
rectangular one's half-side), k = 1.841 / L (round) or pi / (2 L) (rectangular), h the liquid's depth.
Held at a steady acceleration the surface tilts to eta = L a / g; a trapezoid's sudden start and stop
(Klipper's moves change acceleration at once) overshoot that by up to twice. Liquid that rises above
the rim leaves: the tilted surface's volume above the rim. Surface tension (which holds small wells'
menisci) is left out, so the simulator errs on the side of spilling.

A tip's hanging drop falls when the carriage's acceleration beats what holds it: the simulated bench's
`drop_accel`, a property of tip and liquid (docs/devices.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...shared.deck import Deck, Well
from .toolhead_sim import Segment

G_MM_S2 = 9810.0
ZETA = 0.05  # damping ratio of the first mode in a vessel of a few cm (viscous and wall damping)
STEP_S = 0.001


@dataclass
class Mode:
    """One vessel's first mode: its wall rise (mm) and rate, as of device time `t`."""

    eta: float = 0.0
    rate: float = 0.0
    t: float = -math.inf


@dataclass(frozen=True)
class Shape:
    """A vessel's opening seen by a Y move: its half-length along Y, and its width across (None: round)."""

    half_y: float
    width_x: float | None

    @classmethod
    def of(cls, well: Well) -> Shape:
        hx, hy = well.half_extent
        return cls(hy, None if well.diameter is not None else 2 * hx)

    def natural_w(self, depth: float) -> float:
        """The first mode's angular frequency at a liquid depth (mm)."""
        k = (1.841 if self.width_x is None else math.pi / 2) / self.half_y
        return math.sqrt(G_MM_S2 * k * math.tanh(k * max(depth, 1e-3)))

    def overflow_ul(self, eta: float, freeboard: float) -> float:
        """The volume above the rim of a surface tilted to rise `eta` at the wall (a plane through the mean
        level): what leaves the vessel."""
        if eta <= freeboard:
            return 0.0
        y = np.linspace(-self.half_y, self.half_y, 401)
        rise = np.clip(eta * y / self.half_y - freeboard, 0.0, None)
        width = 2 * np.sqrt(np.clip(self.half_y**2 - y**2, 0.0, None)) if self.width_x is None \
            else np.full_like(y, self.width_x)
        f = rise * width
        return float((f.sum() - (f[0] + f[-1]) / 2) * (y[1] - y[0]))  # the trapezoid rule


def _phases(seg: Segment) -> list[tuple[float, float]]:
    """(duration s, acceleration along the move mm/s^2): speeding up, cruising, slowing down."""
    ta, tc, _ = seg._phases()
    return [(ta, seg.a), (tc, 0.0), (ta, -seg.a)] if seg.length > 0 else []


class Slosh:
    """The vessels' modes and the tip's drop, advanced by each move the printer made."""

    def __init__(self, deck: Deck, drop_accel: float, drop_ul: float) -> None:
        self.deck = deck
        self.drop_accel, self.drop_ul = drop_accel, drop_ul
        self.modes: dict[str, Mode] = {}

    def spills(self, seg: Segment) -> dict[str, float]:
        """uL over each vessel's rim during `seg` and the ringing after it (vessels that hold liquid)."""
        d = seg.length
        share = abs(seg.end[1] - seg.start[1]) / d if d > 0 else 0.0
        out: dict[str, float] = {}
        if share <= 1e-9:
            return out
        for well in self.deck.all_wells():
            if self.deck.labware[well.labware].kind == "tiprack" or well.volume_ul <= 0:
                continue
            lost = self._drive(well, seg, share)
            if lost > 1e-6:
                out[well.ref] = lost
        return out

    def _drive(self, well: Well, seg: Segment, share: float) -> float:
        shape = Shape.of(well)
        depth = well.volume_ul / well.area_mm2
        freeboard = (well.z_top - well.z_bottom) - depth
        w = shape.natural_w(depth)
        mode = self.modes.setdefault(well.ref, Mode())
        sign = math.copysign(1.0, seg.end[1] - seg.start[1])
        _ring(mode, w, seg.t0)
        # speeding up and slowing down each add at most twice their steady tilt to the ringing there is
        reach = math.hypot(mode.eta, mode.rate / w) + 4 * shape.half_y * seg.a * share / G_MM_S2
        watch = reach > freeboard
        peak = 0.0
        for dur, acc in _phases(seg):
            peak = max(peak, _run(mode, w, shape.half_y, sign * share * acc, dur, watch))
        peak = max(peak, math.hypot(mode.eta, mode.rate / w))  # the ringing after the move ends
        if peak <= freeboard:
            return 0.0
        lost = min(well.volume_ul, shape.overflow_ul(peak, freeboard))
        mode.eta = math.copysign(min(abs(mode.eta), freeboard), mode.eta)
        return lost

    def drop_falls(self, seg: Segment) -> bool:
        """The carriage (X and Z) accelerated harder than the tip's hanging drop holds on."""
        d = seg.length
        if d <= 0:
            return False
        share = math.hypot(seg.end[0] - seg.start[0], seg.end[2] - seg.start[2]) / d
        return seg.a * share > self.drop_accel


def _ring(mode: Mode, w: float, until: float) -> None:
    """Free, damped ringing from the mode's last time to `until` (exact)."""
    dt = until - mode.t
    mode.t = until
    if not math.isfinite(dt) or dt > 60:
        mode.eta = mode.rate = 0.0
        return
    if dt <= 0:
        return
    _step(mode, w, 0.0, dt)


def _step(mode: Mode, w: float, forcing: float, dt: float) -> None:
    """Advance the damped oscillator by `dt` under a constant forcing (its steady wall rise), exactly."""
    wd = w * math.sqrt(1 - ZETA**2)
    x0, v0 = mode.eta - forcing, mode.rate
    decay = math.exp(-ZETA * w * dt)
    c, s = math.cos(wd * dt), math.sin(wd * dt)
    b = (v0 + ZETA * w * x0) / wd
    mode.eta = forcing + decay * (x0 * c + b * s)
    mode.rate = decay * ((-ZETA * w) * (x0 * c + b * s) + (-x0 * wd * s + b * wd * c))


def _run(mode: Mode, w: float, half: float, accel: float, dur: float, watch: bool = True) -> float:
    """Drive the mode for `dur` s at a steady acceleration; the largest |wall rise| on the way (`watch`: else
    only advanced, exactly, for a vessel that cannot reach its rim)."""
    forcing = half * accel / G_MM_S2
    peak = abs(mode.eta)
    # A damped ringing's largest excursion about its steady tilt comes within its first period: step through
    # that, then advance the rest of the phase exactly in one go.
    stepped = min(dur, 2 * math.pi / w) if watch else 0.0
    left = stepped
    while left > 1e-12:
        dt = min(STEP_S, left)
        _step(mode, w, forcing, dt)
        peak = max(peak, abs(mode.eta))
        left -= dt
    if dur > stepped:
        _step(mode, w, forcing, dur - stepped)
    mode.t += dur
    return peak
