"""A secured bench on loopback: `secure init` makes the CA, the router's certificate, the users and a config
per role; the TLS router admits those users only, and nothing reaches it in plain TCP or without the CA."""

from __future__ import annotations

import base64
import os
import stat
import subprocess
import sys
import tomllib
from collections.abc import Callable
from pathlib import Path

import pytest
import tomli_w
from rainbot.shared.config import load_config
from rainbot.shared.errors import NotAlive
from rainbot.shared.ports import free_port, port_open

from .conftest import needs_tool, wait_for

pytestmark = needs_tool("openssl", "openssl")


def role_variant(sec: Path, role: str, name: str, change: Callable[[dict], None]) -> Path:
    """A copy of a role's config with its [zenoh] table changed, as someone trying their luck would."""
    data = tomllib.loads((sec / f"as-{role}.toml").read_text())
    change(data["zenoh"])
    (sec / name).write_text(tomli_w.dumps(data))
    return sec / name


def wrong_password(z: dict) -> None:
    z["password"] = "guess"


def no_ca(z: dict) -> None:
    z.pop("tls")


def plain_tcp(z: dict) -> None:
    """The router's own address and port, in plain TCP."""
    z["connect"] = [z["connect"][0].replace("tls/", "tcp/").replace("/localhost:", "/127.0.0.1:")]


REFUSED = (wrong_password, no_ca, plain_tcp)  # each must be refused by the router


def _svc(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rainbot", *args], capture_output=True, text=True, timeout=120,
                          stdin=subprocess.DEVNULL)


@pytest.mark.slow
def test_the_tls_router_admits_its_users_only(procs, tmp_path):
    from rainbot.lab import Lab
    from rainbot.services.bench.simconfig import sim_config

    bench = tmp_path / "bench.toml"
    sim_config(tmp_path / "run", router_port=free_port(), services=[]).save(bench)
    port = free_port()
    res = _svc("secure", "init", str(tmp_path / "sec"), "-c", str(bench), "--listen", f"tls/127.0.0.1:{port}")
    assert res.returncode == 0, res.stderr
    sec = tmp_path / "sec"
    users = dict(line.split(":", 1) for line in (sec / "users.txt").read_text().split())
    assert set(users) >= {"gantry", "pipette", "sensor", "operator", "viewer", "console"}
    assert all(pw not in res.stdout + res.stderr for pw in users.values())  # passwords are never printed
    for f in ("users.txt", "router.toml", "as-operator.toml"):
        assert stat.S_IMODE(os.stat(sec / f).st_mode) == 0o600, f
    assert not (sec / "ca.key").exists() and stat.S_IMODE(os.stat(tmp_path / "sec-ca" / "ca.key").st_mode) == 0o600
    again = _svc("secure", "init", str(sec), "-c", str(bench))
    assert again.returncode == 2 and "never overwrites credentials" in again.stderr
    # A role's config is the bench's, with its own credentials: the deck and devices mean what they meant.
    op = load_config(sec / "as-operator.toml")
    assert op.zenoh.user == "operator" and op.path(op.deck) == load_config(bench).path(load_config(bench).deck)

    procs.rainbot("router", "--secure", str(sec), name="router")
    wait_for(port_open(f"tcp/127.0.0.1:{port}"), 15, "the TLS router")
    with Lab.connect(sec / "as-operator.toml") as lab:  # TLS to localhost, checked against the CA, as operator
        assert lab.alive() == set()
    for change in REFUSED:
        with pytest.raises(NotAlive):
            Lab.connect(role_variant(sec, "viewer", f"{change.__name__}.toml", change))


