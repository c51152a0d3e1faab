"""`rainbot-svc pipette`: the relay board driving plunger, tip-eject and spare channels (stirrer, pumps)."""

from __future__ import annotations

import time
from typing import Any, Literal

from pydantic import Field

from ...shared import messages as m
from ...shared.config import BenchConfig
from ...shared.errors import BadInput, DeviceError, Refused
from ...shared.service import Context, Service, command
from .model import PlungerModel
from .relay import RelayBoard, make_board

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


class PipetteService(Service):
    name = "pipette"

    def __init__(self, config: BenchConfig, board: RelayBoard | None = None) -> None:
        super().__init__(config)
        self.cfg = config.pipette
        self.board = board or make_board(self.cfg)
        self.model = PlungerModel(self.cfg)
        self.tip = False
        self.tip_id = ""
        self.plunger_mm = 0.0
        self.pressed_ul = 0.0  # plunger travel that will draw liquid on release
        self.tip_ul = 0.0
        self.tip_liquid = ""
        self.last_actuation: dict[str, Any] | None = None
        self.actuations = 0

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
        }

    # ----------------------------------------------------------------- timed actuation
    def _channel(self, role: str) -> int:
        if role not in self.cfg.channels:
            raise BadInput(f"args.role: unknown channel role {role!r} (configured: "
                           f"{', '.join(sorted(self.cfg.channels))})", field="args.role")
        return self.cfg.channels[role]

    def actuate(self, role: str, seconds: float, ctx: Context) -> float:
        """Energise one channel for `seconds` (device time); returns the measured on-time."""
        ch = self._channel(role)
        wall = seconds / self.config.time_scale
        try:
            self.board.set(ch, True)
            t0 = time.perf_counter()
            deadline = t0 + wall
            # Sleep most of it, then spin: on-time precise to well under a millisecond.
            while True:
                left = deadline - time.perf_counter()
                if left <= 0 or self._abort.is_set():
                    break
                if left > 0.003:
                    self._abort.wait(left - 0.002)
            self.board.set(ch, False)
            t1 = time.perf_counter()
        except DeviceError:
            self._link_failed()
            raise
        actual = (t1 - t0) * self.config.time_scale
        self.actuations += 1
        self.last_actuation = {"role": role, "channel": ch, "requested_s": seconds, "actual_s": actual,
                               "error_ms": (actual - seconds) * 1000}
        ctx.emit("actuation", **self.last_actuation)
        self.check_abort()
        return actual

    def _link_failed(self) -> None:
        self.fault = "relay board link failed: every channel commanded off"
        try:
            self.board.all_off()
        except DeviceError:
            pass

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
        actual = self.actuate("plunger", self.model.seconds_for(args.volume_ul), ctx)
        self.plunger_mm = min(self.cfg.stroke_mm, actual * self.cfg.speed_mm_s / self.model.factor(args.volume_ul))
        self.pressed_ul = args.volume_ul
        ctx.emit("press", volume_ul=args.volume_ul, on_time_s=actual)
        return self.state_data()

    @command("release", Release)
    def release(self, args: Release, ctx: Context) -> dict[str, Any]:
        """Retract the plunger fully: draws the pressed volume when the tip is submerged."""
        if self.plunger_mm <= 0.01:
            return self.state_data()
        self.actuate("plunger_up", self.plunger_mm / self.cfg.speed_mm_s + END_STOP_MARGIN_S, ctx)
        self.plunger_mm = 0.0
        if self.pressed_ul > 0 and args.source:
            self.tip_ul, self.tip_liquid = self.pressed_ul, args.source
            ctx.emit("aspirate", volume_ul=self.pressed_ul, source=args.source)
        self.pressed_ul = 0.0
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
        vol = self.tip_ul if args.volume_ul is None else args.volume_ul
        secs = (self.cfg.full_stroke_s + END_STOP_MARGIN_S) if args.volume_ul is None else self.model.seconds_for(vol)
        actual = self.actuate("plunger", secs, ctx)
        self.plunger_mm = min(self.cfg.stroke_mm, actual * self.cfg.speed_mm_s)
        self.tip_ul = max(0.0, self.tip_ul - vol)
        liquid = self.tip_liquid
        if self.tip_ul <= 1e-9:
            self.tip_ul, self.tip_liquid = 0.0, ""
        ctx.emit("dispense", volume_ul=vol, liquid=liquid, on_time_s=actual)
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

    def halt(self) -> None:
        self.board.all_off()  # from the e-stop thread: every channel off now

    def reset_device(self) -> None:
        self.board.all_off()
