"""`rainbot-svc demo` end to end with a reduced budget: every process stopped, files written."""

from __future__ import annotations

import csv
import subprocess
import sys


def test_demo_short_campaign(tmp_path):
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "rainbot", "demo", "--budget", "4", "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "best formulation" in r.stdout
    rows = list(csv.DictReader((out / "trajectory.csv").open()))
    assert len(rows) == 4
    assert [float(x["best_so_far"]) for x in rows] == sorted((float(x["best_so_far"]) for x in rows), reverse=True)
    assert (out / "best_so_far.png").stat().st_size > 1000
    log = (out / "campaign.jsonl").read_text().splitlines()
    assert sum('"observation"' in line for line in log) == 4 and '"target"' in log[0]
