"""A secured bench attacked from a third host with real credentials and plain clients (network namespaces on a
private LAN: tests/support/netns.py; root only, skipped with the reason elsewhere, failed under CI).

The bench: the TLS router, the operators' gate and the console on "lab"; the simulator, gantry, pipette
and sensor on "pi", each as its own role; an operator, a viewer and the attacker on "remote". The attacker
holds a leaked device credential (the sensor's, or the gantry's), or the console's. What must hold: the
key a message arrives on is its sender (shared/identity.py), so no forged acknowledgement confirms a stop,
no forged state hides a latch, no forged event pauses a run, and one cell's device cannot speak for
another cell; the console's credential stops and pauses and does nothing else; a password cannot be
guessed faster than the gate's throttle; a page of another site gets nothing from the console.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from .conftest import wait_for
from .support.netns import CONSOLE_PORT, connect, lan_for, operator_run, put_until_seen, secured_bench

pytestmark = pytest.mark.slow

DEVICES = ("gantry", "pipette", "sensor")
PASSWORD = "correct horse battery"
GATE = {"free_tries": 3, "first_wait_s": 2.0, "max_wait_s": 8.0}


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    from rainbot.services.gate.passwords import hash_password

    net = lan_for(tmp_path_factory, "attacks")
    try:
        b = secured_bench(net, deadman_s=1.0, devices=DEVICES, speed=10.0,
                          gate={**GATE, "operators": {"alice": hash_password(PASSWORD)}})
        b.sensor_thief = connect(net, "remote", b.sec / "as-sensor.toml", "sensor-thief")
        b.gantry_thief = connect(net, "remote", b.sec / "as-gantry.toml", "gantry-thief")
        b.console_thief = connect(net, "remote", b.sec / "as-console.toml", "console-thief")
        b.browser = connect(net, "remote", b.sec / "as-viewer.toml", "browser")  # its HTTP from "remote"
        yield b
    finally:
        net.close()


def _ack(service: str) -> str:
    return json.dumps({"service": service, "op": "forged", "latched": True, "halt_ms": 0.1})


def _state(service: str, estopped: bool, **data: object) -> str:
    return json.dumps({"service": service, "seq": 1, "actuator": True, "estopped": estopped, "busy": False,
                       "data": data})


def _reset_all(b) -> None:
    for role in ("gantry", "pipette"):
        wait_for(lambda r=role: "error" not in b.op.ask("call", service=r, verb="reset", timeout=60), 60,
                 f"{role} reset")


def _page(b, path: str = "", **kw: object) -> dict:
    return b.browser.ask("http", url=f"{b.console}{path}", **kw)


def test_a_forged_ack_on_a_devices_own_key_confirms_nothing_and_the_stop_names_the_frozen_gantry(bench):
    b = bench
    # The sensor's credential answers its own e-stop key, naming the gantry; the gantry's own key it may not serve.
    b.sensor_thief.ask("answer", key="rainbot/bench/estop/sensor", payload=_ack("gantry"))
    b.sensor_thief.ask("answer", key="rainbot/bench/estop/gantry", payload=_ack("gantry"))
    gantry = b.procs["gantry"]
    os.kill(gantry.pid, signal.SIGSTOP)  # frozen: it cannot ack
    try:
        cli = b.net.start("remote", [sys.executable, "-m", "rainbot", "estop", "-c", str(b.sec / "as-operator.toml")],
                          "estop-cli", stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        said = cli.communicate(timeout=60)[0].decode()
        assert cli.returncode == 1, said  # NOT CONFIRMED: the stop does not lie
        assert "E-STOP NOT CONFIRMED by:" in said and "gantry" in said.split("E-STOP NOT CONFIRMED by:")[1], said
        assert "dropped a reply on rainbot/bench/estop/sensor" in said, said
        origin = b.console.rstrip("/")
        res = _page(b, "api/estop", method="POST", headers={"Origin": origin})
        assert res["status"] == 200, res
        stop = json.loads(res["body"])["result"]
        assert not stop["ok"] and ("gantry" in stop["unconfirmed"] or "gantry" in stop["down"]), stop
    finally:
        os.kill(gantry.pid, signal.SIGCONT)
    wait_for(lambda: "gantry" in b.op.ask("alive")["alive"], 30, "the gantry back")
    _reset_all(b)


def test_a_forged_state_hides_no_latch_from_status_or_the_console_nor_chooses_the_twin(bench):
    b = bench
    assert b.op.ask("estop")["ok"]
    forger = b.sensor_thief
    # Its own state key, answered (status asks) and put (the console listens), naming the gantry unlatched.
    forger.ask("answer", key="rainbot/bench/sensor/state", payload=_state("gantry", False))
    for _ in range(40):  # put naming the gantry unlatched; then naming itself the twin
        forger.ask("put", key="rainbot/bench/sensor/state", payload=_state("gantry", False))
        forger.ask("put", key="rainbot/bench/sensor/state",
                   payload=_state("twin", False, url="http://evil.example/twin"))
    forged_seen = 0
    for _ in range(25):
        forger.ask("put", key="rainbot/bench/sensor/state", payload=_state("gantry", False))
        status = b.op.ask("status")["status"]
        snap = json.loads(_page(b, "api/state")["body"])
        forged_seen += (status["gantry"] is not True) + (snap["services"]["gantry"].get("estopped") is not True)
        assert "evil.example" not in json.dumps(snap)
    assert forged_seen == 0
    _reset_all(b)


def test_a_forged_fault_event_naming_the_camera_pauses_no_run(bench):
    b, net = bench, bench.net
    run, _log = operator_run(b, "forged-run", 200)
    wait_for(lambda: ((b.op.ask("state", service="run")["state"] or {}).get("data") or {}).get("item"), 60,
             "the run in hand")
    fault = json.dumps({"service": "camera", "kind": "fault",
                        "data": {"stops_run": True, "message": "forged: the carriage is lost"}})
    deadline = time.monotonic() + 300
    while run.poll() is None and time.monotonic() < deadline:
        b.sensor_thief.ask("put", key="rainbot/bench/sensor/event", payload=fault)
        time.sleep(0.3)
    assert run.returncode == 0, net.log("forged-run")[-3000:]  # a paused run would wait for the operator
    said = net.log("forged-run")  # the follower prints what the run says
    assert "pausing at the next step" not in said and "the carriage is lost" not in said, said[-2000:]
    # and the run service, where the run is, said why it dropped it
    assert "security: dropped a Event on rainbot/bench/sensor/event that names 'camera'" in net.log("run")


def test_one_cells_gantry_credential_speaks_for_no_other_cell(bench):
    """The operator may watch and query every cell; the gantry's credential of cell bench may neither publish
    nor answer as cell other's gantry (a router shared by cells, or linked with another's)."""
    b = bench
    state, event = "rainbot/other/gantry/state", "rainbot/bench/gantry/event"
    b.viewer.ask("watch", key=state)
    b.viewer.ask("watch", key=event)
    b.gantry_thief.ask("answer", key="rainbot/other/estop/gantry", payload=_ack("gantry"))
    marker = json.dumps({"service": "gantry", "kind": "marker"})

    put_until_seen(b.viewer, b.op, state, _state("gantry", True), 1)  # the watch works: the operator may put
    marks = put_until_seen(b.viewer, b.gantry_thief, event, marker, 1)  # and the credential's link is up
    for _ in range(10):  # forged: this cell's gantry credential speaking as cell other's gantry
        b.gantry_thief.ask("put", key=state, payload=_state("gantry", False, forged=True))
    # then a put the credential may make, on the same link: once it has arrived, the ten sent before it would have
    put_until_seen(b.viewer, b.gantry_thief, event, marker, marks + 1)
    seen = b.viewer.ask("seen", key=state)["seen"]
    assert seen and not any(s.get("data", {}).get("forged") for s in seen), seen  # only the operator's
    assert b.op.ask("raw_get", key="rainbot/other/estop/gantry")["ok_replies"] == 0
    all_cells = b.op.ask("estop_all_cells")
    assert "other" not in all_cells["cells"], all_cells


def test_a_stolen_console_credential_stops_and_pauses_and_commands_nothing(bench):
    b, thief = bench, bench.console_thief
    before = thief.ask("state", service="gantry")["state"]
    for service, verb, args in (("gantry", "reset", {}), ("gantry", "home", {}),
                                ("pipette", "switch", {"role": "drain", "mode": "seconds", "seconds": 1.0}),
                                ("ceid", "approve", {"version": 0})):
        refused = thief.ask("call", service=service, verb=verb, args=args, timeout=2)["error"]
        assert refused["code"] == "role", refused  # our own client says so at once ...
        key = f"rainbot/bench/{service}/cmd/{verb}"
        dropped = thief.ask("raw_get", key=key, payload=json.dumps({"args": args}))
        assert dropped["ok_replies"] == 0  # ... and sent anyway, the router drops it
    # The gate answers it, and acts only for a live operator's session.
    refused = thief.ask("call", service="gate", verb="act", args={"token": "x" * 43, "what": "gantry/home"})["error"]
    assert refused["code"] == "not_logged_in", refused
    after = thief.ask("state", service="gantry")["state"]
    assert after["estopped"] == before["estopped"] and after["data"]["position"] == before["data"]["position"]
    assert thief.ask("estop")["ok"]  # a stop needs no privilege
    _reset_all(b)


def test_guessing_a_password_is_throttled_per_name_and_the_right_one_waits_too(bench):
    b = bench
    b.op.ask("watch", key="rainbot/bench/gate/event")
    page = _page(b)
    csrf = page["body"].split('name="csrf" content="')[1].split('"')[0]
    origin = b.console.rstrip("/")

    def login(password: str) -> str:
        res = _page(b, "login", method="POST", headers={"Origin": origin, "Content-Type":
                                                        "application/x-www-form-urlencoded"},
                    body=f"csrf={csrf}&user=alice&password={password}")
        return res["url"]

    t0 = time.monotonic()
    outcomes = [login(f"guess{k}") for k in range(60)]
    took = time.monotonic() - t0
    assert all("login=" in u for u in outcomes), outcomes[:5]
    assert "login=throttled" in outcomes[-1]
    assert "login=throttled" in login(PASSWORD)  # inside the wait the right password is refused unchecked
    events = [e for e in b.op.ask("seen", key="rainbot/bench/gate/event")["seen"] if e.get("kind") == "login"]
    checked = [e for e in events if e["data"].get("why") != "throttled"]
    # 3 free tries, then waits of 2 s, 4 s, 8 s ...: in `took` seconds at most this many are checked.
    allowed = GATE["free_tries"] + sum(1 for k in range(10) if sum(2.0 * 2 ** j for j in range(k + 1)) <= took + 1)
    assert len(checked) <= allowed, (len(checked), allowed, took)
    time.sleep(GATE["max_wait_s"] + 0.5)
    assert "login=" not in login(PASSWORD)  # after the wait, the right one gets in
    snap = json.loads(_page(b, "api/state")["body"])
    assert "alice" not in json.dumps(snap)  # operators are named to nobody on the page


def test_a_page_of_another_site_gets_nothing_from_the_console(bench):
    b = bench
    rebound = f"evil.example:{CONSOLE_PORT}"  # a name the attacker's DNS points at the console's address
    for path, method, headers in (("", "GET", {"Host": rebound}),
                                  ("api/estop", "POST", {"Host": rebound, "Origin": f"http://{rebound}"}),
                                  ("api/state", "GET", {"Host": rebound})):
        res = _page(b, path, method=method, headers=headers)
        assert res["status"] in (403, 421), (path, res["status"])
    ws = {"Connection": "Upgrade", "Upgrade": "websocket", "Sec-WebSocket-Version": "13",
          "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ=="}
    assert _page(b, "ws", headers={**ws, "Origin": "http://evil.example"})["status"] == 403
    page = _page(b)
    assert page["headers"]["X-Content-Type-Options"] == "nosniff"
    csp = page["headers"]["Content-Security-Policy"]
    assert "connect-src 'self';" in csp and "frame-src *" not in csp and "ws:" not in csp, csp
