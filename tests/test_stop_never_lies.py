"""The stop never lies: an e-stop's answer names every actuator that did not latch, the latch survives a
crash, and a dead, hung or unplugged service cannot leave its hardware running (checked against the
simulated bench's truth)."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import pytest
from rainbot.shared.errors import EStopped, Refused
from rainbot.shared.jsonlog import JsonLog

from .conftest import DRAWN_DECK, TRACK_REL, VOL_REL, start_long_move, wait_for
from .test_pipette_bench import start_bench


def _cli(path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rainbot", *args, "--config", str(path)], capture_output=True,
                          text=True, timeout=60, stdin=subprocess.DEVNULL)


@pytest.mark.slow  # several processes (or key generation): the full suite's, not the editing tier's
def test_estop_and_status_name_a_declared_actuator_that_is_not_running(procs, router, lab):
    path, _ = router  # the bench config declares gantry, pipette and sensor
    start_bench(procs, path, lab, services=("pipette",))
    out = _cli(path, "estop")
    assert out.returncode == 1, out.stdout
    assert "pipette    latched" in out.stdout
    assert "bench      confirmed" in out.stdout and "not an actuator" in out.stdout
    assert "gantry     NOT CONFIRMED: gantry not running: the printer may still be moving; use the printer's own " \
           "stop" in out.stdout
    assert "E-STOP NOT CONFIRMED by: gantry" in out.stdout
    status = _cli(path, "status")
    assert status.returncode == 1
    assert "gantry     DOWN" in status.stdout and "sensor     DOWN" in status.stdout
    assert "pipette    ESTOPPED (e-stop" in status.stdout


@pytest.mark.slow  # several processes (or key generation): the full suite's, not the editing tier's
def test_the_latch_survives_a_kill_and_an_unclean_end_starts_latched(procs, router, lab):
    path, _ = router
    procs.rainbot("bench", "--config", str(path), name="bench")
    wait_for(lambda: "bench" in lab.alive(), 20, "bench")

    def launch():
        p = procs.rainbot("pipette", "--config", str(path), name=f"pipette-{time.time()}")
        wait_for(lambda: "pipette" in lab.alive() and lab.state("pipette") is not None, 20, "pipette")
        return p

    p = launch()
    lab.pipette.stir("on")
    assert lab.estop().acks["pipette"].latched
    p.kill()  # latched, then killed: it must come back latched, and say why
    p.wait(5)
    wait_for(lambda: "pipette" not in lab.alive(), 5, "pipette gone")
    p = launch()
    st = lab.state("pipette")
    assert st.estopped and "e-stop" in st.latched_why
    with pytest.raises(EStopped):
        lab.pipette.stir("on")
    assert lab.call("bench", "truth")["stirring"] is False
    lab.reset("pipette")
    lab.pipette.stir("on")
    p.kill()  # not latched, but killed: nobody knows what it left on
    p.wait(5)
    wait_for(lambda: "pipette" not in lab.alive(), 5, "pipette gone")
    p = launch()
    st = lab.state("pipette")
    assert st.estopped and "did not shut down cleanly" in st.latched_why
    assert lab.call("bench", "truth")["stirring"] is False  # driven safe at start, latched or not
    lab.reset("pipette")
    p.send_signal(signal.SIGTERM)  # a clean stop: it comes back unlatched
    assert p.wait(10) == 0
    wait_for(lambda: "pipette" not in lab.alive(), 5, "pipette gone")
    launch()
    assert not lab.state("pipette").estopped


def _supervised(tmp_path: Path, speed: float | None = None):
    """A whole simulated bench under the `up` supervisor (the same code), stopped by PID at the end; at the
    simulator's own speed unless given."""
    from rainbot.services.bench.harness import simulated_bench
    from rainbot.services.bench.simconfig import sim_config
    from rainbot.shared.ports import free_port

    cfg = sim_config(tmp_path / "run", router_port=free_port(), speed=speed, deck=DRAWN_DECK)
    return simulated_bench(cfg, tmp_path, watch=True)


@pytest.fixture
def supervised(tmp_path):
    """x20: a long move at 5-20 mm/s outlasts what these tests do to the bench while it runs."""
    with _supervised(tmp_path, 20.0) as bench:
        yield bench


