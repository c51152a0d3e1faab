"""Gravimetric calibration: statistics against an independent computation, bad files, the simulated procedure."""

from __future__ import annotations

import contextlib
import csv
import io
import os
import signal
import statistics
import subprocess
import sys

import pytest
from rainbot.services.bench.simconfig import sim_config
from rainbot.services.pipette.config import PipetteConfig
from rainbot.services.pipette.gravimetric import water_density
from rainbot.shared.config import load_config

from .conftest import DRAWN_DECK, wait_for

READINGS = {200.0: [199.1, 199.6, 200.3, 198.9], 500.0: [497.2, 498.8, 498.1], 1000.0: [995.0, 997.5]}


def _calibrate(*args: str, env=None) -> subprocess.CompletedProcess:
    """The command as a user runs it: its own process when it brings up a bench (or is given an environment),
    else rainbot-svc's main in this one (the same parsing, errors and exit codes, without a start-up each)."""
    argv = ["calibrate", "gravimetric", *args]
    if env is not None or "--simulate" in args or ("--bench" in args and "--config" in args):
        return subprocess.run([sys.executable, "-m", "rainbot", *argv], capture_output=True, text=True,
                              timeout=300, stdin=subprocess.DEVNULL, env=env)
    from rainbot.cli import main

    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGHUP)}  # main sets its own
    out, err = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = main(argv)
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
    return subprocess.CompletedProcess(argv, code, out.getvalue(), err.getvalue())


def _write(path, rows, header="volume_ul,mass_mg"):
    path.write_text(header + "\n" + "".join(f"{a},{b}\n" for a, b in rows))
    return path


def test_statistics_match_an_independent_computation_and_config_is_written(tmp_path):
    rows = [(v, m) for v, ms in READINGS.items() for m in ms]
    readings = _write(tmp_path / "r.csv", rows)
    bench = tmp_path / "bench.toml"
    sim_config(tmp_path / "run").save(bench)
    out = _calibrate(str(readings), "--temperature", "22.5", "--out", str(tmp_path / "stats.csv"),
                     "--config", str(bench), "--write-config")
    assert out.returncode == 0, out.stderr
    rho = 0.997655  # water at 22.5 C, from the CRC table
    assert water_density(22.5) == pytest.approx(rho, abs=2e-5)
    got = {float(r["nominal_ul"]): r for r in csv.DictReader((tmp_path / "stats.csv").read_text().splitlines())}
    assert sorted(got) == sorted(READINGS)
    for v, ms in READINGS.items():
        r = got[v]
        mean, sd = statistics.fmean(ms), statistics.stdev(ms)
        assert int(r["n"]) == len(ms)
        assert float(r["mean_mg"]) == pytest.approx(mean, rel=1e-5)
        assert float(r["sd_mg"]) == pytest.approx(sd, rel=1e-5)
        assert float(r["cv_pct"]) == pytest.approx(100 * sd / mean, rel=1e-5)
        assert float(r["mean_ul"]) == pytest.approx(mean / rho, rel=3e-5)
        assert float(r["error_ul"]) == pytest.approx(mean / rho - v, abs=0.02)
        assert float(r["error_pct"]) == pytest.approx(100 * (mean / rho - v) / v, abs=0.005)
    cal = {p.nominal_ul: p.factor for p in PipetteConfig.of(load_config(bench)).calibration}
    assert cal == {v: pytest.approx(v / (statistics.fmean(ms) / rho), abs=1e-4) for v, ms in READINGS.items()}
    assert "CV %" in out.stdout and "written to" in out.stdout

    # Readings taken with that calibration in effect compose with it: a perfect run keeps the factors.
    perfect = _write(tmp_path / "p.csv", [(v, v * 0.998) for v in READINGS for _ in range(2)])
    again = _calibrate(str(perfect), "--config", str(bench), "--write-config")
    assert again.returncode == 0, again.stderr
    written = PipetteConfig.of(load_config(bench)).calibration
    assert {p.nominal_ul: p.factor for p in written} == pytest.approx(cal, abs=1e-4)


