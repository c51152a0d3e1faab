"""Three hosts on one machine: network namespaces on a private LAN, as the multi-host tests and the benchmark
build them (root only).

    lab  10.77.0.1  the router (TLS) and the lab server's processes (a run, the twin)
    pi   10.77.0.2  the device services and the simulated bench, as on a Pi beside the printer
    remote 10.77.0.3  an operator and a viewer in another room

The lab namespace holds the LAN's bridge; each other host reaches it over its own veth pair, so
`cut("pi")` (its link set down) is a pulled cable: no FIN, no RST, just silence. Every address lives
inside these namespaces; they and everything started in them are removed by `close()`.
"""

from __future__ import annotations

import json
import os
import select
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from ..conftest import wait_for

REPO = Path(__file__).resolve().parents[2]
SUBNET = "10.77.0"
HOSTS = {"lab": 1, "pi": 2, "remote": 3}


def why_not() -> str | None:
    """Why namespaces cannot be made here (None: they can)."""
    if sys.platform != "linux":
        return "network namespaces are Linux's"
    if os.geteuid() != 0:
        return "making network namespaces needs root (CI runs as root)"
    if shutil.which("ip") is None:
        return "needs the ip tool (iproute2)"
    probe = f"rbprobe{os.getpid()}"
    res = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if res.returncode != 0:
        return f"ip netns add failed: {res.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def _ip(*args: str) -> None:
    res = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)
    if res.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {res.stderr.strip()}")


class Lan:
    """`hosts`: name -> the last byte of its address; the first holds the LAN's bridge."""

    def __init__(self, tmp: Path, hosts: dict[str, int] = HOSTS) -> None:
        self.tmp, self.hosts = tmp, dict(hosts)
        self.hub = next(iter(self.hosts))
        tag = f"{os.getpid() % 100000}"
        self.ns = {h: f"rb{tag}-{h}" for h in self.hosts}
        # The hub's end of each host's cable (the host's end is ...x); short: interface names are 15 bytes.
        self._veth = {h: f"rb{tag}h{n}" for h, n in self.hosts.items() if h != self.hub}
        self.procs: list[subprocess.Popen] = []
        try:
            self._build()
        except Exception:
            self.close()
            raise

    def addr(self, host: str) -> str:
        return f"{SUBNET}.{self.hosts[host]}"

    def _build(self) -> None:
        for ns in self.ns.values():
            _ip("netns", "add", ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        lab = self.ns[self.hub]
        _ip("-n", lab, "link", "add", "br0", "type", "bridge")
        _ip("-n", lab, "addr", "add", f"{self.addr(self.hub)}/24", "dev", "br0")
        _ip("-n", lab, "link", "set", "br0", "up")
        for host, veth in self._veth.items():
            _ip("link", "add", veth, "netns", lab, "type", "veth", "peer", "name", f"{veth}x", "netns", self.ns[host])
            _ip("-n", lab, "link", "set", veth, "master", "br0", "up")
            _ip("-n", self.ns[host], "addr", "add", f"{self.addr(host)}/24", "dev", f"{veth}x")
            _ip("-n", self.ns[host], "link", "set", f"{veth}x", "up")

    def cut(self, host: str) -> None:
        """Pull `host`'s cable (its link down): packets stop both ways, and nobody is told."""
        _ip("-n", self.ns[host], "link", "set", f"{self._veth[host]}x", "down")

    def mend(self, host: str) -> None:
        _ip("-n", self.ns[host], "link", "set", f"{self._veth[host]}x", "up")

    def listening(self, host: str, port: int) -> Callable[[], bool]:
        """Ready check: something on `host` listens on TCP `port` (asked inside its namespace: this one has no
        route to it)."""
        def check() -> bool:
            res = subprocess.run(["ip", "netns", "exec", self.ns[host], "ss", "-Hltn", f"sport = :{port}"],
                                 capture_output=True, text=True, timeout=10, stdin=subprocess.DEVNULL)
            return res.returncode == 0 and bool(res.stdout.strip())

        return check

    def start(self, host: str, argv: list[str], name: str, **kw: Any) -> subprocess.Popen:
        """A process on `host`, its output in tmp/<name>.log (unless piped)."""
        env = dict(os.environ, PYTHONUNBUFFERED="1", RERUN_ANALYTICS="0")
        if "stdout" not in kw:
            kw["stdout"] = open(self.tmp / f"{name}.log", "ab")  # noqa: SIM115
            kw["stderr"] = subprocess.STDOUT
        kw.setdefault("stdin", subprocess.DEVNULL)
        p = subprocess.Popen(["ip", "netns", "exec", self.ns[host], *argv], env=env, cwd=REPO, **kw)
        self.procs.append(p)
        return p

    def rainbot(self, host: str, *args: str, name: str) -> subprocess.Popen:
        return self.start(host, [sys.executable, "-m", "rainbot", *args], name)

    def client(self, host: str, config: Path, name: str) -> Client:
        p = self.start(host, [sys.executable, "-m", "tests.support.netns_client", str(config)], name,
                       stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=open(self.tmp / f"{name}.log", "ab"))  # noqa: SIM115
        return Client(p, name)

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def close(self) -> None:
        for p in self.procs:  # ip netns exec runs the program in place: its PID is the program's
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 10
        for p in self.procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        for ns in self.ns.values():
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)


def lan_for(tmp_path_factory: Any, name: str) -> Lan:
    """A LAN of the three hosts for a test module: skipped with the reason where namespaces cannot be made,
    failed under CI (which runs as root)."""
    import pytest

    why = why_not()
    if why:
        (pytest.fail if os.environ.get("CI") else pytest.skip)(f"no network namespaces here: {why}")
    return Lan(tmp_path_factory.mktemp(name))