def _events(sup, name: str, kind: str) -> list:
    return [e for e in sup.events if e.name == name and e.kind == kind]


@pytest.mark.slow
def test_a_killed_gantry_leaves_no_printer_moving_and_comes_back_latched(supervised):
    sup, lab, _path = supervised
    th = start_long_move(lab, speed=5.0)
    gantry = next(c for c in sup.children if c.name == "gantry")
    t_kill = time.monotonic()
    gantry.proc.kill()
    wait_for(lambda: lab.call("bench", "truth")["printer_state"] == "shutdown", 2, "the printer stopped")
    stopped_after = time.monotonic() - t_kill
    assert stopped_after < 0.5, stopped_after  # the guardian's M112, not the look-ahead running out
    truth = lab.call("bench", "truth")  # stopped where it was, nothing left queued to move it
    assert truth["printer_queued_s"] == 0 and truth["position"][0] < 400, truth
    # The supervisor notes the halt once the guardian's call returns, which can be after the printer stopped.
    wait_for(lambda: _events(sup, "gantry", "halted"), 10, "the supervisor's note of the halt")
    assert "M112" in _events(sup, "gantry", "halted")[0].detail
    wait_for(lambda: "gantry" in lab.alive() and lab.state("gantry") is not None, 20, "the gantry restarted")
    st = lab.state("gantry")
    assert st.estopped and "guardian" in st.latched_why
    with pytest.raises(EStopped):
        lab.gantry.home()
    lab.reset("gantry")  # FIRMWARE_RESTART: then it must home again
    with pytest.raises(Refused, match="not homed"):
        lab.gantry.move_to(10, 10, 400)
    lab.gantry.home()
    th.join(10)


@pytest.mark.slow
def test_a_hung_pipette_is_killed_its_relays_dropped_and_it_restarts_latched(supervised):
    sup, lab, _ = supervised
    lab.pipette.stir("on")
    assert lab.call("bench", "truth")["stirring"] is True
    pipette = next(c for c in sup.children if c.name == "pipette")
    pipette.proc.send_signal(signal.SIGSTOP)  # alive by liveliness, answering nothing
    wait_for(lambda: _events(sup, "pipette", "hung"), 10, "the supervisor finds it hung")
    wait_for(lambda: lab.call("bench", "truth")["stirring"] is False, 5, "its relays dropped by the guardian")
    wait_for(lambda: "pipette" in lab.alive() and (st := lab.state("pipette")) is not None and st.estopped, 20,
             "restarted, latched")
    lab.reset("pipette")
    lab.pipette.stir("off")


@pytest.mark.slow
def test_a_crashed_router_is_restarted_and_every_service_reconnects(supervised):
    sup, lab, _ = supervised
    router = next(c for c in sup.children if c.name == "router")
    router.proc.kill()
    wait_for(lambda: _events(sup, "router", "restarted"), 10, "router restarted")
    t_restart = _events(sup, "router", "restarted")[0].t
    wait_for(lambda: {"gantry", "pipette", "sensor", "bench"} <= lab.alive(), 10, "services back")
    back_after = time.monotonic() - t_restart
    assert back_after < 2.0, back_after
    assert not lab.state("pipette").estopped  # nothing was killed: no latch
    assert lab.gantry.home() == pytest.approx([0, 0, 505])


@pytest.mark.slow
def test_an_unplugged_printer_and_relay_board_fault_are_made_safe_and_need_a_reset(supervised):
    _sup, lab, _ = supervised
    th = start_long_move(lab, speed=20.0)
    lab.call("bench", "inject", unplug="klipper", unplug_s=1.5)
    wait_for(lambda: (st := lab.state("gantry")).estopped and "link" in (st.fault or ""), 5, "link lost")
    wait_for(lambda: "back" in (lab.state("gantry").fault or ""), 15, "reconnected")
    assert lab.call("bench", "truth")["printer_state"] == "shutdown"  # made safe once back: M112
    with pytest.raises(EStopped):
        lab.gantry.move_to(10, 10, 400)
    lab.reset("gantry")
    lab.gantry.home()
    th.join(10)
    lab.pipette.stir("on")
    lab.call("bench", "inject", unplug="relay", unplug_s=1.5)
    assert lab.call("bench", "truth")["stirring"] is False  # its relays dropped with the board's power
    wait_for(lambda: (st := lab.state("pipette")).estopped and "link" in (st.fault or ""), 5, "relay link lost")
    wait_for(lambda: "back" in (lab.state("pipette").fault or ""), 15, "relay board back")
    lab.reset("pipette")
    lab.pipette.stir("off")


