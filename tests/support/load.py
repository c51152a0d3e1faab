"""Both cores busy: CPU-bound processes at normal priority beside a job, killed by PID afterwards."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from collections.abc import Iterator


@contextlib.contextmanager
def busy_cores(n: int | None = None) -> Iterator[list[int]]:
    """`n` processes (default: one per core) that spin until they are killed; yields their PIDs."""
    n = n if n is not None else os.cpu_count() or 2
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"], stdin=subprocess.DEVNULL)
             for _ in range(n)]
    try:
        yield [p.pid for p in procs]
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait(timeout=5)
