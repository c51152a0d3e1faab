"""One CEID campaign across simulated cells on one router (`ceid campaign --cells`): candidates go to idle
cells, a cell e-stopped mid-experiment gets no more work and its trial is run by another, a crashed
campaign resumes with no trial lost or observed twice, and the common reference corrects each cell's bias."""

from __future__ import annotations

import csv
import json
import re
import signal
from collections import Counter
from pathlib import Path

import pytest
from rainbot.lab.plans.campaign.campaign import CampaignSpec
from rainbot.lab.plans.campaign.cli import cell_configs
from rainbot.optimiser.bias import Correction
from rainbot.shared.errors import BadInput

from .conftest import DRAWN_DECK, wait_for
from .test_fleet import _svc

CAMPAIGN = "target_formulation = [4, 3, 4, 2]\nbudget = {budget}\nbatch = 4\nn_init = 4\n"


def _records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def _observed(log: Path) -> Counter:
    return Counter(r["trial"] for r in _records(log) if r["kind"] == "observation")


def _fleet(procs, tmp_path: Path, cells: int) -> Path:
    from rainbot.shared.ports import free_port

    procs.rainbot("up", "--sim", "--cells", str(cells), "--run-dir", str(tmp_path / "fleet"),
                  "--port", str(free_port()), "--no-twin", "--deck", str(DRAWN_DECK), name="up")
    wait_for(lambda: f"{cells} benches up on one router" in procs.log("up"), 180, f"{cells} benches up")
    return tmp_path / "fleet" / "bench1" / "bench.toml"


def _campaign(procs, tmp_path: Path, config: Path, cells: str, budget: int, *extra: str):
    spec = tmp_path / "campaign.toml"
    spec.write_text(CAMPAIGN.format(budget=budget))
    return procs.rainbot("ceid", "campaign", str(spec), "--cells", cells, "-c", str(config),
                         "--out", str(tmp_path / "out"), *extra, name="campaign")


@pytest.mark.slow
def test_an_estopped_cell_gets_no_more_work_and_its_trial_is_run_by_another(procs, tmp_path):
    config = _fleet(procs, tmp_path, 3)
    from rainbot.shared.config import load_config

    ghost = load_config(config).model_copy(update={"cell": "ghost"})  # named, configured, never started
    ghost.save(tmp_path / "fleet" / "ghost" / "bench.toml")
    log = tmp_path / "out" / "campaign.jsonl"
    camp = _campaign(procs, tmp_path, config, "bench1,bench2,bench3,ghost", 8)
    wait_for(lambda: any(r["kind"] == "dispatch" and r["cell"] == "bench3" and r["trial"] > 4
                         for r in _records(log)), 240, "bench3 working on a trial of the second batch")
    stop = _svc("estop", "--cell", "bench3", "-c", str(config))
    assert stop.returncode == 0, stop.stdout + stop.stderr
    assert camp.wait(timeout=300) == 0, procs.log("campaign")

    records = _records(log)
    lost = [r for r in records if r["kind"] == "cell_lost"]
    assert [r["cell"] for r in lost] == ["ghost", "bench3"], lost
    assert lost[0]["why"] == "not running: gantry, pipette, run, sensor" and lost[0]["requeued"] is None
    assert not [r for r in records if r.get("cell") == "ghost" and r["kind"] != "cell_lost"]  # no part at all
    lost = lost[1:]
    # why: the e-stop event, or the unit the e-stop failed ("[estopped] gantry/...") when that came first
    assert re.search(r"e-?stop", lost[0]["why"], re.IGNORECASE), lost
    rerun = lost[0]["requeued"]
    assert rerun is not None
    assert _observed(log) == Counter(range(1, 9))  # every trial once: none lost, none twice
    obs = {r["trial"]: r for r in records if r["kind"] == "observation"}
    assert obs[rerun]["cell"] in ("bench1", "bench2")
    after = records.index(lost[0])
    assert not [r for r in records[after:] if r["kind"] == "dispatch" and r["cell"] == "bench3"]
    assert {r["cell"] for r in records if r["kind"] == "reference"} == {"bench1", "bench2", "bench3"}
    rows = list(csv.DictReader((tmp_path / "out" / "trajectory.csv").open()))
    assert [int(r["trial"]) for r in rows] == list(range(1, 9))
    assert {r["cell"] for r in rows} <= {"bench1", "bench2", "bench3"} and rows[rerun - 1]["cell"] != "bench3"
    assert "bench3 gets no more work" in procs.log("campaign")


