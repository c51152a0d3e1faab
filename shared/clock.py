"""Device time, the one clock every service and procedure reads (as klippy reads reactor.monotonic()).

On hardware one device second is one wall second (`[clock] scale = 1`, the default). A simulated
bench runs `scale` times faster, and all its processes share one time (`[clock] shared`, a small
memory-mapped file): no other module converts between device and wall time, they ask this clock for
the time, to wait, and for a wall timeout.

A timed relay pulse is the one thing whose result depends on when a process gets the CPU: at x40 a
millisecond of wall time the pulse's timer loses is 40 ms of plunger travel. So the timer of a pulse
may hold the shared time (`freeze` around the edge it writes, `hold_at` the pulse's end): simulated
time then stands still while the timer is late (descheduled, waiting for the GIL), every process
sees it stand still, and the world's physics comes out the same on a busy machine as on an idle one.
On a free-running clock (hardware) holding does nothing and the pulse is as precise as the host.
"""

from __future__ import annotations

import contextlib
import fcntl
import math
import mmap
import os
import struct
import threading
import time
from pathlib import Path
from typing import Any

# How long the shared time may stand still for a late pulse timer (wall seconds): a timer that dies or
# hangs holding it stops the simulated bench for at most this long, and its pulse then comes out long.
MAX_HOLD_WALL_S = 0.5


class Clock:
    """Device seconds, free-running at `scale` times wall time."""

    def __init__(self, scale: float = 1.0) -> None:
        if not scale > 0:
            raise ValueError("time scale must be > 0")
        self.scale = scale
        self._t0 = time.perf_counter()

    @classmethod
    def of(cls, config: Any) -> Clock:
        """The clock a bench config's [clock] implies: shared between a simulated bench's processes, or not."""
        c = config.clock
        if c.shared:
            return SharedClock(config.path(c.shared), c.scale)
        return cls(c.scale)

    def now(self) -> float:
        """Device seconds (monotonic)."""
        return self.at(time.perf_counter())

    def _latest(self) -> tuple[float, float, float, float, float]:
        return self._read(lambda: self._seg(self._u64(_COUNT) - 1))

    def at(self, perf_counter_time: float) -> float:
        """The device time of a moment given as time.perf_counter() (e.g. when a byte arrived)."""
        return (perf_counter_time - self._t0) * self.scale

    def wall(self, seconds: float) -> float:
        """Wall seconds for `seconds` of device time (serial and bus timeouts are wall time)."""
        return seconds / self.scale

    def wait_until(self, t: float, abort: threading.Event | None = None) -> bool:
        """Sleep until device time `t`; False if `abort` was set first."""
        while True:
            left = (t - self.now()) / self.scale
            if left <= 0:
                return True
            if abort is not None:
                if abort.wait(min(left, 0.05)):
                    return False
            else:
                time.sleep(min(left, 0.05))

    def sleep(self, seconds: float, abort: threading.Event | None = None) -> bool:
        return self.wait_until(self.now() + seconds, abort)

    def precise_until(self, t: float, abort: threading.Event | None = None, spin_s: float = 0.002) -> bool:
        """As wait_until, but sleeps most of the way and spins the last `spin_s` of wall time (timed relays)."""
        waiter = abort or threading.Event()
        while True:
            left = (t - self.now()) / self.scale
            if left <= 0:
                return True
            if abort is not None and abort.is_set():
                return False
            if left > spin_s + 0.001:
                waiter.wait(left - spin_s)

    # -- timing a pulse: nothing to do on a free-running clock
    def freeze(self) -> float:
        """Stop time where it is (until `hold_at` or `release`); returns that time."""
        return self.now()

    def hold_at(self, t: float) -> None:
        """Let time run to `t` and stand there until `release`."""

    def release(self) -> None:
        """Let time run freely again."""

    @contextlib.contextmanager
    def held(self) -> Any:
        """`freeze` now, `release` on the way out whatever happens."""
        try:
            yield self.freeze()
        finally:
            self.release()


# The shared time's file: a header, then a ring of segments. A segment maps wall time from W on:
# device = S + (wall - W) * r, capped at H (inf: no cap) until wall time E, after which it runs on
# from H. One writer at a time holds the file's lock and marks the write under way (the sequence odd)
# before it takes W, and ends it (even) once the segment and the count are in; a reader that finds a
# write under way waits on that lock, so nobody maps a moment by a segment a writer is replacing (a
# writer descheduled mid-write would otherwise leave readers on the old segment, then jump). Every
# write is one copy of packed bytes: struct.pack_into zero-fills its target before it writes, and a
# reader in another process once saw a count of 0 (a relay frame then mapped 527 s into the past).
_MAGIC = b"rbclock2"
_HEAD = struct.Struct("<8sQQ")  # magic, segments written, sequence (odd: a write under way)
_U64 = struct.Struct("<Q")
_COUNT, _SEQ = slice(8, 16), slice(16, 24)
_SEG = struct.Struct("<5d")  # W, S, r, H, E
_RING = 256  # segments kept: three a pulse, so the last ~85 pulses (at a demo's rate, 18 s of wall time)
_SIZE = _HEAD.size + _RING * _SEG.size


