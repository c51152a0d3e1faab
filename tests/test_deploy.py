"""The systemd units as shipped: every one verifies (systemd-analyze, where systemd is), and the services
speak systemd's readiness and watchdog protocol over a real datagram socket."""

from __future__ import annotations

import itertools
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rainbot.shared.ports import free_port, port_open

from .conftest import REPO, needs_tool, wait_for

UNITS = REPO / "deploy" / "systemd"
INSTANCES = [f"{p.name.split('@')[0]}@bench.service" for p in sorted(UNITS.glob("rainbot-*@.service"))]


def _verify(tmp: Path, secured: bool = False) -> subprocess.CompletedProcess:
    """systemd-analyze verify on every unit, copied with ExecStart pointing at this interpreter's rainbot-svc
    (`secured`: with the secured bench's drop-ins laid over them)."""
    shutil.copytree(UNITS, tmp, dirs_exist_ok=True, ignore=shutil.ignore_patterns("secured"))
    if secured:
        shutil.copytree(UNITS / "secured", tmp, dirs_exist_ok=True)
    svc = Path(sys.executable).with_name("rainbot-svc")
    for unit in tmp.glob("*.service"):
        unit.write_text(unit.read_text().replace("/opt/rainbot/.venv/bin/rainbot-svc", str(svc)))
    env = dict(os.environ, SYSTEMD_UNIT_PATH=f"{tmp}:")
    return subprocess.run(["systemd-analyze", "verify", "--man=no", *INSTANCES], capture_output=True, text=True,
                          env=env, cwd=tmp, timeout=60)


@needs_tool("systemd-analyze", "systemd")
def test_every_unit_verifies_and_a_broken_one_would_not(tmp_path):
    assert {"rainbot-router@bench.service", "rainbot-gantry@bench.service", "rainbot-pipette@bench.service",
            "rainbot-sensor@bench.service", "rainbot-twin@bench.service", "rainbot-console@bench.service",
            "rainbot-gate@bench.service"} <= set(INSTANCES)
    for secured in (False, True):
        ok = _verify(tmp_path / f"units-{secured}", secured)
        assert ok.returncode == 0 and not ok.stdout.strip() and not ok.stderr.strip(), ok.stdout + ok.stderr
    (tmp_path / "broken" / "rainbot-.service.d").mkdir(parents=True)
    (tmp_path / "broken" / "rainbot-.service.d" / "99-typo.conf").write_text("[Service]\nRestartSecs=1\n")
    bad = _verify(tmp_path / "broken")
    assert "RestartSecs" in bad.stdout + bad.stderr  # the check above would have seen it


def _unit_settings(unit: Path, key: str) -> list[str]:
    """A setting's values in the unit and its secured drop-in, in the order systemd reads them, %i expanded."""
    out = []
    for f in (unit, UNITS / "secured" / f"{unit.name}.d" / "20-secured.conf"):
        out += [line.split("=", 1)[1].replace("%i", "bench") for line in f.read_text().splitlines()
                if line.startswith(f"{key}=")]
    return out


def unit_view(unit: Path, secure_dir: Path, credentials: Path) -> dict[str, str]:
    """What a secured unit sees, as systemd would give it: each LoadCredential= file copied into its own
    credentials folder (`credentials`, %d), and its environment with %d expanded."""
    credentials.mkdir(parents=True)
    for spec in _unit_settings(unit, "LoadCredential"):
        name, source = spec.split(":", 1)
        shutil.copy(source.replace("/etc/rainbot/bench.secure", str(secure_dir)), credentials / name)
    env = {}
    for value in _unit_settings(unit, "Environment"):
        key, val = value.strip('"').split("=", 1)
        env[key] = val.replace("%d", str(credentials))
    return env


