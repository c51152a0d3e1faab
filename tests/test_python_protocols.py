"""Python protocols (`def run(lab)`): the steps they list dry-run exactly as the same TOML protocol does, bad
files are refused naming the line or the step, and a real run has the run log, the operator's pause and resume
(refused when the file now lists other steps)."""

from __future__ import annotations

import signal
import textwrap

import pytest
from rainbot.services.bench.simconfig import example_deck, sim_config
from rainbot.shared.deck import load_deck
from rainbot.shared.errors import BadInput

from .conftest import VOL_REL, at_sim_speed, wait_for
from .test_pipette_bench import start_bench
from .test_runner import _records, _run, _start_run, _svc, _toml

SERIES = '''
metadata = {"name": "series", "vessel": "mix"}
WELLS = ["plate:A1", "plate:A2", "plate:A3"]

def run(lab):
    lab.fill(1000)
    for i, well in enumerate(WELLS):
        lab.transfer("red", well, 200 * (i + 1))          # the fields in order
        lab.transfer(source="water", destination=well, volume_ul=1000 - 200 * i)
    lab.mix(seconds=5)
'''


def _same_as_toml() -> list[dict]:
    steps: list[dict] = [{"kind": "fill", "volume_ul": 1000}]
    for i, well in enumerate(["plate:A1", "plate:A2", "plate:A3"]):
        steps.append({"kind": "transfer", "source": "red", "destination": well, "volume_ul": 200 * (i + 1)})
        steps.append({"kind": "transfer", "source": "water", "destination": well, "volume_ul": 1000 - 200 * i})
    return [*steps, {"kind": "mix", "seconds": 5}]


def test_a_python_protocol_dry_runs_as_the_toml_protocol_of_the_same_steps(tmp_path):
    bench = tmp_path / "bench.toml"
    sim_config(tmp_path / "run", router_port=1).save(bench)  # no router: a dry run contacts nothing
    py, toml = tmp_path / "series.py", tmp_path / "series.toml"
    py.write_text(SERIES)
    toml.write_text(_toml(_same_as_toml(), name="series"))
    a, b = _run(str(py), "-c", str(bench), "--dry-run"), _run(str(toml), "-c", str(bench), "--dry-run")
    assert a.returncode == b.returncode == 0, a.stdout + a.stderr
    assert a.stdout == b.stdout  # the same volumes, tips, duration, line for line
    assert "tips used 6" in a.stdout and "1000 uL water -> plate:A1" in a.stdout


def test_its_problems_are_the_dry_run_s_and_nothing_runs(tmp_path):
    bench = tmp_path / "bench.toml"
    sim_config(tmp_path / "run", router_port=1).save(bench)
    py = tmp_path / "over.py"
    py.write_text("def run(lab):\n    for v in (1000, 1000):\n        lab.transfer('blue', 'plate:B1', v)\n")
    out = _run(str(py), "-c", str(bench), "--dry-run")
    assert out.returncode == 2 and "step 2 (transfer): [overflow] plate:B1 would overflow" in out.stdout, out.stdout


@pytest.mark.parametrize("body, match", [
    ("x = 1\n", r"defines no run\(lab\) function"),
    ("def run(lab):\n    lab.transfer('red', 'mix' 100)\n", r"line 2: invalid syntax"),
    ("def run(lab):\n    lab.fill(500)\n    lab.transfer('red', 'mix', -5)\n",
     r"step 2 \(transfer\): volume_ul: Input should be greater than 0"),
    ("def run(lab):\n    lab.stir(5)\n", r"line 2: AttributeError: lab has no step 'stir' \(steps: transfer, mix"),
    ("def run(lab):\n    lab.mix(5, seconds=6)\n", r"step 1 \(mix\): seconds given twice"),
    ("def run(lab):\n    lab.wait(1, 2)\n", r"step 1 \(wait\): takes at most 1 values \(seconds\), got 2"),
    ("def run(lab):\n    lab.fill(500)\n    1 / 0\n", r"run\(lab\) failed: line 3: ZeroDivisionError"),
    ("def run(lab):\n    pass\n", "listed no steps"),
    ("metadata = {'vesel': 'mix'}\ndef run(lab):\n    lab.fill(500)\n", r"metadata: vesel: Extra inputs"),
])
def test_a_bad_python_protocol_is_refused_naming_its_line_or_its_step(tmp_path, body, match):
    from rainbot.lab.plans.protocol.python import load_python_protocol

    py = tmp_path / "p.py"
    py.write_text(body)
    with pytest.raises(BadInput, match=match):
        load_python_protocol(py, load_deck(example_deck()))


