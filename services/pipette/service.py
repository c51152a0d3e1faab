"""`rainbot-svc pipette`: the relay board driving plunger, tip-eject and spare channels (stirrer, pumps)."""

from __future__ import annotations

import json
import threading
from typing import Any, Literal

from pydantic import Field, ValidationInfo, field_validator

from ...shared import messages as m
from ...shared.clock import Clock
from ...shared.config import BenchConfig
from ...shared.errors import BadInput, DeviceError, Refused
from ...shared.jsonlog import write_json_atomic
from ...shared.service import Context, Service, command
from .config import PipetteConfig
from .model import PlungerModel
from .pulse import PulseTimer
from .relay import MIN_ON_S, RelayBoard, make_board

END_STOP_MARGIN_S = 0.15  # drive a little past full travel so the actuator sits on its end stop


class Volume(m.Args):
    volume_ul: float = Field(gt=0)


class OptVolume(m.Args):
    volume_ul: float | None = Field(None, gt=0, description="omit for a full stroke (expel everything)")


class Release(m.Args):
    source: str = Field("", description="what the tip is in (recorded for carry-over tracking)")


class PickTip(m.Args):
    tip: str = ""


class Eject(m.Args):
    force: bool = False


class Switch(m.Args):
    role: str = Field("stirrer", description="a spare channel's role: stirrer, drain, rinse, ...")
    mode: Literal["on", "off", "seconds"] = "on"
    seconds: float = Field(0.0, ge=0, le=3600)

    @field_validator("seconds")
    @classmethod
    def _timed(cls, v: float, info: ValidationInfo) -> float:
        if info.data.get("mode") == "seconds" and v < MIN_ON_S:
            raise ValueError(f"a timed switch lasts at least {MIN_ON_S:g} s (the relay board times it)")
        return v


class Jog(m.Args):
    channel: int = Field(ge=1, le=16, description="a board channel by its number, whatever role the config gives it")
    seconds: float = Field(0.3, ge=MIN_ON_S, le=5.0, description="how long it is on (a full ejector stroke at most)")


