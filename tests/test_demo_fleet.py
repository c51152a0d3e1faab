"""`rainbot-svc demo --cells 2`: one campaign across two simulated benches, end to end; and the same with both
cores busy, which must measure what it measures when idle. (Its own module: the suite runs a module's tests on
one worker, and the one-bench demo's module is as long.)"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from .support.demo import VALUE_ABS, pulse_errors_ms, run_demo, trials
from .support.load import busy_cores
from .test_twin import rrd_rows


@pytest.fixture(scope="module")
def idle_fleet(tmp_path_factory) -> tuple[subprocess.CompletedProcess, Path]:
    out = tmp_path_factory.mktemp("fleet") / "demo"
    return run_demo(out, "--cells", "2", "--budget", "6", "--stop-noise", "0"), out


@pytest.mark.slow
def test_demo_on_two_cells_runs_one_campaign_and_the_twin_shows_each_cell_and_the_fleet(idle_fleet):
    r, out = idle_fleet
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "best formulation" in r.stdout and "(a panel per cell" in r.stdout
    rows = trials(out)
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


@pytest.mark.slow
def test_a_fleet_demo_with_both_cores_busy_measures_what_it_measures_when_idle(idle_fleet, tmp_path):
    """Which cell takes which job depends on which is idle first; what each formulation measures does not
    (each cell's readings mapped into the first cell's terms), nor, on a busy machine, whether it completes."""
    idle, idle_out = idle_fleet
    assert idle.returncode == 0, idle.stdout[-2000:]
    out = tmp_path / "demo"
    with busy_cores(2):
        r = run_demo(out, "--cells", "2", "--budget", "6", "--stop-noise", "0")
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]

    def by_formulation(rows: list[dict[str, str]]) -> dict[tuple[str, ...], float]:
        return {(x["vR"], x["vY"], x["vB"], x["vW"]): float(x["value"]) for x in rows}

    quiet, busy = by_formulation(trials(idle_out)), by_formulation(trials(out))
    assert sorted(busy) == sorted(quiet)
    assert [busy[k] for k in sorted(quiet)] == pytest.approx([quiet[k] for k in sorted(quiet)], abs=VALUE_ABS)
    errors = pulse_errors_ms(out)  # the fleet's one twin logs every cell's bus
    assert len(errors) > 100 and max(map(abs, errors)) < 1e-3, max(map(abs, errors))
