"""The operator's commands as a user types them: `up --sim`, `status`, `estop`, `reset`, the demo, and what
any of them does when a signal or a closed pipe ends it (nothing it started survives, no traceback)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from rainbot.lab.plans.campaign.campaign import HEADER
from rainbot.shared.ports import free_port

from .conftest import wait_for


def _svc(*args: str, env: dict | None = None, stdout=subprocess.PIPE) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rainbot", *args], stdout=stdout, stderr=subprocess.PIPE,
                          text=True, timeout=60, stdin=subprocess.DEVNULL, env=env)


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, IndexError):
        return False
    return state != "Z"


def _children(text: str) -> dict[str, int]:
    return {m[1]: int(m[2]) for m in re.finditer(r"^  (\w+) +pid (\d+)$", text, re.M)}


@pytest.fixture
def up_sim(procs, tmp_path):
    """`rainbot-svc up --sim` as the README runs it (its folder under $TMPDIR), on a free port."""
    port = free_port()
    up = procs.rainbot("up", "--sim", "--port", str(port), name="up", TMPDIR=str(tmp_path))
    wait_for(lambda: "Ctrl-C stops every process" in procs.log("up") or up.poll() is not None, 60, "up ready")
    assert up.poll() is None, procs.log("up")
    children = _children(procs.log("up"))
    assert {"router", "bench", "gantry", "pipette", "sensor"} <= set(children), procs.log("up")
    return up, children, tmp_path / "rainbot-sim" / "bench.toml"


@pytest.mark.slow
def test_up_sim_then_status_estop_and_reset_as_documented(up_sim):
    _up, _children, config = up_sim
    status = _svc("status", "-c", str(config))
    assert status.returncode == 0, status.stdout + status.stderr
    assert {"gantry", "pipette", "sensor", "bench"} <= {line.split()[0] for line in status.stdout.splitlines()}
    r, w = os.pipe()  # `status | head`: a reader that has gone before anything is written
    os.close(r)
    closed = _svc("status", "-c", str(config), stdout=w)
    os.close(w)
    assert "Traceback" not in closed.stderr and "BrokenPipe" not in closed.stderr, closed.stderr
    estop = _svc("estop", "-c", str(config))
    assert estop.returncode == 0, estop.stdout
    assert re.search(r"^gantry +latched", estop.stdout, re.M) and re.search(r"^pipette +latched", estop.stdout, re.M)
    reset = _svc("reset", "all", "-c", str(config))
    assert reset.returncode == 0, reset.stdout + reset.stderr
    assert re.search(r"^gantry +reset: printer restarted .*not homed", reset.stdout, re.M), reset.stdout
    assert re.search(r"^pipette +reset: every relay off", reset.stdout, re.M), reset.stdout
    assert _svc("reset", "all", "-c", str(config)).stdout.strip() == "nothing is latched: nothing to reset"
    several = _svc("reset", "pipette", "nosuch", "-c", str(config))
    assert several.returncode == 1 and re.search(r"^nosuch +NOT RESET: not running", several.stdout, re.M)
    bad = _svc("reset", "Gantry/x", "-c", str(config))
    assert bad.returncode == 2 and "SERVICE" in bad.stderr and "one lower-case key chunk" in bad.stderr
    assert "all: every latched one" in _svc("reset", "--help").stdout


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP], ids=["TERM", "INT", "HUP"])
def test_any_stop_signal_to_up_stops_every_process_it_started(up_sim, sig):
    up, children, _ = up_sim
    up.send_signal(sig)
    assert up.wait(30) == 0
    assert [n for n, pid in children.items() if _alive(pid)] == []


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP], ids=["TERM", "INT", "HUP"])
def test_any_stop_signal_to_the_demo_stops_every_process_it_started(procs, tmp_path, sig):
    demo = procs.rainbot("demo", "--out", str(tmp_path / "demo"), "--budget", "8", name="demo")
    wait_for(lambda: "  up: " in procs.log("demo") or demo.poll() is not None, 120, "the demo's bench up")
    assert demo.poll() is None, procs.log("demo")
    wait_for(lambda: HEADER in procs.log("demo"), 60, "the campaign started")  # signalled mid-campaign
    pids = {m[1]: int(m[2]) for m in re.finditer(r"(\w+) \(pid (\d+)\)", procs.log("demo"))}
    assert {"router", "bench", "gantry", "pipette", "sensor"} <= set(pids)
    demo.send_signal(sig)
    assert demo.wait(30) == 130  # interrupted, as Ctrl-C is
    assert [n for n, pid in pids.items() if _alive(pid)] == []


def test_a_simulated_benchs_speed_is_refused_by_its_clocks_rule_before_anything_starts(tmp_path):
    for argv, bad in ((["demo", "--out", str(tmp_path / "demo")], "0"),
                      (["calibrate", "gravimetric", "--simulate", "--keep", str(tmp_path / "cal")], "5000")):
        out = _svc(*argv, "--speed", bad)
        assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
        assert f"argument --speed: '{bad}': input should be" in out.stderr and "[clock] scale" in out.stderr
    real = _svc("up", "--speed", "20", "--run-dir", str(tmp_path / "up"))  # a real bench's config says its own
    assert real.returncode == 2 and "--speed: with --sim only" in real.stderr, real.stderr
    assert list(tmp_path.iterdir()) == []  # nothing made, nothing started


@pytest.mark.slow
def test_up_sim_runs_its_bench_at_the_speed_asked(procs, tmp_path):
    from rainbot.services.bench.simconfig import SIM_SPEED
    from rainbot.shared.config import load_config

    for speed, asked in ((SIM_SPEED, ()), (20.0, ("--speed", "20"))):
        run = tmp_path / f"x{speed:g}"
        up = procs.rainbot("up", "--sim", "--no-twin", "--no-console", "--port", str(free_port()), "--run-dir",
                           str(run), *asked, name=f"up-x{speed:g}")
        wait_for(lambda run=run: (run / "bench.toml").exists(), 60, "the bench config written")
        assert load_config(run / "bench.toml").clock.scale == speed
        up.send_signal(signal.SIGTERM)
        assert up.wait(timeout=60) == 0, procs.log(f"up-x{speed:g}")
