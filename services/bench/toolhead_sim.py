"""The simulated printer's motion: where the carriage physically is, moving as Klipper's toolhead moves it.

The bench's own physics (the gantry service plans its published position independently): constant
acceleration trapezoids limited as klippy limits them (a move's Z share caps its speed and acceleration),
and klippy's look-ahead joining a queued move with the next at full speed when its junction-deviation
rule allows it (straight on, or nearly: pieces of one line rounded to a micron) and the next arrives
before the first began to slow down; later than that, the carriage stops and starts
again, as a real printer starved of moves does. Coordinates here are physical: the kinematic position
klippy reports is this minus an offset that homing (or SET_KINEMATIC_POSITION) sets.
"""

from __future__ import annotations

import collections
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass

Vec = tuple[float, float, float]


@dataclass(frozen=True)
class Segment:
    start: Vec
    end: Vec
    t0: float
    v: float  # cruise speed, mm/s
    a: float  # acceleration, mm/s^2

    @property
    def length(self) -> float:
        return math.dist(self.start, self.end)

    def _phases(self) -> tuple[float, float, float]:
        """(accelerating s, cruising s, peak speed)."""
        d = self.length
        if d <= 0:
            return 0.0, 0.0, 0.0
        t_acc = self.v / self.a
        if self.a * t_acc**2 >= d:  # never reaches cruise: a triangle
            peak = math.sqrt(d * self.a)
            return peak / self.a, 0.0, peak
        return t_acc, (d - self.a * t_acc**2) / self.v, self.v

    @property
    def t_end(self) -> float:
        ta, tc, _ = self._phases()
        return self.t0 + 2 * ta + tc

    @property
    def t_decel(self) -> float:
        """When it starts to slow down: until then a longer move along the same line looks the same."""
        ta, tc, _ = self._phases()
        return self.t0 + ta + tc

    def at(self, t: float) -> Vec:
        d = self.length
        if d <= 0 or t >= self.t_end:
            return self.end
        ta, tc, vp = self._phases()
        s = max(0.0, t - self.t0)
        if s < ta:
            x = 0.5 * self.a * s**2
        elif s < ta + tc:
            x = 0.5 * self.a * ta**2 + vp * (s - ta)
        else:
            r = s - ta - tc
            x = 0.5 * self.a * ta**2 + vp * tc + vp * r - 0.5 * self.a * r**2
        f = min(1.0, x / d)
        return tuple(p + (q - p) * f for p, q in zip(self.start, self.end, strict=True))  # type: ignore[return-value]


def _joins_at_speed(a: Segment, end: Vec, accel: float, square_corner_velocity: float) -> bool:
    """Would klippy take the junction from `a` onto a move to `end` without slowing down? Its junction
    deviation rule: v^2 <= R * jd * accel with R = sin(t/2) / (1 - sin(t/2)), t the angle at the corner."""
    u = [q - p for p, q in zip(a.start, a.end, strict=True)]
    w = [q - p for p, q in zip(a.end, end, strict=True)]
    nu, nw = math.hypot(*u), math.hypot(*w)
    if nu == 0 or nw == 0:
        return False
    cos_turn = sum(x * y for x, y in zip(u, w, strict=True)) / (nu * nw)  # 1: straight on
    if cos_turn <= 0:
        return False
    sin_half = math.sqrt(max(0.0, (1 + cos_turn) / 2))  # sin of half the corner's inner angle
    if sin_half >= 1 - 1e-15:
        return True
    jd = square_corner_velocity**2 * (math.sqrt(2) - 1) / accel
    return a.v**2 <= sin_half / (1 - sin_half) * jd * accel


