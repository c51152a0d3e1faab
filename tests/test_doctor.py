"""`rainbot-svc doctor` on the simulated bench, miswired as a new owner's bench may be: two relay channels swapped,
the plunger's leads reversed, the sensor's LED dead, the Z motor reversed (homing down), a tip rack 5 mm off.
The person's answers are what the simulated world shows (tests/support/person.py). Each mistake is caught at its
step with how to fix it, what the doctor learns is written where the services read it, a second sitting goes on
from the log, an e-stop stops it, and the bench is ready only once everything safety-related has passed."""

from __future__ import annotations

import io
import json
import re
import shutil
import subprocess
import sys
from datetime import datetime

import pytest
from rainbot.services.pipette.config import PipetteConfig
from rainbot.shared.config import load_config
from rainbot.shared.deck import load_deck
from rainbot.shared.errors import BadInput

from rainbot.doctor import steps
from rainbot.doctor.core import Bench, run
from rainbot.doctor.person import NoAnswer, Scripted, Terminal

from .conftest import DRAWN_DECK, REPO, wait_for
from .support.person import SimPerson, said
from .test_pipette_bench import start_bench

SERVICES = ("gantry", "pipette", "sensor", "balance", "run")
MISWIRED = {"plunger": 2, "plunger_up": 1, "stirrer": 6, "drain": 5}  # leads reversed; two channels swapped


def test_the_steps_go_in_the_order_a_person_brings_a_bench_up_and_each_says_what_it_moves():
    names = [s.name for s in steps()]
    assert names == ["printer.link", "printer.home", "printer.limits", "relays.board", "relays.map", "pipette.stroke",
                     "sensor.light", "camera.pose", "deck.references", "deck.tip", "pipette.gravimetric", "estop"]
    for s in steps():
        assert s.moves and s.title
        assert all(names.index(n) < names.index(s.name) for n in s.needs), s.name  # what it needs comes first
    assert {s.name for s in steps() if s.safety} >= {"printer.home", "relays.map", "pipette.stroke", "deck.tip"}


def test_answers_are_checked_against_the_question_and_a_bad_file_is_refused_naming_the_field(tmp_path):
    out = io.StringIO()
    t = Terminal(out=out, inp=io.StringIO("maybe\nYES\n"))
    assert t.ask("printer.home.z_top", "Top?", ["yes", "no"]) == "yes"  # asked again, case as the choice is
    assert "'maybe' is not one of yes, no" in out.getvalue()
    assert Terminal(out=out, inp=io.StringIO("")).ask("x.go", "Go?", ["go", "skip"], default="go") == "go"
    with pytest.raises(NoAnswer, match=r"x\.top: no answer"):  # nobody there, and no default: stop, never guess
        Terminal(out=out, inp=io.StringIO("")).ask("x.top", "Top?", ["yes", "no"])
    s = Scripted({"a.b": "sideways"}, out=out)
    with pytest.raises(NoAnswer, match=r"a\.b: 'sideways' is not one of yes, no"):
        s.ask("a.b", "?", ["yes", "no"])
    with pytest.raises(NoAnswer, match=r"c\.d: the answers file does not answer"):
        s.ask("c.d", "Is it?", ["yes", "no"])
    bad = tmp_path / "answers.toml"
    bad.write_text('[answers]\n"printer.home.z_top" = true\n')
    with pytest.raises(BadInput, match=r"\[answers\] table of strings \(not: printer.home.z_top\)"):
        Scripted.load(bad)
    bad.write_text("[answers\n")
    with pytest.raises(BadInput, match="--answers"):
        Scripted.load(bad)


def test_the_command_refuses_an_unknown_step_and_two_sources_of_answers_before_it_connects(tmp_path):
    answers = tmp_path / "a.toml"
    answers.write_text("[answers]\n")
    config = str(REPO / "deploy" / "bench.example.toml")
    for extra, why in ((["--only", "printer.hoem"], "no bring-up step printer.hoem"),
                       (["--console", "--answers", str(answers)], "the answers come from one place")):
        r = subprocess.run([sys.executable, "-m", "rainbot", "doctor", "-c", config, *extra], capture_output=True,
                           text=True, timeout=60, cwd=REPO, stdin=subprocess.DEVNULL)
        assert r.returncode == 2 and why in r.stderr, (r.returncode, r.stderr[-500:])


def _restart(procs, path, lab, name: str) -> None:
    old = next(p for p in procs.procs if p.poll() is None and f" {name} " in f" {' '.join(p.args)} ")
    old.terminate()
    old.wait(20)
    procs.rainbot(name, "--config", str(path), name=f"{name}-again")
    wait_for(lambda: name in lab.alive() and lab.state(name) is not None, 30, f"{name} restarted")


