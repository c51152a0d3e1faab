"""A Klipper-faithful simulated printer: klippy's G-code responses and a trapezoidal toolhead.

Response formats follow klippy/gcode.py, toolhead.py and kinematics/cartesian.py (see
../shared/devices.md section 1). `execute(line)` answers one line as the tty would (ending in
`ok`); `emergency_stop()` may be called from any thread and cuts motion at once. The tty front end
(`KlipperPty`) matches M112 on read, ahead of queued commands, as klippy does.
"""

from __future__ import annotations

import math
import queue
import re
import threading
from collections.abc import Callable
from pathlib import Path

from ...shared.config import Limits
from ...shared.kinematics import Move, plan
from .clock import Clock
from .pty import PtyDevice

SHUTDOWN_BLOCK = [
    "// Shutdown due to M112 command",
    "// Once the underlying issue is corrected, use the",
    '// "FIRMWARE_RESTART" command to reset the firmware, reload the',
    "// config, and restart the host software.",
    "// Printer is shutdown",
    "!! Shutdown due to M112 command",
]
NOT_READY_OK = {"M110", "M112", "M115", "RESTART", "FIRMWARE_RESTART", "ECHO", "STATUS", "HELP", "M105"}
_N_PREFIX = re.compile(r"^N\d+\s*", re.IGNORECASE)
_PARAM = re.compile(r"([A-Z])([-+]?[0-9]*\.?[0-9]*(?:[eE][-+]?\d+)?)")
HOMING_SPEED = {"X": 50.0, "Y": 50.0, "Z": 20.0}


class GcodeError(Exception):
    pass


