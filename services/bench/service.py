"""`rainbot-svc bench`: one simulated world, each device on its own pty speaking its real protocol."""

from __future__ import annotations

import json
import logging
import threading
from pathlib import Path
from typing import Any, Literal

import zenoh
from pydantic import Field

from ...shared import messages as m
from ...shared.config import BenchConfig
from ...shared.errors import BadInput, RainbotError
from ...shared.identity import received
from ...shared.jsonlog import write_json_atomic
from ...shared.service import Context, NoArgs, Service, command
from ..gantry.config import GantryConfig, bench_deck
from ..pipette.config import PipetteConfig
from .config import SimConfig
from .ft245r_sim import Ft245rSim
from .klipper_pty import KlipperPty
from .klipper_sim import KlipperSim
from .printer_cfg import write_bench_printer
from .relay_sim import LcusSim
from .simconfig import sim_balance_port
from .world import World

SIM_WATER_MG_UL = 0.99820  # the simulated liquids weigh as water at 20 C

log = logging.getLogger("rainbot.bench")


class Inject(m.Args):
    """Faults for tests and demos; each field left out is left as it is."""

    tip_blockage: float | None = Field(None, ge=0, lt=0.5, description="mean fraction lost per aspiration (erratic)")
    as7341_gain_index: int | None = Field(None, ge=0, le=10, description="the bridge's gain (10 = 512x saturates)")
    sensors_silent: bool | None = Field(None, description="every simulated sensor stops sending")
    corrupt_lines: int | None = Field(None, ge=0, le=1000, description="next N sensor lines/frames corrupted")
    unplug: Literal["klipper", "relay"] | None = Field(None, description="this device's link vanishes ...")
    unplug_s: float = Field(2.0, gt=0, le=600, description="... and comes back after this many (wall) seconds")
    camera_dark: bool | None = Field(None, description="the simulated webcam's lens covered (frames, no markers)")
    camera_garbage: bool | None = Field(None, description="the simulated webcam's frames no longer decode")
    camera_board: list[float] | None = Field(None, description="a ChArUco board held under the webcam: x, y, z "
                                             "(its centre, mm), tilts about X, Y, Z (degrees); [] takes it away")
    tips_put_back: bool | None = Field(None, description="a person puts every tip rack back full")
    belt_slip_mm: list[float] | None = Field(None, min_length=2, max_length=2,
                                             description="the carriage's true X/Y offset from where the printer "
                                             "thinks it is (a slipped belt); [0, 0] mends it")
    # Wrong wiring and setup, as a new owner's bench may have it (rainbot-svc doctor finds each):
    wiring: dict[str, int] | None = Field(None, description="the relay board's true wiring, role -> channel (two "
                                          "swapped, a plunger's leads reversed); {} wires it as the config says")
    led_dead: bool | None = Field(None, description="the sensor's LED does not light")
    z_reversed: bool | None = Field(None, description="the Z motor turns the other way: homing stalls at the bottom")
    labware_offset_mm: dict[str, list[float]] | None = Field(None, description="labware standing this far (X, Y mm) "
                                                             "from where the deck file puts it")
    emptied: list[str] | None = Field(None, max_length=500, description="wells a person emptied (or took away) "
                                      "without telling the deck, e.g. [\"red\"]")


