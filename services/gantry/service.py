"""`rainbot-svc gantry`: the printer as a deck-aware, homing-guarded, e-stoppable motion service.

Safety, in the order a command meets it: the printer's own setup is checked at connect (Z homes to
the top, a [homing_override] lifts Z before X and Y move, its limits contain ours: setup_check.py);
no motion before homing; every target inside the travel and every straight segment above the deck;
travel at the deck's safe height; speeds within the printer's and a plan no longer than max_move_s.
Motion goes to the printer in pieces, never more than `lookahead_s` of it queued, so if this process
dies the carriage stops within that time even when nothing else acts.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import threading
from collections.abc import Iterator
from typing import Any, Literal

from pydantic import Field, model_validator

from ...shared import messages as m
from ...shared.clock import Clock
from ...shared.config import BenchConfig
from ...shared.deck import Deck
from ...shared.errors import BadInput, DeviceError, EStopped, RainbotError, Refused
from ...shared.service import Context, NoArgs, Service, command
from . import setup_check
from .config import GantryConfig, bench_deck
from .driver import PrinterDriver, PrinterSetup, make_driver
from .kinematics import Move, plan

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
    z: float | None = Field(None, description="the absolute height, mm, instead of where/offset (e.g. a level "
                            "the caller computed from the liquid it tracks)")
    speed: float | None = None

    @model_validator(mode="after")
    def _one_height(self) -> ToWell:
        if self.z is not None and (self.where != "above" or self.offset != 0.0):
            raise ValueError("give z, or where with an offset, not both")
        return self


class GantryService(Service):
    name = "gantry"

    def __init__(self, config: BenchConfig, driver: PrinterDriver | None = None, deck: Deck | None = None,
                 clock: Clock | None = None) -> None:
        super().__init__(config, clock)
        self.cfg = GantryConfig.of(config)
        self.driver = driver or make_driver(self.cfg)
        self.deck = deck or bench_deck(config, state=False)
        self.homed: set[str] = set()
        self.pos: Vec | None = None  # last known position; None before the first home
        self.setup_problems: list[str] | None = None  # None: not checked yet (printer not answering)
        self.setup_report: PrinterSetup | None = None  # the printer's own report of its setup
        self._plan: list[Move] = []  # the moves of the command in progress, in device time, for interpolation
        self._plan_lock = threading.Lock()
        self._liquid_held = False  # the printer runs under the liquid limits (one command's motion)

    # ----------------------------------------------------------------- lifecycle hooks
    def open(self) -> None:
        self.driver.on_traffic = self._traffic
        try:
            self.driver.open()
            self.driver.printer_state()
        except RainbotError as exc:
            self.fault = f"printer not answering: {exc.message}"
            return
        if self.driver.state == "shutdown":  # latched from the start (start() sees it); the setup is read at reset
            return
        try:
            self._check_setup()
        except RainbotError as exc:
            self.fault = exc.message

    def start(self) -> None:
        super().start()
        self._watch_printer()

    def _watch_printer(self) -> None:
        """A printer in shutdown is a latched stop, whoever caused it (our e-stop, the guardian's halt, a
        person at the printer's screen, a thermal fault): latch, and say why and how to clear it."""
        if self.driver.state == "shutdown" and not self.estopped:
            why = self.driver.state_why or "shut down"
            self.trip(f"the printer is shut down ({why}): reset (FIRMWARE_RESTART, then home) to clear it",
                      kind="printer_shutdown")

    def _check_setup(self) -> list[str]:
        """Read the printer's limits and homing setup and compare them with ours (named, every one)."""
        try:
            setup = self.driver.setup()
        except RainbotError as exc:
            self.setup_problems = None
            raise DeviceError(f"cannot read the printer's setup: {exc.message}", code="printer_setup") from exc
        self.setup_report = setup
        self.setup_problems = setup_check.problems(setup, self.cfg.limits, self.deck)
        if self.setup_problems:
            self.fault = "printer setup: " + "; ".join(self.setup_problems)
        return self.setup_problems

    def _require_setup(self) -> None:
        problems = self.setup_problems if self.setup_problems is not None else self._check_setup()
        if problems:
            raise Refused("the printer is not set up as the gantry needs (docs/klipper.md): " + "; ".join(problems),
                          code="printer_setup")

    def make_safe(self) -> None:
        if self._moving():
            self.driver.emergency_stop()

    def halt(self) -> None:
        self.driver.emergency_stop()  # both drivers return at once (Moonraker's POST runs on its own thread)
        frozen = self.live_position()
        with self._plan_lock:
            self._plan.clear()
        self.pos = frozen
        self.homed.clear()

    def reset_device(self) -> str:
        self.driver.firmware_restart(timeout=self.cfg.restart_timeout_s)
        self.homed.clear()
        self._check_setup()  # a restart reloads printer.cfg: someone may have fixed (or broken) it
        return "printer restarted (FIRMWARE_RESTART); not homed: home before any move"

    def close(self) -> None:
        self.driver.close()

    def check_link(self) -> None:
        self.driver.quiet = True  # a STATUS a second is not traffic worth logging
        try:
            self.driver.printer_state()  # keeps printer_state the printer's own, too (its own stop button, say)
        finally:
            self.driver.quiet = False
        self._watch_printer()

    def reopen(self) -> None:
        self.driver.close()
        self.driver.open()
        self.driver.printer_state()

    def make_safe_after_loss(self) -> None:
        """Whatever the printer did while we could not see it: stop it; it must be restarted and homed."""
        self.driver.emergency_stop()
        with self._plan_lock:
            self._plan.clear()
        self.homed.clear()

    def state_hz(self) -> float:
        return 25.0 if self._moving() else self.min_state_hz

    def state_data(self) -> dict[str, Any]:
        p = self.live_position()
        return {
            "position": list(p) if p else None,
            "target": self._target(),  # where the last command sends the carriage (the position gets there)
            "homed_axes": "".join(a for a in "xyz" if a in self.homed),
            "moving": self._moving(),
            "printer_state": self.driver.state,
            "printer_setup": self.setup_problems,
            "estop": self.driver.estop_report,
            "safe_z": self.deck.safe_z,
        }

    # ----------------------------------------------------------------- position model
    def _target(self) -> list[float] | None:
        with self._plan_lock:
            return list(self._plan[-1].end) if self._plan else None

    def _moving(self) -> bool:
        with self._plan_lock:
            return bool(self._plan) and self._plan[-1].t_end > self.clock.now()

    def live_position(self) -> Vec | None:
        """Interpolated along the planned moves while moving (the trapezoids Klipper plans)."""
        with self._plan_lock:
            t = self.clock.now()
            for mv in self._plan:
                if t < mv.t_end:
                    return mv.position(t)
            if self._plan:
                return self._plan[-1].end
        return self.pos

    def _traffic(self, direction: str, line: str) -> None:
        if self.session is not None:
            msg = m.GcodeLine(dir=direction, line=line)
            self.session.put(self.keys.gcode(), m.encode(msg), encoding=m.MSGPACK)

    # ----------------------------------------------------------------- checks (before any byte is sent)
    def _check_speed(self, speed: float | None, field: str = "args.speed") -> float:
        v = self.cfg.travel_speed if speed is None else speed
        lim = self.cfg.limits.max_velocity
        if not self.cfg.min_speed <= v <= lim:
            raise BadInput(f"{field}: {v:g} mm/s is outside {self.cfg.min_speed:g}..{lim:g} mm/s "
                           "(gantry.min_speed .. the printer's max_velocity)", field=field, code="out_of_range")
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

    def _plan_moves(self, points: list[Vec], speed: float) -> list[Move]:
        """The trapezoids Klipper will run (from t=0), refused when the whole plan is too long."""
        lim = self.cfg.limits
        max_v, max_a = self.cfg.motion()
        moves, t, prev = [], 0.0, self.pos
        assert prev is not None
        for p in points:
            v = min(speed, self.cfg.z_speed) if (p[0], p[1]) == (prev[0], prev[1]) else speed
            mv = plan(prev, p, t, v, max_v, max_a, lim.max_z_velocity, lim.max_z_accel)
            moves.append(mv)
            t, prev = mv.t_end, p
        if t > self.cfg.max_move_s:
            raise Refused(f"the move would take {t:.0f} s, over gantry.max_move_s ({self.cfg.max_move_s:g} s): "
                          "raise the speed", code="too_long")
        return moves

    # ----------------------------------------------------------------- execution
    @contextlib.contextmanager
    def _liquid_limits(self) -> Iterator[None]:
        """The command's motion under the liquid limits; the printer's own [printer] values after (a shut-down
        printer is restarted before it moves again, and a restart reloads them)."""
        hold = self.cfg.liquid_command()
        if hold is None or self._liquid_held:
            yield
            return
        margin = self.cfg.timeout_margin_s
        self.driver.run([hold], timeout=margin)
        self._liquid_held, done = True, False
        try:
            yield
            done = True
        finally:
            self._liquid_held = False
            if not self.estopped and self.driver.state != "shutdown":
                try:
                    self.driver.run([self._printer_limits()], timeout=margin)
                except RainbotError:
                    if done:  # else the command's own error is the one to report
                        raise

    def _printer_limits(self) -> str:
        """SET_VELOCITY_LIMIT back to the printer's own values (from its setup report; ours if it had none)."""
        own = self.setup_report.motion_limits if self.setup_report is not None else None
        v, a, scv = own or (self.cfg.limits.max_velocity, self.cfg.limits.max_accel, None)
        words = f"SET_VELOCITY_LIMIT VELOCITY={v:g} ACCEL={a:g}"
        if self.cfg.liquid_corner_velocity is not None and scv is not None:  # only what the hold changed
            words += f" SQUARE_CORNER_VELOCITY={scv:g}"
        return words

    def _execute(self, points: list[Vec], speed: float, ctx: Context) -> Vec:
        moves = self._plan_moves(points, speed)  # refused before any byte is sent
        with self._liquid_limits():
            return self._send(moves, points, ctx)

    def _send(self, moves: list[Move], points: list[Vec], ctx: Context) -> Vec:
        cfg, clock = self.cfg, self.clock
        piece_s = cfg.lookahead_s / 2
        pieces: list[tuple[Vec, float, float]] = []  # (end, planned end time, speed)
        for mv in moves:
            n = max(1, math.ceil(mv.duration / piece_s))
            for k in range(1, n + 1):
                d = mv.distance * k / n
                pieces.append((mv.point_at(d), mv.time_at(d), mv.v))
        start, target = self.pos, points[-1]
        assert start is not None
        ctx.emit("move_started", start=list(start), target=list(target), waypoints=[list(p) for p in points])
        margin = cfg.timeout_margin_s
        self.driver.run(["G90"], timeout=margin)
        t0 = clock.now()
        with self._plan_lock:
            self._plan = [dataclasses.replace(mv, t0=mv.t0 + t0) for mv in moves]
        self.publish_state()
        try:
            for i, ((x, y, z), t_end, v) in enumerate(pieces):
                # Send the next piece only once the queue ahead of it has room: never more than lookahead_s.
                if i and not clock.wait_until(t0 + t_end - cfg.lookahead_s, self._abort):
                    raise EStopped(f"{self.name}: stopped by e-stop")
                ahead = max(0.0, t0 + t_end - clock.now())
                self.driver.run([f"G1 X{x:.3f} Y{y:.3f} Z{z:.3f} F{v * 60:.1f}"], timeout=clock.wall(ahead) + margin)
                # The printer took this piece no later than its ok. The first one starts the motion; one taken
                # after the motion before it had ended (we, or the link, were late) restarts it from rest.
                ok_at = clock.now()
                if i == 0 or ok_at > t0 + pieces[i - 1][1]:
                    t0 = ok_at - (pieces[i - 1][1] if i else 0.0)
                    with self._plan_lock:
                        self._plan = [dataclasses.replace(mv, t0=mv.t0 + t0) for mv in moves]
            left = max(0.0, t0 + moves[-1].t_end - clock.now())
            self.driver.run(["M400"], timeout=clock.wall(left) + margin)
        finally:
            with self._plan_lock:
                if not self.estopped:
                    self._plan.clear()
        self.check_abort()
        self.pos = target
        ctx.emit("move_done", position=list(target))
        return target

    # ----------------------------------------------------------------- commands
    @command("home")
    def home(self, args: NoArgs, ctx: Context) -> dict[str, Any]:
        """G28 (the printer's [homing_override] lifts Z to the top first, then homes X and Y)."""
        self._require_setup()
        ctx.emit("home_started")
        margin = self.cfg.timeout_margin_s
        with self._liquid_limits():  # homing moves the bed too
            self.driver.run(["G28"], timeout=self.clock.wall(self.cfg.home_timeout_s) + margin)
            self.driver.run(["M400"], timeout=margin)
            self.check_abort()
            self.pos = self.driver.position()
            self.homed = {"x", "y", "z"}
            lim = self.cfg.limits
            inside = (min(max(self.pos[0], lim.x.min), lim.x.max), min(max(self.pos[1], lim.y.min), lim.y.max),
                      self.pos[2])
            if inside != self.pos:  # a printer homing beyond our limits (X -7, say): into them, at the top
                self._execute([inside], self.cfg.travel_speed, ctx)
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
        """Go to a well: above it (safe height), at its top, or at its bottom, plus `offset` mm; or at the
        absolute height `z`. Never below the well's bottom (the deck's geometry)."""
        speed = self._check_speed(args.speed)
        w = self.deck.well(args.labware, args.well)
        if args.z is not None:
            z = args.z
        else:
            z = {"above": self.deck.safe_z, "top": w.z_top, "bottom": w.z_bottom}[args.where] + args.offset
        if z < w.z_bottom - 1e-6:
            raise Refused(f"{w.ref}: z {z:g} would be below the well's bottom ({w.z_bottom:g})", code="collision")
        points = self._route((w.x, w.y, z), direct=False)
        pos = self._execute(points, speed, ctx) if points else self.pos
        return {"position": list(pos or ()), "well": w.ref}

    @command("position", motion=False)
    def position(self, args: NoArgs, ctx: Context) -> dict[str, Any]:
        """The live (interpolated) position and homing state."""
        return self.state_data()
