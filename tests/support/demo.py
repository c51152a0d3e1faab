"""The demo run as the README's first command runs it, and what a test reads from its files."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import msgpack

# Two runs of one campaign differ by their simulated sensors' noise alone (every pulse is exact on the
# simulated bench, whatever the load: shared/clock.py): seen between idle runs and busy ones, at most
# 0.003 in a value. A press 5 % off moves the best formulation's value by about 0.006.
VALUE_ABS = 0.005


def run_demo(out: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rainbot", "demo", *args, "--out", str(out)],
                          capture_output=True, text=True, timeout=900)


def trials(out: Path) -> list[dict[str, str]]:
    return list(csv.DictReader((out / "trajectory.csv").open()))


def pulse_errors_ms(out: Path) -> list[float]:
    """Every relay pulse's measured error, from the twin's bus log (the pipette's actuation events)."""
    from rainbot.services.twin.buslog import LogReader

    errors = []
    for rec in LogReader(out / "twin" / "buslog"):
        if rec.key.endswith("/pipette/event"):
            ev = msgpack.unpackb(rec.payload)
            if ev["kind"] == "actuation":
                errors.append(ev["data"]["error_ms"])
    return errors
