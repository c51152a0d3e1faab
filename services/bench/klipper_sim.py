"""A simulated Klipper host (klippy) that answers as the real one does (../shared/klipper transcripts).

It reads a Klipper printer.cfg (with includes, as klippy does: `printer_cfg`), so limits, homing
directions, a `[homing_override]`, `[respond]`, `[force_move]` and gcode macros come from the same
files a real printer uses. Commands are parsed with klippy's rules (traditional `G1 X10` words, and
`KEY=VALUE` parameters for extended commands), answered with klippy's texts, and executed one at a
time by one worker fed by every front end (the pty, Moonraker's API). The host's states follow klippy:
ready; shutdown after M112 (motion refused, M114 and GET_POSITION still answer); after FIRMWARE_RESTART
`ok`, then `// Klipper state: Disconnect`, deaf for `restart_s`, the lines that arrived meanwhile
answered "not ready", then `// Klipper state: Ready`, nothing homed, the position reset to zero.
"""

from __future__ import annotations

import math
import queue
import re
import shlex
import threading
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path

from .clock import Clock
from .klipper_macros import Coord, MacroError, Macros
from .printer_cfg import PrinterConfig, load_printer_config
from .toolhead_sim import Toolhead

SHUTDOWN_TAIL = ("Once the underlying issue is corrected, use the\n"
                 '"FIRMWARE_RESTART" command to reset the firmware, reload the\n'
                 "config, and restart the host software.\nPrinter is shutdown\n")
STARTUP_MESSAGE = ("Printer is not ready\nThe klippy host software is attempting to connect.  Please\n"
                   "retry in a few moments.\n")
READY_MESSAGE = "Printer is ready"
BUFFER_S = 1.0  # klippy delays a G1's ok while more than about this much motion is queued
DISCONNECT_NOTICE_S = 0.03  # the restart's "Klipper state: Disconnect" follows its ok by ~30 ms
NOT_READY_OK = {"M110", "M112", "M115", "RESTART", "FIRMWARE_RESTART", "ECHO", "STATUS", "HELP", "M118", "RESPOND"}
# Refused while shut down (as klippy's toolhead refuses them), beside the macros
MOTION = {"G0", "G1", "G4", "G28", "M400", "M18", "M84", "SET_KINEMATIC_POSITION", "SET_VELOCITY_LIMIT"}
_WORDS = re.compile(r"([A-Z_]+|[A-Z*])")
_EXTENDED = re.compile(r"^\s*(?:N[0-9]+\s*)?(?P<cmd>[a-zA-Z_][a-zA-Z0-9_]+)(?:\s+|$)(?P<args>[^#*;]*?)\s*(?:[#*;].*)?$")
_READY = object()


class GcodeError(Exception):
    """What klippy reports as `!!` (a multi-line message is sent as `//` lines first)."""


@dataclass(frozen=True)
class Result:
    """One line's answer: what the terminal shows (ending in ok), and the error's own text if it failed."""

    lines: list[str]
    error: str | None = None


def error_lines(msg: str) -> list[str]:
    lines = [ln.strip() for ln in msg.strip().split("\n")]
    out = [f"// {ln}" for ln in lines] if len(lines) > 1 else []
    return [*out, f"!! {lines[0]}"]


def _info(msg: str) -> list[str]:
    return [f"// {ln.strip()}" for ln in msg.strip().split("\n")]


def _traditional(cmd: str) -> bool:
    """klippy's test: a letter followed by a number (G1, M114) is a traditional command."""
    try:
        float(cmd[1:])
    except (ValueError, IndexError):
        return False
    return cmd[:1].isalpha() and cmd[:1].isupper()