def _outcomes(rows) -> dict[str, str]:
    return {r["step"]: r["outcome"] for r in rows}


@pytest.mark.slow  # a bench miswired five ways, brought up over four sittings
def test_each_wiring_and_setup_mistake_is_caught_at_its_step_and_the_bench_is_ready_only_once_mended(
        procs, router, tmp_path):
    from rainbot.lab import Lab

    path, cfg = router
    deck = tmp_path / "deck.toml"
    shutil.copy(DRAWN_DECK, deck)  # the doctor writes the deck file: the bench's own copy
    cfg.deck = str(deck)
    cfg.services = list(SERVICES)  # with its balance: the press's time weighed
    cfg.save(path)
    with Lab.connect(path) as lab:
        _sittings(procs, path, cfg, lab, deck, tmp_path)


def _sittings(procs, path, cfg, lab, deck, tmp_path) -> None:
    start_bench(procs, path, lab, services=SERVICES)
    lab.pipette.switch("rinse", "seconds", 8.0)  # the sensor's vessel filled with clear water, for the blank
    lab.call("bench", "inject", wiring=MISWIRED, led_dead=True, z_reversed=True,
             labware_offset_mm={"tips": [5.0, 0.0]})
    z_max = cfg.section("gantry").limits.z.max
    bench = Bench(load_config(path), path, lab, SimPerson(lab, z_max))

    # Sitting 1: Z homes down, the relays are miswired, the LED is dead; nothing that needs a good home moves.
    ready, rows = run(bench)
    got = _outcomes(rows)
    assert not ready
    assert got["printer.link"] == "passed" and got["printer.limits"] == "passed" and got["relays.board"] == "passed"
    by = {r["step"]: r for r in rows}
    assert got["printer.home"] == "failed" and "invert [stepper_z] dir_pin" in by["printer.home"]["said"]
    assert got["relays.map"] == "failed"
    assert "the plunger runs the other way round (plunger is channel 2, plunger_up is 1)" in by["relays.map"]["said"]
    assert "drain and stirrer are swapped (channels 5 and 6)" in by["relays.map"]["said"]
    assert "restart the pipette service" in by["relays.map"]["said"]
    written = PipetteConfig.of(load_config(path)).channels
    assert {r: written[r] for r in MISWIRED} == MISWIRED  # the map as wired, into [pipette.channels]
    assert written["eject"] == 3 and written["eject_up"] == 4 and written["rinse"] == 7
    assert list(tmp_path.glob("bench.toml.*.bak"))  # the config as it was, kept
    assert got["sensor.light"] == "failed" and "the LED does not light" in by["sensor.light"]["said"]
    assert got["pipette.stroke"] == "skipped" and "needs relays.map" in by["pipette.stroke"]["said"]
    assert got["deck.references"] == "skipped" and "needs printer.home" in by["deck.references"]["said"]
    assert got["deck.tip"] == "skipped" and "needs deck.references" in by["deck.tip"]["said"]
    assert got["estop"] == "passed" and "all-off confirmed by the board's read-back" in by["estop"]["said"]
    assert not lab.latched() and lab.call("gantry", "position")["homed_axes"] == ""  # reset: homing needed again
    truth = lab.call("bench", "truth")
    assert truth["plunger_mm"] < 0.5 and truth["ejector_mm"] < 0.5  # the actuators left at rest
    assert truth["position"][:2] == pytest.approx(lab.state("gantry").data["position"][:2], abs=0.5)  # no X/Y move

    # Mended: the Z motor's direction, the LED; the pipette restarted on the map the doctor wrote.
    lab.call("bench", "inject", z_reversed=False, led_dead=False)
    _restart(procs, path, lab, "pipette")

    # Sitting 2: what passed stays passed; the rest is done again. The person presses the e-stop mid-stroke.
    def press_estop() -> None:
        assert lab.estop().ok

    bench.person = SimPerson(lab, z_max, then={"pipette.stroke.plunger": press_estop})
    ready, rows = run(bench)
    got = _outcomes(rows)
    assert not ready and got["printer.home"] == "passed" and got["relays.map"] == "passed"
    assert said(bench.person, r"== printer.link: passed on \d{4}-\d\d-\d\d")  # kept from the first sitting
    assert "relays.channel1" in bench.person.asked  # the map confirmed again, against the new config
    assert said(bench.person, r"STOPPED: .*e-stop")
    assert got["pipette.stroke"] == "skipped" and got["sensor.light"] == "failed"  # as the first sitting left them
    assert "sensor.blank_ready" not in bench.person.asked  # nothing after the stop
    assert {"gantry", "pipette"} <= set(lab.latched())

    # Sitting 3: reset, home again (--repeat), on from the stroke; the tip rack found 5 mm off and saved.
    from .test_runner import _svc

    assert _svc("reset", "all", "-c", str(path)).returncode == 0
    bench.person = SimPerson(lab, z_max)
    ready, rows = run(bench, repeat={"printer.home"})
    got, by = _outcomes(rows), {r["step"]: r for r in rows}
    assert not ready
    assert got["printer.home"] == "passed" and got["pipette.stroke"] == "passed" and got["sensor.light"] == "passed"
    assert "[AS7341 behind its bridge" in by["sensor.light"]["said"] and "[GY-33 module" in by["sensor.light"]["said"]
    assert got["deck.references"] == "failed"
    assert "tips stood +5.0, +0.0 mm from where the deck file put it" in by["deck.references"]["said"]
    assert got["deck.tip"] == "skipped"
    moved = load_deck(deck)
    assert moved.well("tips:A1").x == pytest.approx(load_deck(DRAWN_DECK).well("tips:A1").x + 5.0)
    assert moved.well("plate:A1").x == pytest.approx(load_deck(DRAWN_DECK).well("plate:A1").x)  # only the rack
    assert list(tmp_path.glob("deck.toml.*.bak"))

    # Sitting 4, on the command line with its answers from a file: the services read the saved deck; the rack
    # confirmed, a tip picked and ejected; ready.
    for name in ("gantry", "pipette"):
        _restart(procs, path, lab, name)
    answers = tmp_path / "answers.toml"
    yes = [f"deck.{n}" for n in load_deck(deck).wells] + ["deck.tip.on", "printer.home.ready", "printer.home.z_top",
                                                          "printer.home.xy", "pipette.gravimetric.write"]
    answers.write_text("[answers]\n" + "".join(f'"{k}" = "yes"\n' for k in yes))
    r = subprocess.run([sys.executable, "-m", "rainbot", "doctor", "-c", str(path), "--answers", str(answers),
                        "--repeat", "printer.home"],
                       capture_output=True, text=True, timeout=300, cwd=REPO)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "READY: every safety step passed" in r.stdout, r.stdout[-2000:]
    assert "still unverified: camera.pose" in r.stdout, r.stdout[-2000:]
    assert re.search(r"pipette.gravimetric +passed +time correction 500 uL x\d\.\d{4}, written", r.stdout)
    assert PipetteConfig.of(load_config(path)).calibration  # the weighed correction, in the config
    truth = lab.call("bench", "truth")
    assert truth["tip"] is None and len(truth["used_tips"]) == 1 + 3  # the tip truly taken and ejected; 3 weighed
    assert truth["volumes"]["balance"]["water"] == pytest.approx(1500, rel=0.03)
    assert re.search(r"estop +passed .*all-off confirmed by the board's read-back", r.stdout), r.stdout[-2000:]
    log = [json.loads(x) for x in (tmp_path / "bring-up.jsonl").read_text().splitlines()]
    assert [x["ready"] for x in log if x["kind"] == "report"] == [False, False, False, True]
    assert all(datetime.fromisoformat(x["ts"]).year >= 2024 for x in log)  # every line dated


