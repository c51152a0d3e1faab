"""Relay boards behind one interface: SainSmart FT245R (bit-bang, the published bench's) and LCUS (CH340).

Every board is driven all-off at start-up, shutdown and e-stop, whatever we believe its state is, and
then read back where it can be: a relay that did not switch is a fault, never a silent success.

- SainSmart 8-channel USB (FTDI FT245R, USB 0403:6001): no byte protocol; the chip in async bit-bang
  mode sets all eight relays from one byte, and reads its pins back.
- LCUS-1/2/4/8 (CH340, USB 1a86:7523) at 9600 8N1: a 4-byte frame per relay, `A0 <ch> <op> <sum>`;
  the board handles one frame at a time, so frames are spaced (`frame_gap_s`); the `0xFF` query
  answers `CHn: ON|OFF` lines. Opening checks that answer: an FT245R board (or nothing) on the port
  fails loudly instead of leaving every command unheard. With the read-back, an all-off sends frames
  only to the relays believed on and to those the board then reports on: an e-stop that finds one
  actuator running needs one frame and one reply, not eight spaced frames.
Facts, their sources and what is unverified on real boards: docs/devices.md.
"""

from __future__ import annotations

import math
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any

import serial

from ...shared.clock import Clock
from ...shared.errors import BadInput, DeviceError
from ...shared.serialport import open_serial

MIN_ON_S = 0.05  # shortest timed switch the boards can hold: LCUS frames are 10 ms apart, jitter above that


def lcus_frame(channel: int, on: bool) -> bytes:
    """[0xA0, channel, op, checksum]: relay 1 on = A0 01 01 A2."""
    if not 1 <= channel <= 8:
        raise BadInput(f"channel: LCUS channels are 1..8, got {channel}", field="channel")
    op = 1 if on else 0
    return bytes([0xA0, channel, op, (0xA0 + channel + op) & 0xFF])


def parse_lcus_status(text: str, channels: int) -> dict[int, bool]:
    """`CH1: ON \\r\\nCH2: OFF\\r\\n...` to {channel: on}; lines it cannot read are skipped."""
    out: dict[int, bool] = {}
    for line in text.splitlines():
        line = line.strip()
        if not line.startswith("CH") or ":" not in line:
            continue
        num, _, val = line[2:].partition(":")
        if num.isdigit() and 1 <= int(num) <= channels and val.strip().upper() in ("ON", "OFF"):
            out[int(num)] = val.strip().upper() == "ON"
    return out


class RelayBoard(ABC):
    frame_gap_s = 0.0  # the board's time between two commands (device seconds)

    def __init__(self, channels: int, clock: Clock | None = None) -> None:
        self.channels = channels
        self.state: dict[int, bool] = dict.fromkeys(range(1, channels + 1), False)
        self.lock = threading.Lock()
        self.clock = clock or Clock()
        self.last_all_off_s: float | None = None  # how long the last all-off took, read-back included
        self.pulsing = False  # a timed pulse is under way: the idle link check leaves the board alone
        # Each channel's last on-frame, and its first off-frame since (device time, the middle of its write): an
        # e-stop's all-off switches a pulsing channel off before the pulse's own off-frame, and the pulse is as
        # long as the first of them.
        self.on_at: dict[int, float] = {}
        self.off_at: dict[int, float] = {}

    def _check(self, channel: int) -> None:
        if channel not in self.state:
            raise BadInput(f"channel: {channel} is not on this {self.channels}-channel board", field="channel")

    def set(self, channel: int, on: bool, *, freeze: bool = False) -> float:
        """Switch one channel; returns the device time it switched (the middle of its write). `freeze`: stop
        the (simulated bench's shared) time just before the write, once the board can take it: a pulse's
        timer, which holds it until the pulse's end (services/pipette/pulse.py)."""
        self._check(channel)
        with self.lock:
            self._ready()
            before = self.clock.freeze() if freeze else self.clock.now()
            self._write(channel, on)
            self.state[channel] = on
            at = (before + self.clock.now()) / 2
            self._switched(channel, on, at)
            return at

    def _switched(self, channel: int, on: bool, at: float) -> None:
        """Keep when `channel` went on, and when it first went off after that."""
        if on:
            self.on_at[channel] = at
        elif self.off_at.get(channel, -math.inf) < self.on_at.get(channel, -math.inf):
            self.off_at[channel] = at

    def first_off(self, channel: int, since: float) -> float | None:
        """When `channel` was last switched off, if that was after `since` (an all-off cutting a pulse short)."""
        at = self.off_at.get(channel)
        return at if at is not None and at >= since else None

    def all_off(self) -> bool:
        """Every channel OFF, confirmed by the board's own read-back where it has one (returns whether it
        was); DeviceError names any relay still on. The channels believed on go first; the board's report
        then says which others need a frame (all of them, without a read-back), and each one still on gets
        one retry."""
        t0 = time.perf_counter()
        with self.lock:
            believed_on = [ch for ch, on in self.state.items() if on]
            for ch in self.state:
                self.state[ch] = False
            self._off_stamped(believed_on)
            still: list[int] = []
            read: dict[int, bool] | None = None
            for attempt in range(3):
                read = self.read_back()
                if read is None:  # no read-back: every channel, whatever we believe, and trust the frames
                    if attempt == 0:
                        self._off_stamped([ch for ch in self.state if ch not in believed_on])
                    break
                still = sorted(ch for ch in self.state if read.get(ch, True))  # unreported counts as on
                if not still or attempt == 2:
                    break
                self._off_stamped(still)
        self.last_all_off_s = time.perf_counter() - t0
        if still:
            for ch in still:
                self.state[ch] = True
            raise DeviceError(f"relay board: channel(s) {', '.join(map(str, still))} still ON after all-off",
                              code="relay_stuck")
        return read is not None

    @abstractmethod
    def open(self) -> None: ...

    @abstractmethod
    def close(self) -> None: ...

    @abstractmethod
    def _write(self, channel: int, on: bool) -> None: ...

    def _all_off(self, order: list[int]) -> None:
        for ch in order:
            self._write(ch, False)

    def _off_stamped(self, order: list[int]) -> None:
        """The all-off's frames (`_all_off`: one byte, or a frame a channel), the moment kept for each channel."""
        before = self.clock.now()
        self._all_off(order)
        at = (before + self.clock.now()) / 2
        for ch in order:
            self._switched(ch, False, at)

    def _ready(self) -> None:  # noqa: B027 (most boards take a command at once: nothing to wait for)
        """Wait until the board can take the next command (default: at once)."""

    def read_back(self) -> dict[int, bool] | None:
        """The relays as the board reports them; None when it cannot say."""
        return None

    def _settling(self) -> bool:
        """Is the board too soon after a command to report its relays truly? (default: never)"""
        return False

    def check(self) -> None:
        """Is the board still there? DeviceError(code="link") if it is not (asked about once a second)."""
        with self.lock:
            if self.pulsing or self._settling():  # a board just written to is asked later, not waited for
                return
            if self.read_back() == {}:
                raise DeviceError("the relay board does not answer its status query", code="link")