def _device(seg: tuple[float, float, float, float, float], t: float) -> float:
    w, s, r, h, e = seg
    u = s + (t - w) * r
    if math.isinf(h) or u <= h:
        return u
    reached = w + (h - s) / r  # when the cap was reached
    if t <= e:
        return h
    return h + (t - max(e, reached)) * r


class SharedClock(Clock):
    """One simulated time for every process of a bench, which a pulse's timer may hold (see the module)."""

    def __init__(self, path: str | Path, scale: float) -> None:
        super().__init__(scale)
        self.path = Path(path)
        self._lock = threading.Lock()
        self._holder: int | None = None  # the thread that froze or holds the time, in this process
        self._fd = self._open()  # the writer's lock and the mapping
        self._wait_fd = os.open(self.path, os.O_RDONLY)  # a reader waits on the writer's lock through its own
        self._mm = mmap.mmap(self._fd, _SIZE)
        if self._latest()[2] != scale:
            # A bench restarted at another speed: every process follows the file.
            self._append(lambda t, now: (t, now, scale, math.inf, math.inf))

    def _open(self) -> int:
        """The file, made whole (first segment: device time 0 now) before anyone can see it."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            try:
                fd = os.open(self.path, os.O_RDWR)
            except FileNotFoundError:
                tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.{threading.get_ident()}")
                with open(tmp, "wb") as fh:
                    seg = _SEG.pack(time.perf_counter(), 0.0, self.scale, math.inf, math.inf)
                    fh.write(_HEAD.pack(_MAGIC, 1, 0) + seg + bytes(_SIZE - _HEAD.size - _SEG.size))
                try:
                    os.link(tmp, self.path)  # atomic: whoever links first made the one file
                except FileExistsError:
                    pass
                finally:
                    tmp.unlink()
                continue
            head = os.pread(fd, _HEAD.size, 0)
            if os.fstat(fd).st_size == _SIZE and head[:8] == _MAGIC:
                count = _HEAD.unpack(head)[1]
                w = _SEG.unpack(os.pread(fd, _SEG.size, _HEAD.size + (count - 1) % _RING * _SEG.size))[0]
                if w <= time.perf_counter():
                    return fd
            # Not ours, or left from before a reboot (its wall times are in the future): start afresh.
            os.close(fd)
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()

    def _u64(self, where: slice) -> int:
        return _U64.unpack(self._mm[where])[0]

    def _seg(self, k: int) -> tuple[float, float, float, float, float]:
        at = _HEAD.size + k % _RING * _SEG.size
        return _SEG.unpack(self._mm[at:at + _SEG.size])

    def _read(self, read: Any) -> Any:
        """`read()` of the segments as no write is under way (waiting for one that is)."""
        while True:
            seq = self._u64(_SEQ)
            if seq % 2 == 0:
                value = read()
                if self._u64(_SEQ) == seq:
                    return value
                continue
            fcntl.flock(self._wait_fd, fcntl.LOCK_SH)  # the writer's lock: free once it has published
            fcntl.flock(self._wait_fd, fcntl.LOCK_UN)
            if self._u64(_SEQ) == seq:  # still odd, the lock free: its writer died mid-write
                return read()  # the count still excludes what it did not finish

    def at(self, perf_counter_time: float) -> float:
        def read() -> float:
            n = self._u64(_COUNT)
            k = n - 1
            while k > max(0, n - _RING + 1) and self._seg(k)[0] > perf_counter_time:
                k -= 1  # a moment before the latest change: the segment that held then
            return _device(self._seg(k), perf_counter_time)

        return self._read(read)

    def _append(self, make: Any) -> float:
        """A new segment from now, made from (wall now, device now); returns device now."""
        with self._lock:
            fcntl.flock(self._fd, fcntl.LOCK_EX)
            try:
                seq = self._u64(_SEQ) | 1  # odd even if a writer died mid-write
                self._mm[_SEQ] = _U64.pack(seq)
                n = self._u64(_COUNT)
                t = time.perf_counter()
                now = _device(self._seg(n - 1), t)
                at = _HEAD.size + n % _RING * _SEG.size
                self._mm[at:at + _SEG.size] = _SEG.pack(*make(t, now))
                self._mm[_COUNT] = _U64.pack(n + 1)
                self._mm[_SEQ] = _U64.pack(seq + 1)
                return now
            finally:
                fcntl.flock(self._fd, fcntl.LOCK_UN)

    def freeze(self) -> float:
        self._holder = threading.get_ident()
        return self._append(lambda t, now: (t, now, self.scale, now, t + MAX_HOLD_WALL_S))

    def hold_at(self, t_dev: float) -> None:
        self._holder = threading.get_ident()

        def seg(t: float, now: float) -> tuple[float, ...]:
            cap = max(t_dev, now)
            return (t, now, self.scale, cap, t + (cap - now) / self.scale + MAX_HOLD_WALL_S)

        self._append(seg)

    def release(self) -> None:
        if self._holder is None:
            return
        self._holder = None
        self._append(lambda t, now: (t, now, self.scale, math.inf, math.inf))

    def wait_until(self, t: float, abort: threading.Event | None = None) -> bool:
        if self._holder == threading.get_ident():
            cap = self._latest()[3]
            if t > cap:  # would wait out MAX_HOLD_WALL_S for time this very thread stopped
                raise RuntimeError(f"waiting for device time {t:.3f} beyond the hold at {cap:.3f} this thread set")
        return super().wait_until(t, abort)
