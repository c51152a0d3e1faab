"""A simulated device's end of a pseudo-terminal, at a stable path (a symlink, as klippy's -I)."""

from __future__ import annotations

import os
import select
import termios
import threading
import tty
from collections.abc import Callable
from pathlib import Path


class PtyDevice:
    """Opens a pty, links `path` to its slave side, and feeds every byte read to `on_bytes`."""

    def __init__(self, path: str | Path, on_bytes: Callable[[bytes], None], name: str = "pty") -> None:
        self.path = Path(path)
        self.name = name
        self._on_bytes = on_bytes
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        attrs = termios.tcgetattr(self.slave)
        attrs[3] &= ~termios.ECHO
        termios.tcsetattr(self.slave, termios.TCSANOW, attrs)
        self.slave_name = os.ttyname(self.slave)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(self.slave_name)
        tmp.replace(self.path)
        self._wlock = threading.Lock()
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._reader, name=f"pty-{name}", daemon=True)
        self._thread.start()

    def write(self, data: bytes) -> None:
        if self._closed.is_set():
            return
        with self._wlock:
            view = memoryview(data)
            while view:
                try:
                    n = os.write(self.master, view)
                except BlockingIOError:
                    select.select([], [self.master], [], 0.1)
                    continue
                except OSError:
                    return
                view = view[n:]

    def _reader(self) -> None:
        while not self._closed.is_set():
            r, _, _ = select.select([self.master], [], [], 0.1)
            if not r:
                continue
            try:
                data = os.read(self.master, 4096)
            except OSError:  # no client attached yet (EIO): wait for one
                self._closed.wait(0.05)
                continue
            if data:
                self._on_bytes(data)

    def close(self) -> None:
        self._closed.set()
        self._thread.join(timeout=2)
        try:
            if self.path.is_symlink() and os.readlink(self.path) == self.slave_name:
                self.path.unlink()
        except OSError:
            pass
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass
