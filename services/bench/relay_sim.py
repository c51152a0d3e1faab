"""An LCUS-1/2/4/8 (CH340) relay board: 4-byte frames, the 0xFF status query.

As the board does, it handles one frame at a time: a frame that arrives while it is still busy with the
previous one (`busy_s` of device time) is lost, so a driver that sends all-off frames back to back
leaves relays on. Its status answer lags its relays (`status_lag_s`): a query soon after a frame reports
the relays as they were before it (independent drivers query twice, or wait 100 ms, because the first
answer is often stale), so a driver that trusts one early answer can miss a relay still on.
Unplugged (a test fault), every relay drops, as the board's USB power goes.
Its channels drive the world's actuators through a role map (the same map as the pipette's config),
each change applied at the moment its frame arrived: the link is a loopback datagram socket whose
kernel receive stamps make the plunger's travel independent of when the simulator gets to read
(services/bench/datagram_device.py says why a pty cannot).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from .clock import Clock
from .datagram_device import DatagramDevice

log = logging.getLogger("rainbot.bench")

BUSY_S = 0.005  # the board's time to handle one frame
STATUS_LAG_S = 0.05  # how long its status answer shows the relays as they were before the last frame


class LcusSim:
    def __init__(self, channels: int = 8, on_change: Callable[[dict[int, bool], float], None] | None = None,
                 clock: Clock | None = None, busy_s: float = BUSY_S, port: int = 0,
                 status_lag_s: float = STATUS_LAG_S) -> None:
        self.n = channels
        self.clock = clock or Clock()
        self.busy_s = busy_s
        self.status_lag_s = status_lag_s
        self.state: dict[int, bool] = dict.fromkeys(range(1, channels + 1), False)
        self._switched: dict[int, tuple[float, bool]] = {}  # channel -> (device time of its last frame, before)
        self.on_change = on_change
        self.bad_frames = 0
        self.dropped = 0  # frames lost because they came while the board was busy
        self.stuck: set[int] = set()  # a test fault: relays welded on (they ignore OFF)
        self.frames: list[bytes] = []  # every frame the board acted on, for tests
        self._buf = b""
        self._busy_until = -1.0
        self._last_at = -1.0
        self.link = DatagramDevice(self._on_bytes, port, name="relay")
        self.port = self.link.port
        self.endpoint = self.link.endpoint  # what the driver opens: udp://127.0.0.1:<port>

    def _on_bytes(self, data: bytes, t_arrived: float) -> None:
        at = self.clock.at(t_arrived)
        self._buf += data
        while self._buf:
            if self._buf[0] == 0xFF:
                self._buf = self._buf[1:]
                text = "".join(f"CH{c}: {'ON ' if on else 'OFF'}\r\n" for c, on in self.reported(at).items())
                self.link.write(text.encode())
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
            if at < self._busy_until:
                self.dropped += 1
                log.warning("relay board: a frame for channel %d came %.1f ms (device) after the last, while the "
                            "board was still busy (%g ms): dropped, as the board drops it", ch,
                            (at - self._busy_until + self.busy_s) * 1000, self.busy_s * 1000)
                continue
            if at < self._last_at:
                log.warning("relay board: a frame stamped %.4f s, before the last one's %.4f s", at, self._last_at)
            self._last_at = at
            self._busy_until = at + self.busy_s
            self.frames.append(bytes(frame))
            self._switched[ch] = (at, self.state[ch])
            self.state[ch] = bool(op) or ch in self.stuck
            self._changed(at)

    def reported(self, at: float) -> dict[int, bool]:
        """What the status query answers at device time `at`: a relay a frame switched less than
        status_lag_s before still as it was."""
        out = dict(self.state)
        for ch, (t, before) in self._switched.items():
            if at - t < self.status_lag_s:
                out[ch] = before
        return out

    def _changed(self, at: float) -> None:
        if self.on_change:
            self.on_change(dict(self.state), at)

    def unplug(self) -> None:
        """The board vanishes (its link closes): every relay drops."""
        self.link.close()
        self.state = dict.fromkeys(self.state, False)
        self._changed(self.clock.now())

    def plug(self) -> None:
        self._buf = b""
        self.link = DatagramDevice(self._on_bytes, self.port, name="relay")

    def close(self) -> None:
        self.link.close()
