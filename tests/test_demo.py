"""`rainbot-svc demo` end to end with a reduced budget: every process stopped, files written."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest

from .test_twin import rrd_rows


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
    # The live twin: its page announced; its recording read back with Rerun's reader holds the campaign.
    assert "twin: open http://127.0.0.1:" in r.stdout and "console: open http://127.0.0.1:" in r.stdout
    rows = rrd_rows(out / "twin" / "bench.rrd")
    assert [x["Scalars:scalars"][0] for x in rows["/plots/ceid/distance"]] == pytest.approx(values, abs=1e-6)
    assert len(rows["/plots/ceid/best"]) == 4 and "/spectra/target" in rows and len(rows["/spectra/latest"]) == 4
    # Its bus log: every sample, in files named by the campaign's run id.
    from rainbot.services.twin.buslog import LogReader

    run_id = records[0]["run_id"]
    files = sorted((out / "twin" / "buslog").glob("*.rblog"))
    assert any(f.name.startswith(f"bench-{run_id}-") for f in files), [f.name for f in files]
    bus = list(LogReader(out / "twin" / "buslog"))
    assert sum(1 for x in bus if x.key.endswith("/ceid/observation")) == 4
    assert any(x.key.endswith("/gantry/gcode") for x in bus) and any(x.key.endswith("/lab/deck") for x in bus)
    tips = json.loads((out / "deck-state.json").read_text())["used"]
    assert len(tips) == 4 * 5  # target + 4 experiments, 4 liquids each: every tip tracked