class Command:
    """One parsed line: its command, parameters (as klippy's GCodeCommand gives them) and raw text."""

    def __init__(self, line: str) -> None:
        self.origline = line
        text = line.split(";", 1)[0].strip()
        parts = _WORDS.split(text.upper())
        self.cmd = ""
        if len(parts) >= 3 and parts[1] != "N":
            self.cmd = parts[1] + parts[2].strip()
        elif len(parts) >= 5 and parts[1] == "N":
            self.cmd = parts[3] + parts[4].strip()
        self.params = {parts[i]: parts[i + 1].strip() for i in range(1, len(parts) - 1, 2)}
        self.commandline = text

    def extended(self) -> dict[str, str]:
        """KEY=VALUE parameters of an extended command (values may be quoted)."""
        mt = _EXTENDED.match(self.commandline)
        if mt is None:
            raise GcodeError(f"Malformed command '{self.commandline}'")
        try:
            pairs = [arg.split("=", 1) for arg in shlex.split(mt.group("args"))]
            return {k.upper(): v for k, v in pairs}
        except ValueError as exc:
            raise GcodeError(f"Malformed command '{self.commandline}'") from exc

    def get_float(self, key: str, above: float | None = None, minval: float | None = None,
                  below: float | None = None) -> float | None:
        """An extended command's number, checked with klippy's GCodeCommand.get_float words."""
        raw = self.extended().get(key)
        if raw is None:
            return None
        try:
            v = float(raw)
        except ValueError as exc:
            raise GcodeError(f"Error on '{self.origline.strip()}': unable to parse {raw}") from exc
        for bad, rule in ((minval is not None and v < minval, f"must have minimum of {minval}"),
                          (above is not None and v <= above, f"must be above {above}"),
                          (below is not None and v >= below, f"must be below {below}")):
            if bad:
                raise GcodeError(f"Error on '{self.origline.strip()}': {key} {rule}")
        return v

    def raw_params(self) -> str:
        """The text after the command's name (what M118 and a macro's `rawparams` see)."""
        head = self.commandline.split(None, 1)
        return head[1] if len(head) > 1 else ""

    def float(self, key: str) -> float | None:
        if key not in self.params:
            return None
        try:
            v = float(self.params[key])
        except ValueError as exc:
            raise GcodeError(f"Unable to parse move '{self.commandline}'") from exc
        if not math.isfinite(v):
            raise GcodeError(f"Unable to parse move '{self.commandline}'")
        return v