def test_its_lab_reads_the_deck_as_it_is_and_books_nothing_on_it(tmp_path):
    from rainbot.lab.plans.protocol.python import load_python_protocol

    deck = load_deck(example_deck())
    py = tmp_path / "each.py"
    py.write_text(textwrap.dedent('''
        def run(lab):
            for name, well in lab.deck.wells["plate"].items():
                if name.startswith("A"):
                    lab.transfer("red", well.ref, 100)
    '''))
    proto, digest = load_python_protocol(py, deck)
    _again, digest2 = load_python_protocol(py, deck)
    assert [s.destination for s in proto.steps] == [f"plate:A{c}" for c in range(1, 9)]
    assert digest == digest2 and deck.volumes() == load_deck(example_deck()).volumes()


@pytest.mark.slow
def test_a_python_protocol_runs_waits_for_its_operator_and_resumes_only_the_steps_it_lists_again(procs, router, lab,
                                                                                                 tmp_path):
    """A protocol that reads the deck (the plate's first empty wells) is listed again, to resume, against the deck
    its run started with: listed against today's, where step 1 has filled a well, it would list other wells and
    could not be resumed."""
    path = at_sim_speed(router)
    start_bench(procs, path, lab, services=("gantry", "pipette", "run"))
    py = tmp_path / "two.py"
    first = ("def run(lab):\n"
             "    empty = [w.ref for w in lab.deck.wells['plate'].values() if not w.contents]\n"
             "    lab.transfer('blue', empty[0], 300)\n    lab.pause('look at the first')\n"
             "    lab.transfer('yellow', empty[1], 400)\n")
    py.write_text(first)
    wells = [w.ref for w in lab.deck.wells["plate"].values()][:3]  # the first empty ones, as the run starts
    log = tmp_path / "run.jsonl"
    run = _start_run(procs, path, py, log)
    wait_for(lambda: any(r.get("kind") == "done" and r["unit"] == "step 1" for r in _records(log)), 120, "step 1")
    wait_for(lambda: (st := lab.state("run")) is not None and st.data["state"] == "waiting", 60, "the pause")
    assert "look at the first" in lab.state("run").data["message"]
    run.send_signal(signal.SIGKILL)  # the follower: the run goes on waiting in the run service
    run.wait(timeout=10)
    assert lab.state("run").data["state"] == "waiting"
    assert _svc("run-ctl", "abort", "-c", str(path), timeout=30).returncode == 0  # stopped: its log resumable
    py.write_text(first.replace("empty[1], 400", "empty[2], 400"))  # other steps now
    refused = _run(str(py), "-c", str(path), "--resume", str(log), timeout=120)
    assert refused.returncode != 0 and "cannot say which of them are done" in refused.stdout + refused.stderr
    py.write_text(first)
    resumed = _start_run(procs, path, py, log, "--resume", str(log))
    wait_for(lambda: (st := lab.state("run")) is not None and st.data["state"] == "waiting", 120, "the pause again")
    assert _svc("run-ctl", "resume", "-c", str(path), timeout=30).returncode == 0
    assert resumed.wait(timeout=240) == 0
    vols = lab.call("bench", "truth")["volumes"]
    assert vols[wells[0]]["blue"] == pytest.approx(300, rel=VOL_REL)  # once: not repeated by the resume
    assert vols[wells[1]]["yellow"] == pytest.approx(400, rel=VOL_REL) and wells[2] not in vols
    assert sorted(r["unit"] for r in _records(log) if r["kind"] == "done") == ["step 1", "step 2", "step 3"]