def _toml(steps: list[dict]) -> str:
    import json

    out = ['name = "faults"', ""]
    for s in steps:
        out += ["[[steps]]", *(f"{k} = {json.dumps(v)}" for k, v in s.items()), ""]
    return "\n".join(out)


def _run_state(lab) -> dict:
    st = lab.state("run")
    return st.data if st is not None else {}


def _kill_and_recover(sup, lab, path, name: str, latched: bool) -> None:
    """Kill `name` now; the supervisor restarts it; the run waits; the operator resets and resumes."""
    child = next(c for c in sup.children if c.name == name)
    n_restarts = len(_events(sup, name, "restarted"))
    child.proc.kill()
    wait_for(lambda: _run_state(lab).get("state") == "waiting", 60, f"the run waiting after {name} died")
    wait_for(lambda: len(_events(sup, name, "restarted")) > n_restarts and name in lab.alive()
             and lab.state(name) is not None, 30, f"{name} restarted")
    assert lab.state(name).estopped is latched
    refused = _cli(path, "run-ctl", "resume")  # not while it is latched
    if latched:
        assert refused.returncode == 2 and f"{name} still latched" in refused.stderr, refused.stderr
        assert _run_state(lab).get("state") == "waiting"
        lab.reset(name)
        wait_for(lambda: _run_state(lab).get("state") == "waiting", 30, "still waiting")
        assert _cli(path, "run-ctl", "resume").returncode == 0
    wait_for(lambda: _run_state(lab).get("state") == "running", 30, "running again")


@pytest.mark.slow
def test_a_protocol_run_survives_each_service_killed_mid_run_and_the_deck_stays_true(supervised, tmp_path, procs):
    import json

    sup, lab, path = supervised
    proto = tmp_path / "p.toml"
    proto.write_text(_toml([
        {"kind": "fill", "volume_ul": 1000},
        {"kind": "blank", "n": 5},
        {"kind": "transfer", "source": "red", "destination": "plate:A1", "volume_ul": 1200},
        {"kind": "mix", "seconds": 60},
        {"kind": "measure", "name": "m", "n": 60},
        {"kind": "transfer", "source": "yellow", "destination": "plate:A2", "volume_ul": 600},
    ]))
    log = tmp_path / "run.jsonl"
    run = procs.rainbot("run", str(proto), "-c", str(path), "--log", str(log), name="run")
    records = lambda: [json.loads(x) for x in log.read_text().splitlines()] if log.exists() else []  # noqa: E731
    # The gantry, in the middle of the first transfer's moves.
    wait_for(lambda: any(r.get("stage") == "tip" and r["unit"] == "step 3" for r in records()), 60, "transfer started")
    wait_for(lambda: (st := lab.state("gantry")) is not None and st.data["moving"], 30, "gantry moving")
    _kill_and_recover(sup, lab, path, "gantry", latched=True)
    # The pipette, while it stirs.
    wait_for(lambda: _run_state(lab).get("step") == 4 and lab.call("bench", "truth")["stirring"], 120, "stirring")
    _kill_and_recover(sup, lab, path, "pipette", latched=True)
    assert _events(sup, "pipette", "halted")
    # The sensor, while it measures.
    wait_for(lambda: _run_state(lab).get("step") == 5, 120, "measuring")
    time.sleep(0.3)
    _kill_and_recover(sup, lab, path, "sensor", latched=False)
    assert run.wait(timeout=240) == 0, (tmp_path / "run.log").read_text()[-3000:]
    done = sorted(int(r["unit"].split()[1]) for r in records() if r["kind"] == "done")
    assert done == [1, 2, 3, 4, 5, 6]
    assert sum(1 for r in records() if r["kind"] == "result" and r["name"] == "m") == 1  # measured once
    truth = lab.call("bench", "truth")["volumes"]
    assert truth["plate:A1"]["red"] == pytest.approx(1200, rel=VOL_REL)  # not repeated, not lost
    assert truth["plate:A2"]["yellow"] == pytest.approx(600, rel=VOL_REL)
    tracked = json.loads((tmp_path / "deck-state.json").read_text())["contents"]
    for well, contents in truth.items():  # every vessel, the waste included: the tracked deck is the truth
        for liquid, ul in contents.items():
            assert tracked.get(well, {}).get(liquid, 0.0) == pytest.approx(ul, rel=TRACK_REL, abs=2.0), (well, liquid)