class KlipperSim:
    def __init__(self, config: PrinterConfig | str | Path, clock: Clock | None = None, restart_s: float = 1.05,
                 position: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        self.cfg = config if isinstance(config, PrinterConfig) else load_printer_config(config)
        self.clock = clock or Clock()
        self.restart_s = restart_s
        c = self.cfg
        self.toolhead = Toolhead(self.clock.now, c.max_velocity, c.max_accel, c.max_z_velocity, c.max_z_accel,
                                 position, c.square_corner_velocity)
        self.macros = Macros(c.macros)
        self.state = "ready"  # ready | shutdown | startup
        self.state_message = READY_MESSAGE
        self.homed: set[str] = set()
        self.offset = list(position)  # physical - kinematic, per axis; homing makes it zero
        self.base = [0.0, 0.0, 0.0, 0.0]  # G92 offsets
        self.commanded = [0.0, 0.0, 0.0, 0.0]  # kinematic position of the last queued move (and E)
        self.absolute = True
        self.speed = 25.0  # mm/s: klippy's initial
        self.connected = True  # the API socket is up (Moonraker sees klippy)
        self.restarted_at = -math.inf
        self._cut = threading.Event()  # set by a shutdown: abandons every wait
        self._deaf_until = 0.0
        self._in_override = False
        self._q: queue.Queue = queue.Queue()
        self._lock = threading.RLock()
        self.on_state: Callable[[str], None] | None = None  # async "// Klipper state: X" lines
        self.on_broadcast: Callable[[list[str]], None] | None = None  # API commands' output, echoed on the tty
        self.on_line: Callable[[], None] | None = None  # before each line: the world sees every resting position
        self.halted_at: tuple[float, float, float] | None = None
        self.shutdown_at: float | None = None  # wall time of the last shutdown (a test's stopwatch, across hosts)
        self.restarts = 0
        self.received: Counter[str] = Counter()  # the lines the host was given, by command (a test's witness)
        self.max_queued_s = 0.0  # the most motion ever queued by G1 moves (homing is one move by nature)
        self.homing_log: list[tuple[str, bool]] = []  # (axis, towards +) in the order homed, for tests
        # Injected: axes whose motor turns the other way (its wires swapped). Homing one stalls at the far end
        # of its travel, and klippy takes that for the endstop: it believes the carriage is where it is not.
        self.reversed_axes: set[str] = set()
        self._worker = threading.Thread(target=self._work, name="klippy", daemon=True)
        self._worker.start()

    # ----------------------------------------------------------------- positions
    def position(self) -> tuple[float, float, float]:
        """Where the carriage physically is now (the world's truth)."""
        return self.toolhead.position()

    def live_kinematic(self) -> list[float]:
        p = self.toolhead.position()
        return [p[i] - self.offset[i] for i in range(3)]

    def limits(self) -> tuple[list[float], list[float]]:
        r = self.cfg.rails
        return [r[a].position_min for a in "xyz"], [r[a].position_max for a in "xyz"]

    # ----------------------------------------------------------------- front ends
    def submit(self, line: str, broadcast: bool = False) -> Future:
        """Queue a line for the one command processor; the future gets its Result."""
        fut: Future = Future()
        self._q.put((line, fut, broadcast))
        return fut

    def _work(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            if item is _READY:
                self._become_ready()
                continue
            line, fut, broadcast = item
            left = (self._deaf_until - self.clock.now()) / self.clock.scale
            if left > 0:
                threading.Event().wait(left)  # klippy reads nothing while it restarts
            res = self.run(line)
            if broadcast and self.on_broadcast:
                self.on_broadcast([ln for ln in res.lines if not (ln == "ok" or ln.startswith("ok "))])
            fut.set_result(res)

    def close(self) -> None:
        self._cut.set()
        self._q.put(None)

    def _notify(self, state: str) -> None:
        if self.on_state:
            self.on_state(state)

    # ----------------------------------------------------------------- state changes
    def emergency_stop(self, reason: str = "M112 command") -> None:
        """Shut down now (M112 seen on read, or Moonraker's emergency_stop): motion stops where it is."""
        with self._lock:
            if self.state == "shutdown":
                return
            self.halted_at = self.toolhead.stop()  # M114 still reports the commanded end, as klippy does
            self.shutdown_at = time.time()
            self.state = "shutdown"
            self.state_message = f"Shutdown due to {reason}\n{SHUTDOWN_TAIL}"
            self._cut.set()
        self._notify("Shutdown")

    def restart(self) -> None:
        """FIRMWARE_RESTART: the host reloads; deaf for restart_s; then not homed, position zero."""
        with self._lock:
            self.toolhead.stop()
            self.state, self.state_message = "startup", STARTUP_MESSAGE
            self.connected = False
            self.restarts += 1
            now = self.clock.now()
            self.restarted_at = now
            self._deaf_until = now + self.restart_s
            self.homed.clear()
            p = self.toolhead.position()
            self.offset = list(p)
            self.commanded = [0.0, 0.0, 0.0, 0.0]
            self.base = [0.0, 0.0, 0.0, 0.0]
            self.absolute, self.speed = True, 25.0
            c = self.cfg  # a restart reloads printer.cfg: SET_VELOCITY_LIMIT's values are gone
            self.toolhead.set_limits(c.max_velocity, c.max_accel, c.square_corner_velocity, 0.5)

        def back() -> None:
            self.clock.sleep(self.restart_s)
            self._q.put(_READY)

        threading.Thread(target=back, daemon=True).start()
        # The notice follows the restart's ok (by ~30 ms on a real host; never before it here).
        threading.Timer(max(DISCONNECT_NOTICE_S / self.clock.scale, 0.005), self._notify, ("Disconnect",)).start()

    def _become_ready(self) -> None:
        with self._lock:
            if self.state != "startup":
                return
            self._cut.clear()
            self.state, self.state_message = "ready", READY_MESSAGE
            self.connected = True
        self._notify("Ready")

    def deafen(self, seconds: float) -> None:
        """A test fault: the host reads nothing for `seconds` (simulated), then answers what queued up."""
        self._deaf_until = max(self._deaf_until, self.clock.now() + seconds)

    # ----------------------------------------------------------------- one line, as klippy's tty answers it
    def execute(self, line: str) -> list[str]:
        return self.run(line).lines

    def run(self, line: str) -> Result:
        if self.on_line:
            self.on_line()
        out: list[str] = []
        ack, error = "", None
        try:
            c = Command(line)
            self.received[c.cmd] += 1  # a line from the host (not a macro's own)
            ack = self._run(c, out)
        except GcodeError as exc:
            error = str(exc)
            out.extend(error_lines(error))
        out.append(f"ok {ack}" if ack else "ok")
        return Result(out, error)

    def _run(self, c: Command, out: list[str]) -> str:
        cmd = c.cmd
        if not cmd:
            return ""
        if cmd == "M112":
            self.emergency_stop()
            return ""
        if cmd == "M105":
            return "T:0"
        if self.state == "startup" and cmd not in NOT_READY_OK:
            raise GcodeError(self.state_message)
        if self.state == "shutdown" and cmd in MOTION:
            raise GcodeError(self.state_message)
        handler = getattr(self, f"_cmd_{cmd}", None)
        if handler is not None and (cmd not in ("RESPOND", "M118") or self.cfg.respond) and \
                (cmd != "SET_KINEMATIC_POSITION" or self.cfg.force_move):
            return handler(c, out) or ""
        if cmd in self.macros:
            if self.state == "shutdown":  # real klippy refuses a macro while shut down (RAINBOT_REPORT too)
                raise GcodeError(self.state_message)
            return self._macro(c, out)
        if self.state != "ready":
            raise GcodeError(self.state_message)
        if cmd in ("M21", "M107", "M82", "M83", "G21", "M110") or (cmd in ("M104", "M140", "M106") and
                                                                     not (c.float("S") or 0)):
            return ""
        out.extend(_info(f'Unknown command:"{cmd}"'))
        return ""

    # ----------------------------------------------------------------- status and queries
    def status(self) -> dict:
        """klippy's status objects (printer.* in macros, objects/query in Moonraker)."""
        lo, hi = self.limits()
        live = self.live_kinematic()
        th = self.toolhead
        return {
            "toolhead": {"position": Coord(*self.commanded), "homed_axes": "".join(a for a in "xyz" if a in self.homed),
                         "axis_minimum": Coord(*lo, 0), "axis_maximum": Coord(*hi, 0),
                         "max_velocity": th.max_v, "max_accel": th.max_a, "square_corner_velocity": th.scv,
                         "minimum_cruise_ratio": th.min_cruise_ratio},
            "motion_report": {"live_position": Coord(*live, self.commanded[3])},
            "webhooks": {"state": self.state, "state_message": self.state_message},
            "configfile": {"settings": self.cfg.settings},
            "gcode_move": {"position": Coord(*self.commanded), "absolute_coordinates": self.absolute,
                           "speed": self.speed * 60},
        }

    def _cmd_STATUS(self, c: Command, out: list[str]) -> str:
        if self.state == "ready":
            out.append("// Klipper state: Ready")
            return ""
        raise GcodeError(self.state_message.rstrip() + "\nKlipper state: Not ready")

    def _cmd_M115(self, c: Command, out: list[str]) -> str:
        return "FIRMWARE_NAME:Klipper FIRMWARE_VERSION:?"

    def _cmd_M114(self, c: Command, out: list[str]) -> str:
        x, y, z, e = (self.commanded[i] - self.base[i] for i in range(4))
        out.append(f"X:{x:.3f} Y:{y:.3f} Z:{z:.3f} E:{e:.3f}")
        return ""

    def _cmd_GET_POSITION(self, c: Command, out: list[str]) -> str:
        r = self.cfg.rails
        phys = [self.commanded[i] + self.offset[i] for i in range(3)]
        k = self.commanded
        fmt = lambda labels, vals: " ".join(f"{a}:{v:.6f}" for a, v in zip(labels, vals, strict=True))  # noqa: E731
        lines = [
            "mcu: " + " ".join(f"{r[a].name}:{round(phys[i] * r[a].steps_per_mm)}" for i, a in enumerate("xyz")),
            "stepper: " + fmt([r[a].name for a in "xyz"], k[:3]),
            "kinematic: " + fmt("XYZ", k[:3]),
            "toolhead: " + fmt("XYZE", k),
            "gcode: " + fmt("XYZE", [k[i] - self.base[i] for i in range(4)]),
            "gcode base: " + fmt("XYZE", self.base),
            "gcode homing: " + fmt("XYZ", [0.0, 0.0, 0.0]),
        ]
        out.extend(_info("\n".join(lines)))
        return ""

    def _cmd_QUERY_ENDSTOPS(self, c: Command, out: list[str]) -> str:
        out.append(" ".join(f"{self.cfg.rails[a].name}:open" for a in "xyz"))  # virtual endstops: open at rest
        return ""

    def _cmd_HELP(self, c: Command, out: list[str]) -> str:
        names = sorted({n[5:] for n in dir(self) if n.startswith("_cmd_")} | set(self.macros.names))
        out.extend(_info("Available extended commands:\n" + "\n".join(names)))
        return ""

    def _cmd_ECHO(self, c: Command, out: list[str]) -> str:
        c.extended()
        out.extend(_info(c.commandline))
        return ""

    def _cmd_M118(self, c: Command, out: list[str]) -> str:
        msg = c.raw_params()
        out.append(f"echo: {msg}" if msg else "echo:")
        return ""

    def _cmd_RESPOND(self, c: Command, out: list[str]) -> str:
        p = c.extended()
        prefix = {"echo": "echo:", "command": "//", "error": "!!"}
        kind = p.get("TYPE")
        pre = "echo:"
        if kind is not None:
            if kind.lower() not in prefix:
                raise GcodeError(f"RESPOND TYPE '{kind}' is invalid. Must be one of 'echo', 'command', or 'error'")
            pre = prefix[kind.lower()]
        pre = p.get("PREFIX", pre)
        msg = p.get("MSG", "")
        out.append(f"{pre} {msg}" if msg else pre)
        return ""

    def _cmd_SET_VELOCITY_LIMIT(self, c: Command, out: list[str]) -> str:
        """klippy's toolhead: set what is given (no ceiling: the config's max is only the start); with
        nothing it knows (an unknown parameter is ignored), report the limits."""
        v, a = c.get_float("VELOCITY", above=0.0), c.get_float("ACCEL", above=0.0)
        scv = c.get_float("SQUARE_CORNER_VELOCITY", minval=0.0)
        mcr = c.get_float("MINIMUM_CRUISE_RATIO", minval=0.0, below=1.0)
        th = self.toolhead
        th.set_limits(v, a, scv, mcr)
        if (v, a, scv, mcr) == (None, None, None, None):
            out.extend(_info(f"max_velocity: {th.max_v:.6f}\nmax_accel: {th.max_a:.6f}\n"
                             f"minimum_cruise_ratio: {th.min_cruise_ratio:.6f}\n"
                             f"square_corner_velocity: {th.scv:.6f}"))
        return ""

    # ----------------------------------------------------------------- state commands
    def _cmd_FIRMWARE_RESTART(self, c: Command, out: list[str]) -> str:
        self.restart()
        return ""

    _cmd_RESTART = _cmd_FIRMWARE_RESTART

    def _cmd_G90(self, c: Command, out: list[str]) -> str:
        self.absolute = True
        return ""

    def _cmd_G91(self, c: Command, out: list[str]) -> str:
        self.absolute = False
        return ""

    def _cmd_G92(self, c: Command, out: list[str]) -> str:
        for i, ax in enumerate("XYZE"):
            v = c.float(ax)
            if v is not None:
                self.base[i] = self.commanded[i] - v
        return ""

    def _cmd_G20(self, c: Command, out: list[str]) -> str:
        raise GcodeError("Machine does not support G20 (inches) command")

    # ----------------------------------------------------------------- motion
    def _wait(self, until: float) -> bool:
        """Wait for simulated time `until`; False when a shutdown cut it short."""
        return self.clock.wait_until(until, self._cut)

    def _cmd_G1(self, c: Command, out: list[str]) -> str:
        f = c.float("F")
        if f is not None:
            if f <= 0:
                raise GcodeError(f"Invalid speed in '{c.commandline}'")
            speed = f / 60.0
        else:
            speed = self.speed
        new = list(self.commanded)
        for i, ax in enumerate("XYZE"):
            v = c.float(ax)
            if v is not None:
                new[i] = (v + self.base[i]) if self.absolute else self.commanded[i] + v
        lo, hi = self.limits()
        for i, ax in enumerate("xyz"):  # the first moving axis at fault names the error, as klippy's check does
            if abs(new[i] - self.commanded[i]) <= 1e-12:
                continue
            if ax not in self.homed or not lo[i] <= new[i] <= hi[i]:
                msg = "Must home axis first" if ax not in self.homed else "Move out of range"
                raise GcodeError("{}: {:.3f} {:.3f} {:.3f} [{:.3f}]".format(msg, *new))
        self.speed = speed
        with self._lock:
            target = tuple(new[i] + self.offset[i] for i in range(3))
            self.toolhead.move(target, speed)  # type: ignore[arg-type]
            self.commanded = new
            self.max_queued_s = max(self.max_queued_s, self.toolhead.queued_s())  # the look-ahead audit (G1s)
        # klippy holds the ok while more than about a second of motion is queued ahead
        self._wait(self.toolhead.idle_at() - BUFFER_S)
        return ""

    _cmd_G0 = _cmd_G1

    def _cmd_M400(self, c: Command, out: list[str]) -> str:
        self._wait(self.toolhead.idle_at())  # a shutdown ends the wait: plain ok, as klippy answers
        return ""

    def _cmd_G4(self, c: Command, out: list[str]) -> str:
        ms = c.float("P") or 0.0
        if self._wait(self.toolhead.idle_at()):
            self._wait(self.clock.now() + ms / 1000.0)
        return ""

    def _cmd_M18(self, c: Command, out: list[str]) -> str:
        self._wait(self.toolhead.idle_at())
        self.homed.clear()
        return ""

    _cmd_M84 = _cmd_M18

    def _cmd_SET_KINEMATIC_POSITION(self, c: Command, out: list[str]) -> str:
        p = c.extended()
        self._wait(self.toolhead.idle_at())
        phys = self.toolhead.position()
        for i, ax in enumerate("XYZ"):
            if ax in p:
                try:
                    self.commanded[i] = float(p[ax])
                except ValueError as exc:
                    raise GcodeError(f"Unable to parse '{p[ax]}' as a float") from exc
            self.offset[i] = phys[i] - self.commanded[i]
        self.homed |= {"x", "y", "z"}
        return ""

    # ----------------------------------------------------------------- homing
    def _cmd_G28(self, c: Command, out: list[str]) -> str:
        axes = "".join(a for a in "XYZ" if a in c.params) or "XYZ"
        ho = self.cfg.homing_override
        if ho is not None and not self._in_override and set(axes) & set(ho.axes):
            for a, v in ho.set_position.items():
                i = "xyz".index(a)
                phys = self.toolhead.position()[i]
                self.commanded[i] = v
                self.offset[i] = phys - v
                self.homed.add(a)
            self._in_override = True
            try:
                for line in ho.gcode:
                    self._run(Command(line), out)
            finally:
                self._in_override = False
            for a in axes:
                if a.lower() not in self.homed:
                    raise GcodeError(f"homing_override did not home requested axis {a}")
            return ""
        sz = self.cfg.safe_z_home
        if sz is not None and not self._in_override and "Z" in axes:
            return self._safe_z_home(axes, sz)
        for a in "XYZ":  # klippy's cartesian kinematics home one axis after another, in this order
            if a in axes:
                self._home_axis(a.lower())
        return ""

    def _safe_z_home(self, axes: str, sz) -> str:
        if sz.z_hop and "z" not in self.homed:  # lift before anything else, from wherever Z is
            p = self.toolhead.position()
            self.toolhead.move((p[0], p[1], p[2] + sz.z_hop), sz.z_hop_speed)
        for a in "XY":
            if a in axes:
                self._home_axis(a.lower())
        p = self.toolhead.position()
        self.toolhead.move((sz.x + self.offset[0], sz.y + self.offset[1], p[2]), sz.speed)
        self._home_axis("z")
        return ""

    def _home_axis(self, ax: str) -> None:
        rail = self.cfg.rails[ax]
        i = "xyz".index(ax)
        self.homing_log.append((ax, rail.homing_positive_dir))
        if not self._wait(self.toolhead.idle_at()):
            raise GcodeError(self.state_message)
        p = list(self.toolhead.position())
        towards_max = rail.homing_positive_dir != (ax in self.reversed_axes)
        p[i] = end = (rail.position_endstop if ax not in self.reversed_axes else  # the endstop's place, physically
                      rail.position_max if towards_max else rail.position_min)  # or where a reversed motor stalls
        self.toolhead.move(tuple(p), rail.homing_speed)  # type: ignore[arg-type]
        r = rail.homing_retract_dist
        if r > 0:  # retract, then a second, slower approach
            q = list(p)
            q[i] += -r if towards_max else r
            self.toolhead.move(tuple(q), rail.homing_speed)  # type: ignore[arg-type]
            self.toolhead.move(tuple(p), rail.second_homing_speed)  # type: ignore[arg-type]
        if not self._wait(self.toolhead.idle_at()):
            raise GcodeError(self.state_message)
        self.offset[i] = end - rail.position_endstop
        self.commanded[i] = rail.position_endstop
        self.homed.add(ax)

    # ----------------------------------------------------------------- macros
    def _macro(self, c: Command, out: list[str]) -> str:
        params = c.extended() if not _traditional(c.cmd) else {k: v for k, v in c.params.items() if k != c.cmd[0]}
        try:
            lines = self.macros.render(c.cmd, self.status(), params, c.raw_params(),
                                       lambda msg: out.extend(_info(msg)))
        except MacroError as exc:
            raise GcodeError(str(exc)) from exc
        for line in lines:
            self._run(Command(line), out)
        return ""
