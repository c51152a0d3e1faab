"""`rainbot-svc demo` end to end with a reduced budget: every process stopped, files written."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest


@pytest.mark.slow
def test_demo_short_campaign(tmp_path):
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "rainbot", "demo", "--budget", "4", "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "best formulation" in r.stdout
    rows = list(csv.DictReader((out / "trajectory.csv").open()))
    assert len(rows) == 4
    values = [float(x["value"]) for x in rows]
    assert [float(x["best_so_far"]) for x in rows] == [min(values[: i + 1]) for i in range(len(values))]
    assert (out / "best_so_far.png").stat().st_size > 1000
    log = (out / "campaign.jsonl").read_text().splitlines()
    assert sum('"observation"' in line for line in log) == 4
    records = [json.loads(line) for line in log]
    assert [r["kind"] for r in records[:5]] == ["start", "references", "done", "target", "done"]
    # The twin's recording: a Rerun file the rerun tool reads, with the campaign's values in it.
    rrd = out / "bench.rrd"
    assert "twin recording" in r.stdout and rrd.stat().st_size > 10_000
    rerun = Path(sys.executable).with_name("rerun")
    stats = subprocess.run([str(rerun), "rrd", "stats", str(rrd)], capture_output=True, text=True, timeout=120)
    assert stats.returncode == 0, stats.stderr
    raw = [json.loads(x) for x in (out / "bench.jsonl").read_text().splitlines()]
    assert sum(1 for x in raw if x["key"].endswith("/ceid/observation")) == 4
    assert any(x["key"].endswith("/gantry/gcode") for x in raw)
    tips = json.loads((out / "deck-state.json").read_text())["used"]
    assert len(tips) == 4 * 5  # target + 4 experiments, 4 liquids each: every tip tracked