@pytest.mark.parametrize("content, match", [
    ("volume,mass\n200,199\n200,200\n", "line 1: the header must be exactly 'volume_ul,mass_mg'"),
    ("volume_ul,mass_mg\n200,199\n200,abc\n", "line 3: mass_mg: 'abc' is not a number"),
    ("volume_ul,mass_mg\n200,199\n200,nan\n", "line 3: mass_mg: must be a finite number > 0"),
    ("volume_ul,mass_mg\n-200,199\n200,200\n", "line 2: volume_ul: must be a finite number > 0"),
    ("volume_ul,mass_mg\n200,199,1\n", "line 2: expected 2 fields"),
    ("volume_ul,mass_mg\n200,199\n200,200\n500,498\n", "fewer than 2 replicates for 500 uL"),
    ("volume_ul,mass_mg\n", "no readings below the header"),
    ("volume_ul,mass_mg\n200,100\n200,101\n", "fitted time factor 1.986 is outside 0.5-1.5"),
])
def test_bad_readings_files_name_the_line_and_field_and_change_nothing(tmp_path, content, match):
    bad = tmp_path / "bad.csv"
    bad.write_text(content)
    bench = tmp_path / "bench.toml"
    sim_config(tmp_path / "run").save(bench)
    before = bench.read_bytes()
    out = _calibrate(str(bad), "--config", str(bench), "--write-config", "--out", str(tmp_path / "s.csv"))
    assert out.returncode == 2
    assert match in out.stderr, out.stderr
    assert bench.read_bytes() == before


def test_bad_arguments_are_refused(tmp_path):
    assert "give READINGS.csv, --bench or --simulate" in _calibrate().stderr
    assert "--bench needs --config" in _calibrate("--bench").stderr
    assert "outside 0-40 C" in _calibrate(str(tmp_path / "x.csv"), "--temperature", "80").stderr
    assert "cannot read the readings file" in _calibrate(str(tmp_path / "missing.csv")).stderr


@pytest.mark.slow
def test_simulated_procedure_reports_its_figures_and_fits_a_slow_plunger(tmp_path):
    bench = tmp_path / "bench.toml"
    sim_config(tmp_path / "run", deck=DRAWN_DECK).save(bench)
    # At the simulator's own speed (x40): a press is exact however late its timer is scheduled, as the
    # simulated time stands still for it (shared/clock.py), so the balance weighs the plunger's error alone.
    tmp = tmp_path / "tmp"  # the temporary folder the simulated bench uses, removed at the end
    tmp.mkdir()
    out = _calibrate("--simulate", "--volumes", "500,1000", "--replicates", "3",
                     "--speed-error", "-0.05", "--out", str(tmp_path / "stats.csv"), "--config", str(bench),
                     "--write-config", env=dict(os.environ, TMPDIR=str(tmp)))
    assert out.returncode == 0, out.stdout + out.stderr
    assert list(tmp.iterdir()) == []
    stats = {float(r["nominal_ul"]): r for r in csv.DictReader((tmp_path / "stats.csv").read_text().splitlines())}
    for v in (500.0, 1000.0):
        assert int(stats[v]["n"]) == 3
        assert float(stats[v]["error_pct"]) == pytest.approx(-5.0, abs=2.5)  # the slow plunger delivers 5 % less
        assert float(stats[v]["cv_pct"]) < 2.5
    cal = {p.nominal_ul: p.factor for p in PipetteConfig.of(load_config(bench)).calibration}
    assert cal[1000.0] == pytest.approx(1 / 0.95, abs=0.03)


@pytest.mark.slow
def test_on_a_running_bench_the_dispenses_are_weighed_by_its_balance_service(procs, router, lab):
    from .test_pipette_bench import start_bench

    path, _ = router
    start_bench(procs, path, lab, services=("gantry", "pipette", "run"))
    out = _calibrate("--bench", "--volumes", "500", "--replicates", "2", "--config", str(path))
    assert out.returncode == 2 and "weighs on the balance service" in out.stderr, out.stdout + out.stderr
    procs.rainbot("balance", "--config", str(path), name="balance")
    wait_for(lambda: "balance" in lab.alive(), 20, "the balance")
    assert lab.state("balance").data["serial_number"]  # it named itself (I4) when it opened
    def on_pan() -> float:  # uL in the balance's vessel, as the simulated world has it
        return sum(sum(c.values()) for ref, c in lab.call("bench", "truth")["volumes"].items()
                   if ref.split(":")[0] == "balance")

    before = on_pan()
    out = _calibrate("--bench", "--volumes", "500", "--replicates", "2", "--config", str(path))
    assert out.returncode == 0, out.stdout + out.stderr
    readings = next(path.parent.glob("gravimetric-*.csv"))
    rows = list(csv.DictReader(readings.read_text().splitlines()))
    delivered = on_pan() - before
    assert [float(r["volume_ul"]) for r in rows] == [500.0, 500.0]
    # what the balance weighed is what the simulated world holds: water at 0.998 mg/uL, to its 0.01 mg
    assert sum(float(r["mass_mg"]) for r in rows) == pytest.approx(delivered * 0.9982, abs=0.05)
    assert "density" in out.stdout and "500" in out.stdout
