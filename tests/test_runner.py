"""Protocol runs: validation, the dry run's findings, a real run with pause/resume/abort and an e-stop,
a SIGKILLed run resumed without repeating a transfer, and the RYB proof of concept."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from datetime import UTC, datetime

import pytest
from rainbot.services.bench.config import SimConfig
from rainbot.services.bench.simconfig import SIM_SPEED, sim_config
from rainbot.shared.model import read_toml

from .conftest import DRAWN_DECK, TRACK_REL, VOL_REL, at_sim_speed, dead_man_tripped, wait_for
from .test_pipette_bench import start_bench

ALL = ("gantry", "pipette", "sensor", "run")


def _toml(steps: list[dict], name: str = "test") -> str:
    out = [f'name = "{name}"', ""]
    for s in steps:
        out.append("[[steps]]")
        for k, v in s.items():
            out.append(f"{k} = {json.dumps(v)}")
        out.append("")
    return "\n".join(out)


def _svc(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rainbot", *args], capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL)


def _run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return _svc("run", *args, timeout=timeout)


def _records(path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def test_invalid_protocol_lists_every_problem_with_its_step(tmp_path):
    bench = tmp_path / "bench.toml"
    sim_config(tmp_path / "run").save(bench)
    bad = tmp_path / "bad.toml"
    bad.write_text(_toml([{"kind": "transfer", "source": "red", "destination": "mix", "volume_ul": -5},
                          {"kind": "stir", "seconds": 3},
                          {"kind": "mix"},
                          {"kind": "measure", "name": "m", "n": 0}]))
    out = _run(str(bad), "-c", str(bench), "--dry-run")
    assert out.returncode == 2
    for msg in ("step 1 (transfer): volume_ul: Input should be greater than 0", "step 2 (stir): unknown kind 'stir'",
                "step 3 (mix): seconds: Field required", "step 4 (measure): n: Input should be greater than"):
        assert msg in out.stderr, out.stderr
    assert "4 problem(s)" in out.stderr


def test_dry_run_reports_each_problem_with_its_step_and_nothing_runs(tmp_path):
    deck = read_toml(DRAWN_DECK)
    for lw in deck["labware"]:
        if lw["kind"] == "tiprack":
            lw["rows"], lw["columns"] = 1, 2  # 4 tips on the deck
    import tomli_w

    deck_path = tmp_path / "deck.toml"
    deck_path.write_bytes(tomli_w.dumps(deck).encode())
    bench = tmp_path / "bench.toml"
    sim_config(tmp_path / "run", deck=deck_path, router_port=1).save(bench)  # no router: nothing may be contacted
    proto = tmp_path / "p.toml"
    proto.write_text(_toml([
        {"kind": "transfer", "source": "red", "destination": "plate:A1", "volume_ul": 500},
        {"kind": "transfer", "source": "red", "destination": "plate:Z9", "volume_ul": 100},
        {"kind": "transfer", "source": "red", "destination": "plate:A2", "volume_ul": 50},
        {"kind": "transfer", "source": "yellow", "destination": "plate:A1", "volume_ul": 1500},
        {"kind": "transfer", "source": "nowhere", "destination": "mix", "volume_ul": 100},
        {"kind": "fill", "volume_ul": 20000},
        {"kind": "transfer", "source": "mix", "destination": "plate:B1", "volume_ul": 300},
        {"kind": "transfer", "source": "blue", "destination": "plate:B2", "volume_ul": 200},
        {"kind": "transfer", "source": "blue", "destination": "plate:B3", "volume_ul": 200},
        {"kind": "transfer", "source": "blue", "destination": "plate:B4", "volume_ul": 200},
        {"kind": "transfer", "source": "blue", "destination": "plate:B5", "volume_ul": 200},
        {"kind": "wait", "seconds": 60},
    ]))
    out = _run(str(proto), "-c", str(bench), "--dry-run")
    assert out.returncode == 2, out.stdout + out.stderr
    text = out.stdout
    assert "step 2 (transfer): [bad_input] plate has no well 'Z9'" in text
    assert "step 3 (transfer): [out_of_range] volume_ul: 50 uL is outside the pipette's range 100-1000 uL" in text
    assert "step 4 (transfer): [overflow] plate:A1 would overflow" in text
    assert "step 5 (transfer): [bad_input] unknown labware 'nowhere'" in text
    assert "step 6 (fill): [overflow] mix would overflow" in text
    assert "step 7 (transfer): [source_low] mix holds" in text  # the sensor vessel is empty: it would run dry
    assert "step 10 (transfer)" not in text  # the fourth and last tip
    assert "step 11 (transfer): [out_of_tips] out of tips" in text
    assert "nothing runs" in text
    bench_min, scale, wall_min = re.search(r"estimated duration ([\d.]+) min of bench time .*this bench runs at "
                                           r"x([\d.]+): ([\d.]+) min of wall time", text).groups()
    assert float(scale) == SIM_SPEED
    assert float(wall_min) == pytest.approx(float(bench_min) / SIM_SPEED, abs=0.06)
    assert "plate:A1" in text  # volumes per vessel after the steps

    ok = tmp_path / "ok.toml"
    ok.write_text(_toml([{"kind": "fill", "volume_ul": 1000}, {"kind": "transfer", "source": "red",
                                                                "destination": "mix", "volume_ul": 200}]))
    good = _run(str(ok), "-c", str(bench), "--dry-run")
    assert good.returncode == 0, good.stdout + good.stderr
    assert "mix: water 1000 uL, red 200 uL" in good.stdout


def _start_run(procs, path, proto, log, *extra):
    return procs.rainbot("run", str(proto), "-c", str(path), "--log", str(log), *extra, name=f"run-{time.time()}")


def _ctl(path, verb) -> subprocess.CompletedProcess:
    return _svc("run-ctl", verb, "-c", str(path), timeout=30)


@pytest.mark.slow
def test_a_run_started_with_a_tip_left_on_the_cone_discards_it_first_and_runs(procs, router, lab, tmp_path):
    """What a crashed earlier run left on the cone (a fleet campaign's cell begins each run afresh) goes to the
    waste before the first step: the cell was given up at its first pick_tip ("already holding a tip")."""
    path = at_sim_speed(router)
    start_bench(procs, path, lab, services=ALL)
    # An earlier run took the rack's last tip (booked on the deck) and ended with it on the cone.
    lab.live().do({"kind": "pick_up_tip", "tip": "tips:H12"})
    lab.live().close()
    assert lab.call("bench", "truth")["tip"] is not None
    proto = tmp_path / "p.toml"
    proto.write_text(_toml([{"kind": "transfer", "source": "red", "destination": "plate:A1", "volume_ul": 200}]))
    log = tmp_path / "run.jsonl"
    run = _start_run(procs, path, proto, log)
    assert run.wait(timeout=120) == 0
    recs = _records(log)
    assert [r["unit"] for r in recs if r["kind"] == "recovered"] == ["start"]
    truth = lab.call("bench", "truth")
    assert truth["tip"] is None and truth["volumes"]["plate:A1"]["red"] == pytest.approx(200, rel=VOL_REL)


@pytest.mark.slow
def test_an_estop_mid_dispense_books_what_reached_the_well_and_the_run_moves_only_the_rest(
        procs, router, lab, tmp_path):
    """An e-stop cuts a dispense short: the pipette books what its plunger pushed out before it stops, the
    recovery discards only what the tip still held, and the resumed transfer moves only what is missing (it
    moved the whole volume again: a well asked for 300 uL held 602)."""
    path, cfg = router
    # A slow plunger (a 30 s stroke of bench time, 0.75 s of wall time at x40): a dispense long enough to see
    # pressing and stop in, on a busy machine too.
    cfg.section("pipette").speed_mm_s = 1.0
    cfg.clock.scale = 40.0
    cfg.save(path)
    start_bench(procs, path, lab, services=ALL)
    proto = tmp_path / "p.toml"
    proto.write_text(_toml([{"kind": "transfer", "source": "red", "destination": "plate:A1", "volume_ul": 600}]))
    log = tmp_path / "run.jsonl"
    run = _start_run(procs, path, proto, log)
    wait_for(lambda: any(r.get("stage") == "aspirated" for r in _records(log)), 120, "aspirated")
    plunger = str(cfg.section("pipette").channels["plunger"])
    wait_for(lambda: lab.state("pipette").data["relays"][plunger], 60, "the dispense pressing")
    lab.estop()
    wait_for(lambda: lab.state("run").data["state"] == "waiting", 20, "waiting after the e-stop")
    held = lab.state("pipette").data["tip_volume_ul"]
    assert 0 < held < 600, held  # part of it is in the well: the plunger stopped mid-stroke
    in_well = lab.call("bench", "truth")["volumes"]["plate:A1"]["red"]
    assert in_well + held == pytest.approx(600, rel=VOL_REL), (in_well, held)  # the pipette's books are the truth
    assert _svc("reset", "all", "-c", str(path)).returncode == 0
    assert _ctl(path, "resume").returncode == 0
    assert run.wait(timeout=120) == 0
    recs = _records(log)
    recovered = next(r for r in recs if r["kind"] == "recovered")
    assert recovered["discarded_ul"] == pytest.approx(held)  # only what the tip still held went to the waste
    truth = lab.call("bench", "truth")["volumes"]
    assert truth["plate:A1"]["red"] == pytest.approx(600, rel=VOL_REL), truth["plate:A1"]  # not more, not less
    tracked = json.loads((tmp_path / "deck-state.json").read_text())["contents"]
    # The cut pulse is measured to the e-stop's all-off (the first off-frame of its channel, as the relay and the
    # world's plunger saw it), not to the pulse timer's own off-frame a moment later: what the pipette books is
    # what the plunger pushed out, to the actuator's own error (it was up to 23 uL over, at x40, under load).
    for well in ("plate:A1", "waste", "red"):
        for liquid, ul in truth[well].items():
            assert tracked.get(well, {}).get(liquid, 0.0) == pytest.approx(ul, rel=TRACK_REL, abs=5.0), (well, liquid)


@pytest.mark.slow
def test_real_run_pause_resume_estop_recovery_and_abort(procs, router, lab, tmp_path):
    path = at_sim_speed(router)
    start_bench(procs, path, lab, services=ALL)
    proto = tmp_path / "p.toml"
    steps = [{"kind": "transfer", "source": "red", "destination": f"plate:A{k}", "volume_ul": 300} for k in (1, 2, 3)]
    steps += [{"kind": "pause", "message": "check the plate"},
              {"kind": "transfer", "source": "red", "destination": "plate:A4", "volume_ul": 300},
              {"kind": "wait", "seconds": 600}]
    proto.write_text(_toml(steps))
    log = tmp_path / "run.jsonl"
    run = _start_run(procs, path, proto, log)
    wait_for(lambda: lab.state("run").data["state"] in ("starting", "running"), 20, "the run in hand")
    assert _ctl(path, "pause").returncode == 0
    wait_for(lambda: (st := lab.state("run")) is not None and st.data["state"] == "paused", 60, "paused")
    logged, resumed_at = len(_records(log)), datetime.now(UTC)  # the engine logs a unit's stages as it runs it
    assert _ctl(path, "resume").returncode == 0  # a command-line client's start-up: seconds paused
    wait_for(lambda: len(_records(log)) > logged, 60, "the run going on")
    after = [datetime.fromisoformat(r["ts"]) for r in _records(log)[logged:]]
    assert min(after) > resumed_at, after  # nothing was done while it was paused

    # An e-stop mid-transfer: the run waits for the operator; reset, resume: the transfer completes once.
    wait_for(lambda: any(r.get("stage") == "aspirated" and r["unit"] == "step 3" for r in _records(log)), 60, "step 3")
    lab.estop()
    wait_for(lambda: lab.state("run").data["state"] == "waiting", 20, "waiting after the e-stop")
    assert "e-stop" in lab.state("run").data["message"]
    refused = _ctl(path, "resume")  # the devices are still latched: refused, with the reason, and nothing changes
    assert refused.returncode == 2 and "gantry, pipette still latched" in refused.stderr, refused.stderr
    assert lab.state("run").data["state"] == "waiting"
    reset = _svc("reset", "all", "-c", str(path))
    assert reset.returncode == 0, reset.stderr
    assert "gantry     reset: printer restarted (FIRMWARE_RESTART); not homed" in reset.stdout, reset.stdout
    assert "pipette    reset: every relay off" in reset.stdout and "sensor" not in reset.stdout  # only the latched
    resumed = _ctl(path, "resume")
    assert resumed.returncode == 0 and "state=resuming" in resumed.stdout, resumed.stdout  # the state it led to
    wait_for(lambda: lab.state("run").data["message"] == "check the plate", 120, "the pause step")
    assert lab.state("run").data["waiting_for_operator"]
    _ctl(path, "resume")
    wait_for(lambda: lab.state("run").data.get("kind") == "wait", 120, "the wait step")
    assert _ctl(path, "abort").returncode == 0
    assert run.wait(timeout=60) == 3
    recs = _records(log)
    assert recs[-1]["kind"] == "finished" and recs[-1]["state"] == "aborted"
    assert {r["unit"] for r in recs if r["kind"] == "done"} == {f"step {k}" for k in (1, 2, 3, 4, 5)}
    vols = lab.call("bench", "truth")["volumes"]
    for k in (1, 2, 3, 4):
        assert vols[f"plate:A{k}"]["red"] == pytest.approx(300, rel=VOL_REL), vols  # step 3 not doubled nor lost


@pytest.mark.slow
def test_a_killed_run_service_holds_its_run_again_and_it_resumes_without_repeating_a_transfer(procs, router, lab,
                                                                                           tmp_path):
    """The run service SIGKILLed between the two dispenses of a transfer: the dead-man halts the actuators (the
    lease's holder is gone); restarted, the service holds the run again, refuses to resume it while the devices
    are latched, and after the reset the run moves only what had not arrived."""
    path = at_sim_speed(router)
    start_bench(procs, path, lab, services=("gantry", "pipette", "run"))
    service = next(p for p in procs.procs if p.args[3] == "run-service")
    proto = tmp_path / "p.toml"
    proto.write_text(_toml([{"kind": "transfer", "source": "blue", "destination": f"plate:B{k}", "volume_ul": 1200}
                            for k in (1, 2, 3)]))  # 1200 uL: two aspirations each
    log = tmp_path / "run.jsonl"
    run = _start_run(procs, path, proto, log)
    # Killed between the two dispenses of step 2: half of it is in plate:B2 already.
    wait_for(lambda: sum(1 for r in _records(log) if r.get("stage") == "dispensed" and r["unit"] == "step 2") == 1, 120,
             "step 2 half done")
    service.send_signal(signal.SIGKILL)
    service.wait(timeout=10)
    dead_man_tripped(lab, ("gantry", "pipette"))
    procs.rainbot("run-service", "--config", str(path), name="run-again")
    wait_for(lambda: "run" in lab.alive() and lab.state("run").data["state"] == "waiting", 30, "the run held again")
    assert "the run service restarted" in lab.state("run").data["message"]
    refused = _ctl(path, "resume")
    assert refused.returncode == 2 and "gantry, pipette still latched" in refused.stderr, refused
    assert _svc("reset", "all", "-c", str(path)).returncode == 0  # the operator, having looked at the bench
    assert _ctl(path, "resume").returncode == 0
    assert run.wait(timeout=300) == 0
    vols = lab.call("bench", "truth")["volumes"]
    for k in (1, 2, 3):
        assert vols[f"plate:B{k}"]["blue"] == pytest.approx(1200, rel=VOL_REL), (vols, _records(log))
    done = [int(r["unit"].split()[1]) for r in _records(log) if r["kind"] == "done"]
    assert sorted(done) == [1, 2, 3] and len(done) == 3
    state = json.loads((tmp_path / "deck-state.json").read_text())
    assert set(state["used"]) == set(lab.call("bench", "truth")["used_tips"])  # tracking = the world's racks
    for k in (1, 2, 3):
        assert state["contents"][f"plate:B{k}"]["blue"] == pytest.approx(vols[f"plate:B{k}"]["blue"], rel=TRACK_REL)
    assert state["contents"]["blue"]["blue"] == pytest.approx(vols["blue"]["blue"], rel=0.01)


@pytest.mark.slow
@pytest.mark.parametrize("blockage, ok", [(0.0, True), (0.4, False)])
def test_ryb_proof_of_concept(procs, router, lab, tmp_path, blockage, ok):
    path, cfg = router
    SimConfig.of(cfg).tip_blockage = blockage
    at_sim_speed(router)
    start_bench(procs, path, lab, services=ALL)
    log = tmp_path / "ryb.jsonl"
    out = _run("ryb-poc", "-c", str(path), "--log", str(log), timeout=600)
    assert out.returncode == (0 if ok else 4), out.stdout + out.stderr
    mae = float(out.stdout.split("mean absolute error")[1].split("pp")[0])
    rows = [r["ryb"] for r in _records(log) if r["kind"] == "result"]
    assert len(rows) == 7
    if ok:
        assert mae <= 2.0 and "within the 2 pp tolerance" in out.stdout, out.stdout
    else:
        assert mae > 2.0 and "ABOVE the 2 pp tolerance" in out.stdout, out.stdout  # not a wrong success


class _Bare:
    """A plan with nothing to do: the engine's documents are recorded by the test itself."""

    name = "bare"

    def bind(self, engine) -> None:
        pass

    def header(self) -> dict:
        return {}

    def check_log(self, start) -> None:
        pass

    def resume(self, records) -> None:
        pass

    def recovered(self, records) -> None:
        pass

    def size(self) -> int:
        return 0

    def units(self):
        return iter(())


def test_a_crashing_subscriber_is_logged_and_counted_and_cannot_turn_a_failed_check_into_a_pass(tmp_path, caplog):
    """Bluesky's dispatcher warns when a callback fails; so does the engine, and the verdict is the log's."""
    from rainbot.lab.engine import Engine
    from rainbot.lab.plans.protocol.runner import RybVerdict, ryb_check
    from rainbot.services.run.cli import exit_code
    from rainbot.services.run.service import RunService

    log = tmp_path / "run.jsonl"
    engine = Engine(RunService(sim_config(tmp_path / "run")), None, _Bare(), log)  # its host, never started
    said, seen = [], []

    def crashing(doc) -> None:
        raise RuntimeError("a renderer's bug")

    for fn in (crashing, RybVerdict(2.0, say=said.append), seen.append):
        engine.subscribe(fn)
    with caplog.at_level("ERROR", logger="rainbot.engine"):
        engine.record({"kind": "result", "unit": "step 1", "name": "mix", "ryb": {
            "name": "mix", "measured": {"r": 40.0}, "expected": {"r": 45.0}, "error_pp": {"r": -5.0}}})
        engine.record({"kind": "done", "unit": "step 1"})
        engine.record({"kind": "summary", "log": str(log)})
    assert engine.subscriber_errors == 3 and engine.state_data()["subscriber_errors"] == 3
    assert [r.levelname for r in caplog.records] == ["ERROR"] * 3 and "RuntimeError" in caplog.text
    assert [d["kind"] for d in seen] == ["result", "done", "summary"]  # the others still told
    assert said == ["RYB: 1 measurements, mean absolute error 5.00 pp, ABOVE the 2 pp tolerance: check the "
                    "pipetting (tips, calibration) and the references"]
    # How the run ended, as the run service reports it: its RYB check read from the log, which no subscriber can
    # make a pass.
    def ended(state: str, tolerance: float) -> dict:
        return {"state": state, "ryb": ryb_check(log, tolerance).__dict__}

    assert exit_code(ended("done", 2.0)) == 4
    assert exit_code(ended("done", 6.0)) == 0 and exit_code(ended("aborted", 6.0)) == 3


@pytest.mark.slow
def test_the_deck_refilled_while_a_run_waits_or_while_it_is_stopped_stays_refilled_when_it_goes_on(
        procs, router, lab, tmp_path):
    """A protocol that stops for fresh tip racks. Refilled while it waits (`deck refill-tips` goes to the run in
    hand, which logs it), its run service killed and restarted: the refill stands. Refilled while the run is
    stopped (aborted, in the history), then resumed: it stands too. `deck reset` is refused while a run is live.
    Each refill is the person's at the simulated bench too: the racks there are full again."""
    path = at_sim_speed(router)
    start_bench(procs, path, lab, services=("gantry", "pipette", "run"))
    proto = tmp_path / "p.toml"
    proto.write_text(_toml([{"kind": "transfer", "source": "red", "destination": "plate:C1", "volume_ul": 100},
                            {"kind": "pause", "message": "put fresh tip racks in"},
                            {"kind": "transfer", "source": "red", "destination": "plate:C2", "volume_ul": 100}]))
    state_file = tmp_path / "deck-state.json"

    def at_the_pause() -> None:
        wait_for(lambda: (st := lab.state("run")) is not None and st.data["message"] == "put fresh tip racks in"
                 and st.data["waiting_for_operator"], 120, "the pause step")

    for how in ("live", "stopped"):
        log = tmp_path / f"run-{how}.jsonl"
        run = _start_run(procs, path, proto, log)
        at_the_pause()
        first = json.loads(state_file.read_text())["used"]
        assert len(first) == 1  # step 1's tip
        if how == "live":
            reset = _svc("deck", "reset", "-c", str(path))
            assert reset.returncode == 2 and "a run is live and owns the deck" in reset.stderr, reset
            refill = _svc("deck", "refill-tips", "-c", str(path))
            assert refill.returncode == 0 and "1 tips fresh again" in refill.stdout, refill
            assert "booked it in its log" in refill.stdout
            assert [r["freed"] for r in _records(log) if r["kind"] == "deck"] == [1]
            service = next(p for p in procs.procs if p.args[3] == "run-service" and p.poll() is None)
            service.send_signal(signal.SIGKILL)
            service.wait(timeout=10)
            dead_man_tripped(lab, ("gantry", "pipette"))
            procs.rainbot("run-service", "--config", str(path), name=f"run-{how}-again")
            wait_for(lambda: "run" in lab.alive() and lab.state("run").data["state"] == "waiting", 30, "held again")
            assert _svc("reset", "all", "-c", str(path)).returncode == 0
            assert _ctl(path, "resume").returncode == 0  # the restart's hold
        else:
            assert _ctl(path, "abort").returncode == 0
            assert run.wait(timeout=60) == 3
            refill = _svc("deck", "refill-tips", "-c", str(path))
            assert refill.returncode == 0 and json.loads(state_file.read_text())["used"] == [], refill
            run = _start_run(procs, path, proto, log, "--resume", str(log))
        wait_for(lambda: lab.call("bench", "truth")["used_tips"] == [], 10, "the simulated racks full again")
        at_the_pause()  # the pause step was not done: it asks again
        assert _ctl(path, "resume").returncode == 0
        assert run.wait(timeout=300) == 0
        assert {r["unit"] for r in _records(log) if r["kind"] == "done"} == {"step 1", "step 2", "step 3"}
        used = json.loads(state_file.read_text())["used"]
        assert used == first, used  # the refilled racks' first tip went to step 3: none is marked used twice
        assert set(used) == set(lab.call("bench", "truth")["used_tips"])  # and the bench took that very tip
        assert _svc("deck", "refill-tips", "-c", str(path)).returncode == 0  # for the next round
    vols = lab.call("bench", "truth")["volumes"]
    assert vols["plate:C2"]["red"] == pytest.approx(200, rel=VOL_REL), vols  # step 3 of both runs, once each