@pytest.mark.slow  # several processes (or key generation): the full suite's, not the editing tier's
@needs_tool("openssl", "openssl")
def test_each_secured_unit_sees_its_own_roles_file_alone_and_it_is_enough(tmp_path):
    """Every role's secrets are in its one file (0600, root's), which systemd copies into that unit's private
    credentials folder: no unit sees another role's file, the router's users or any key but its own, and
    the CA's key is not among the bench's files at all."""
    import stat
    import tomllib

    from rainbot.shared.config import load_config

    (tmp_path / "bench.toml").write_text('cell = "bench"\nservices = []\n')
    sec = tmp_path / "bench.secure"  # /etc/rainbot/bench.secure on a host
    made = subprocess.run([sys.executable, "-m", "rainbot", "secure", "init", str(sec), "--mtls", "-c",
                           str(tmp_path / "bench.toml")], capture_output=True, text=True, timeout=120)
    assert made.returncode == 0, made.stderr
    assert not any(f.name.endswith(".key") for f in sec.iterdir())  # keys travel inside their one file
    assert (tmp_path / "bench.secure-ca" / "ca.key").is_file() and "move it off this machine" in made.stdout
    assert stat.S_IMODE(sec.stat().st_mode) == 0o700
    for f in sec.iterdir():
        assert stat.S_IMODE(f.stat().st_mode) == (0o644 if f.suffix == ".crt" else 0o600), f.name
    units = sorted(UNITS.glob("rainbot-*@.service"))
    assert len(units) == len(list((UNITS / "secured").iterdir())) == 9  # a drop-in for every unit
    secrets_of = {}
    for unit in units:
        role = unit.name.split("@")[0].removeprefix("rainbot-")
        view = tmp_path / "views" / role
        env = unit_view(unit, sec, view)
        seen = sorted(p.name for p in view.iterdir())
        if role == "router":
            assert seen == ["router.toml", "users.txt"], seen
            flag, folder = env["RAINBOT_ROUTER"].split()
            cfg = load_config(Path(folder) / "router.toml")
            assert flag == "--secure" and Path(cfg.router.users_file).parent == view  # its users, from its view
        else:
            assert seen == [f"as-{role}.toml"], seen
            assert "${RAINBOT_CONFIG}" in unit.read_text()
            cfg = load_config(env["RAINBOT_CONFIG"])
            assert cfg.zenoh.user == role, (unit.name, env)
            assert set(cfg.zenoh.tls) >= {"root_ca_certificate_base64", "connect_private_key_base64"}
        secrets_of[role] = tomllib.loads((view / seen[0]).read_text())
    keys = [v["zenoh"]["tls"].get("connect_private_key_base64") for r, v in secrets_of.items() if r != "router"]
    assert len(set(keys)) == len(keys)  # each its own key
    users = dict(line.split(":", 1) for line in (sec / "users.txt").read_text().split())
    for role in secrets_of:  # each file holds its own password and nobody else's
        if role != "router":
            text = (tmp_path / "views" / role / f"as-{role}.toml").read_text()
            assert [r for r, pw in users.items() if pw in text] == [role], role


@pytest.mark.slow
def test_services_tell_systemd_they_are_ready_keep_pinging_its_watchdog_and_say_they_stop(tmp_path, procs):
    from rainbot.services.bench.simconfig import sim_config

    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(tmp_path / "notify"))
    sock.settimeout(0.2)
    got: list[tuple[float, str]] = []

    def drain(until: float) -> None:
        while time.monotonic() < until:
            try:
                got.append((time.monotonic(), sock.recv(4096).decode()))
            except TimeoutError:
                pass

    port = free_port()
    cfg = sim_config(tmp_path / "run", router_port=port, services=[])
    path = tmp_path / "bench.toml"
    cfg.save(path)
    env = {"NOTIFY_SOCKET": str(tmp_path / "notify"), "WATCHDOG_USEC": "3000000"}  # WatchdogSec=3
    router = procs.rainbot("router", "-c", str(path), name="router", **env)
    wait_for(port_open(f"tcp/127.0.0.1:{port}"), 10, "router")
    drain(time.monotonic() + 3.5)  # pings at half of WatchdogSec
    assert got and got[0][1] == "READY=1" and sum(m == "WATCHDOG=1" for _, m in got) >= 2, got
    got.clear()
    twin = procs.rainbot("twin", "-c", str(path), "--no-serve", "--out", str(tmp_path / "twin"), name="twin", **env)
    ready_by = time.monotonic() + 60  # the twin imports rerun-sdk first: seconds on a busy machine
    while "READY=1" not in [m for _, m in got] and time.monotonic() < ready_by:
        drain(time.monotonic() + 0.5)
    assert "READY=1" in [m for _, m in got], got
    drain(time.monotonic() + 4.5)  # the router's and the twin's pings, each at half of WatchdogSec
    pings = [t for t, m in got if m == "WATCHDOG=1"]
    assert len(pings) >= 3 and max(b - a for a, b in itertools.pairwise(pings)) < 3.0, pings  # within WatchdogSec
    got.clear()
    for p in (twin, router):
        p.send_signal(signal.SIGTERM)
        p.wait(timeout=15)
    drain(time.monotonic() + 0.5)
    assert [m for _, m in got].count("STOPPING=1") == 2, got


def test_an_endpoint_started_inside_a_process_tells_systemd_nothing(tmp_path, router, monkeypatch):
    """Readiness, the GIL's switch interval and the collector's freeze are the process's (Service.run), not
    each endpoint's: a process that starts several endpoints (a test's, a tool's) is not 'ready' when its first is."""
    from rainbot.shared.config import load_config

    from .support.actuator import TestActuator

    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(tmp_path / "notify"))
    sock.settimeout(0.5)
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "notify"))
    before = sys.getswitchinterval()
    endpoints = [TestActuator(load_config(router[0]), f"act{i}") for i in range(2)]
    for e in endpoints:
        e.start()
    for e in endpoints:
        e.stop()
    with pytest.raises(TimeoutError):
        sock.recv(4096)  # neither READY=1 nor STOPPING=1
    assert sys.getswitchinterval() == before


def test_every_package_folder_is_in_the_wheel():
    """pyproject lists its packages by hand (the folders map into one namespace): a folder left off is missing
    from a wheel (pip install rainbot, not -e), as services/balance was."""
    import tomllib

    tool = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(tool["packages"])
    found = set()
    for name, folder in tool["package-dir"].items():
        for init in (REPO / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(REPO / folder).parts
            if ".venv" not in rel and "__pycache__" not in rel:
                found.add(".".join((name, *rel)))
    assert found - listed == set(), "packages missing from pyproject's [tool.setuptools] packages"
    assert listed - found == set(), "packages listed that have no folder"