class BenchService(Service):
    name = "bench"
    actuator = False

    def __init__(self, config: BenchConfig) -> None:
        super().__init__(config)
        self.deck = bench_deck(config, state=False)
        self.sim, pc = SimConfig.of(config), PipetteConfig.of(config)
        self.pipette = pc
        self.world = World(self.deck, self.clock, seed=self.sim.seed, full_ul=1000.0, stroke_mm=pc.stroke_mm,
                           speed_mm_s=pc.speed_mm_s * (1 + self.sim.plunger_speed_error),
                           eject_stroke_mm=pc.eject_stroke_mm, pump_ul_s=pc.pump_ul_s,
                           drop_accel=self.sim.drop_accel, drop_ul=self.sim.drop_ul)
        self.world.tip_blockage = self.sim.tip_blockage
        self.run_dir = config.path(self.sim.run_dir)
        self.devices: list[Any] = []
        self.ports: dict[str, str] = {}
        self._ticker_stop = threading.Event()
        self.sensors: dict[str, Any] = {}
        self.slip = (0.0, 0.0)
        self.wiring = dict(self.pipette.channels)  # the board's true wiring: as the config says, unless injected
        self.offsets: dict[str, tuple[float, float]] = {}
        self.switched_on: dict[str, int] = {}  # per role, as truly wired: how often its relay closed (heard, seen)
        self._was_on: set[str] = set()

    def open(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._restore_world()  # as a real bench, it keeps its liquids and tips when its software stops
        self.world.on_change = self._save_world
        sc = self.sim
        cfg_path = self.config.path(sc.printer_cfg) if sc.printer_cfg else write_bench_printer(self.run_dir)
        self.printer = KlipperSim(cfg_path, self.clock, position=sc.power_on_position)
        # Where the carriage truly is: the printer's position, unless a belt has slipped.
        self.world.position = lambda: self._slipped(self.printer.position())
        self.world.position_at = lambda t: self._slipped(self.printer.toolhead.position_at(t))
        self.printer.on_line = self.world.tick
        self.printer.toolhead.on_moved = self.world.moved  # every move shakes the liquid on the bed and the tip
        self.terminal = KlipperPty(self.printer, self.run_dir / "klipper")
        self.devices.append(self.terminal)
        self.ports["klipper"] = str(self.run_dir / "klipper")
        if sc.moonraker_port is not None:
            from .moonraker_sim import MoonrakerSim

            self.moonraker = MoonrakerSim(self.printer, sc.moonraker_port, GantryConfig.of(self.config).api_key)
            self.devices.append(self.moonraker)
            self.ports["moonraker"] = self.moonraker.url
        if sc.relay_board == "ft245r":
            self.relay = Ft245rSim(self.pipette.board_channels, self._on_relays, self.clock,
                                   bit_map=self.pipette.ft245r_bits(), port=sc.relay_port or 0)
        else:
            self.relay = LcusSim(self.pipette.board_channels, self._on_relays, self.clock, port=sc.relay_port or 0)
        self.devices.append(self.relay)
        self.ports["relay"] = self.relay.endpoint
        self._open_sensors()
        balance = sim_balance_port(self.config)
        if balance:  # a simulated MT-SICS balance under one vessel
            from .sics_sim import SicsBalanceSim

            self.balance = SicsBalanceSim(balance, lambda: self._liquid_mg(sc.balance_vessel))
            self.devices.append(self.balance)
            self.ports["balance"] = balance
        if sc.camera_port is not None:
            from ..camera.config import CameraConfig
            from .camera_sim import CameraSim

            self.camera = CameraSim(CameraConfig.of(self.config), self.world.position, at=sc.camera_at,
                                    tilt_deg=sc.camera_tilt_deg, fps=sc.camera_fps, port=sc.camera_port, seed=sc.seed,
                                    lens=sc.camera_lens, mount=sc.camera_mount)
            self.devices.append(self.camera)
            self.ports["camera"] = self.camera.url
        threading.Thread(target=self._tick, name="bench-world", daemon=True).start()
        for name, path in self.ports.items():
            print(f"bench: {name:9s} {path}", flush=True)

    def _slipped(self, p: tuple[float, float, float]) -> tuple[float, float, float]:
        return (p[0] + self.slip[0], p[1] + self.slip[1], p[2])

    def _open_sensors(self) -> None:
        from .sensor_sim import open_sensor_sims

        self.sensors = open_sensor_sims(self.config, self.world)
        for name, dev in self.sensors.items():
            self.devices.append(dev)
            self.ports[name] = str(dev.pty.path)

    def _on_relays(self, state: dict[int, bool], at: float) -> None:
        ch = self.wiring
        on = lambda role: state.get(ch.get(role, -1), False)  # noqa: E731
        now_on = {role for role in ch if on(role)}
        for role in now_on - self._was_on:
            self.switched_on[role] = self.switched_on.get(role, 0) + 1
        self._was_on = now_on
        self.world.set_plunger(on("plunger"), on("plunger_up"), at)
        self.world.set_ejector(on("eject"), on("eject_up"), at)
        if "stirrer" in ch:
            self.world.set_stirrer(on("stirrer"), at)
        self.world.set_pumps(on("drain"), on("rinse"), at)

    def _tick(self) -> None:
        while not self._ticker_stop.wait(0.01):
            self.world.tick()

    # ----------------------------------------------------------------- the world outlives the process
    @property
    def world_file(self) -> Path:
        return self.run_dir / "world.json"

    def _restore_world(self) -> None:
        """The world as the bench last left it in this run folder (none: a fresh deck, as its file sets it up)."""
        self._saved: dict | None = None
        if not self.world_file.exists():
            return
        try:
            snap = json.loads(self.world_file.read_text())
            self.world.restore(snap)
            self._saved = snap
            print(f"bench: the world as it was left ({self.world_file}; rainbot-svc deck reset sets it up afresh)",
                  flush=True)
        except (ValueError, KeyError, TypeError, RainbotError) as exc:
            log.warning("bench: %s does not fit this deck (%s): starting from the deck file", self.world_file, exc)

    def _save_world(self) -> None:
        """After every physical change: replaced whole, without an fsync (it must outlive the process, killed or
        not, as a real bench's liquids do; not the machine's power)."""
        with self.world.lock:
            snap = self.world.snapshot()
            if snap != self._saved:
                write_json_atomic(self.world_file, snap, sync=False)
                self._saved = snap

    def on_bus(self, session: zenoh.Session) -> None:
        """The person at the simulated bench does what the deck's owner is told was done (a refill, a reset)."""
        self._declared.append(session.declare_subscriber(self.keys.event("run"), self._on_run_event))

    def _on_run_event(self, sample: zenoh.Sample) -> None:
        try:
            got = received(sample.key_expr, sample.payload.to_bytes(), m.Event, str(sample.encoding))
        except RainbotError:
            return
        if got is None or got[0].service != "run" or got[1].kind != "deck":
            return
        action, rack = got[1].data.get("action"), got[1].data.get("rack")
        try:
            if action == "refill-tips":
                self.world.refill_tips(rack if isinstance(rack, str) else None)
            elif action == "reset":
                self.world.reset_deck()
        except RainbotError as exc:
            log.warning("bench: the deck's %s could not be played: %s", action, exc)

    def close(self) -> None:
        self._ticker_stop.set()
        for d in reversed(self.devices):
            d.close()
        self.printer.close()
        self._save_world()

    def state_data(self) -> dict[str, Any]:
        return {"ports": self.ports, "sim_time": self.clock.now(), "time_scale": self.clock.scale}

    @command("truth", motion=False)
    def truth(self, args: NoArgs, ctx: Context) -> dict[str, Any]:
        """The world's true state: every vessel's contents, the tip, the printer's live position."""
        th = self.printer.toolhead
        return {**self.world.truth(), "printer_state": self.printer.state,
                "printer_shutdown_at": self.printer.shutdown_at, "printer_queued_s": th.queued_s(),
                "printer_max_queued_s": self.printer.max_queued_s, "printer_received": dict(self.printer.received),
                "printer_late_pieces": th.late_pieces, "under_cone": self._under_cone(),
                "relays_switched_on": dict(self.switched_on),
                "relay_frames_lost": self.relay.dropped, "relays_undriven": getattr(self.relay, "undriven", [])}

    def _under_cone(self) -> dict[str, Any] | None:
        """What a person looking down the cone sees: the nearest well's centre within 15 mm, from the cone."""
        x, y, _ = self.world.position()
        with self.world.lock:
            wells = [w for ws in self.world.deck.wells.values() for w in ws.values()]
        near = min(wells, key=lambda w: (w.x - x) ** 2 + (w.y - y) ** 2, default=None)
        if near is None or (near.x - x) ** 2 + (near.y - y) ** 2 > 15.0 ** 2:
            return None
        return {"well": near.ref, "dx": round(near.x - x, 3), "dy": round(near.y - y, 3)}

    def _check_inject(self, args: Inject) -> None:
        """What names this bench's parts must name one (checked before anything changes)."""
        unknown = set(args.wiring or {}) - set(self.pipette.channels)
        if unknown:
            raise BadInput(f"args.wiring: no channel role {', '.join(sorted(unknown))} in the config",
                           field="args.wiring")
        for ref in args.emptied or []:
            try:
                self.world.deck.well(ref)
            except BadInput as exc:
                raise BadInput(f"args.emptied: {exc.message}", field="args.emptied") from None
        for name, off in (args.labware_offset_mm or {}).items():
            if name not in self.world.deck.wells or len(off) != 2:
                raise BadInput(f"args.labware_offset_mm.{name}: a labware on this deck, and its X and Y offset",
                               field=f"args.labware_offset_mm.{name}")

    def _shift(self, labware: str, dx: float, dy: float) -> None:
        old = self.offsets.get(labware, (0.0, 0.0))
        with self.world.lock:
            for w in self.world.deck.wells[labware].values():
                w.x, w.y = w.x + dx - old[0], w.y + dy - old[1]
        self.offsets[labware] = (dx, dy)

    def _liquid_mg(self, vessel: str) -> float:
        """The true mass of the liquid in one vessel (nothing: no such labware on this deck)."""
        if vessel not in self.deck.wells:
            return 0.0
        with self.world.lock:
            return sum(w.volume_ul for w in self.deck.wells[vessel].values()) * SIM_WATER_MG_UL

    @command("inject", Inject, motion=False)
    def inject(self, args: Inject, ctx: Context) -> dict[str, Any]:
        """Fault injection for tests and demos (a partly blocked tip, a saturating or silent sensor)."""
        self._check_inject(args)
        if args.tip_blockage is not None:
            self.world.tip_blockage = args.tip_blockage
        for dev in self.sensors.values():
            if args.sensors_silent is not None:
                dev.silent = args.sensors_silent
            if args.corrupt_lines is not None:
                dev.corrupt = args.corrupt_lines
        if args.as7341_gain_index is not None and "as7341" in self.sensors:
            self.sensors["as7341"].gain_index = args.as7341_gain_index
        if args.unplug == "klipper":
            self.terminal.unplug(args.unplug_s)  # the printer keeps running what it has queued
        elif args.unplug == "relay":
            self.relay.unplug()  # its relays drop with its power
            threading.Timer(args.unplug_s, self.relay.plug).start()
        if args.camera_dark is not None and hasattr(self, "camera"):
            self.camera.dark = args.camera_dark
        if args.camera_garbage is not None and hasattr(self, "camera"):
            self.camera.garbage = args.camera_garbage
        if args.camera_board is not None and hasattr(self, "camera"):
            if args.camera_board and len(args.camera_board) != 6:
                raise BadInput("args.camera_board: x, y, z, tilt about X, Y, Z (6 numbers), or [] for none",
                               field="args.camera_board")
            self.camera.board_pose = tuple(args.camera_board) if args.camera_board else None  # type: ignore[assignment]
        if args.belt_slip_mm is not None:
            self.slip = (float(args.belt_slip_mm[0]), float(args.belt_slip_mm[1]))
        if args.wiring is not None:
            self.wiring = {**self.pipette.channels, **args.wiring}
        if args.led_dead is not None:
            self.world.led_dead = args.led_dead
        if args.z_reversed is not None:
            self.printer.reversed_axes = {"z"} if args.z_reversed else set()
        for name, off in (args.labware_offset_mm or {}).items():
            self._shift(name, off[0], off[1])
        if args.tips_put_back:
            self.world.refill_tips()
        for ref in args.emptied or []:
            with self.world.lock:
                w = self.world.deck.well(ref)
                w.take(w.volume_ul)
        if args.emptied or args.tips_put_back:
            self._save_world()
        return {"tip_blockage": self.world.tip_blockage, "belt_slip_mm": list(self.slip), "wiring": self.wiring,
                "led_dead": self.world.led_dead, "z_reversed": "z" in self.printer.reversed_axes,
                "labware_offset_mm": {k: list(v) for k, v in self.offsets.items()},
                "sensors": {n: {"silent": d.silent, "corrupt": d.corrupt} for n, d in self.sensors.items()}}
