"""`rainbot-svc demo` end to end, as the README's first command runs it: every process stopped, files
written; and the same campaign with both cores busy, which must print the trials it prints when idle."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import msgpack
import pytest

from .support.load import busy_cores
from .test_twin import rrd_rows

# Two runs of one campaign differ by their simulated sensors' noise alone (every pulse is exact on the
# simulated bench, whatever the load: shared/clock.py): seen between idle runs and busy ones, at most
# 0.003 in a value. A press 5 % off moves the best formulation's value by about 0.006.
VALUE_ABS = 0.005


def _demo(out: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rainbot", "demo", *args, "--out", str(out)],
                          capture_output=True, text=True, timeout=900)


def _trials(out: Path) -> list[dict[str, str]]:
    return list(csv.DictReader((out / "trajectory.csv").open()))


def _pulse_errors_ms(out: Path) -> list[float]:
    """Every relay pulse's measured error, from the twin's bus log (the pipette's actuation events)."""
    from rainbot.services.twin.buslog import LogReader

    errors = []
    for rec in LogReader(out / "twin" / "buslog"):
        if rec.key.endswith("/pipette/event"):
            ev = msgpack.unpackb(rec.payload)
            if ev["kind"] == "actuation":
                errors.append(ev["data"]["error_ms"])
    return errors


@pytest.fixture(scope="module")
def idle_demo(tmp_path_factory) -> tuple[subprocess.CompletedProcess, Path]:
    """The README's demo as a new user runs it: the published campaign, stopping when nothing left may beat
    the best by more than the noise."""
    out = tmp_path_factory.mktemp("idle") / "demo"
    return _demo(out), out


@pytest.mark.slow
def test_demo_runs_the_campaign_and_keeps_its_files(idle_demo):
    r, out = idle_demo
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "best formulation vR/vY/vB/vW = 4/3/4/2" in r.stdout
    rows = _trials(out)
    assert 12 <= len(rows) <= 24
    values = [float(x["value"]) for x in rows]
    assert [float(x["best_so_far"]) for x in rows] == [min(values[: i + 1]) for i in range(len(values))]
    assert (out / "best_so_far.png").stat().st_size > 1000
    log = (out / "campaign.jsonl").read_text().splitlines()
    assert sum('"observation"' in line for line in log) == len(rows)
    records = [json.loads(line) for line in log]
    # a campaign of one cell: its run on the bench's engine, the references, the target formulation (the
    # common reference, uncorrected on its own frame cell) as the target
    assert [r["kind"] for r in records[:6]] == ["start", "cell_run", "references", "frame", "reference", "target"]
    assert next(r for r in records if r["kind"] == "reference")["gains"] == [1.0] * len(records[5]["spectrum"])
    # The live twin: its page announced; its recording read back with Rerun's reader holds the campaign.
    assert "twin: open http://127.0.0.1:" in r.stdout and "console: open http://127.0.0.1:" in r.stdout
    rec = rrd_rows(out / "twin" / "bench.rrd")
    assert [x["Scalars:scalars"][0] for x in rec["/plots/ceid/distance"]] == pytest.approx(values, abs=1e-6)
    assert len(rec["/plots/ceid/best"]) == len(rows) and "/spectra/target" in rec
    assert len(rec["/spectra/latest"]) == len(rows)
    # Its bus log: every sample, in files named by the campaign's run id.
    from rainbot.services.twin.buslog import LogReader

    run_id = records[1]["run_id"]
    files = sorted((out / "twin" / "buslog").glob("*.rblog"))
    assert any(f.name.startswith(f"bench-{run_id}-") for f in files), [f.name for f in files]
    bus = list(LogReader(out / "twin" / "buslog"))
    assert sum(1 for x in bus if x.key.endswith("/ceid/observation")) == len(rows)
    assert any(x.key.endswith("/gantry/gcode") for x in bus) and any(x.key.endswith("/lab/deck") for x in bus)
    tips = json.loads((out / "deck-state.json").read_text())["used"]
    assert len(tips) == 4 * (len(rows) + 1)  # the target and each experiment, 4 liquids each: every tip tracked


@pytest.mark.slow
def test_demo_with_both_cores_busy_prints_the_trials_it_prints_when_idle(idle_demo, tmp_path):
    """Two CPU-bound processes beside the demo (the machine CI runs on has two cores): at x40 a millisecond
    the pipette's timer loses is 40 ms of plunger travel, which made 7 of 7 demos fail a press. The
    simulated bench's time now stands still while the timer is late: the same campaign comes out."""
    idle, idle_out = idle_demo
    assert idle.returncode == 0, idle.stdout[-2000:]
    out = tmp_path / "demo"
    with busy_cores(2):
        r = _demo(out)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    quiet, busy = _trials(idle_out), _trials(out)
    key = ("vR", "vY", "vB", "vW")
    assert [tuple(x[k] for k in key) for x in busy] == [tuple(x[k] for k in key) for x in quiet]
    assert [float(x["value"]) for x in busy] == pytest.approx([float(x["value"]) for x in quiet], abs=VALUE_ABS)
    best = [line for line in r.stdout.splitlines() if line.startswith("best formulation")]
    assert best and best[0].split(",")[0] == next(x for x in idle.stdout.splitlines()
                                                   if x.startswith("best formulation")).split(",")[0]
    errors = _pulse_errors_ms(out)
    assert len(errors) > 200 and max(map(abs, errors)) < 1e-3, max(map(abs, errors))  # every pulse as asked


@pytest.fixture(scope="module")
def idle_fleet(tmp_path_factory) -> tuple[subprocess.CompletedProcess, Path]:
    out = tmp_path_factory.mktemp("fleet") / "demo"
    return _demo(out, "--cells", "2", "--budget", "6", "--stop-noise", "0"), out


@pytest.mark.slow
def test_demo_on_two_cells_runs_one_campaign_and_the_twin_shows_each_cell_and_the_fleet(idle_fleet):
    r, out = idle_fleet
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "best formulation" in r.stdout and "(a panel per cell" in r.stdout
    rows = _trials(out)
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
        r = _demo(out, "--cells", "2", "--budget", "6", "--stop-noise", "0")
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]

    def by_formulation(rows: list[dict[str, str]]) -> dict[tuple[str, ...], float]:
        return {(x["vR"], x["vY"], x["vB"], x["vW"]): float(x["value"]) for x in rows}

    quiet, busy = by_formulation(_trials(idle_out)), by_formulation(_trials(out))
    assert sorted(busy) == sorted(quiet)
    assert [busy[k] for k in sorted(quiet)] == pytest.approx([quiet[k] for k in sorted(quiet)], abs=VALUE_ABS)
    errors = _pulse_errors_ms(out)  # the fleet's one twin logs every cell's bus
    assert len(errors) > 100 and max(map(abs, errors)) < 1e-3, max(map(abs, errors))