class PipetteService(Service):
    name = "pipette"

    def __init__(self, config: BenchConfig, board: RelayBoard | None = None, clock: Clock | None = None) -> None:
        super().__init__(config, clock)
        self.cfg = PipetteConfig.of(config)
        self.board = board or make_board(self.cfg, self.clock)
        self.timer = PulseTimer(self.clock, self.cfg.realtime_priority)
        self.model = PlungerModel(self.cfg)
        self.tip = False
        self.tip_id = ""
        self.plunger_mm = 0.0
        self.pressed_ul = 0.0  # plunger travel that will draw liquid on release
        self.tip_ul = 0.0
        self.tip_liquid = ""
        self.last_actuation: dict[str, Any] | None = None
        self.actuations = 0
        self.all_off: dict[str, Any] | None = None  # the last e-stop's all-off: confirmed by read-back, and when
        # What the cone holds and where the plunger stands outlive the process (a crash, a restart): a tip left on
        # the cone is then cleared by the next run's recovery, never taken for a fresh one.
        self.tip_file = config.path(config.state_dir) / f"{config.cell}-pipette.tip.json"
        self._remembered: dict[str, Any] | None = None
        self._recall()

    # ----------------------------------------------------------------- what the cone holds, on disk
    def _held(self) -> dict[str, Any]:
        return {"tip": self.tip, "tip_id": self.tip_id, "tip_ul": self.tip_ul, "tip_liquid": self.tip_liquid,
                "plunger_mm": self.plunger_mm, "pressed_ul": self.pressed_ul}

    def _recall(self) -> None:
        try:
            data = json.loads(self.tip_file.read_text())
            self.tip, self.tip_id = bool(data["tip"]), str(data["tip_id"])
            self.tip_ul, self.tip_liquid = float(data["tip_ul"]), str(data["tip_liquid"])
            self.plunger_mm, self.pressed_ul = float(data["plunger_mm"]), float(data["pressed_ul"])
            self._remembered = self._held()
        except FileNotFoundError:
            return
        except (ValueError, KeyError, TypeError) as exc:  # unreadable: say so; the operator checks the cone
            self.fault = f"{self.tip_file} is unreadable ({exc}): check the cone for a tip, then reset"

    def _remember(self) -> None:
        held = self._held()
        if held != self._remembered:
            write_json_atomic(self.tip_file, held)
            self._remembered = held

    def _run_job(self, job: Any) -> None:
        """Every command, then what the cone holds remembered on disk (an e-stop's cut pulse included)."""
        try:
            super()._run_job(job)
        finally:
            self._remember()

    # ----------------------------------------------------------------- hooks
    def open(self) -> None:
        self.board.open()

    def make_safe(self) -> None:
        try:
            self.board.all_off()
        except DeviceError as exc:
            self.fault = str(exc)
            raise

    def close(self) -> None:
        self.board.close()

    def check_link(self) -> None:
        self.board.check()

    def state_data(self) -> dict[str, Any]:
        return {
            "tip": self.tip,
            "tip_id": self.tip_id,
            "plunger_mm": round(self.plunger_mm, 3),
            "tip_volume_ul": round(self.tip_ul, 2),
            "tip_liquid": self.tip_liquid,
            "relays": {str(k): v for k, v in self.board.state.items()},
            "last_actuation": self.last_actuation,
            "actuations": self.actuations,
            "all_off": self.all_off,
            "channels": dict(self.cfg.channels),  # the map this process drives (the config as it was at start)
        }

    # ----------------------------------------------------------------- timed actuation
    def _channel(self, role: str) -> int:
        if role not in self.cfg.channels:
            raise BadInput(f"args.role: unknown channel role {role!r} (configured: "
                           f"{', '.join(sorted(self.cfg.channels))})", field="args.role")
        return self.cfg.channels[role]

    def actuate(self, role: str, seconds: float, ctx: Context, check: bool = True) -> float:
        """Energise one channel for `seconds` (device time) on the pulse timer's thread; returns the measured
        on-time (each switching moment the middle of its write, so a process descheduled on either side of
        a write does not bias it). An e-stop cuts the pulse short and raises EStopped after it; `check=False`:
        the caller books what the plunger travelled until then first, and calls check_abort itself."""
        return self._pulse(self._channel(role), role, seconds, ctx, check)

    def _pulse(self, ch: int, role: str, seconds: float, ctx: Context, check: bool = True) -> float:
        try:
            actual = self.timer.pulse(self.board, ch, seconds, self._abort).on_s
        except DeviceError as exc:
            self._link_failed(exc)
            raise
        self.actuations += 1
        self.last_actuation = {"role": role, "channel": ch, "requested_s": seconds, "actual_s": actual,
                               "error_ms": (actual - seconds) * 1000}
        ctx.emit("actuation", **self.last_actuation)
        if check:
            self.check_abort()
        return actual

    def _link_failed(self, exc: DeviceError) -> None:
        """Every channel commanded off where the board still listens; a board gone (unplugged) latches now,
        not at the next idle check, and is looked for again in the background."""
        try:
            self.board.all_off()
        except DeviceError:
            pass
        if exc.code == "link":
            self.link_lost(exc)
        else:
            self.fault = f"relay board failed: {exc.message}; every channel commanded off"

    # ----------------------------------------------------------------- commands
    @command("pick_tip", PickTip)
    def pick_tip(self, args: PickTip, ctx: Context) -> dict[str, Any]:
        """Record that the gantry pushed the cone onto a fresh tip."""
        if self.tip:
            raise Refused(f"already holding a tip ({self.tip_id or 'unnamed'}): eject it first", code="tip_present")
        self.tip, self.tip_id, self.tip_ul, self.tip_liquid = True, args.tip, 0.0, ""
        ctx.emit("tip_picked", tip=args.tip)
        return self.state_data()

    @command("press", Volume)
    def press(self, args: Volume, ctx: Context) -> dict[str, Any]:
        """Press the plunger by the amount for `volume_ul` (before entering the liquid)."""
        self.model.check(args.volume_ul)
        if not self.tip:
            raise Refused("no tip: pick a tip before aspirating", code="no_tip")
        if self.tip_ul > 0:
            raise Refused(f"the tip already holds {self.tip_ul:g} uL of {self.tip_liquid or 'liquid'}", code="tip_full")
        if self.plunger_mm > 0.01:
            raise Refused("the plunger is not released: release before pressing again", code="plunger_down")
        tol = self.cfg.press_tolerance_pct / 100 * args.volume_ul
        for attempt in range(1, self.cfg.press_attempts + 1):
            actual = self.actuate("plunger", self.model.seconds_for(args.volume_ul), ctx, check=False)
            self.plunger_mm = min(self.cfg.stroke_mm,
                                  actual * self.cfg.speed_mm_s / self.model.factor(args.volume_ul))
            # What the tip will draw is what the plunger travelled (the measured on-time), not what was asked.
            self.pressed_ul = self.model.ul_for_mm(self.plunger_mm)
            ctx.emit("press", volume_ul=args.volume_ul, pressed_ul=self.pressed_ul, on_time_s=actual,
                     attempt=attempt)
            self.check_abort()
            if abs(self.pressed_ul - args.volume_ul) <= tol:
                return {**self.state_data(), "attempts": attempt}
            self._retract_plunger(ctx)  # still above the liquid: undo it and press again
            self.check_abort()
        raise DeviceError(f"press: {self.cfg.press_attempts} presses of {args.volume_ul:g} uL each measured more "
                          f"than {self.cfg.press_tolerance_pct:g} % off (last {self.last_actuation['actual_s']:.3f} s "
                          f"for {self.model.seconds_for(args.volume_ul):.3f} s); the plunger is released",
                          code="press_timing")

    def _retract_plunger(self, ctx: Context) -> float:
        """Back to rest; returns the part of the pressed volume the travel drew (all of it unless an e-stop cut
        the pulse: then the plunger stays pressed by what is left, and the caller books before it raises)."""
        pressed_mm, pressed_ul = self.plunger_mm, self.pressed_ul
        actual = self.actuate("plunger_up", pressed_mm / self.cfg.speed_mm_s + END_STOP_MARGIN_S, ctx, check=False)
        travelled = min(pressed_mm, actual * self.cfg.speed_mm_s)
        self.plunger_mm = pressed_mm - travelled if pressed_mm - travelled > 0.01 else 0.0
        drawn = pressed_ul if self.plunger_mm == 0.0 else pressed_ul * travelled / pressed_mm
        self.pressed_ul = pressed_ul - drawn
        return drawn

    @command("release", Release)
    def release(self, args: Release, ctx: Context) -> dict[str, Any]:
        """Retract the plunger fully: draws the pressed volume when the tip is submerged."""
        if self.plunger_mm <= 0.01:
            return self.state_data()
        drawn = self._retract_plunger(ctx)
        if drawn > 0 and args.source:
            self.tip_ul, self.tip_liquid = self.tip_ul + drawn, args.source
            ctx.emit("aspirate", volume_ul=drawn, source=args.source)
        self.check_abort()
        return self.state_data()

    @command("dispense", OptVolume)
    def dispense(self, args: OptVolume, ctx: Context) -> dict[str, Any]:
        """Press to expel: a full stroke (everything) or `volume_ul` of what the tip holds."""
        if not self.tip or self.tip_ul <= 0:
            raise Refused("nothing to dispense: the tip holds no liquid", code="tip_empty")
        if self.plunger_mm > 0.01:
            raise Refused("the plunger is not released", code="plunger_down")
        if args.volume_ul is not None and args.volume_ul > self.tip_ul + 1e-9:
            raise Refused(f"cannot dispense {args.volume_ul:g} uL: the tip holds {self.tip_ul:g} uL",
                          code="tip_short")
        full = args.volume_ul is None
        secs = (self.cfg.full_stroke_s + END_STOP_MARGIN_S) if full else self.model.seconds_for(args.volume_ul)
        actual = self.actuate("plunger", secs, ctx, check=False)
        factor = 1.0 if full else self.model.factor(args.volume_ul)
        self.plunger_mm = min(self.cfg.stroke_mm, actual * self.cfg.speed_mm_s / factor)
        # As measured; a full stroke empties the tip, one an e-stop cut short expels what its travel pushed out.
        whole = full and self.plunger_mm >= self.cfg.stroke_mm - 1e-9
        vol = self.tip_ul if whole else min(self.tip_ul, self.model.ul_for_mm(self.plunger_mm))
        self.tip_ul = max(0.0, self.tip_ul - vol)
        liquid = self.tip_liquid
        if self.tip_ul <= 1e-9:
            self.tip_ul, self.tip_liquid = 0.0, ""
        ctx.emit("dispense", volume_ul=vol, liquid=liquid, on_time_s=actual)
        self.check_abort()
        return self.state_data()

    @command("eject", Eject)
    def eject(self, args: Eject, ctx: Context) -> dict[str, Any]:
        """Press the tip-eject button, then retract it."""
        if not self.tip:
            raise Refused("no tip to eject", code="no_tip")
        if self.tip_ul > 0 and not args.force:
            raise Refused(f"the tip holds {self.tip_ul:g} uL of {self.tip_liquid}: dispense first or force",
                          code="tip_full")
        t = self.cfg.eject_stroke_mm / self.cfg.speed_mm_s + END_STOP_MARGIN_S
        self.actuate("eject", t, ctx)
        self.actuate("eject_up", t, ctx)
        ctx.emit("eject", tip=self.tip_id, liquid_ul=self.tip_ul)
        self.tip, self.tip_id, self.tip_ul, self.tip_liquid = False, "", 0.0, ""
        return self.state_data()

    @command("switch", Switch)
    def switch(self, args: Switch, ctx: Context) -> dict[str, Any]:
        """A spare channel (stirrer, drain pump, rinse pump...): on, off, or on for `seconds`."""
        if args.role in ("plunger", "plunger_up", "eject", "eject_up"):
            raise BadInput(f"args.role: {args.role!r} is driven by its own verbs", field="args.role")
        ch = self._channel(args.role)
        if args.mode == "seconds":
            self.actuate(args.role, args.seconds, ctx)
        else:
            self.board.set(ch, args.mode == "on")
        ctx.emit("switch", role=args.role, mode=args.mode, seconds=args.seconds)
        return self.state_data()

    @command("jog", Jog)
    def jog(self, args: Jog, ctx: Context) -> dict[str, Any]:
        """One board channel on for `seconds`, by number (bring-up: which channel drives what). Refused with a
        tip on the cone: a pulse may press the plunger or push the ejector."""
        if args.channel > self.cfg.board_channels:
            raise BadInput(f"args.channel: {args.channel} is not on a {self.cfg.board_channels}-channel board",
                           field="args.channel")
        if self.tip:
            raise Refused("a tip is on the cone: eject it before pulsing channels by number", code="tip_present")
        role = next((r for r, c in self.cfg.channels.items() if c == args.channel), "")
        actual = self._pulse(args.channel, role, args.seconds, ctx)
        return {**self.state_data(), "on_s": actual}

    def halt(self) -> None:
        """Every channel off, on a thread of its own: the ack does not wait for the spaced frames and the
        read-back; the channels believed on go first, and the result (or a stuck relay) lands in state."""
        self.all_off = None
        threading.Thread(target=self._all_off_confirmed, name="pipette-all-off", daemon=True).start()

    def _all_off_confirmed(self) -> None:
        t0 = self.clock.now()
        try:
            confirmed = self.board.all_off()  # its own read-back, where the board has one: not asked twice
            self.all_off = {"confirmed": confirmed, "ms": (self.clock.now() - t0) * 1000, "error": None}
        except Exception as exc:
            message = exc.message if isinstance(exc, DeviceError) else f"{type(exc).__name__}: {exc}"
            self.fault = message
            self.all_off = {"confirmed": False, "ms": (self.clock.now() - t0) * 1000, "error": message}
        self.publish_state()

    def reset_device(self) -> str:
        self.board.all_off()  # raises, naming the relay, if the board's read-back says one is still on
        return "every relay off; the tip and plunger as they were: check them before the next transfer"
