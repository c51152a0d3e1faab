"""A secured bench across three hosts (network namespaces on a private LAN: tests/support/netns.py):
the TLS router on "lab", the device services and the simulated bench on "pi", an operator and a viewer on
"remote", each as its own role. Needs root: skipped with the reason on a user's machine, failed under CI."""

from __future__ import annotations

import json
import time
from typing import Any

import pytest

from .conftest import wait_for
from .support.netns import connect, lan_for, operator_run, put_until_seen, secured_bench
from .test_secure import REFUSED, role_variant

pytestmark = pytest.mark.slow

DEADMAN_S = 1.0
DEVICES = ("gantry", "pipette")


def bench_truth(op: Any, timeout: float = 10.0) -> dict[str, Any]:
    """The simulator's truth. Its token and its queryable reach the router as two declarations when the pi
    rejoins, so ask until the queryable answers, and say the last answer if it never does."""
    deadline = time.monotonic() + timeout
    while True:
        answer = op.ask("call", service="bench", verb="truth")
        if "result" in answer:
            return answer["result"]
        assert time.monotonic() < deadline, f"the simulator's truth: {answer}"
        time.sleep(0.2)


@pytest.fixture(scope="module")
def lan(tmp_path_factory):
    net = lan_for(tmp_path_factory, "lan")
    try:
        yield secured_bench(net, deadman_s=DEADMAN_S, devices=DEVICES, speed=10.0)
    finally:
        net.close()


def test_across_hosts_the_router_refuses_what_a_role_may_not_do(lan):
    refused = lan.viewer.ask("call", service="gantry", verb="home")["error"]
    assert refused["type"] == "Refused" and "may read, e-stop and pause, not command" in refused["message"]
    assert lan.viewer.ask("raw_get", key="rainbot/bench/gantry/cmd/home")["ok_replies"] == 0  # sent anyway: dropped
    assert lan.viewer.ask("state", service="gantry")["state"]["data"]["homed_axes"] == ""  # nothing happened
    assert "error" not in lan.op.ask("call", service="gantry", verb="describe")  # an operator commands

    for change in REFUSED:
        client = lan.net.client("remote", role_variant(lan.sec, "operator", f"{change.__name__}.toml", change),
                                change.__name__)
        assert client.ready["error"]["type"] == "NotAlive", (change.__name__, client.ready)

    # A device cannot speak for another: the pipette's user puts a gantry state; nobody hears it.
    lan.op.ask("watch", key="rainbot/bench/gantry/state")
    forger = connect(lan.net, "pi", lan.sec / "as-pipette.toml", "forger")
    lan.op.ask("watch", key="rainbot/bench/pipette/event")
    event, marker = "rainbot/bench/pipette/event", json.dumps({"service": "pipette", "kind": "marker"})
    wait_for(lambda: lan.op.ask("seen", key="rainbot/bench/gantry/state")["seen"], 10, "the gantry's own states")
    marks = put_until_seen(lan.op, forger, event, marker, 1)  # both watches live, the forger's link up
    forger.ask("put", key="rainbot/bench/gantry/state", payload=json.dumps({"service": "forged"}))
    # then what it may put, on the same link: once that has arrived, the forged state, sent first, would have too
    put_until_seen(lan.op, forger, event, marker, marks + 1)
    seen = {s.get("service") for s in lan.op.ask("seen", key="rainbot/bench/gantry/state")["seen"]}
    assert seen == {"gantry"}, seen


def test_an_operators_estop_from_remote_latches_every_actuator_on_the_pi(lan):
    res = lan.op.ask("estop")
    assert res["ok"] and res["latched"] == list(DEVICES), res
    for role in DEVICES:
        st = lan.viewer.ask("state", service=role)["state"]
        assert st["estopped"] and st["latched_why"].startswith("e-stop"), st
    viewer_stop = lan.viewer.ask("estop")  # a viewer may stop too: a stop never waits for a privilege
    assert viewer_stop["ok"], viewer_stop
    for role in DEVICES:
        assert "error" not in lan.op.ask("call", service=role, verb="reset"), role


def test_a_cut_link_to_the_pi_mid_move_halts_and_latches_and_the_run_waits_for_the_operator(lan):
    op, net = lan.op, lan.net
    run, log = operator_run(lan, "run", 300)

    def moving() -> bool:
        st = op.ask("state", service="gantry")["state"]
        return bool(st and st["data"]["moving"])

    wait_for(moving, 60, "the gantry moving in the run")
    cut_at = time.time()
    net.cut("pi")
    time.sleep(DEADMAN_S + 2.0)
    net.mend("pi")
    # the simulator rejoins on its own session: its queryable can come back after the devices' tokens
    wait_for(lambda: {"bench", *DEVICES} <= set(op.ask("alive")["alive"]), 20, "the pi back on the router")
    for role in DEVICES:  # each latched by its own dead-man: the run's lease and the router went silent together
        # "alive" can come back before a rejoined service's state does: wait for the state itself
        wait_for(lambda r=role: op.ask("state", service=r)["state"] is not None, 20, f"{role}'s state after the mend")
        st = op.ask("state", service=role)["state"]
        assert st["estopped"] and st["latched_why"].startswith("dead-man: "), st
    truth = bench_truth(op)
    assert truth["printer_state"] == "shutdown"
    halted_after = truth["printer_shutdown_at"] - cut_at
    assert 0 < halted_after < DEADMAN_S + 0.5, halted_after  # the printer's M112 (benchmarks/multihost.py times it)
    assert truth["printer_queued_s"] == 0  # shut down with nothing left queued: nothing moves it after

    wait_for(lambda: (op.ask("state", service="run")["state"] or {}).get("data", {}).get("waiting_for_operator"),
             60, "the run waiting for the operator")
    early = op.ask("call", service="run", verb="resume")["error"]
    assert "still latched" in early["message"], early  # the link's return resumed nothing, nor may a resume
    for role in DEVICES:
        assert "error" not in op.ask("call", service=role, verb="reset"), role
    assert "error" not in op.ask("call", service="run", verb="resume")
    assert run.wait(timeout=180) == 0, net.log("run")[-3000:]
    records = [json.loads(x) for x in log.read_text().splitlines()]
    assert sorted(r["unit"] for r in records if r["kind"] == "done") == ["step 1", "step 2"]