class KlipperSim:
    def __init__(self, limits: Limits | None = None, clock: Clock | None = None,
                 restart_s: float = 1.0) -> None:
        self.limits = limits or Limits()
        self.clock = clock or Clock()
        self.restart_s = restart_s
        self.state = "ready"  # ready | shutdown | startup
        self.homed: set[str] = set()
        self.gcode_pos = [0.0, 0.0, 0.0, 0.0]  # last commanded X Y Z E
        self.absolute = True
        self.speed = 25.0  # mm/s (Klipper's initial)
        self.moves: list[Move] = []
        self._pos = (0.0, 0.0, 0.0)  # where the toolhead rests when no move is active
        self._lock = threading.RLock()
        self._cut = threading.Event()  # set by an emergency stop: abandons waits
        self.on_state: Callable[[str], None] | None = None  # async "// Klipper state" lines
        # Called before each line: the world sees every resting position (a tip pressed on, then lifted).
        self.on_line: Callable[[], None] | None = None
        self.halted_at: tuple[float, float, float] | None = None

    # ----------------------------------------------------------------- toolhead
    def position(self) -> tuple[float, float, float]:
        """The live toolhead position (interpolated along the active move)."""
        with self._lock:
            t = self.clock.now()
            while self.moves and self.moves[0].t_end <= t:
                self._pos = self.moves.pop(0).end
            if self.moves and self.moves[0].t0 <= t:
                return self.moves[0].position(t)
            return self._pos

    def busy(self) -> bool:
        with self._lock:
            return bool(self.moves) and self.moves[-1].t_end > self.clock.now()

    def _last_planned(self) -> tuple[tuple[float, float, float], float]:
        if self.moves:
            return self.moves[-1].end, max(self.moves[-1].t_end, self.clock.now())
        return self.position(), self.clock.now()

    def _queue_move(self, end: tuple[float, float, float], speed: float) -> None:
        start, t0 = self._last_planned()
        lim = self.limits
        mv = plan(start, end, t0, speed, lim.max_velocity, lim.max_accel, lim.max_z_velocity, lim.max_z_accel)
        if mv.distance > 0:
            self.moves.append(mv)

    def _wait_moves(self) -> None:
        with self._lock:
            t_end = self.moves[-1].t_end if self.moves else 0.0
        if not self.clock.wait_until(t_end, self._cut):
            raise GcodeError("Shutdown due to M112 command")

    def emergency_stop(self) -> None:
        """M112: motion stops where it is; the printer is shut down."""
        with self._lock:
            self._pos = self.position()
            self.moves.clear()
            self.halted_at = self._pos
            self.state = "shutdown"
            self._cut.set()

    # ----------------------------------------------------------------- G-code
    def execute(self, line: str) -> list[str]:
        """Answer one line exactly as klippy's tty does: info lines, maybe `!! msg`, then `ok`."""
        if self.on_line:
            self.on_line()
        raw = line.split(";", 1)[0].strip()
        raw = _N_PREFIX.sub("", raw)
        if not raw:
            return ["ok"]
        parts = raw.split()
        cmd = parts[0].upper()
        if cmd == "M112":
            self.emergency_stop()
            return ["// Klipper state: Shutdown", "ok"]
        with self._lock:
            if self.state == "shutdown" and cmd not in NOT_READY_OK:
                return [*SHUTDOWN_BLOCK, "ok"]
            if self.state == "startup" and cmd not in NOT_READY_OK:
                return ["// Printer is not ready", "!! Printer is not ready", "ok"]
        try:
            out = self._dispatch(cmd, raw)
        except GcodeError as exc:
            msg = str(exc)
            if msg.startswith("Shutdown due to M112"):
                return [*SHUTDOWN_BLOCK, "ok"]
            return [f"!! {msg}", "ok"]
        return out

    def _params(self, raw: str) -> dict[str, float]:
        out: dict[str, float] = {}
        for tok in raw.split()[1:]:
            mt = _PARAM.fullmatch(tok.upper())
            if not mt:
                raise GcodeError(f"Malformed command '{raw}'")
            try:
                val = float(mt.group(2))
            except ValueError as exc:
                raise GcodeError(f"Unable to parse '{tok}' as a float") from exc
            if not math.isfinite(val):
                raise GcodeError(f"Unable to parse '{tok}' as a float")
            out[mt.group(1)] = val
        return out

    def _dispatch(self, cmd: str, raw: str) -> list[str]:
        if cmd in ("G0", "G1"):
            return self._g1(raw)
        if cmd == "G28":
            return self._g28(raw)
        if cmd == "M400":
            self._wait_moves()
            return ["ok"]
        if cmd == "M114":
            x, y, z, e = self.gcode_pos
            return [f"X:{x:.3f} Y:{y:.3f} Z:{z:.3f} E:{e:.3f}", "ok"]
        if cmd == "G90":
            self.absolute = True
            return ["ok"]
        if cmd == "G91":
            self.absolute = False
            return ["ok"]
        if cmd == "G92":
            p = self._params(raw)
            for i, ax in enumerate("XYZE"):
                if ax in p:
                    self.gcode_pos[i] = p[ax]
            return ["ok"]
        if cmd == "G4":
            p = self._params(raw)
            self._wait_moves()
            if not self.clock.sleep(p.get("P", 0.0) / 1000.0, self._cut):
                raise GcodeError("Shutdown due to M112 command")
            return ["ok"]
        if cmd == "G20":
            raise GcodeError("Machine does not support G20 (inches) command")
        if cmd in ("G21", "M110", "M82", "M83"):
            return ["ok"]
        if cmd == "M115":
            return ["ok FIRMWARE_NAME:Klipper FIRMWARE_VERSION:v0.12.0-sim"]
        if cmd == "M105":
            return ["ok T:0"]
        if cmd == "STATUS":
            label = {"ready": "Ready", "shutdown": "Shutdown", "startup": "Startup"}[self.state]
            return [f"// Klipper state: {label}", "ok"]
        if cmd in ("FIRMWARE_RESTART", "RESTART"):
            self._restart()
            return ["ok"]
        if cmd == "ECHO":
            return [f"// {raw[5:]}", "ok"]
        if cmd == "HELP":
            return ["// Available extended commands:", "// STATUS: Report the printer status", "ok"]
        return [f'// Unknown command:"{cmd}"', "ok"]

    def _g1(self, raw: str) -> list[str]:
        p = self._params(raw)
        if "F" in p:
            if p["F"] <= 0:
                raise GcodeError(f"Invalid speed in '{raw}'")
            self.speed = p["F"] / 60.0
        new = list(self.gcode_pos)
        for i, ax in enumerate("XYZE"):
            if ax in p:
                new[i] = p[ax] if self.absolute else self.gcode_pos[i] + p[ax]
        end = tuple(new[:3])
        moving = [ax for i, ax in enumerate("XYZ") if abs(new[i] - self.gcode_pos[i]) > 1e-9]
        fmt = "{:.3f} {:.3f} {:.3f} [{:.3f}]".format(*new)
        if any(ax.lower() not in self.homed for ax in moving):
            raise GcodeError(f"Must home axis first: {fmt}")
        for i, ax in enumerate("xyz"):
            axis = getattr(self.limits, ax)
            if ax.upper() in moving and not (axis.min <= new[i] <= axis.max):
                raise GcodeError(f"Move out of range: {fmt}")
        with self._lock:
            self._queue_move(end, self.speed)  # type: ignore[arg-type]
            self.gcode_pos = new
        return ["ok"]

    def _g28(self, raw: str) -> list[str]:
        axes = [a for a in "XYZ" if a in raw.upper().split()[1:] or f"{a}0" in raw.upper()] or list("XYZ")
        self._wait_moves()
        lim = self.limits
        home = {"X": lim.x.min, "Y": lim.y.min, "Z": lim.z.max}  # this bench homes Z to the top
        for ax in ("Z", "X", "Y"):  # Z first: lift clear before X/Y move
            if ax not in axes:
                continue
            i = "XYZ".index(ax)
            with self._lock:
                start, _ = self._last_planned()
                end = list(start)
                end[i] = home[ax]
                self._queue_move(tuple(end), HOMING_SPEED[ax])  # type: ignore[arg-type]
            self._wait_moves()
            with self._lock:
                self.homed.add(ax.lower())
                self.gcode_pos[i] = home[ax]
        return ["ok"]

    def _restart(self) -> None:
        with self._lock:
            self.state = "startup"
            self.homed.clear()
            self.moves.clear()
            self._pos = self.position()
            self.gcode_pos = [*self._pos, 0.0]
            self.absolute = True
        if self.on_state:
            self.on_state("Disconnect")

        def ready() -> None:
            self.clock.sleep(self.restart_s)
            with self._lock:
                self._cut.clear()
                self.state = "ready"
            if self.on_state:
                self.on_state("Ready")

        threading.Thread(target=ready, daemon=True).start()

    def status(self) -> dict:
        """Klipper's status objects as Moonraker's objects/query reports them."""
        pos = self.position()
        return {
            "toolhead": {
                "position": [*pos, self.gcode_pos[3]],
                "homed_axes": "".join(a for a in "xyz" if a in self.homed),
                "axis_minimum": [self.limits.x.min, self.limits.y.min, self.limits.z.min, 0.0],
                "axis_maximum": [self.limits.x.max, self.limits.y.max, self.limits.z.max, 0.0],
            },
            "webhooks": {"state": self.state},
        }


