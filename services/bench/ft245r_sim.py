"""The SainSmart 8-channel relay board as its FTDI FT245R shows itself on USB, served on a loopback link.

The pipette's FT245R driver runs the real pyftdi and pyusb; only pyusb's lowest layer, the backend that
would hand transfers to libusb, is replaced (services/pipette/usb_link.py) by one that sends each
transfer here as a datagram. This is the chip's end: its descriptors (0403:6001, bcdDevice 0x0600,
"FT245R USB FIFO", one interface, bulk endpoints 0x81 and 0x02 of 64 bytes), FTDI's vendor requests
(reset and purges, latency timer, baud rate, SET_BITMODE, READ_PINS, POLL_MODEM_STATUS) and the bulk
pipes (each IN packet led by the two modem-status bytes). In asynchronous bit-bang mode a written byte
drives the output pins (the direction mask from SET_BITMODE); in any other mode (reset, as pyftdi's
close() leaves it, and at power-up) D0..D7 are the FIFO's data lines, undriven: held up only by the
chip's weak internal pull-ups, so what the board's relays then do is not known (pyftdi issue #132 saw
them toggle). The simulated relays drop while their pins are undriven, and `undriven` says so: a test
asserts the driver never leaves them so. Facts and sources: docs/devices.md.

Unplugged (a test fault) every transfer fails with ENODEV and the relays drop; plugged in again the
chip comes back at a new bus address, reset. Each bulk write drives the relays at the kernel's receive
time of its datagram (datagram_device.py), so the world books a pulse by when the host wrote it.
"""

from __future__ import annotations

import errno
import logging
from collections.abc import Callable

import msgpack

from .clock import Clock
from .datagram_device import DatagramDevice

log = logging.getLogger("rainbot.bench")

VENDOR, PRODUCT, BCD_DEVICE = 0x0403, 0x6001, 0x0600
STRINGS = {1: "FTDI", 2: "FT245R USB FIFO", 3: "A10K7RB8"}
DEVICE = {"bLength": 18, "bDescriptorType": 1, "bcdUSB": 0x0200, "bDeviceClass": 0, "bDeviceSubClass": 0,
          "bDeviceProtocol": 0, "bMaxPacketSize0": 8, "idVendor": VENDOR, "idProduct": PRODUCT,
          "bcdDevice": BCD_DEVICE, "iManufacturer": 1, "iProduct": 2, "iSerialNumber": 3, "bNumConfigurations": 1}
CONFIG = {"bLength": 9, "bDescriptorType": 2, "wTotalLength": 32, "bNumInterfaces": 1, "bConfigurationValue": 1,
          "iConfiguration": 0, "bmAttributes": 0xA0, "bMaxPower": 45}
INTERFACE = {"bLength": 9, "bDescriptorType": 4, "bInterfaceNumber": 0, "bAlternateSetting": 0, "bNumEndpoints": 2,
             "bInterfaceClass": 0xFF, "bInterfaceSubClass": 0xFF, "bInterfaceProtocol": 0xFF, "iInterface": 2}
ENDPOINTS = [{"bLength": 7, "bDescriptorType": 5, "bEndpointAddress": a, "bmAttributes": 2, "wMaxPacketSize": 64,
              "bInterval": 0, "bRefresh": 0, "bSynchAddress": 0} for a in (0x81, 0x02)]
# FTDI vendor requests (the SIO_* of libftdi and pyftdi)
RESET, MODEM_CTRL, FLOW_CTRL, BAUDRATE, DATA, POLL_MODEM_STATUS = 0, 1, 2, 3, 4, 5
EVENT_CHAR, ERROR_CHAR, SET_LATENCY, GET_LATENCY, SET_BITMODE, READ_PINS, READ_EEPROM = 6, 7, 9, 10, 11, 12, 0x90
BITBANG = 0x01  # asynchronous bit-bang; 0x00 is the FIFO (reset) mode
MODEM_STATUS = bytes([0x01, 0x60])  # CTS... and the transmitter empty (THRE, TEMT)


class UsbGone(Exception):
    """The device is not on the bus (ENODEV, as libusb says it)."""


class Ft245rChip:
    """The chip's state as its requests set it."""

    def __init__(self) -> None:
        self.mode = 0
        self.direction = 0
        self.latch = 0
        self.latency = 16
        self.baudrate = 9600

    @property
    def driven(self) -> int:
        """The pins the chip drives: the outputs, in bit-bang mode only."""
        return self.direction if self.mode == BITBANG else 0

    def pins(self) -> int:
        """Every pin's level: driven outputs as latched, the rest held high by the internal pull-ups."""
        return (self.latch & self.driven) | (0xFF & ~self.driven)

    def control(self, request_type: int, request: int, value: int, index: int, data: bytes | int) -> bytes | int:
        if request_type == 0x80 and request == 6:  # GET_DESCRIPTOR (strings: the only ones asked this way)
            kind, k = value >> 8, value & 0xFF
            if kind != 3:
                raise ValueError(f"descriptor type {kind} not asked by control transfer")
            if k == 0:
                return bytes([4, 3, 0x09, 0x04])  # LANGID en-US
            text = STRINGS[k].encode("utf-16-le")
            return (bytes([2 + len(text), 3]) + text)[: int(data)]
        if request_type == 0x40:
            if request == SET_BITMODE:
                self.direction, self.mode = value & 0xFF, value >> 8
            elif request == SET_LATENCY:
                self.latency = value & 0xFF
            elif request == BAUDRATE:
                self.baudrate = value
            elif request not in (RESET, MODEM_CTRL, FLOW_CTRL, DATA, EVENT_CHAR, ERROR_CHAR):
                raise ValueError(f"vendor request {request:#x} is not the FT245R's")
            return len(data) if isinstance(data, bytes) else 0
        if request_type == 0xC0:
            if request == READ_PINS:
                return bytes([self.pins()])
            if request == POLL_MODEM_STATUS:
                return MODEM_STATUS
            if request == GET_LATENCY:
                return bytes([self.latency])
            if request == READ_EEPROM:
                return b"\xff\xff"  # blank
        raise ValueError(f"control request {request_type:#x}/{request:#x} is not the FT245R's")


class Ft245rSim:
    """The relay board: relay n on bit map[n] of the chip's driven pins (active high), on a loopback link."""

    def __init__(self, channels: int = 8, on_change: Callable[[dict[int, bool], float], None] | None = None,
                 clock: Clock | None = None, bit_map: dict[int, int] | None = None, port: int = 0) -> None:
        self.n = channels
        self.clock = clock or Clock()
        self.bit_map = bit_map or {ch: ch - 1 for ch in range(1, channels + 1)}
        self.on_change = on_change
        self.chip = Ft245rChip()
        self.address = 5
        self.plugged = True
        self.state = self._relays()
        self.writes: list[int] = []  # every byte the pins were set to, for tests
        self.dropped = 0  # (the LCUS board's busy-time loss: an FT245R has none)
        self.link = DatagramDevice(self._on_datagram, port, name="ft245r")
        self.port = self.link.port
        self.endpoint = self.link.endpoint  # pipette.usb_bus: udp://127.0.0.1:<port>

    @property
    def undriven(self) -> list[int]:
        """The relays whose pins nothing drives (the chip reset, or not yet configured)."""
        return sorted(ch for ch, bit in self.bit_map.items() if not self.chip.driven >> bit & 1)

    def _relays(self) -> dict[int, bool]:
        pins = self.chip.pins() & self.chip.driven if self.plugged else 0
        return {ch: bool(pins >> bit & 1) for ch, bit in self.bit_map.items()}

    def _changed(self, at: float) -> None:
        new = self._relays()
        if new != self.state:
            self.state = new
            if self.on_change:
                self.on_change(dict(new), at)

    def _on_datagram(self, data: bytes, t_arrived: float) -> None:
        try:
            seq, op, *args = msgpack.unpackb(data)
        except (ValueError, msgpack.UnpackException, TypeError):
            log.warning("ft245r: a datagram that is no transfer: %r", data[:32])
            return
        try:
            result = self._transfer(op, args, self.clock.at(t_arrived))
            reply = [seq, True, result]
        except UsbGone:
            reply = [seq, False, errno.ENODEV, "No such device (it may have been disconnected)"]
        except (ValueError, KeyError, TypeError) as exc:
            reply = [seq, False, errno.EPIPE, f"Pipe error ({exc})"]  # a stalled request, as a chip stalls it
        self.link.write(msgpack.packb(reply))

    def _transfer(self, op: str, args: list, at: float) -> object:
        if op == "enumerate":
            return [{"address": self.address, "bus": 1, "port_number": 2, "speed": 2, **DEVICE,
                     "config": CONFIG, "interface": INTERFACE, "endpoints": ENDPOINTS}] if self.plugged else []
        address, *rest = args
        if not self.plugged or address != self.address:
            raise UsbGone
        if op == "ctrl":
            return self.chip.control(*rest)
        if op == "bulk_write":
            ep, payload = rest
            if ep != 0x02 or not payload:
                raise ValueError(f"bulk OUT endpoint {ep:#x}")
            for byte in payload:  # async bit-bang clocks each byte out in turn: the last one stays
                self.chip.latch = byte
                self.writes.append(byte)
            self._changed(at)
            return len(payload)
        if op == "bulk_read":
            ep, size = rest
            if ep != 0x81:
                raise ValueError(f"bulk IN endpoint {ep:#x}")
            return MODEM_STATUS[:size]  # no samples kept: the driver reads its pins with READ_PINS
        if op == "open" or op == "reset":
            return None
        raise ValueError(f"transfer {op!r}")

    def unplug(self) -> None:
        """The board vanishes from the bus: every transfer fails, every relay drops with its USB power."""
        self.plugged = False
        self._changed(self.clock.now())

    def plug(self) -> None:
        """Plugged in again: a new address, the chip reset (FIFO mode, pins undriven) until the host configures it."""
        self.chip = Ft245rChip()
        self.address += 1
        self.plugged = True
        self._changed(self.clock.now())

    def close(self) -> None:
        self.link.close()
