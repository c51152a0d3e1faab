"""A USB bus on a loopback datagram link: pyusb's lowest layer for the simulated bench's FT245R board.

pyftdi finds and drives an FTDI chip through pyusb, and pyusb hands each transfer to a backend (libusb
on a real machine). `[pipette] usb_bus = "udp://127.0.0.1:<port>"` puts this backend in libusb's place:
every control and bulk transfer goes, as it is, to the simulated chip (services/bench/ft245r_sim.py),
and its answer or its USB error comes back. Everything above (pyusb's device objects, pyftdi's
protocol, our driver) is the code that drives the real board.
"""

from __future__ import annotations

import array
import itertools
import socket
import threading
from types import SimpleNamespace
from typing import Any

import msgpack
import usb.backend
import usb.core

_TIMEOUT_S = 1.0  # a loopback answer takes microseconds: silence this long is a bus gone
_backend: _DatagramBus | None = None


class _DatagramBus(usb.backend.IBackend):
    def __init__(self, endpoint: str) -> None:
        self.addr = _address(endpoint)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.settimeout(_TIMEOUT_S)
        self.lock = threading.Lock()
        self.seq = itertools.count(1)

    def _ask(self, op: str, *args: Any) -> Any:
        with self.lock:
            seq = next(self.seq)
            try:
                self.sock.sendto(msgpack.packb([seq, op, *args]), self.addr)
                while True:
                    got = msgpack.unpackb(self.sock.recv(65536))
                    if got[0] == seq:  # an answer to an earlier, timed-out request is stale
                        break
            except OSError as exc:
                raise usb.core.USBError(f"No such device (the bus at {self.addr} is silent: {exc})",
                                        error_code=-4, errno=19) from exc
        if not got[1]:
            raise usb.core.USBError(got[3], error_code=-4 if got[2] == 19 else -9, errno=got[2])
        return got[2]

    # descriptors: the chip's, as enumeration returned them
    def enumerate_devices(self):
        for d in self._ask("enumerate"):
            d.setdefault("port_numbers", (d["port_number"],))
            yield SimpleNamespace(**{k: v for k, v in d.items()})

    def get_device_descriptor(self, dev):
        return dev

    def get_configuration_descriptor(self, dev, config):
        return SimpleNamespace(**dev.config, extra_descriptors=[])

    def get_interface_descriptor(self, dev, intf, alt, config):
        return SimpleNamespace(**dev.interface, extra_descriptors=[])

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        return SimpleNamespace(**dev.endpoints[ep], extra_descriptors=[])

    # a handle is the device's address on the bus: a replugged chip has a new one
    def open_device(self, dev):
        self._ask("open", dev.address)
        return dev.address

    def close_device(self, dev_handle) -> None:
        pass

    def set_configuration(self, dev_handle, config_value) -> None:
        pass

    def get_configuration(self, dev_handle) -> int:
        return 1

    def set_interface_altsetting(self, dev_handle, intf, altsetting) -> None:
        pass

    def claim_interface(self, dev_handle, intf) -> None:
        pass

    def release_interface(self, dev_handle, intf) -> None:
        pass

    def is_kernel_driver_active(self, dev_handle, intf) -> bool:
        return False

    def detach_kernel_driver(self, dev_handle, intf) -> None:
        pass

    def attach_kernel_driver(self, dev_handle, intf) -> None:
        pass

    def reset_device(self, dev_handle) -> None:
        self._ask("reset", dev_handle)

    def clear_halt(self, dev_handle, ep) -> None:
        pass

    # transfers
    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        if bmRequestType & 0x80:  # IN: `data` is the buffer to fill
            got = self._ask("ctrl", dev_handle, bmRequestType, bRequest, wValue, wIndex, len(data))
            data[:len(got)] = array.array("B", got)
            return len(got)
        return self._ask("ctrl", dev_handle, bmRequestType, bRequest, wValue, wIndex, bytes(data))

    def bulk_write(self, dev_handle, ep, intf, data, timeout):
        return self._ask("bulk_write", dev_handle, ep, bytes(data))

    def bulk_read(self, dev_handle, ep, intf, buff, timeout):
        got = self._ask("bulk_read", dev_handle, ep, len(buff))
        buff[:len(got)] = array.array("B", got)
        return len(got)


def _address(endpoint: str) -> tuple[str, int]:
    host, _, port = endpoint.removeprefix("udp://").rpartition(":")
    return host, int(port)


def get_backend() -> usb.backend.IBackend | None:
    """pyftdi's hook (its UsbTools.BACKENDS names modules with this function)."""
    return _backend


def use(endpoint: str) -> None:
    """Make pyftdi find its devices on the bus at `endpoint` (udp://host:port), in this process."""
    global _backend
    from pyftdi.usbtools import UsbTools

    if _backend is None or _backend.addr != _address(endpoint):
        _backend = _DatagramBus(endpoint)
    UsbTools.BACKENDS = (__name__,)