class KlipperPty:
    """klippy's pseudo-terminal: lines in, responses out; M112 is matched on read."""

    def __init__(self, sim: KlipperSim, path: str | Path) -> None:
        self.sim = sim
        self._buf = b""
        self._q: queue.Queue[str | None] = queue.Queue()
        self.pty = PtyDevice(path, self._on_bytes, name="klipper")
        self.received: list[str] = []  # every line received, for tests and the recorder
        sim.on_state = lambda st: self._write([f"// Klipper state: {st}"])
        self._worker = threading.Thread(target=self._run, name="klipper-sim", daemon=True)
        self._worker.start()

    def _write(self, lines: list[str]) -> None:
        self.pty.write(("\n".join(lines) + "\n").encode())

    def _on_bytes(self, data: bytes) -> None:
        self._buf += data
        while b"\n" in self._buf:
            line, self._buf = self._buf.split(b"\n", 1)
            text = line.decode("ascii", "replace").strip()
            self.received.append(text)
            if text.split(";", 1)[0].strip().upper() == "M112":
                self._write(self.sim.execute(text))  # jumps the queue
            else:
                self._q.put(text)

    def _run(self) -> None:
        while True:
            line = self._q.get()
            if line is None:
                return
            self._write(self.sim.execute(line))

    def close(self) -> None:
        self._q.put(None)
        self.pty.close()