@pytest.mark.slow
def test_a_campaign_pauses_survives_a_killed_pipette_aborts_and_resumes_from_its_log(tmp_path):
    """The same engine as a protocol run: run-ctl pause and resume, a failure that waits for the operator,
    abort, and --resume LOG, with no experiment lost or repeated and the deck's tracking true."""
    import json

    with _supervised(tmp_path) as (sup, lab, path):
        camp = tmp_path / "campaign.toml"
        spec = {"target_formulation": [4, 3, 4, 2], "budget": 5, "batch": 2, "n_init": 2, "seed": 3, "readings": 3,
                "stir_s": 5.0, "rinse_ul": 1000.0}
        camp.write_text("\n".join(f"{k} = {json.dumps(v)}" for k, v in spec.items()) + "\n")
        out = tmp_path / "out"
        log = out / "campaign.jsonl"
        obs = lambda: [json.loads(x) for x in log.read_text().splitlines() if '"observation"' in x] \
            if log.exists() else []  # noqa: E731
        args = [sys.executable, "-m", "rainbot", "ceid", "campaign", str(camp), "-c", str(path), "--out", str(out)]
        run = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               stdin=subprocess.DEVNULL)
        try:
            wait_for(lambda: len(obs()) >= 1, 240, "one observation")
            assert _cli(path, "run-ctl", "pause").returncode == 0
            wait_for(lambda: _run_state(lab).get("state") == "paused", 120, "paused at the next experiment")
            cell_log = Path(next(r["log"] for r in JsonLog(log).read() if r["kind"] == "cell_run"))
            logged, resumed_at = len(JsonLog(cell_log).read()), datetime.now(UTC)  # its engine logs each stage it runs
            resumed = _cli(path, "run-ctl", "resume")
            assert resumed.returncode == 0 and re.search(r"state=(resuming|running)", resumed.stdout), resumed.stdout
            wait_for(lambda: lab.call("bench", "truth")["tip"] is not None, 60, "a transfer under way")
            wait_for(lambda: len(JsonLog(cell_log).read()) > logged, 60, "the transfer in the cell's log")
            after = [datetime.fromisoformat(r["ts"]) for r in JsonLog(cell_log).read()[logged:]]
            assert min(after) > resumed_at, after  # nothing was done while it was paused
            _kill_and_recover(sup, lab, path, "pipette", latched=True)  # it waits for the operator, as a run does
            assert _cli(path, "run-ctl", "abort").returncode == 0
            output = run.communicate(timeout=240)[0]
        finally:
            run.kill()
        assert run.returncode == 3 and "--resume" in output, output  # aborted, and says how to go on
        before = [tuple(o["candidate"]) for o in obs()]
        assert len(before) < 5
        res = subprocess.run([*args, "--resume", str(log)], capture_output=True, text=True, timeout=400,
                             stdin=subprocess.DEVNULL)
        assert res.returncode == 0, res.stdout + res.stderr
        after = obs()
        assert [tuple(o["candidate"]) for o in after][:len(before)] == before
        assert [o["trial"] for o in after] == [1, 2, 3, 4, 5] and len({tuple(o["candidate"]) for o in after}) == 5
        truth = lab.call("bench", "truth")["volumes"]
        tracked = json.loads((tmp_path / "deck-state.json").read_text())["contents"]
        for well, contents in truth.items():  # the liquid the stop left in the tip was booked to the waste
            for liquid, ul in contents.items():
                assert tracked.get(well, {}).get(liquid, 0.0) == pytest.approx(ul, rel=TRACK_REL, abs=2.0), \
                    (well, liquid)