def connect(net: Lan, host: str, config: Path, name: str, attempts: int = 30) -> Client:
    """A client on `host`, retried while the router starts."""
    for _ in range(attempts):
        client = net.client(host, config, name)
        if client.ready.get("ready"):
            return client
        time.sleep(0.5)
    raise RuntimeError(f"{name} could not connect: {client.ready}")


CONSOLE_PORT = 8443


def secured_bench(net: Lan, *, deadman_s: float, devices: tuple[str, ...], speed: float,
                  gate: dict[str, Any] | None = None) -> SimpleNamespace:
    """`secure init` for the LAN, the TLS router on "lab", the simulator, `devices` and the run service on "pi"
    (each as its own role), an operator and a viewer on "remote". `gate`: also the operators' gate (these [gate]
    settings in its own role file) and the console on "lab", serving the LAN."""
    import tomllib

    import tomli_w
    from rainbot.services.bench.simconfig import sim_config

    cfg = sim_config(net.tmp / "run", speed=speed, services=[*devices, "run"])  # the run service beside them
    cfg.zenoh.deadman_s = deadman_s
    if gate is not None:
        console = cfg.section("console")
        console.bind, console.port = net.addr("lab"), CONSOLE_PORT
    cfg.save(net.tmp / "bench.toml")
    sec = net.tmp / "sec"
    made = subprocess.run([sys.executable, "-m", "rainbot", "secure", "init", str(sec),
                           "-c", str(net.tmp / "bench.toml"), "--host", net.addr("lab"),
                           "--listen", f"tls/{net.addr('lab')}:7447"],
                          capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    if made.returncode != 0:
        raise RuntimeError(f"secure init failed: {made.stderr}")
    net.rainbot("lab", "router", "--secure", str(sec), name="router")
    op = connect(net, "remote", sec / "as-operator.toml", "operator")
    procs = {"bench": net.rainbot("pi", "bench", "--config", str(sec / "as-bench.toml"), name="bench")}
    wait_for(lambda: "bench" in op.ask("alive")["alive"], 30, "the simulator on pi")
    for role in devices:
        procs[role] = net.rainbot("pi", role, "--config", str(sec / f"as-{role}.toml"), name=role)
    procs["run"] = net.rainbot("pi", "run-service", "--config", str(sec / "as-run.toml"), name="run")
    wait_for(lambda: {*devices, "run"} <= set(op.ask("alive")["alive"]), 30, "the devices and the run service on pi")
    url = None
    if gate is not None:
        role_file = sec / "as-gate.toml"
        data = tomllib.loads(role_file.read_text())
        data["gate"] = gate
        role_file.write_text(tomli_w.dumps(data))
        procs["gate"] = net.rainbot("lab", "gate", "--config", str(role_file), name="gate")
        wait_for(lambda: "gate" in op.ask("alive")["alive"], 30, "the gate on lab")
        procs["console"] = net.rainbot("lab", "console", "--config", str(sec / "as-console.toml"), name="console")
        wait_for(lambda: "console" in op.ask("alive")["alive"], 30, "the console on lab")
        url = f"http://{net.addr('lab')}:{CONSOLE_PORT}/"
    viewer = connect(net, "remote", sec / "as-viewer.toml", "viewer")
    return SimpleNamespace(net=net, sec=sec, op=op, viewer=viewer, tmp=net.tmp, procs=procs, console=url)


def operator_run(b: SimpleNamespace, name: str, volume_ul: float) -> tuple[subprocess.Popen, Path]:
    """A protocol of two transfers of red (plate A1, A2), run on "lab" as the operator; the run and its log."""
    from ..test_runner import _toml

    proto = b.tmp / f"{name}.toml"
    proto.write_text(_toml([{"kind": "transfer", "source": "red", "destination": f"plate:A{k}", "volume_ul": volume_ul}
                            for k in (1, 2)], name=name))
    log = b.tmp / f"{name}.jsonl"
    run = b.net.rainbot("lab", "run", str(proto), "-c", str(b.sec / "as-operator.toml"), "--log", str(log),
                        name=name)
    return run, log


class Client:
    """A Lab session inside a namespace (tests/support/netns_client.py), asked one JSON line at a time."""

    def __init__(self, proc: subprocess.Popen, name: str) -> None:
        self.proc, self.name = proc, name
        self.ready = self._read(30)

    def _read(self, timeout: float) -> dict[str, Any]:
        assert self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        if not ready:
            raise TimeoutError(f"{self.name}: no answer in {timeout} s")
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"{self.name}: exited ({self.proc.poll()})")
        return json.loads(line)

    def ask(self, action: str, timeout: float = 60, **args: Any) -> dict[str, Any]:
        assert self.proc.stdin is not None
        self.proc.stdin.write((json.dumps({"action": action, **args}) + "\n").encode())
        self.proc.stdin.flush()
        return self._read(timeout)


def put_until_seen(watcher: Any, who: Any, key: str, payload: str, n: int) -> int:
    """`who` puts `payload` on `key` until `watcher` (watching `key`) has seen `n` samples there: a watch reaches
    the router a moment after it is declared, so a first put can find no one. How many it has seen."""
    sent = 0.0

    def seen() -> bool:
        nonlocal sent
        if len(watcher.ask("seen", key=key)["seen"]) >= n:
            return True
        if time.monotonic() - sent > 0.5:
            who.ask("put", key=key, payload=payload)
            sent = time.monotonic()
        return False

    wait_for(seen, 30, f"a put on {key} seen")
    return len(watcher.ask("seen", key=key)["seen"])