class LcusBoard(RelayBoard):
    frame_gap_s = 0.01  # drivers for these boards space frames 10-100 ms: it handles one at a time

    settle_s = 0.1  # after a frame, the status answer is trusted only this much later (device seconds)

    def __init__(self, port: str, channels: int = 8, open_timeout: float = 10.0, status_query: bool = True,
                 frame_gap_s: float | None = None, clock: Clock | None = None, settle_s: float | None = None) -> None:
        super().__init__(channels, clock)
        self.port = port
        if settle_s is not None:
            self.settle_s = settle_s
        self.open_timeout = open_timeout
        self.status_query = status_query
        if frame_gap_s is not None:
            self.frame_gap_s = frame_gap_s
        self._ser: serial.Serial | None = None
        self._last_frame = -1e9  # device time of the last frame sent

    def open(self) -> None:
        self._ser = open_serial(self.port, 9600, "relay board", timeout=0.05, open_timeout=self.open_timeout,
                                write_timeout=1)
        if self.status_query and not self.query():
            self.close()
            raise DeviceError(f"no LCUS relay board answers the status query on {self.port}: if this is the "
                              "SainSmart FT245R board, set pipette.driver = 'ft245r'; if your LCUS board has no "
                              "status query, set pipette.status_query = false", code="wrong_board")
        # Whoever drove it last (our previous process, just before it died) may have sent a frame a moment
        # ago: its answers are trusted only once it has settled from now.
        self._last_frame = self.clock.now()

    def _settled_at(self) -> float:
        """The device time from which the board's status answer can be trusted."""
        return self._last_frame + max(self.frame_gap_s, self.settle_s)

    def _settling(self) -> bool:
        return self.clock.now() < self._settled_at()

    def close(self) -> None:
        if self._ser is not None:
            self._ser.close()
            self._ser = None

    def _ready(self) -> None:
        wait = self._last_frame + self.frame_gap_s - self.clock.now()
        if wait > 0:  # the board is still handling the previous frame
            self.clock.sleep(wait)

    def _write(self, channel: int, on: bool) -> None:
        if self._ser is None:
            raise DeviceError("relay board is not open")
        self._ready()
        try:
            self._ser.write(lcus_frame(channel, on))
            self._ser.flush()
        except (serial.SerialException, OSError) as exc:
            raise DeviceError(f"relay board link failed: {exc}", code="link") from exc
        self._last_frame = self.clock.now()

    def read_back(self) -> dict[int, bool] | None:
        """The board's own report, once it is settled: asked `settle_s` after the last frame (a board's first
        answer after a frame is often stale), and taken only when two answers in a row agree."""
        if not self.status_query:
            return None
        wait = self._settled_at() - self.clock.now()
        if wait > 0:
            self.clock.sleep(wait)
        last = self._query()
        for _ in range(3):
            again = self._query()
            if again == last:
                return again
            last = again
        return {}  # it never said the same twice: nothing it said is confirmed (unreported counts as on)

    def query(self) -> dict[int, bool]:
        """0xFF status query: the board's own view of every channel (empty if nothing answered)."""
        with self.lock:
            return self._query()

    def _query(self) -> dict[int, bool]:
        assert self._ser is not None
        try:
            self._ser.reset_input_buffer()
            self._ser.write(b"\xff")
            text = ""
            deadline = time.monotonic() + 0.5
            while text.count("\n") < self.channels and time.monotonic() < deadline:
                text += self._ser.read(self._ser.in_waiting or 1).decode("ascii", "replace")
        except (serial.SerialException, OSError) as exc:
            raise DeviceError(f"relay board link failed: {exc}", code="link") from exc
        return parse_lcus_status(text, self.channels)


