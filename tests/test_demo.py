"""`rainbot-svc demo` end to end, as the README's first command runs it: every process stopped, files
written; and the same campaign with both cores busy, which must print the trials it prints when idle."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from .support.demo import VALUE_ABS, pulse_errors_ms, run_demo, trials
from .support.load import busy_cores
from .test_twin import rrd_rows


@pytest.fixture(scope="module")
def idle_demo(tmp_path_factory) -> tuple[subprocess.CompletedProcess, Path]:
    """The README's demo as a new user runs it: the published campaign, stopping when nothing left may beat
    the best by more than the noise."""
    out = tmp_path_factory.mktemp("idle") / "demo"
    return run_demo(out), out


@pytest.mark.slow
def test_demo_runs_the_campaign_and_keeps_its_files(idle_demo):
    r, out = idle_demo
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "best formulation vR/vY/vB/vW = 4/3/4/2" in r.stdout
    rows = trials(out)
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
    assert any(x.key.endswith("/gantry/gcode") for x in bus) and any(x.key.endswith("/run/deck") for x in bus)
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
        r = run_demo(out)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    quiet, busy = trials(idle_out), trials(out)
    key = ("vR", "vY", "vB", "vW")
    assert [tuple(x[k] for k in key) for x in busy] == [tuple(x[k] for k in key) for x in quiet]
    assert [float(x["value"]) for x in busy] == pytest.approx([float(x["value"]) for x in quiet], abs=VALUE_ABS)
    best = [line for line in r.stdout.splitlines() if line.startswith("best formulation")]
    assert best and best[0].split(",")[0] == next(x for x in idle.stdout.splitlines()
                                                   if x.startswith("best formulation")).split(",")[0]
    errors = pulse_errors_ms(out)
    assert len(errors) > 200 and max(map(abs, errors)) < 1e-3, max(map(abs, errors))  # every pulse as asked
