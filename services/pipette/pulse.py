"""Timed relay pulses, on a thread that does nothing else: a pulse's length is the volume it moves.

On hardware (x1) a pulse is as precise as the host allows: a monotonic deadline, a sleep to 2 ms before
it and a spin for the rest, at real-time priority (SCHED_FIFO) with the process's memory locked, and
the CPUs kept out of their idle states while a pulse runs (a PM QoS request on /dev/cpu_dma_latency, as
cyclictest makes: a core woken from a deep idle state, or a virtual one from its halt, can take
milliseconds to run the timer; seen here: sleeps 1-3 ms late on an idle KVM guest, 0.05 ms with the
request), each where the system permits it (root, or a unit's LimitRTPRIO, LimitMEMLOCK and access to
the device: deploy/systemd); the timer says at start what it got. 1 ms of a 0.6 s press is 0.17 % of
its volume.

On a simulated bench the bench's shared time stands still from just before the on-frame is written and
at the pulse's end until the off-frame is (shared/clock.py), so a late timer cannot lengthen a pulse
in the simulated world, however busy the machine: the world, which times the plunger by each frame's
arrival, and the pipette, which books the on-time it measured, agree with what was asked.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import queue
import resource
import struct
import threading
from collections.abc import Iterator
from dataclasses import dataclass

from ...shared.clock import Clock
from .relay import RelayBoard

log = logging.getLogger("rainbot.pipette")

# MCL_ONFAULT: pages are locked as they are first touched, so a thread's unused stack is not made resident.
_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4
CPU_LATENCY = "/dev/cpu_dma_latency"  # PM QoS: while a request is open, no CPU enters a slower idle state


@dataclass(frozen=True)
class Pulse:
    on_at: float  # device time the relay switched on (the middle of the on-frame's write)
    off_at: float  # ... and off
    completed: bool  # False: cut short by an e-stop

    @property
    def on_s(self) -> float:
        return self.off_at - self.on_at


@dataclass
class _Job:
    board: RelayBoard
    channel: int
    seconds: float
    abort: threading.Event
    done: threading.Event
    result: Pulse | None = None
    error: BaseException | None = None


def realtime(priority: int) -> list[str]:
    """Real-time priority for the calling thread and the process's memory locked, each where permitted;
    says what it got and, where it got nothing, what would permit it."""
    said = []
    if priority <= 0:
        said.append("normal priority (pipette.realtime_priority = 0)")
    else:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))  # 0: this thread
            said.append(f"real-time priority {priority} (SCHED_FIFO)")
        except (OSError, AttributeError) as exc:
            said.append(f"normal priority: real-time refused ({getattr(exc, 'strerror', exc)}; run as root or give "
                        "the unit LimitRTPRIO=) so a busy host can make pulses late")
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    if soft != resource.RLIM_INFINITY and os.geteuid() != 0:
        # Locking future allocations under a finite limit would make them fail later: do not start.
        said.append(f"memory not locked (RLIMIT_MEMLOCK {soft} bytes; the unit's LimitMEMLOCK=infinity permits it)")
    else:
        libc = ctypes.CDLL(None, use_errno=True)
        every = _MCL_CURRENT | _MCL_FUTURE
        if libc.mlockall(every | _MCL_ONFAULT) == 0 or libc.mlockall(every) == 0:  # ONFAULT: Linux >= 4.4
            said.append("memory locked")
        else:
            said.append(f"memory not locked ({os.strerror(ctypes.get_errno())})")
    try:
        with cpus_awake(CPU_LATENCY):
            said.append(f"CPUs kept awake during pulses ({CPU_LATENCY})")
    except OSError as exc:
        said.append(f"CPU idle states not held off ({CPU_LATENCY}: {exc.strerror}): an idle host may wake the timer "
                    "late")
    return said


@contextlib.contextmanager
def cpus_awake(path: str | None) -> Iterator[None]:
    """A PM QoS request of 0 us wake-up latency for as long as it is held (None: nothing held)."""
    if path is None:
        yield
        return
    fd = os.open(path, os.O_WRONLY)
    try:
        os.write(fd, struct.pack("i", 0))
        yield
    finally:
        os.close(fd)  # closing the file withdraws the request


class PulseTimer:
    """Pulses one relay channel at a time, each on this timer's own thread."""

    def __init__(self, clock: Clock, priority: int = 50) -> None:
        self.clock = clock
        self._jobs: queue.Queue[_Job | None] = queue.Queue()
        self._started = threading.Event()
        self.said: list[str] = []
        self._awake: str | None = None  # the PM QoS device, where it may be opened
        self._thread = threading.Thread(target=self._loop, args=(priority,), name="pipette-pulse", daemon=True)
        self._thread.start()
        self._started.wait(5)
        log.info("pipette: pulses timed with %s", ", ".join(self.said))

    def pulse(self, board: RelayBoard, channel: int, seconds: float, abort: threading.Event) -> Pulse:
        """Switch `channel` on for `seconds` of device time (or until `abort`); the measured pulse. Raises
        what the board raised (the channel commanded off where the link still takes it)."""
        job = _Job(board, channel, seconds, abort, threading.Event())
        self._jobs.put(job)
        job.done.wait()
        if job.error is not None:
            raise job.error
        assert job.result is not None
        return job.result

    def close(self) -> None:
        self._jobs.put(None)
        self._thread.join(timeout=5)

    def _loop(self, priority: int) -> None:
        self.said = realtime(priority)
        self._awake = CPU_LATENCY if any(CPU_LATENCY in line and "kept awake" in line for line in self.said) else None
        self._started.set()
        while (job := self._jobs.get()) is not None:
            try:
                job.result = self._pulse(job)
            except BaseException as exc:  # the caller raises it; this thread serves the next pulse
                job.error = exc
            job.done.set()

    def _pulse(self, job: _Job) -> Pulse:
        clock, board = self.clock, job.board
        board.pulsing = True  # the idle link check leaves the board alone until the pulse is over
        try:
            with cpus_awake(self._awake):
                on_at = board.set(job.channel, True, freeze=True)  # time stands still from just before the frame
                end = on_at + job.seconds
                clock.hold_at(end)  # ... runs to the pulse's end, and stands there until the off-frame is out
                completed = clock.precise_until(end, job.abort)
                if not completed:
                    clock.release()  # an e-stop's all-off waits out frame gaps: time must run for it
                # An e-stop's all-off (its own thread) may have switched this channel off before this off-frame:
                # the relay, and the plunger, stopped then, and the pulse is measured to that moment.
                cut = board.first_off(job.channel, on_at) if not completed else None
                off_at = board.set(job.channel, False)
                if cut is not None and cut < off_at:
                    off_at = cut
        finally:
            clock.release()
            board.pulsing = False
        return Pulse(on_at, off_at, completed)