class Toolhead:
    def __init__(self, now, max_v: float, max_a: float, max_z_v: float, max_z_a: float,
                 position: Vec = (0.0, 0.0, 0.0), square_corner_velocity: float = 5.0) -> None:
        self.now = now  # () -> simulated seconds
        self.max_v, self.max_a, self.max_z_v, self.max_z_a = max_v, max_a, max_z_v, max_z_a
        self.scv = square_corner_velocity
        self.min_cruise_ratio = 0.5  # klippy's default; kept only to report it
        # Each move once the carriage has made it (or an e-stop cut it), outside the lock: the world's physics.
        self.on_moved: Callable[[Segment], None] | None = None
        self.lock = threading.RLock()
        self._rest: Vec = position  # where the carriage sits when nothing moves
        self.queue: list[Segment] = []
        self.max_queued_s = 0.0  # the most motion ever queued ahead of the carriage (look-ahead audit)
        self.late_pieces = 0  # moves that would have joined the one before but came after it began to slow
        self._last: Segment | None = None  # the latest move queued (kept after it ended)
        self._done: collections.deque[Segment] = collections.deque(maxlen=256)  # recent moves, for position_at
        self._unreported: list[Segment] = []  # made moves on_moved has not heard of yet

    def _now_at(self) -> Vec:
        """Where the carriage is now, finished moves retired into the history (call under the lock)."""
        t = self.now()
        while self.queue and self.queue[0].t_end <= t:
            seg = self.queue.pop(0)
            self._done.append(seg)
            self._unreported.append(seg)
            self._rest = seg.end
        return self.queue[0].at(t) if self.queue and self.queue[0].t0 <= t else self._rest

    def position(self) -> Vec:
        with self.lock:
            p = self._now_at()
        self._report()
        return p

    def _report(self) -> None:
        """Each made move to on_moved, outside the lock: the world takes its own lock, and holding it asks
        the toolhead where the carriage was."""
        with self.lock:
            moved, self._unreported = self._unreported, []
        if self.on_moved is not None:
            for seg in moved:
                self.on_moved(seg)

    def position_at(self, t: float) -> Vec:
        """Where the carriage was at device time `t` (a moment just past: when a relay frame arrived)."""
        self.position()  # retire finished moves into the history (and report them) before taking the lock
        with self.lock:
            for seg in (*self._done, *self.queue):
                if seg.t0 <= t < seg.t_end:
                    return seg.at(t)
            later = [seg for seg in (*self._done, *self.queue) if seg.t0 > t]
            if later:  # at rest before the first of them began
                return later[0].start
            return self._rest if not self.queue else self.queue[-1].end

    def queued_s(self) -> float:
        """Seconds of motion still ahead of the carriage."""
        with self.lock:
            return max(0.0, self.queue[-1].t_end - self.now()) if self.queue else 0.0

    def end(self) -> Vec:
        with self.lock:
            return self.queue[-1].end if self.queue else self._now_at()

    def limits_for(self, start: Vec, end: Vec, speed: float) -> tuple[float, float]:
        """klippy's rule: the speed is capped at max_velocity, and a move's Z share caps speed and accel."""
        d = math.dist(start, end)
        v, a = min(speed, self.max_v), self.max_a
        dz = abs(end[2] - start[2])
        if d > 0 and dz > 0:
            v = min(v, self.max_z_v * d / dz)
            a = min(a, self.max_z_a * d / dz)
        return v, a

    def move(self, end: Vec, speed: float, accel: float | None = None) -> float:
        """Queue a straight move; returns when it will end (simulated seconds)."""
        with self.lock:
            t = self.now()
            start = self.end()
            if math.dist(start, end) <= 1e-9:
                return self.queue[-1].t_end if self.queue else t
            v, a = self.limits_for(start, end, speed)
            if accel is not None:
                a = min(a, accel)
            last = self.queue[-1] if self.queue else None
            prev = self._last
            if last is not None and t < last.t_decel and abs(last.v - v) < 1e-6 * v and abs(last.a - a) < 1e-6 * a \
                    and _joins_at_speed(last, end, a, self.scv):
                self.queue[-1] = Segment(last.start, end, last.t0, v, a)  # joined: the carriage keeps cruising
            else:
                if prev is not None and prev.end == start and t >= prev.t_decel and \
                        _joins_at_speed(prev, end, a, self.scv):
                    self.late_pieces += 1  # starved: the carriage slowed, stopped, and starts again
                t0 = max(t, last.t_end) if last is not None else t
                self.queue.append(Segment(start, end, t0, v, a))
            self._last = self.queue[-1]
            return self.queue[-1].t_end

    def set_limits(self, velocity: float | None = None, accel: float | None = None,
                   square_corner_velocity: float | None = None, min_cruise_ratio: float | None = None) -> None:
        """SET_VELOCITY_LIMIT: moves queued from now on obey the new limits."""
        with self.lock:
            self.max_v = self.max_v if velocity is None else velocity
            self.max_a = self.max_a if accel is None else accel
            self.scv = self.scv if square_corner_velocity is None else square_corner_velocity
            self.min_cruise_ratio = self.min_cruise_ratio if min_cruise_ratio is None else min_cruise_ratio

    def stop(self) -> Vec:
        """Motion ends where the carriage is now (an emergency stop)."""
        with self.lock:
            p = self._now_at()
            t = self.now()
            for seg in self.queue:  # what was travelled of the cut move stays in the history
                if seg.t0 <= t:
                    cut = Segment(seg.start, p, seg.t0, seg.v, seg.a) if seg.t_end > t else seg
                    self._done.append(cut)
                    self._unreported.append(cut)
            self.queue.clear()
            self._rest = p
        self._report()
        return p

    def idle_at(self) -> float:
        with self.lock:
            return self.queue[-1].t_end if self.queue else self.now()
