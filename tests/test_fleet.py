"""Benches side by side on one Zenoh network: each cell its own key space; status and the e-stop for one
named cell or for every cell at once (one query reaches every actuator of every cell)."""

from __future__ import annotations

import re
import signal
import subprocess
import sys

import pytest
from rainbot.shared.config import load_config

from .conftest import wait_for


def _svc(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rainbot", *args], capture_output=True, text=True, timeout=60,
                          stdin=subprocess.DEVNULL)


def test_status_and_estop_for_one_named_cell_or_every_cell(lab, two_cells):
    path_a, _path_b, b = two_cells
    assert "act2" not in lab.alive() and lab.cells() == ["b", load_config(path_a).cell]

    everywhere = _svc("status", "--all-cells", "-c", str(path_a))
    assert everywhere.returncode == 0, everywhere.stdout + everywhere.stderr
    assert "bench/act1" in everywhere.stdout and "b/act2" in everywhere.stdout

    only_b = _svc("estop", "--cell", "b", "-c", str(path_a))
    assert only_b.returncode == 0 and "act2       latched" in only_b.stdout, only_b.stdout
    assert b.state("act2").estopped and not lab.state("act1").estopped  # the other cell untouched
    b.reset("act2")

    res = _svc("estop", "--all-cells", "-c", str(path_a))
    assert res.returncode == 0, res.stdout
    assert "bench/act1 latched" in res.stdout and "b/act2     latched" in res.stdout, res.stdout
    assert lab.state("act1").estopped and b.state("act2").estopped

    bad = _svc("estop", "--cell", "B/x", "-c", str(path_a))
    assert bad.returncode == 2 and "--cell: cell 'B/x' must match" in bad.stderr, bad.stderr


@pytest.mark.slow
def test_up_sim_cells_starts_benches_that_differ_and_an_all_cells_estop_latches_every_actuator(procs, tmp_path):
    from rainbot.services.bench.config import SimConfig
    from rainbot.shared.ports import free_port

    port = free_port()
    up = procs.rainbot("up", "--sim", "--cells", "2", "--run-dir", str(tmp_path / "fleet"), "--port", str(port),
                       name="up")
    wait_for(lambda: "2 benches up on one router" in procs.log("up"), 120, "two benches up")
    cfgs = [load_config(tmp_path / "fleet" / f"bench{k}" / "bench.toml") for k in (1, 2)]
    assert [c.cell for c in cfgs] == ["bench1", "bench2"]
    sims = [SimConfig.of(c) for c in cfgs]
    assert sims[0].seed != sims[1].seed  # not identical benches
    assert (sims[0].plunger_speed_error, sims[0].led_shift_nm) != (sims[1].plunger_speed_error, sims[1].led_shift_nm)
    path = str(tmp_path / "fleet" / "bench1" / "bench.toml")
    status = _svc("status", "--all-cells", "-c", path)
    assert status.returncode == 0, status.stdout
    for cell in ("bench1", "bench2"):
        for service in ("bench", "gantry", "pipette", "sensor"):
            assert f"{cell}/{service}" in status.stdout, status.stdout
    stop = _svc("estop", "--all-cells", "-c", path)
    assert stop.returncode == 0, stop.stdout
    for cell in ("bench1", "bench2"):
        for service in ("gantry", "pipette"):
            assert re.search(rf"^{cell}/{service} +latched", stop.stdout, re.M), stop.stdout
    up.send_signal(signal.SIGTERM)
    assert up.wait(timeout=60) == 0