def _question(drv) -> str:
    return drv.execute_script("const d = snap.services.doctor; return d && d.alive && d.data && d.data.question ? "
                              "d.data.question.key : '';") or ""


def _click(drv, key: str, answer: str) -> None:
    """Answer the question `key` on the page, by its button, once the page shows it."""
    wait_for(lambda: _question(drv) == key, 60, f"the page asking {key}")
    js = ("const b = document.querySelector(`#doctor-choices button[data-answer=\"${arguments[0]}\"]`); "
          "if (!b || b.disabled) return false; b.click(); return true;")
    assert drv.execute_script(js, answer), (key, answer)
    wait_for(lambda: _question(drv) != key, 30, f"{key} taken")


@pytest.mark.slow  # a bench, the gate and the console, the doctor on the bus, and a browser
def test_the_bring_up_is_answered_from_the_console_page_by_an_operator(procs, router, tmp_path):
    from rainbot.lab import Lab

    from .support.browser import chromium
    from .test_console import login, message, open_page, start_console, ws_send

    path, _cfg = router
    with Lab.connect(path) as lab:
        start_bench(procs, path, lab, services=("gantry", "pipette"))
        url = start_console(procs, router)
        doctor = procs.rainbot("doctor", "-c", str(path), "--console", "--only", "printer.link", "--only",
                               "printer.home", name="doctor")
        drv = chromium(900, 1400)
        try:
            open_page(drv, url)
            wait_for(lambda: _question(drv) == "printer.link.go", 60, "the first question on the page")
            assert "== printer.link" in drv.find_element("id", "doctor-said").text
            assert not drv.execute_script("return document.querySelector('#doctor-choices button').disabled === false")
            ws_send(drv, {"type": "doctor", "key": "printer.link.go", "answer": "go"})  # a viewer may not answer
            wait_for(lambda: "needs an operator login" in message(drv), 10, "the viewer refused")
            login(drv, url)
            ws_send(drv, {"type": "doctor", "key": "printer.home.go", "answer": "go"})  # not the question waiting
            wait_for(lambda: "the question waiting is 'printer.link.go'" in message(drv), 10, "a stale answer refused")
            _click(drv, "printer.link.go", "go")
            for key in ("printer.home.go", "printer.home.ready", "printer.home.z_top", "printer.home.xy"):
                _click(drv, key, "go" if key.endswith(".go") else "yes")
            assert doctor.wait(60) == 1  # two steps done: the bench is not yet ready
            said = "snap.services.doctor.data.said.join('\\n')"  # the page keeps the doctor's last state
            wait_for(lambda: "NOT READY: printer.limits, relays.board" in drv.execute_script(f"return {said}"), 10,
                     "the report on the page")
        finally:
            drv.quit()
        log = [json.loads(x) for x in (tmp_path / "bring-up.jsonl").read_text().splitlines()]
        assert {x["step"]: x["outcome"] for x in log if x["kind"] == "step"} == {"printer.link": "passed",
                                                                                 "printer.home": "passed"}
        assert lab.call("gantry", "position")["homed_axes"] == "xyz"  # homed, as answered from the page


