"""An LCUS-1/2/4/8 (CH340) relay board on a pty: 4-byte frames, the 0xFF status query.

Its channels drive the world's actuators through a role map (the same map as the pipette's config).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from .pty import PtyDevice


class LcusSim:
    def __init__(self, path: str | Path, channels: int = 8,
                 on_change: Callable[[dict[int, bool]], None] | None = None) -> None:
        self.n = channels
        self.state: dict[int, bool] = dict.fromkeys(range(1, channels + 1), False)
        self.on_change = on_change
        self.bad_frames = 0
        self.frames: list[bytes] = []  # every valid frame received, for tests
        self._buf = b""
        self.pty = PtyDevice(path, self._on_bytes, name="relay")

    def _on_bytes(self, data: bytes) -> None:
        self._buf += data
        while self._buf:
            if self._buf[0] == 0xFF:
                self._buf = self._buf[1:]
                text = "".join(f"CH{c}: {'ON ' if on else 'OFF'}\r\n" for c, on in self.state.items())
                self.pty.write(text.encode())
                continue
            if self._buf[0] != 0xA0:
                self._buf = self._buf[1:]  # resynchronise on the next frame start
                self.bad_frames += 1
                continue
            if len(self._buf) < 4:
                return
            frame, self._buf = self._buf[:4], self._buf[4:]
            _, ch, op, chk = frame
            if chk != (0xA0 + ch + op) & 0xFF or not 1 <= ch <= self.n or op not in (0, 1):
                self.bad_frames += 1
                continue
            self.frames.append(bytes(frame))
            self.state[ch] = bool(op)
            if self.on_change:
                self.on_change(dict(self.state))

    def close(self) -> None:
        self.pty.close()
