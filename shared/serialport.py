"""Opening a device's serial port, waiting a bounded time for it to appear (a pty or a USB hotplug).

A port is a tty path, a pyserial URL (socket://host:port for a device behind ser2net), or
udp://host:port: a device that takes each write as one datagram (the simulated bench's relay board,
whose physics needs each frame's own arrival time). Every kind gives the serial API the drivers use.
"""

from __future__ import annotations

import select
import socket
import time
from pathlib import Path

import serial

from .errors import DeviceError


def open_serial(port: str, baudrate: int, what: str, timeout: float = 0.1, open_timeout: float = 10.0,
                **kw: object) -> serial.Serial:
    if port.startswith("udp://"):
        return UdpSerial(port, timeout)  # type: ignore[return-value]
    if "://" in port:
        return _open_url(port, baudrate, what, timeout, open_timeout, **kw)
    deadline = time.monotonic() + open_timeout
    while not Path(port).exists():
        if time.monotonic() > deadline:
            raise DeviceError(f"{what} port {port} does not exist")
        time.sleep(0.05)
    try:
        return serial.Serial(port, baudrate, timeout=timeout, **kw)
    except serial.SerialException as exc:
        raise DeviceError(f"cannot open {what} {port}: {exc}") from exc


def _open_url(url: str, baudrate: int, what: str, timeout: float, open_timeout: float, **kw: object) -> serial.Serial:
    deadline = time.monotonic() + open_timeout
    while True:
        try:
            ser = serial.serial_for_url(url, baudrate=baudrate, timeout=timeout, **kw)
            break
        except (serial.SerialException, ValueError) as exc:
            if time.monotonic() > deadline:
                raise DeviceError(f"cannot open {what} {url}: {exc}") from exc
            time.sleep(0.05)
    sock = getattr(ser, "_socket", None)  # pyserial's socket:// leaves Nagle on: small frames must go at once
    if sock is not None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return ser


class UdpSerial:
    """The part of pyserial's API the drivers use, over a connected UDP socket (one write, one datagram)."""

    def __init__(self, url: str, timeout: float | None) -> None:
        host, _, port = url[len("udp://"):].rpartition(":")
        if not host or not port.isdigit():
            raise DeviceError(f"udp port {url!r}: expected udp://host:port")
        self.port = url
        self.timeout = timeout
        self._buf = b""
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.connect((host, int(port)))

    def _pull(self, wait: float | None) -> None:
        try:
            r, _, _ = select.select([self._sock], [], [], wait)
            while r:
                self._buf += self._sock.recv(65536)
                r, _, _ = select.select([self._sock], [], [], 0)
        except ConnectionRefusedError as exc:  # nothing listens there (the board is unplugged)
            raise serial.SerialException(f"{self.port}: no device answers ({exc})") from exc
        except OSError as exc:
            raise serial.SerialException(f"{self.port}: {exc}") from exc

    @property
    def in_waiting(self) -> int:
        self._pull(0)
        return len(self._buf)

    def read(self, size: int = 1) -> bytes:
        if len(self._buf) < size:
            self._pull(self.timeout)
        out, self._buf = self._buf[:size], self._buf[size:]
        return out

    def write(self, data: bytes) -> int:
        try:
            return self._sock.send(data)
        except OSError as exc:
            raise serial.SerialException(f"{self.port}: {exc}") from exc

    def flush(self) -> None:
        pass

    def reset_input_buffer(self) -> None:
        self._pull(0)
        self._buf = b""

    def close(self) -> None:
        self._sock.close()
