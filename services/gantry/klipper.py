"""Klipper over a serial tty or klippy's pty: one line out, read until its `ok`; M112 from any thread.

The link never falls out of step. klippy answers every line with exactly one `ok`, but a line that
timed out, a restart (klippy is deaf for a second or more and then answers what queued up) or a
reconnect leaves `ok`s in flight that would be taken for the next command's. So after any of these
the driver sends nothing until it has drained the input and seen the echo of a unique marker
(`RESPOND`, registered by rainbot.cfg's [respond], works in every printer state): the `ok` after the
marker's echo is the marker's own, so the next `ok` belongs to the next line.
"""

from __future__ import annotations

import json
import secrets
import threading
import time

import serial

from ...shared.errors import CommandTimeout, DeviceError, EStopped
from ...shared.serialport import open_serial
from .driver import PrinterDriver, PrinterSetup

_STATE = "// Klipper state: "
SYNC_PREFIX = "rainbot-sync"
QUIET_S = 0.15  # a drained link has been silent this long


class KlipperDriver(PrinterDriver):
    def __init__(self, port: str, baudrate: int = 250000, open_timeout: float = 10.0, sync_timeout: float = 5.0,
                 restart_timeout: float = 60.0) -> None:
        super().__init__()
        self.port = port
        self.baudrate = baudrate
        self.open_timeout = open_timeout
        self.sync_timeout = sync_timeout
        self.restart_timeout = restart_timeout
        self._ser: serial.Serial | None = None
        self._buf = b""
        self._cmd_lock = threading.Lock()  # one command in flight (klippy's flow control)
        self._write_lock = threading.Lock()  # M112 may interleave between, never inside, writes
        self._stopped = threading.Event()
        self.synced = False
        self.restarting = False  # saw "Disconnect" and not yet "Ready"
        self.respond = True  # the printer has RESPOND (rainbot.cfg's [respond])
        self.resyncs = 0

    # ----------------------------------------------------------------- the line
    def open(self) -> None:
        self._ser = open_serial(self.port, self.baudrate, "printer", timeout=0.02, open_timeout=self.open_timeout,
                                write_timeout=2)
        self._buf = b""
        self.synced = False
        with self._cmd_lock:
            self._sync()

    def close(self) -> None:
        if self._ser is not None:
            self._ser.close()
            self._ser = None
        self.synced = False

    def _write(self, line: str) -> None:
        if self._ser is None:
            raise DeviceError("printer port is not open")
        try:
            with self._write_lock:
                self._ser.write((line + "\n").encode("ascii"))
        except (serial.SerialException, OSError) as exc:
            self.synced = False
            raise DeviceError(f"printer link failed: {exc}", code="link") from exc
        self._log("tx", line)

    def _line(self, deadline: float) -> str | None:
        """The next line from the printer, or None at the deadline (monotonic)."""
        assert self._ser is not None
        while b"\n" not in self._buf:
            if time.monotonic() > deadline:
                return None
            try:
                self._buf += self._ser.read(self._ser.in_waiting or 1)
            except (serial.SerialException, OSError) as exc:
                self.synced = False
                raise DeviceError(f"printer link failed: {exc}", code="link") from exc
        raw, self._buf = self._buf.split(b"\n", 1)
        line = raw.decode("ascii", "replace").strip()
        if line:
            self._log("rx", line)
            if line.startswith(_STATE):
                self._note_state(line[len(_STATE):].strip().lower())
        return line

    def _note_state(self, st: str) -> None:
        if st == "disconnect":
            self.restarting = True
            self.saw("startup")
        elif st == "ready":
            self.restarting = False
            self.saw("ready")
        elif st == "shutdown":
            self.saw("shutdown")

    # ----------------------------------------------------------------- staying in step
    def _sync(self) -> None:
        """Drain, wait out a restart, then echo a unique marker: afterwards the link is in step."""
        if self._ser is None:
            raise DeviceError("printer port is not open")
        deadline = time.monotonic() + self.restart_timeout
        quiet_until = time.monotonic() + QUIET_S
        while time.monotonic() < quiet_until or self.restarting:  # what is in flight, and a restart's deafness
            line = self._line(min(quiet_until if not self.restarting else deadline, deadline))
            if line is None and self.restarting and time.monotonic() >= deadline:
                raise DeviceError(f"printer did not come back within {self.restart_timeout:g} s of a restart")
            if line is not None:
                quiet_until = time.monotonic() + QUIET_S
        nonce = "".join(chr(ord("A") + int(c, 16)) for c in secrets.token_hex(5))  # letters: klippy splits digits off
        markers = [(f"RESPOND PREFIX={SYNC_PREFIX} MSG={nonce}", f"{SYNC_PREFIX} {nonce}"),
                   # Without [respond] (rainbot.cfg not installed): an unknown command echoes its own name,
                   # but only while the printer is ready.
                   (f"RAINBOT_SYNC_{nonce}", f'// Unknown command:"RAINBOT_SYNC_{nonce}"')]
        for send, echo in markers:
            self._write(send)
            deadline = time.monotonic() + self.sync_timeout
            seen = False
            while True:
                line = self._line(deadline)
                if line is None:
                    raise DeviceError(f"printer link not in step: no echo of the sync marker within "
                                      f"{self.sync_timeout:g} s (printer state {self.state})", code="link")
                if line in (echo, echo[3:]):
                    seen = True
                elif line == '// Unknown command:"RESPOND"':
                    self.respond = False
                    break  # its ok is RESPOND's: try the other marker
                elif seen and (line == "ok" or line.startswith("ok ")):
                    self.synced = True
                    self.resyncs += 1
                    return
            self._read_ok(deadline)

    def _read_ok(self, deadline: float) -> None:
        while (line := self._line(deadline)) is not None:
            if line == "ok" or line.startswith("ok "):
                return
        raise DeviceError("printer link not in step: an ok went missing", code="link")

    def _transact(self, line: str, timeout: float) -> tuple[list[str], str | None]:
        """One line and its answer: (info lines, the first `!!` message or None). Caller holds _cmd_lock."""
        if self._stopped.is_set():
            raise EStopped("printer emergency-stopped (M112)")
        if not self.synced:
            self._sync()
        self._write(line)
        info: list[str] = []
        error: str | None = None
        deadline = time.monotonic() + timeout
        while True:
            if self._stopped.is_set():
                self.synced = False  # the M112's ok and this line's are both still to come
                raise EStopped("printer emergency-stopped (M112)")
            got = self._line(min(deadline, time.monotonic() + 0.05))
            if got is None:
                if time.monotonic() > deadline:
                    self.synced = False  # its ok may still come: the next command re-synchronises first
                    raise CommandTimeout(f"printer did not answer {line!r} within {timeout:.3g} s; the link is "
                                         "re-synchronised before the next command")
                continue
            if got == "ok" or got.startswith("ok "):
                return info, error
            if got.startswith("!! ") and error is None:
                error = got[3:]
            elif got.startswith("//"):
                info.append(got[2:].strip())
            elif got:
                info.append(got)

    def run(self, lines: list[str], timeout: float) -> list[str]:
        out: list[str] = []
        with self._cmd_lock:
            for line in lines:
                info, error = self._transact(line, timeout)
                if error is not None:
                    raise DeviceError(f"Klipper: {error} (after {line!r})", code="printer")
                out.extend(info)
        return out

    def emergency_stop(self) -> None:
        self._stopped.set()
        self.saw("shutdown", "Shutdown due to M112 command")  # what the printer is once it reads this
        t0 = time.perf_counter()
        try:
            self._write("M112")
            self.estop_report = {"sent": True, "ms": (time.perf_counter() - t0) * 1000, "error": None}
        except DeviceError as exc:
            self.estop_report = {"sent": False, "ms": (time.perf_counter() - t0) * 1000, "error": str(exc)}
            raise

    def printer_state(self) -> str:
        """STATUS: Ready, or the reason it is not (shut down, starting up, or a config error)."""
        with self._cmd_lock:
            info, error = self._transact("STATUS", timeout=2.0)
        if error is None:
            if not any("Klipper state: Ready" in ln for ln in info):
                raise DeviceError(f"STATUS answered ok without 'Klipper state: Ready': {' | '.join(info)[:80]!r}")
            return self.saw("ready")
        if error.startswith("Shutdown") or any("Printer is shutdown" in ln for ln in info):
            return self.saw("shutdown", error)
        if error.startswith("Printer is not ready"):
            return self.saw("startup")
        return self.saw("error", error)

    def position(self) -> tuple[float, float, float]:
        for line in self.run(["M114"], timeout=2.0):
            if line.startswith("X:"):
                vals = dict(tok.split(":", 1) for tok in line.split() if ":" in tok)
                return self.xyz([vals.get(k) for k in "XYZ"], f"M114's position line {line[:80]!r}")
        raise DeviceError("M114 gave no position line")

    def setup(self) -> PrinterSetup | None:
        with self._cmd_lock:
            info, error = self._transact("RAINBOT_REPORT", timeout=5.0)
        for line in info:
            if line.startswith("rainbot-setup "):
                try:
                    return PrinterSetup.from_report(json.loads(line[len("rainbot-setup "):]))
                except (ValueError, KeyError, TypeError) as exc:
                    raise DeviceError(f"RAINBOT_REPORT printed an unreadable report ({exc}): {line[:120]}") from exc
        if error is not None:
            raise DeviceError(f"RAINBOT_REPORT failed: {error}")
        return None  # Unknown command: the include is not installed

    def _restart(self) -> None:
        with self._cmd_lock:
            self._stopped.clear()
            self.synced = False  # after an M112 the link holds oks nobody read: in step first
            self._transact("FIRMWARE_RESTART", timeout=5.0)
            self.synced = False  # deaf, then it answers what queued: re-synchronise
            self.restarting = True
            self.saw("startup")