class Ft245rBoard(RelayBoard):
    """SainSmart FT245R boards: one byte sets every relay (async bit-bang through pyftdi).

    Every USB failure (pyftdi's FtdiError, pyusb's USBError: an unplugged board) is a DeviceError with
    code "link", so the service latches at once. pyftdi caches the devices it enumerated: each open
    flushes that cache, or a board plugged in again (a new bus address) would never be found. Closing
    leaves the pins driven as they are (pyftdi's `freeze`): a reset chip lets D0..D7 float up to its
    pull-ups, and the board's relays may switch on (docs/devices.md)."""

    def __init__(self, url: str, channels: int = 8, bit_map: dict[int, int] | None = None,
                 clock: Clock | None = None, usb_bus: str | None = None) -> None:
        super().__init__(channels, clock)
        self.url = url
        self.usb_bus = usb_bus  # None: the machine's own USB (libusb); udp://...: the simulated bench's
        self.bit_map = bit_map or {ch: ch - 1 for ch in range(1, channels + 1)}
        self._gpio = None

    def open(self) -> None:
        try:
            from pyftdi.gpio import GpioAsyncController  # optional extra: rainbot[ftdi]
            from pyftdi.usbtools import UsbTools
        except ImportError as exc:
            raise DeviceError("the FT245R driver needs pyftdi: pip install 'rainbot[ftdi]'") from exc
        if self.usb_bus:
            from .usb_link import use

            use(self.usb_bus)
        UsbTools.flush_cache()  # enumerate afresh: a replugged board has a new address (pyftdi #148)
        gpio = GpioAsyncController()
        try:
            gpio.configure(self.url, direction=0xFF, initial=0x00)  # energise nothing while initialising
        except Exception as exc:  # pyftdi raises its own USB errors: no such device, busy, no permission
            raise DeviceError(f"no FTDI FT245R board at {self.url} ({exc}): if the board is a CH340 (LCUS) one, "
                              "set pipette.driver = 'lcus' and pipette.port", code="wrong_board") from exc
        self._gpio = gpio

    def close(self) -> None:
        gpio, self._gpio = self._gpio, None
        if gpio is not None:
            try:
                gpio.close(freeze=True)  # the pins stay driven (low, after an all-off) instead of floating up
            except Exception:
                pass

    def byte_for(self, state: dict[int, bool]) -> int:
        return sum(1 << self.bit_map[ch] for ch, on in state.items() if on)

    def _usb(self, call: Callable[[Any], Any]) -> Any:
        """`call(gpio)`, pyftdi's and pyusb's errors alike a link error: the board is gone or wedged."""
        if self._gpio is None:
            raise DeviceError("FT245R board is not open", code="link")
        try:
            return call(self._gpio)
        except Exception as exc:
            raise DeviceError(f"FT245R board link failed: {exc}", code="link") from exc

    def _put(self, byte: int) -> None:
        self._usb(lambda gpio: gpio.write(byte))

    def _write(self, channel: int, on: bool) -> None:
        new = dict(self.state)
        new[channel] = on
        self._put(self.byte_for(new))

    def _all_off(self, order: list[int]) -> None:
        self._put(0x00)  # one byte: every relay at once

    def read_back(self) -> dict[int, bool] | None:
        if self._gpio is None:
            return None
        pins = self._usb(lambda gpio: gpio.read())
        return {ch: bool(pins >> bit & 1) for ch, bit in self.bit_map.items()}


def make_board(cfg, clock: Clock | None = None) -> RelayBoard:  # cfg: PipetteConfig
    if cfg.driver == "ft245r":
        return Ft245rBoard(cfg.ftdi_url, cfg.board_channels, cfg.ft245r_bits(), clock=clock, usb_bus=cfg.usb_bus)
    return LcusBoard(cfg.port, cfg.board_channels, status_query=cfg.status_query, frame_gap_s=cfg.frame_gap_s,
                     clock=clock, settle_s=cfg.status_settle_s)
