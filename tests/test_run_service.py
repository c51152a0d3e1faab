"""The run service: the bench owns its runs and its deck. A run outlives the process that submitted it; a live
script that dies pauses its run at the unit in hand; one bench per key (a second service, or a second `up` on a
taken port, is refused and leaves nothing on the bus); the queue's verbs over the bus in JSON; the deck's one
writer, whose refill and reset the simulated bench plays; a reading that did not see the dye stops the run; the
run's states are a table."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rainbot.shared.ports import free_port, port_open

from .conftest import TRACK_REL, at_sim_speed, bench_truth, wait_for
from .test_pipette_bench import start_bench

ALL = ("gantry", "pipette", "sensor", "run")


def _svc(*args: str, timeout: float = 120, **env: str) -> subprocess.CompletedProcess:
    import os

    return subprocess.run([sys.executable, "-m", "rainbot", *args], capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL, env={**os.environ, **env})


def _toml(steps: list[dict], name: str = "test") -> str:
    out = [f'name = "{name}"', ""]
    for s in steps:
        out.append("[[steps]]")
        out += [f"{k} = {json.dumps(v)}" for k, v in s.items()]
        out.append("")
    return "\n".join(out)


def _agree(lab, truth: dict) -> None:
    """The tracked deck (the run service's, as a client sees it) and the simulator's truth: tips exactly, every
    well's volume within the actuator's own error."""
    lab.reload_deck()
    deck = lab.deck
    assert sorted(deck.used_tips) == sorted(truth["used_tips"])
    tracked = deck.volumes()
    for ref in set(tracked) | set(truth["volumes"]):
        a, b = sum(tracked.get(ref, {}).values()), sum(truth["volumes"].get(ref, {}).values())
        assert a == pytest.approx(b, rel=TRACK_REL, abs=2.0), (ref, tracked.get(ref), truth["volumes"].get(ref))


def _ended(lab, item: str, timeout: float) -> dict:
    wait_for(lambda: lab.run.item(item)["state"] not in ("queued", "running"), timeout, f"run {item} to end")
    return lab.run.item(item)


# ----------------------------------------------------------------- the state machine
def test_the_run_states_are_a_table_and_an_illegal_move_is_refused_named_and_logged(tmp_path, caplog):
    from rainbot.lab.engine import Engine
    from rainbot.lab.states import FINISHED, TRANSITIONS, IllegalTransition, RunState, check
    from rainbot.services.bench.simconfig import sim_config
    from rainbot.services.run.service import RunService

    from .test_runner import _Bare

    assert set(TRANSITIONS) == set(RunState)
    for state in FINISHED:
        assert TRANSITIONS[state] == frozenset()  # an ended run stays ended
    assert check(RunState.PAUSED, RunState.RESUMING) == RunState.RESUMING
    with caplog.at_level("ERROR", logger="rainbot.engine"), pytest.raises(IllegalTransition) as exc:
        check(RunState.PAUSED, RunState.RUNNING)  # a paused run goes on only through resuming (recovery first)
    assert exc.value.code == "illegal_transition" and "from paused to running" in exc.value.message
    assert "resuming" in exc.value.message and "from paused to running" in caplog.text
    engine = Engine(RunService(sim_config(tmp_path / "run")), None, _Bare(), tmp_path / "run.jsonl")
    assert engine.state == RunState.STARTING
    engine._set(RunState.RUNNING)
    engine._set(RunState.DONE)
    with pytest.raises(IllegalTransition, match="none: it is final"):
        engine._set(RunState.RUNNING)
    assert engine.state == RunState.DONE  # refused: the state is as it was


# ----------------------------------------------------------------- a run outlives its submitter
PROTOCOL = [{"kind": "transfer", "source": "red", "destination": "plate:A1", "volume_ul": 300},
            {"kind": "transfer", "source": "blue", "destination": "plate:A2", "volume_ul": 400},
            {"kind": "transfer", "source": "yellow", "destination": "plate:A3", "volume_ul": 500},
            {"kind": "transfer", "source": "red", "destination": "plate:A4", "volume_ul": 600}]


@pytest.mark.slow  # a bench, its services and a follower killed mid-run
def test_a_protocol_goes_on_when_the_process_that_submitted_it_is_killed(procs, router, lab, tmp_path):
    path = at_sim_speed(router)
    start_bench(procs, path, lab, services=("gantry", "pipette", "run"))
    proto = tmp_path / "p.toml"
    proto.write_text(_toml(PROTOCOL))
    follower = procs.rainbot("run", str(proto), "-c", str(path), name="follower")
    wait_for(lambda: lab.run.state().get("step", 0) >= 2, 90, "the run to reach its second step")
    item = lab.run.state()["item"]
    follower.send_signal(signal.SIGKILL)
    follower.wait(10)
    ended = _ended(lab, item, 120)
    assert ended["state"] == "done", ended
    truth = bench_truth(lab)
    for well, ul in (("A1", 300), ("A2", 400), ("A3", 500), ("A4", 600)):
        assert sum(truth["volumes"][f"plate:{well}"].values()) == pytest.approx(ul, rel=0.02)
    _agree(lab, truth)
    assert "queued next as" in procs.log("follower")  # it had submitted, and was killed following


@pytest.mark.slow  # a bench, its services and a PyLabRobot script killed mid-run
def test_a_killed_plr_script_pauses_its_run_and_the_operator_finishes_it_with_no_double_dispense(procs, router, lab,
                                                                                                 tmp_path):
    path = at_sim_speed(router)
    start_bench(procs, path, lab, services=("gantry", "pipette", "run"))
    marks = tmp_path / "marks"
    script = tmp_path / "script.py"
    script.write_text(f'''
import asyncio, pathlib, sys
from pylabrobot.liquid_handling import LiquidHandler
from rainbot.plr import RainbotBackend

config, marks = {str(path)!r}, pathlib.Path({str(marks)!r})

async def main():
    lh = LiquidHandler(backend=RainbotBackend(config), deck=RainbotBackend.deck_for(config))
    await lh.setup()
    tips, plate = lh.deck.get_resource("tips"), lh.deck.get_resource("plate")
    red = lh.deck.get_resource("red")
    await lh.pick_up_tips(tips["A1"])
    await lh.aspirate([red], vols=[300])
    await lh.dispense(plate["A1"], vols=[300])
    await lh.discard_tips()
    await lh.pick_up_tips(tips["A2"])
    await lh.aspirate([red], vols=[400])
    marks.write_text("aspirated")
    await lh.dispense(plate["A2"], vols=[400])
    marks.write_text("dispensed")
    await asyncio.sleep(3600)

asyncio.run(main())
''')
    plr = procs.start([sys.executable, str(script)], "plr")
    wait_for(lambda: marks.exists(), 120, "the script's second aspiration")
    plr.send_signal(signal.SIGKILL)  # mid-run: its dispense sent or about to be
    plr.wait(10)
    wait_for(lambda: lab.run.state().get("state") == "paused", 30, "the run to pause")
    st = lab.run.state()
    assert "its client" in st["message"] and "went silent" in st["message"], st
    before = bench_truth(lab)
    time.sleep(2.0)  # nothing moves while it waits for the operator
    after = bench_truth(lab)
    assert after["position"] == before["position"] and after["relays_switched_on"] == before["relays_switched_on"]
    assert after["volumes"] == before["volumes"]
    out = _svc("run-ctl", "resume", "-c", str(path), timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
    ended = _ended(lab, st["item"], 60)
    assert ended["state"] == "aborted" and "its client went silent" in ended["note"], ended
    truth = bench_truth(lab)
    assert truth["tip"] is None  # the cone was cleared into the waste
    assert sum(truth["volumes"]["plate:A1"].values()) == pytest.approx(300, rel=0.02)
    a2 = sum(truth["volumes"].get("plate:A2", {}).values())
    assert a2 == pytest.approx(400, rel=0.02) or a2 < 1.0, truth["volumes"]  # the dispense in hand finished, or
    # never began (then the tip's 400 uL went to the waste): never twice
    _agree(lab, truth)


# ----------------------------------------------------------------- one bench per key
@pytest.mark.slow  # two copies of one service on one bus
def test_a_second_service_under_a_key_already_alive_refuses_to_start_naming_the_first(procs, bare_router, lab):
    path, _cfg = bare_router
    first = procs.start([sys.executable, "-m", "tests.support.actuator", "--config", str(path), "--name", "act1"],
                        "act1")
    wait_for(lambda: "act1" in lab.alive(), 20, "the first act1")
    second = procs.start([sys.executable, "-m", "tests.support.actuator", "--config", str(path), "--name", "act1"],
                         "act1-again")
    assert second.wait(30) != 0
    said = procs.log("act1-again")
    assert "act1 of cell 'bench' is already running (on host" in said and f"pid {first.pid})" in said, said
    assert first.poll() is None and lab.state("act1").pid == first.pid  # the first one untouched


@pytest.mark.slow  # two simulated benches asked for on one port
def test_a_second_up_on_a_taken_port_exits_2_and_nothing_of_it_is_on_the_bus(procs, tmp_path):
    from rainbot.lab import Lab
    from rainbot.shared.config import load_config

    port = free_port()
    procs.rainbot("up", "--sim", "--port", str(port), "--run-dir", str(tmp_path / "one"), "--no-twin",
                  "--no-console", name="up1")
    config = tmp_path / "one" / "bench.toml"
    wait_for(port_open(f"tcp/127.0.0.1:{port}"), 30, "the first bench's router")
    with Lab.connect(load_config(config)) as lab:
        wait_for(lambda: {"bench", *ALL} <= lab.alive(), 90, "the first bench")
        tokens = lambda: sorted(str(r.ok.key_expr) for r in lab.session.liveliness().get("rainbot/**", timeout=1.0)  # noqa: E731
                                if r.ok is not None)
        seen = tokens()
        second = _svc("up", "--sim", "--port", str(port), "--run-dir", str(tmp_path / "two"), "--no-twin",
                      "--no-console", timeout=60, RAINBOT_CONFIG=str(config))
        assert second.returncode == 2, second.stdout + second.stderr
        assert f"the router's port tcp/127.0.0.1:{port} is taken" in second.stderr
        assert "nothing was started" in second.stderr
        assert f"ignoring RAINBOT_CONFIG={config}" in second.stderr  # said, not silently used
        assert not (tmp_path / "two" / "bench.toml").exists()  # nothing written either
        again = _svc("up", "--sim", "--port", str(free_port()), "--run-dir", str(tmp_path / "one"), "--no-twin",
                     "--no-console", timeout=60)
        assert again.returncode == 2 and "is another simulated bench's" in again.stderr, again.stderr
        assert tokens() == seen  # one of each, the first bench's
        status = _svc("status", "-c", str(config))
        assert status.returncode == 0 and len(status.stdout.strip().splitlines()) == len(seen), status.stdout


# ----------------------------------------------------------------- the queue, the deck, the senses
@pytest.mark.slow  # a bench and its services: the queue driven in plain JSON, the deck's verbs played by the bench
def test_the_queue_in_json_and_the_deck_one_writer_whose_refill_and_reset_the_bench_plays(procs, router, lab,
                                                                                          tmp_path):
    from rainbot.shared.bus import open_session

    path = at_sim_speed(router)
    _path, cfg = router
    start_bench(procs, path, lab, services=("gantry", "pipette", "run"))
    session = open_session(cfg.zenoh)

    def get(verb: str, **args) -> dict:
        """A run service verb as any Zenoh tool sends it: plain JSON, the reply in JSON."""
        payload = json.dumps({"v": 1, "op": "t", "args": args}).encode()
        for reply in session.get(f"rainbot/bench/run/cmd/{verb}", payload=payload, timeout=15.0):
            body = (reply.ok or reply.err).payload.to_bytes()
            assert body.lstrip().startswith(b"{")
            return {"ok": reply.ok is not None, **json.loads(body)}
        raise AssertionError("no reply")

    try:
        held = get("hold")
        assert held["ok"] and held["result"]["held"] is True
        proto = {"name": "two", "steps": [{"kind": "transfer", "source": "red", "destination": "plate:B1",
                                           "volume_ul": 200}]}
        items = [get("submit", protocol={**proto, "name": f"run {i}"}, digest="d", source="x.toml")["result"]["item"]
                 for i in range(3)]
        bad = get("submit", protocol={"name": "bad", "steps": [{"kind": "transfer", "volume_ul": -1}]}, digest="d")
        assert not bad["ok"] and bad["code"] == "bad_input" and "step 1 (transfer)" in bad["message"]
        assert [i["item"] for i in get("queue")["result"]["queue"]] == items
        assert get("move", item=items[2], to=0)["result"]["position"] == 0
        gone = get("remove", item=items[1])
        assert gone["ok"] and gone["result"]["item"]["state"] == "removed"
        refused = get("remove", item="0000000000")
        assert not refused["ok"] and refused["field"] == "item"
        assert [i["item"] for i in get("queue")["result"]["queue"]] == [items[2], items[0]]
        wrong = get("deck", action="teleport")
        assert not wrong["ok"] and wrong["field"] == "args.action"
        assert get("start")["ok"]
        for it in (items[2], items[0]):
            assert _ended(lab, it, 90)["state"] == "done"
        history = get("history", limit=5)["result"]["history"]
        assert [h["item"] for h in history[:3]] == [items[0], items[2], items[1]]
        assert get("clear", what="history")["result"]["cleared"] >= 3 and get("history")["result"]["history"] == []
    finally:
        session.close()

    truth = bench_truth(lab)
    assert len(truth["used_tips"]) == 2
    _agree(lab, truth)
    # The deck's one writer: a view refuses to be written; the service's verbs change it, and the simulated person
    # does the same to the world.
    from rainbot.shared.errors import Refused

    with pytest.raises(Refused, match="the deck is the run service's"):
        lab.deck.use_tip(lab.deck.next_tip())
    assert _svc("deck", "refill-tips", "-c", str(path)).returncode == 0
    wait_for(lambda: bench_truth(lab)["used_tips"] == [], 10, "the simulated racks refilled")
    _agree(lab, bench_truth(lab))
    assert _svc("deck", "reset", "-c", str(path)).returncode == 0
    wait_for(lambda: "plate:B1" not in bench_truth(lab)["volumes"], 10, "the simulated deck set up again")
    _agree(lab, bench_truth(lab))


@pytest.mark.slow  # a bench and its services: a source emptied behind the deck's back, before a run and during one
def test_the_deck_and_the_bench_disagreeing_before_a_run_or_a_reading_that_did_not_see_the_dye_stop_it(
        procs, router, lab, tmp_path):
    path = at_sim_speed(router)
    start_bench(procs, path, lab, services=ALL)
    proto = tmp_path / "p.toml"
    proto.write_text(_toml([{"kind": "empty", "rinse_ul": 1500}, {"kind": "fill", "volume_ul": 1300},
                            {"kind": "blank"}, {"kind": "transfer", "source": "blue", "destination": "mix",
                                                "volume_ul": 200},
                            {"kind": "mix", "seconds": 10}, {"kind": "measure", "name": "blue"}]))
    # Before: a person took the blue tube away, the deck not told. The run holds before its first step.
    lab.call("bench", "inject", emptied=["blue"])
    follower = procs.rainbot("run", str(proto), "-c", str(path), name="follower")
    wait_for(lambda: lab.run.state().get("state") == "waiting", 120, "the run held before its first step")
    st = lab.run.state()
    assert st["step"] == 0 and "the tracked deck and the bench disagree" in st["error"], st
    assert "blue 40000 uL tracked, 0 uL there" in st["error"], st
    assert _svc("run-ctl", "abort", "-c", str(path)).returncode == 0
    assert follower.wait(30) == 3
    stopped = st["log"]
    reset = _svc("deck", "reset", "-c", str(path))  # set up again, on the bench too: blue is back
    assert reset.returncode == 0 and "can no longer be resumed" in reset.stdout, reset.stdout
    wait_for(lambda: sum(bench_truth(lab)["volumes"].get("blue", {}).values()) > 0, 10, "the blue tube back")
    again = _svc("run", str(proto), "-c", str(path), "--resume", stopped)  # the deck it tracked is gone
    assert again.returncode == 2 and "the deck was reset since it stopped" in again.stderr, again.stderr
    # During: taken away once the run has checked the deck (at its blank). The reading after the blue transfer
    # sees no blue: the unit fails, the run waits, and no result is logged.
    follower = procs.rainbot("run", str(proto), "-c", str(path), name="follower2")
    wait_for(lambda: lab.run.state().get("step", 0) >= 3, 120, "the run's blank")
    lab.call("bench", "inject", emptied=["blue"])
    wait_for(lambda: lab.run.state().get("state") == "waiting", 120, "the run to wait for the operator")
    st = lab.run.state()
    assert st["step"] == 6 and "senses_disagree" in st["error"], st
    assert "cannot be told from the blank" in st["error"] and "blue" in st["error"], st
    assert not any(r.get("kind") == "result" for r in map(json.loads, Path(st["log"]).read_text().splitlines()))
    assert _svc("run-ctl", "abort", "-c", str(path)).returncode == 0
    assert follower.wait(30) == 3  # ended short: never a result


@pytest.mark.slow  # a bench brought up, stopped mid-run and brought up again
def test_a_run_held_across_a_restart_of_up_resumes_against_the_world_it_left(procs, tmp_path):
    """Ctrl-C of `up` during a run, `up` again and `run-ctl resume`: the run goes on against the deck and the
    simulated world as the stop left them (both kept on disk: a real bench keeps its liquids), to the end."""
    from rainbot.lab import Lab
    from rainbot.shared.config import load_config

    port, run_dir = free_port(), tmp_path / "sim"
    up = ["up", "--sim", "--port", str(port), "--run-dir", str(run_dir), "--no-twin", "--no-console"]
    config = run_dir / "bench.toml"
    first = procs.rainbot(*up, name="up1")
    wait_for(port_open(f"tcp/127.0.0.1:{port}"), 30, "the bench's router")
    proto = tmp_path / "p.toml"
    proto.write_text(_toml(PROTOCOL))
    with Lab.connect(load_config(config)) as lab:
        wait_for(lambda: {"bench", *ALL} <= lab.alive(), 90, "the bench")
        submitted = _svc("run", str(proto), "-c", str(config), "--detach")
        assert submitted.returncode == 0, submitted.stdout + submitted.stderr
        wait_for(lambda: lab.run.state().get("step", 0) >= 3, 90, "the run's third step")
        item = lab.run.state()["item"]
        first.send_signal(signal.SIGINT)
        assert first.wait(60) == 0
        procs.rainbot(*up, name="up2")
        wait_for(lambda: {"run", "bench"} <= lab.alive() and lab.run.state().get("state") == "waiting", 90,
                 "the run held again")
        assert lab.run.state()["item"] == item and "the run service restarted" in lab.run.state()["message"]
        assert _svc("reset", "all", "-c", str(config)).returncode == 0
        out = _svc("run-ctl", "resume", "-c", str(config), timeout=60)
        assert out.returncode == 0, out.stdout + out.stderr
        assert _ended(lab, item, 120)["state"] == "done"
        truth = bench_truth(lab)
        for well, ul in (("A1", 300), ("A2", 400), ("A3", 500), ("A4", 600)):
            assert sum(truth["volumes"][f"plate:{well}"].values()) == pytest.approx(ul, rel=0.02), truth["volumes"]
        _agree(lab, truth)
