"""The shared simulated time (shared/clock.py): held by a pulse's timer, the same in every process, and never
read torn while another process writes it."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time

import pytest
from rainbot.shared import clock as C


def test_time_stands_still_from_the_freeze_runs_to_the_hold_and_resumes_at_the_release(tmp_path):
    c = C.SharedClock(tmp_path / "clock", 40.0)
    other = C.SharedClock(tmp_path / "clock", 40.0)  # another process's view: the same file
    t0 = c.now()
    time.sleep(0.05)
    assert other.now() - t0 == pytest.approx(2.0, abs=0.4)
    frozen = c.freeze()
    stamp = time.perf_counter()
    time.sleep(0.05)
    assert other.now() == frozen and other.at(stamp) == frozen  # stands still, for everyone
    c.hold_at(frozen + 1.0)
    time.sleep(0.1)  # 4 s of device time would have passed: it stops at the hold
    assert other.now() == frozen + 1.0
    released = time.perf_counter()
    c.release()
    time.sleep(0.02)
    assert other.now() == pytest.approx(frozen + 1.0 + (time.perf_counter() - released) * 40, abs=0.2)
    assert other.at(released - 0.001) == frozen + 1.0  # a moment before the release maps as it was then
    with pytest.raises(RuntimeError, match="beyond the hold"):
        c.hold_at(c.now() + 0.5)
        c.wait_until(c.now() + 5.0)  # this thread holds the time: waiting past the hold would stall it
    c.release()


def test_a_hold_left_standing_expires_after_max_hold_and_time_runs_on_from_it(tmp_path, monkeypatch):
    monkeypatch.setattr(C, "MAX_HOLD_WALL_S", 0.1)
    c = C.SharedClock(tmp_path / "clock", 40.0)
    frozen = c.freeze()
    time.sleep(0.3)  # the holder died: after 0.1 s wall time runs on from where it stood
    assert c.now() == pytest.approx(frozen + 0.2 * 40, abs=1.5)


WRITER = textwrap.dedent("""
    import sys, time
    from rainbot.shared.clock import SharedClock
    c = SharedClock(sys.argv[1], 40.0)
    end = time.monotonic() + float(sys.argv[2])
    while time.monotonic() < end:  # a pulse a millisecond: 200 times a demo's rate, inside the ring's reach
        f = c.freeze()
        c.hold_at(f + 0.001)
        c.release()
        time.sleep(0.001)
""")


@pytest.mark.slow  # two processes racing for seconds: the full suite's, not the editing tier's
def test_a_reader_never_sees_the_segment_count_fall_while_another_process_writes(tmp_path):
    """struct.pack_into zero-fills before it writes: a count written with it was read as 0 by another process
    (a relay frame then mapped 527 s into the past). Every write is one copy of packed bytes now."""
    path = tmp_path / "clock"
    c = C.SharedClock(path, 40.0)
    w = subprocess.Popen([sys.executable, "-c", WRITER, str(path), "2.0"])
    try:
        lowest_step, reads, last = 0, 0, c._u64(C._COUNT)
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            n = c._u64(C._COUNT)  # the raw field, as every reader reads it
            lowest_step = min(lowest_step, n - last)
            last, reads = max(last, n), reads + 1
            t = time.perf_counter() - 0.002
            # A reader waits out a write under way, so a moment maps the same whenever it is asked: 1 ms of
            # wall time is 40 ms of device time, or none while held (the torn count once mapped 527 s off).
            step = c.at(t + 0.001) - c.at(t)
            assert -1e-9 <= step <= 0.04 + 1e-6, step
    finally:
        w.wait(timeout=10)
    assert w.returncode == 0 and reads > 10_000 and last > 100
    assert lowest_step == 0, lowest_step