@pytest.mark.slow
def test_a_crashed_fleet_campaign_resumes_with_no_trial_lost_or_repeated(procs, tmp_path):
    config = _fleet(procs, tmp_path, 2)
    log = tmp_path / "out" / "campaign.jsonl"
    camp = _campaign(procs, tmp_path, config, "bench1,bench2", 8)
    wait_for(lambda: len(_observed(log)) >= 2 and any(
        r["kind"] == "dispatch" and r["trial"] not in _observed(log) for r in _records(log)), 240,
        "two trials observed, one in hand")
    camp.send_signal(signal.SIGKILL)  # a crash, no goodbye: each cell's run pauses once its experiment is done
    camp.wait(timeout=10)
    before = _observed(log)
    cells = [tmp_path / "fleet" / c / "bench.toml" for c in ("bench1", "bench2")]
    for cfg in cells:
        wait_for(lambda cfg=cfg: "state=paused" in _svc("run-ctl", "state", "-c", str(cfg)).stdout, 120,
                 "the cell's run paused, its client gone")
        assert "ESTOPPED" not in _svc("status", "-c", str(cfg)).stdout  # its run service holds the lease: no trip
        res = _svc("run-ctl", "abort", "-c", str(cfg))  # the operator ends the orphaned run
        assert res.returncode == 0, res.stdout + res.stderr

    resumed = _campaign(procs, tmp_path, config, "bench1,bench2", 8, "--resume", str(log))
    assert resumed.wait(timeout=300) == 0, procs.log("campaign")
    after = _observed(log)
    assert after == Counter(range(1, 9)), after  # every trial once across both runs
    assert all(after[t] == 1 for t in before)
    assert "resumed with" in procs.log("campaign")

    # The cells differ (bench2: LED +3 nm, red +3 %, blue -3 %): the same formulation near the common
    # reference reads apart on the two, and together once bench2 is corrected by the reference.
    from rainbot.lab import Lab

    from .support.cells import cross_cell_distances

    with Lab.connect(cells[0]) as one, Lab.connect(cells[1]) as two:
        one.gantry.home()
        two.gantry.home()
        raw, corrected = cross_cell_distances(one, two, (4, 3, 4, 2), [(4, 4, 3, 2)])[(4, 4, 3, 2)]
    # Near the reference the cells' difference is only a few reading-noise SDs (raw 0.007-0.01), so a
    # ratio (corrected < 0.6 raw) failed on noise alone: the correction must bring them closer, and to
    # within the noise of two readings.
    assert corrected < raw and corrected < 0.01, (raw, corrected)


@pytest.mark.slow
def test_a_fleet_campaign_to_a_given_spectrum_runs_without_a_common_reference(procs, tmp_path):
    config = _fleet(procs, tmp_path, 2)
    spec = tmp_path / "campaign.toml"
    target = [0.19, 0.16, 0.16, 0.23, 0.43, 0.42, 0.25, 0.5]  # 4/3/4/2 as bench1 reads it
    spec.write_text(f"target_spectrum = {target}\nbudget = 4\nbatch = 2\nn_init = 2\n")
    camp = procs.rainbot("ceid", "campaign", str(spec), "--cells", "bench1,bench2", "-c", str(config),
                         "--out", str(tmp_path / "out"), name="campaign")
    assert camp.wait(timeout=300) == 0, procs.log("campaign")
    records = _records(tmp_path / "out" / "campaign.jsonl")
    assert _observed(tmp_path / "out" / "campaign.jsonl") == Counter(range(1, 5))
    assert not [r for r in records if r["kind"] in ("reference", "cell_lost")]  # nothing to correct, none lost
    assert {r["cell"] for r in records if r["kind"] == "observation"} == {"bench1", "bench2"}


def test_the_common_reference_maps_a_cell_onto_the_frame_and_refuses_a_broken_one():
    frame = [0.9, 0.5, 0.2, 0.95]
    cell = [0.9 ** 1.1, 0.5 ** 1.05, 0.2 ** 0.95, 0.95]  # absorbance 10 % / 5 % high, 5 % low; one clear channel
    corr = Correction.between(frame, cell)
    assert corr.gains[3] == 1.0  # the reference barely absorbs there: no scale
    assert corr.apply(cell) == pytest.approx(frame, abs=1e-6)
    other = [0.7 ** 1.1, 0.3 ** 1.05, 0.1 ** 0.95, 0.95]  # another mixture, same bias
    assert corr.apply(other)[:3] == pytest.approx([0.7, 0.3, 0.1], abs=1e-6)
    with pytest.raises(BadInput, match=r"absorbs 3\.00x"):
        Correction.between(frame, [0.9 ** 3, 0.5, 0.2, 0.95], "bench9")
    with pytest.raises(BadInput, match="channels"):
        Correction.between(frame, cell[:3])


def test_fleet_inputs_are_checked_at_the_edge(tmp_path):
    with pytest.raises(ValueError, match="reference: 4 non-negative unit counts"):
        CampaignSpec(target_formulation=[4, 3, 4, 2], reference=[1, 2])
    from rainbot.services.bench.simconfig import sim_config

    cfg = sim_config(tmp_path / "a", cell="alpha")
    cfg.save(tmp_path / "a" / "bench.toml")
    other = sim_config(tmp_path / "beta", cell="gamma")
    other.save(tmp_path / "beta" / "bench.toml")
    with pytest.raises(BadInput, match="no config for cell 'delta'"):
        cell_configs(str(tmp_path / "a" / "bench.toml"), "alpha,delta")
    with pytest.raises(BadInput, match="is cell 'gamma', not 'beta'"):
        cell_configs(str(tmp_path / "a" / "bench.toml"), "alpha,beta")
    with pytest.raises(BadInput, match="distinct"):
        cell_configs(str(tmp_path / "a" / "bench.toml"), "alpha,alpha")
    with pytest.raises(BadInput, match="must match"):
        cell_configs(str(tmp_path / "a" / "bench.toml"), "alpha,Bad/Cell")
    assert [c.cell for c in cell_configs(str(tmp_path / "a" / "bench.toml"), "alpha")] == ["alpha"]
