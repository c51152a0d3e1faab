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


@pytest.mark.slow
def test_demo_on_two_cells_runs_one_campaign_and_the_twin_shows_each_cell_and_the_fleet(tmp_path):
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "rainbot", "demo", "--cells", "2", "--budget", "6", "--stop-noise", "0",
                        "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "best formulation" in r.stdout and "(a panel per cell" in r.stdout
    rows = list(csv.DictReader((out / "trajectory.csv").open()))
    assert [int(x["trial"]) for x in rows] == list(range(1, 7))
    assert {x["cell"] for x in rows} == {"bench1", "bench2"}  # both cells measured
    records = [json.loads(line) for line in (out / "campaign.jsonl").read_text().splitlines()]
    assert {x["cell"] for x in records if x["kind"] == "reference"} == {"bench1", "bench2"}
    assert sum(x["kind"] == "observation" for x in records) == 6
    rec = rrd_rows(out / "twin" / "bench.rrd")
    for cell in ("bench1", "bench2"):  # each cell's own tree, and its line in the overview
        assert f"/{cell}/bench/carriage" in rec and f"/{cell}/bench/deck/mix/liquid" in rec, sorted(rec)[:40]
        assert f"/fleet/best/{cell}" in rec and f"/fleet/progress/{cell}" in rec
    by_cell = {c: [float(x["value"]) for x in rows if x["cell"] == c] for c in ("bench1", "bench2")}
    for cell, values in by_cell.items():
        drawn = [x["Scalars:scalars"][0] for x in rec[f"/{cell}/plots/ceid/distance"]]
        assert sorted(drawn) == pytest.approx(sorted(values), abs=1e-6)
    status = rec["/fleet/status"][-1]["TextDocument:text"][0]
    assert "| bench1 |" in status and "| bench2 |" in status