@pytest.mark.slow  # a bench with its webcam, and the camera service
def test_the_camera_step_asks_for_the_lens_first_then_fits_the_pose_to_the_deck_markers(procs, tmp_path):
    pytest.importorskip("cv2", reason="the camera needs the [camera] extra (opencv-python-headless)")
    from rainbot.services.camera.config import CameraConfig

    from .test_camera import camera_bench

    with camera_bench(procs, tmp_path) as (path, lab):
        lens = CameraConfig.of(load_config(path)).lens
        cfg = load_config(path)
        CameraConfig.of(cfg).lens = None  # the file as a new owner's is: no lens measured yet
        cfg.save(path)
        bench = Bench(load_config(path), path, lab, SimPerson(lab, cfg.section("gantry").limits.z.max))
        _ready, rows = run(bench, only={"printer.link", "printer.home", "camera.pose"})
        by = {r["step"]: r for r in rows}
        assert by["printer.home"]["outcome"] == "passed"
        assert by["camera.pose"]["outcome"] == "failed"
        assert "rainbot-svc camera calibrate-lens" in by["camera.pose"]["said"]
        cfg = load_config(path)
        CameraConfig.of(cfg).lens = lens  # measured (calibrate-lens saves it so)
        cfg.save(path)
        bench.config = load_config(path)
        _ready, rows = run(bench, only={"camera.pose"})
        pose = {r["step"]: r for r in rows}["camera.pose"]
        assert pose["outcome"] == "passed", pose
        saved = CameraConfig.of(load_config(path)).calibration
        assert saved is not None and saved.residual_mm == pytest.approx(pose["learned"]["residual_mm"])
        assert saved.residual_mm < 1.0


@pytest.mark.slow  # a bench whose plunger is a quarter slower than its config says
def test_a_slow_plunger_is_timed_to_its_ends_and_its_speed_written(procs, router, tmp_path):
    from rainbot.lab import Lab
    from rainbot.services.bench.config import SimConfig

    path, cfg = router
    SimConfig.of(cfg).plunger_speed_error = -0.25  # the actuator as bought: 11.25 mm/s, not the 15 configured
    cfg.save(path)
    with Lab.connect(path) as lab:
        start_bench(procs, path, lab)
        bench = Bench(load_config(path), path, lab, SimPerson(lab, cfg.section("gantry").limits.z.max))
        _ready, rows = run(bench, only={"relays.board", "relays.map", "pipette.stroke"})
        by = {r["step"]: r for r in rows}
        assert by["relays.map"]["outcome"] == "passed"  # wired as configured
        stroke = by["pipette.stroke"]
        assert stroke["outcome"] == "failed" and "it is slower than speed_mm_s = 15 says" in stroke["said"], stroke
        speed = PipetteConfig.of(load_config(path)).speed_mm_s
        assert speed == pytest.approx(15 * 0.75, rel=0.05) and speed <= 15 * 0.75  # timed to within a look
        assert lab.call("bench", "truth")["plunger_mm"] < 0.2  # back at rest
        _restart(procs, path, lab, "pipette")
        bench.config = load_config(path)
        _ready, rows = run(bench, only={"pipette.stroke"})
        assert {r["step"]: r for r in rows}["pipette.stroke"]["outcome"] == "passed"
