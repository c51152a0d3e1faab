"""Every command block in README.md and docs/*.md runs as written, so the docs cannot rot.

Each document's ```sh blocks run in order in one bash session (`set -e`: any failing command fails the
test), in an empty folder where `.venv/bin/activate` puts this interpreter first on PATH (as the quick
start's venv does), activated as the README's first block leaves the reader's shell. A ```python script
runs at its place in the session from the file the line before it names. Not run here: README's quick
start itself (it is exactly what CI runs, `.ci/run`; the demo has its own test), python API sketches,
and blocks of anything else (configs, diagrams, printer output).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from .test_commands import _alive

REPO = Path(__file__).resolve().parents[1]
FENCE = re.compile(r"^```(\w*)\n(.*?)^```\s*$", re.M | re.S)
QUICK_START = "python3 -m venv .venv"


def blocks(path: Path) -> list[tuple[str, str]]:
    return [(m[1], m[2]) for m in FENCE.finditer(path.read_text())]


def session_script(path: Path) -> str:
    """The document's runnable blocks as one bash script. A python block is a script when the line before it
    names its file (`python3 NAME.py`); otherwise it is an API sketch and is not run."""
    text = path.read_text()
    parts = ["set -euo pipefail", "source .venv/bin/activate  # the reader's shell, as README's first block leaves it"]
    for m in FENCE.finditer(text):
        lang, body = m[1], m[2]
        if lang == "sh" and QUICK_START not in body:
            parts.append(body)
        elif lang == "python":
            intro = text[:m.start()].rstrip().rsplit("\n", 1)[-1]
            name = re.search(r"`python3 ([\w.-]+\.py)`", intro)
            if name:
                parts.append(f"cat > {name[1]} <<'PYTHON'\n{body}PYTHON\npython3 {name[1]}")
    return "\n".join(parts) + "\n"


def run_document(path: Path, tmp: Path, timeout: float) -> subprocess.CompletedProcess:
    work = tmp / "work"
    (work / ".venv" / "bin").mkdir(parents=True)
    (work / ".venv" / "bin" / "activate").write_text(f'export PATH="{Path(sys.executable).parent}:$PATH"\n')
    (tmp / "tmp").mkdir()
    env = {k: v for k, v in os.environ.items() if k != "RAINBOT_CONFIG"}
    env.update(TMPDIR=str(tmp / "tmp"), RERUN_ANALYTICS="0", PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(["bash", "-c", session_script(path)], cwd=work, env=env, stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        try:  # the session and what it left in the background (up stops its own children on SIGTERM)
            os.killpg(proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        proc.wait(30)
        up_log = work / "up.log"
        if up_log.exists():
            for pid in map(int, re.findall(r"pid (\d+)", up_log.read_text())):
                if _alive(pid):
                    os.kill(pid, signal.SIGKILL)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def test_every_document_with_commands_has_a_runnable_block():
    docs = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
    runnable = {p.name for p in docs if any(lang == "sh" for lang, _ in blocks(p))}
    assert {"README.md", "ceid.md", "zenoh-cli.md", "fleet.md"} <= runnable
    for p in docs:  # a command in an unmarked block would escape this test: every block says what it holds
        assert all(lang for lang, _ in blocks(p)), f"{p.name}: a fenced block without a language"


@pytest.mark.slow
def test_readme_commands_run_as_written(tmp_path):
    r = run_document(REPO / "README.md", tmp_path, timeout=1200)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    assert re.search(r"^gantry +latched", r.stdout, re.M)
    assert re.search(r"^gantry +reset: printer restarted", r.stdout, re.M)
    assert "estimated duration" in r.stdout and "min of wall time" in r.stdout
    assert "pause_requested=True" in r.stdout
    # The campaign after `deck refill-tips`: the simulated racks were refilled too (the run service's verb, played
    # on the bench), so every trial was really made and measured; a reading that saw no dye would have stopped
    # the run (lab/senses.py), never scored as a perfect match (it was: best (4, 4, 2, 1) value 0.0000).
    import csv

    with (tmp_path / "work" / "campaign-out" / "trajectory.csv").open() as fh:
        trials = list(csv.DictReader(fh))
    assert len(trials) == 8 and all(float(t["value"]) > 1e-3 for t in trials), trials
    best = re.search(r"^best \((\d+), (\d+), (\d+), (\d+)\) value ([\d.]+)", r.stdout, re.M)
    assert best and float(best[5]) == pytest.approx(min(float(t["value"]) for t in trials), abs=1e-4), r.stdout[-2000:]
    assert re.search(r"^twin: open http://127\.0\.0\.1:\d+/$", r.stdout, re.M)  # the twin up --sim started, its page
    assert (tmp_path / "work" / "bus-tables" / "gantry_positions.csv").exists()
    assert "samples rendered to past.rrd" in r.stdout and (tmp_path / "work" / "past.rrd").stat().st_size > 10_000
    assert re.search(r"^replayed \d+ samples of \d+ into rainbot/replay/", r.stdout, re.M)
    assert re.search(r"^console: open http://127\.0\.0\.1:\d+/", r.stdout, re.M)
    assert re.search(r"^scrypt\$16384\$8\$1\$[0-9a-f]{32}\$[0-9a-f]{128}$", r.stdout, re.M)
    assert list((tmp_path / "tmp").iterdir()) == [tmp_path / "tmp" / "rainbot-sim"]  # up's folder, nothing else


@pytest.mark.slow
def test_ceid_commands_run_as_written(tmp_path):
    r = run_document(REPO / "docs" / "ceid.md", tmp_path, timeout=120)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    rows = [line for line in r.stdout.splitlines() if re.fullmatch(r"\d,\d,\d,\d", line)]
    assert len(rows) == 8 and len(set(rows)) == 8  # two batches of 4, none proposed twice


@pytest.mark.slow
def test_fleet_commands_run_as_written(tmp_path):
    r = run_document(REPO / "docs" / "fleet.md", tmp_path, timeout=400)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    for cell in ("bench1", "bench2"):
        assert re.search(rf"^{cell}/gantry +idle", r.stdout, re.M), r.stdout[-2000:]
    assert re.search(r"^best \(\d+, \d+, \d+, \d+\) value [\d.]+ \(trial \d, on bench[12]\)", r.stdout, re.M)
    assert re.search(r"^4$", r.stdout, re.M)  # four dispatches, one per trial


@pytest.mark.slow
def test_zenoh_cli_and_a_plain_zenoh_script_drive_the_bench(tmp_path):
    r = run_document(REPO / "docs" / "zenoh-cli.md", tmp_path, timeout=300)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    out = r.stdout
    assert '"key": "rainbot/bench/alive/gantry", "status": "ALIVE"' in out
    assert re.search(r'^\{"v": 1, .*"service": "gantry", .*"estopped": false', out, re.M)  # state, in JSON
    assert re.search(r"^rainbot/bench/gantry/state \{", out, re.M)  # watched, msgpack decoded by our decoder
    assert '"result": {"position": [100.0, 100.0, 400.0]}' in out  # the move, answered in JSON
    assert '"code": "out_of_range"' in r.stderr and '"field": "args.x"' in r.stderr  # the refusal, in JSON
    assert len(re.findall(r'"service": "(gantry|pipette)", [^\n]*"latched": true', out)) == 2  # zenoh-cli's e-stop
    assert len(re.findall(r"'service': '(gantry|pipette)', [^\n]*'latched': True", out)) == 2  # the script's
    assert '"did": "printer restarted' in out
    assert "move_to {'v': 1" in out and "'position': [100.0, 100.0, 400.0]" in out  # the plain script


@pytest.mark.slow
def test_the_pylabrobot_example_runs_as_written_on_the_simulated_bench(tmp_path, procs):
    pytest.importorskip("pylabrobot", reason="the plr extra: pip install 'rainbot[plr]'")
    from rainbot.shared.ports import free_port

    from .conftest import wait_for

    run_dir = tmp_path / "sim"
    procs.rainbot("up", "--sim", "--run-dir", str(run_dir), "--port", str(free_port()), "--no-twin",
                  "--no-console", name="up")
    wait_for(lambda: "bench up (config" in procs.log("up"), 120, "the simulated bench up")
    out = subprocess.run([sys.executable, str(REPO / "examples" / "plr_transfers.py"), str(run_dir / "bench.toml")],
                         capture_output=True, text=True, timeout=180, stdin=subprocess.DEVNULL,
                         env={**os.environ, "RERUN_ANALYTICS": "0"})
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    held = float(re.search(r"^plate:A1 holds (\d+) uL$", out.stdout, re.M)[1])
    assert held == pytest.approx(800, rel=0.03)  # 300 uL of red and 500 of water, as PyLabRobot's tracker has it