@pytest.mark.slow
def test_the_router_gives_each_role_what_it_may_do_and_nothing_more(procs, tmp_path):
    from rainbot.lab import Lab
    from rainbot.services.bench.simconfig import sim_config
    from rainbot.shared.errors import Refused

    bench = tmp_path / "bench.toml"
    sim_config(tmp_path / "run", router_port=free_port(), services=["gantry", "pipette"], speed=20.0).save(bench)
    port = free_port()
    assert _svc("secure", "init", str(tmp_path / "sec"), "-c", str(bench), "--listen",
                f"tls/127.0.0.1:{port}").returncode == 0
    sec = tmp_path / "sec"
    procs.rainbot("router", "--secure", str(sec), name="router")
    wait_for(port_open(f"tcp/127.0.0.1:{port}"), 15, "the TLS router")
    with Lab.connect(sec / "as-operator.toml") as op, Lab.connect(sec / "as-viewer.toml") as viewer, \
            Lab.connect(sec / "as-gantry.toml") as device:
        procs.rainbot("bench", "--config", str(sec / "as-bench.toml"), name="bench")  # each device as itself
        wait_for(lambda: "bench" in viewer.alive(), 30, "the simulator, seen by a viewer")
        for role in ("gantry", "pipette"):
            procs.rainbot(role, "--config", str(sec / f"as-{role}.toml"), name=role)
        wait_for(lambda: {"gantry", "pipette"} <= viewer.alive(), 30, "the devices, seen by a viewer")
        assert viewer.state("gantry").data["homed_axes"] == ""  # a viewer reads state
        with pytest.raises(Refused, match="may read, e-stop and pause, not command"):
            viewer.gantry.home()
        # Sent by hand anyway, the router drops it: the gantry never sees it.
        assert [r for r in viewer.session.get("rainbot/bench/gantry/cmd/home", timeout=1.0) if r.ok] == []
        assert op.call("gantry", "describe")["verbs"]  # an operator commands
        with Lab.connect(sec / "as-console.toml") as gateway:  # the console reads; it commands through the gate
            assert gateway.state("pipette") is not None
            with pytest.raises(Refused, match="role"):
                gateway.call("gantry", "describe")
            assert [r for r in gateway.session.get("rainbot/bench/gantry/cmd/describe", timeout=1.0) if r.ok] == []
        seen: list[str] = []
        op.subscribe("rainbot/bench/pipette/state", lambda k, d: seen.append(d.get("service")))
        device.session.put("rainbot/bench/pipette/state", b'{"service": "forged"}')  # a device as another
        with pytest.raises(Refused, match="role"):  # nor does a device command another: refused at once ...
            device.call("pipette", "describe", timeout=1.0)
        # ... and sent by hand, dropped by the router
        assert [r for r in device.session.get("rainbot/bench/pipette/cmd/describe", timeout=1.0) if r.ok] == []
        res = viewer.estop()  # a stop never waits for a privilege
        assert res.ok and set(op.latched()) == {"gantry", "pipette"}, res
        wait_for(lambda: "pipette" in seen, 5, "the pipette's own states")  # the subscriber does hear states
        assert "forged" not in seen



@pytest.mark.slow
def test_mutual_tls_asks_each_role_for_its_certificate_and_its_password(procs, tmp_path):
    """`--mtls`: a certificate per role (common name = role); the router admits a client with a certificate of
    its CA only, and its rules know a role by its user name AND its certificate's common name."""
    from rainbot.lab import Lab

    bench = tmp_path / "bench.toml"
    bench.write_text('cell = "bench"\nservices = []\n')
    port = free_port()
    sec = tmp_path / "sec"
    res = _svc("secure", "init", str(sec), "-c", str(bench), "--listen", f"tls/127.0.0.1:{port}", "--mtls")
    assert res.returncode == 0, res.stderr
    viewer_tls = tomllib.loads((sec / "as-viewer.toml").read_text())["zenoh"]["tls"]
    (tmp_path / "viewer.crt").write_bytes(base64.b64decode(viewer_tls["connect_certificate_base64"]))
    subject = subprocess.run(["openssl", "x509", "-in", str(tmp_path / "viewer.crt"), "-noout", "-subject"],
                             capture_output=True, text=True, check=True).stdout
    assert "CN = viewer" in subject or "CN=viewer" in subject, subject
    assert stat.S_IMODE(os.stat(sec / "as-viewer.toml").st_mode) == 0o600  # its key inside, the file 0600
    procs.rainbot("router", "--secure", str(sec), name="router")
    wait_for(port_open(f"tcp/127.0.0.1:{port}"), 15, "the mTLS router")

    def variant(name: str, cert_of: str | None) -> Path:
        def change(z: dict) -> None:
            if cert_of is None:
                del z["tls"]["connect_certificate_base64"], z["tls"]["connect_private_key_base64"]
            else:
                other = tomllib.loads((sec / f"as-{cert_of}.toml").read_text())["zenoh"]["tls"]
                z["tls"].update({k: other[k] for k in ("connect_certificate_base64", "connect_private_key_base64")})

        return role_variant(sec, "operator", name, change)

    with pytest.raises(NotAlive):  # no client certificate: the TLS handshake is refused
        Lab.connect(variant("no-cert.toml", None))
    with Lab.connect(sec / "as-operator.toml") as device, Lab.connect(sec / "as-operator.toml") as op, \
            Lab.connect(variant("mixed.toml", "viewer")) as mixed:  # the operator's password, a viewer's certificate
        called: list[str] = []

        def answer(query) -> None:
            called.append(str(query.key_expr))
            query.reply(query.key_expr, b"{}")

        q = device.session.declare_queryable("rainbot/bench/gantry/cmd/*", answer)
        wait_for(lambda: [r for r in op.session.get("rainbot/bench/gantry/cmd/describe", timeout=1.0) if r.ok], 5,
                 "the operator's query answered")
        assert [r for r in mixed.session.get("rainbot/bench/gantry/cmd/home", timeout=1.0) if r.ok] == []
        assert all(k.endswith("/describe") for k in called), called  # the mixed identity's query never arrived
        q.undeclare()
