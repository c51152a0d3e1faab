"""`rainbot-svc gantry`: the printer as a deck-aware, homing-guarded, e-stoppable motion service."""

from __future__ import annotations

import math
import threading
import time
from typing import Any, Literal

from pydantic import Field

from ...shared import messages as m
from ...shared.config import BenchConfig
from ...shared.deck import Deck, load_deck
from ...shared.errors import BadInput, Refused
from ...shared.kinematics import Move, plan
from ...shared.service import Context, NoArgs, Service, command
from .driver import PrinterDriver, make_driver

Vec = tuple[float, float, float]


class MoveTo(m.Args):
    x: float
    y: float
    z: float
    speed: float | None = Field(None, description="mm/s; default the configured travel speed")
    direct: bool = Field(False, description="straight line instead of lift / travel / descend")


class ToWell(m.Args):
    labware: str
    well: str = "A1"
    where: Literal["above", "top", "bottom"] = "above"
    offset: float = Field(0.0, description="mm added to the reference height (negative: deeper)")
    speed: float | None = None


class GantryService(Service):
    name = "gantry"

    def __init__(self, config: BenchConfig, driver: PrinterDriver | None = None, deck: Deck | None = None) -> None:
        super().__init__(config)
        self.cfg = config.gantry
        self.driver = driver or make_driver(self.cfg)
        self.deck = deck or load_deck(config.path(config.deck), self.cfg.limits)
        self.homed: set[str] = set()
        self.pos: Vec | None = None  # last known position; None before the first home
        self._plan: list[Move] = []  # the moves of the command in progress, for interpolation
        self._plan_lock = threading.Lock()
        self._t0 = time.monotonic()

    # ----------------------------------------------------------------- lifecycle hooks
    def open(self) -> None:
        self.driver.on_traffic = self._traffic
        self.driver.open()
        try:
            self.driver.printer_state()
        except Exception as exc:
            self.fault = f"printer not answering: {exc}"
        if self.driver.state == "shutdown":
            self.fault = "printer is shut down: reset (FIRMWARE_RESTART) needed"

    def make_safe(self) -> None:
        if self._moving():
            self.driver.emergency_stop()

    def halt(self) -> None:
        self.driver.emergency_stop()
        frozen = self.live_position()
        with self._plan_lock:
            self._plan.clear()
        self.pos = frozen
        self.homed.clear()

    def reset_device(self) -> None:
        self.driver.firmware_restart(timeout=self.cfg.timeout_s)
        self.homed.clear()

    def close(self) -> None:
        self.driver.close()

    def state_hz(self) -> float:
        return 25.0 if self._moving() else self.min_state_hz

    def state_data(self) -> dict[str, Any]:
        p = self.live_position()
        return {
            "position": list(p) if p else None,
            "homed_axes": "".join(a for a in "xyz" if a in self.homed),
            "moving": self._moving(),
            "printer_state": self.driver.state,
            "safe_z": self.deck.safe_z,
        }

    # ----------------------------------------------------------------- position model
    def _sim_now(self) -> float:
        return (time.monotonic() - self._t0) * self.config.time_scale

    def _moving(self) -> bool:
        with self._plan_lock:
            return bool(self._plan) and self._plan[-1].t_end > self._sim_now()

    def live_position(self) -> Vec | None:
        """Interpolated between commanded points while moving (the same trapezoids Klipper plans)."""
        with self._plan_lock:
            t = self._sim_now()
            for mv in self._plan:
                if t < mv.t_end:
                    return mv.position(t)
            if self._plan:
                return self._plan[-1].end
        return self.pos

    def _traffic(self, direction: str, line: str) -> None:
        if self.session is not None:
            msg = {"v": m.SCHEMA_VERSION, "ts": m.utcnow(), "dir": direction, "line": line}
            self.session.put(self.keys.gcode(), m.msgpack.packb(msg), encoding=m.MSGPACK)

    # ----------------------------------------------------------------- checks (before any byte is sent)
    def _check_speed(self, speed: float | None, field: str = "args.speed") -> float:
        v = self.cfg.travel_speed if speed is None else speed
        if not v > 0:
            raise BadInput(f"{field}: speed must be > 0 mm/s, got {v:g}", field=field)
        if v > self.cfg.limits.max_velocity:
            raise BadInput(f"{field}: {v:g} mm/s exceeds the printer's limit {self.cfg.limits.max_velocity:g} mm/s",
                           field=field)
        return v

    def _check_target(self, p: Vec) -> None:
        lim = self.cfg.limits
        for ax, val in zip("xyz", p, strict=True):
            axis = getattr(lim, ax)
            if not math.isfinite(val):
                raise BadInput(f"args.{ax}: must be a finite number", field=f"args.{ax}")
            if not axis.min <= val <= axis.max:
                raise BadInput(f"args.{ax}: {val:g} is outside the printer's travel {axis.min:g}..{axis.max:g}",
                               field=f"args.{ax}", code="out_of_range")

    def _require_homed(self) -> Vec:
        if self.homed != {"x", "y", "z"} or self.pos is None:
            raise Refused("not homed: run 'home' before any move", code="not_homed")
        return self.pos

    def _route(self, target: Vec, direct: bool) -> list[Vec]:
        """Waypoints: straight, or lift to safe Z, travel X/Y, descend (each checked against the deck)."""
        start = self._require_homed()
        self._check_target(target)
        if direct or (abs(start[0] - target[0]) < 1e-6 and abs(start[1] - target[1]) < 1e-6):
            points = [target]
        else:
            safe = max(self.deck.safe_z, start[2])
            points = [(start[0], start[1], safe), (target[0], target[1], safe), target]
            points = [p for i, p in enumerate(points) if i == 0 or p != points[i - 1]]
            if points[0] == start:
                points = points[1:]
        prev = start
        for p in points:
            self._check_target(p)
            self.deck.check_path(prev, p)
            prev = p
        return points

    # ----------------------------------------------------------------- execution
    def _execute(self, points: list[Vec], speed: float, ctx: Context) -> Vec:
        lim = self.cfg.limits
        start = self.pos
        assert start is not None
        lines = []
        moves = []
        t = self._sim_now()
        prev = start
        for p in points:
            v = min(speed, self.cfg.z_speed) if (p[0], p[1]) == (prev[0], prev[1]) else speed
            lines.append(f"G1 X{p[0]:.3f} Y{p[1]:.3f} Z{p[2]:.3f} F{v * 60:.0f}")
            mv = plan(prev, p, t, v, lim.max_velocity, lim.max_accel, lim.max_z_velocity, lim.max_z_accel)
            moves.append(mv)
            t = mv.t_end
            prev = p
        target = points[-1]
        ctx.emit("move_started", start=list(start), target=list(target), waypoints=[list(p) for p in points])
        with self._plan_lock:
            self._plan = moves
        self.publish_state()
        try:
            self.driver.run(["G90", *lines, "M400"], timeout=self.cfg.timeout_s)
        finally:
            with self._plan_lock:
                done = not self.estopped
                if done:
                    self._plan.clear()
        self.check_abort()
        self.pos = target
        ctx.emit("move_done", position=list(target))
        return target

    # ----------------------------------------------------------------- commands
    @command("home")
    def home(self, args: NoArgs, ctx: Context) -> dict[str, Any]:
        """G28: Z to the top of travel, then X and Y."""
        ctx.emit("home_started")
        self.driver.run(["G28", "M400"], timeout=self.cfg.timeout_s)
        self.check_abort()
        self.pos = self.driver.position()
        self.homed = {"x", "y", "z"}
        ctx.emit("home_done", position=list(self.pos))
        return {"position": list(self.pos)}

    @command("move_to", MoveTo)
    def move_to(self, args: MoveTo, ctx: Context) -> dict[str, Any]:
        """Move the tip end to (x, y, z), at safe height unless `direct`."""
        speed = self._check_speed(args.speed)
        points = self._route((args.x, args.y, args.z), args.direct)
        if not points:
            return {"position": list(self.pos or ())}
        return {"position": list(self._execute(points, speed, ctx))}

    @command("to_well", ToWell)
    def to_well(self, args: ToWell, ctx: Context) -> dict[str, Any]:
        """Go to a well: above it (safe height), at its top, or at its bottom, plus `offset` mm."""
        speed = self._check_speed(args.speed)
        w = self.deck.well(args.labware, args.well)
        base = {"above": self.deck.safe_z, "top": w.z_top, "bottom": w.z_bottom}[args.where]
        z = base + args.offset
        if z < w.z_bottom - 1e-6:
            raise Refused(f"{w.ref}: z {z:g} would be below the well's bottom ({w.z_bottom:g})", code="collision")
        points = self._route((w.x, w.y, z), direct=False)
        pos = self._execute(points, speed, ctx) if points else self.pos
        return {"position": list(pos or ()), "well": w.ref}

    @command("position", motion=False)
    def position(self, args: NoArgs, ctx: Context) -> dict[str, Any]:
        """The live (interpolated) position and homing state."""
        return self.state_data()
