"""E-stop across three real actuator processes on a loopback router; liveliness; reset."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time

import pytest
from rainbot.shared.errors import BadInput, EStopped

from .conftest import wait_for


def start_actuators(procs, path, names):
    out = {}
    for n in names:
        out[n] = procs.start([sys.executable, "-m", "tests.support.actuator", "--config", str(path), "--name", n], n)
    return out


@pytest.mark.slow  # several processes (or key generation): the full suite's, not the editing tier's
def test_estop_reaches_three_busy_actuators_latches_and_reset_clears(procs, bare_router, lab):
    path, _ = bare_router
    names = ["act1", "act2", "act3"]
    start_actuators(procs, path, names)
    wait_for(lambda: set(names) <= lab.alive(), 15, "three actuators alive")

    results: dict[str, object] = {}

    def spin(n: str) -> None:
        try:
            results[n] = lab.call(n, "spin", seconds=60.0, timeout=30)
        except Exception as exc:
            results[n] = exc

    threads = [threading.Thread(target=spin, args=(n,)) for n in names]
    for t in threads:
        t.start()
    wait_for(lambda: all((s := lab.state(n)) is not None and s.busy for n in names), 10, "all busy")

    out = subprocess.run([sys.executable, "-m", "rainbot", "estop", "--config", str(path)],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stdout + out.stderr
    for n in names:
        assert f"{n}" in out.stdout and "latched" in out.stdout
    for t in threads:
        t.join(timeout=10)
    for n in names:  # the long commands were cut short with an e-stop error, not completed
        assert isinstance(results[n], EStopped), results[n]
        st = lab.state(n)
        assert st.estopped and not st.busy and st.data["energised"] is False
        with pytest.raises(EStopped):
            lab.call(n, "set", level=3)
        assert lab.state(n).data["level"] == 0
        assert lab.call(n, "ping")["pong"] is True  # non-motion commands still answer

    reset = subprocess.run([sys.executable, "-m", "rainbot", "reset", "act2", "--config", str(path)],
                           capture_output=True, text=True, timeout=30)
    assert reset.returncode == 0, reset.stderr
    assert lab.call("act2", "set", level=4)["level"] == 4
    assert not lab.state("act2").estopped
    with pytest.raises(EStopped):
        lab.call("act1", "set", level=4)


@pytest.mark.slow  # several processes (or key generation): the full suite's, not the editing tier's
def test_estop_exit_code_reflects_a_missing_ack(procs, bare_router, lab):
    path, cfg = bare_router
    # A frozen process's link is dropped after the lease (deadman_s): make it outlast a slow CLI start,
    # so act2 is still alive (and silent) when the e-stop asks.
    cfg.zenoh.deadman_s = 30
    cfg.save(path)
    p = start_actuators(procs, path, ["act1", "act2"])
    wait_for(lambda: {"act1", "act2"} <= lab.alive(), 15, "actuators alive")
    p["act2"].send_signal(signal.SIGSTOP)  # alive by liveliness, but cannot answer
    try:
        out = subprocess.run([sys.executable, "-m", "rainbot", "estop", "--config", str(path)],
                             capture_output=True, text=True, timeout=30)
        assert out.returncode == 1
        assert "act2       NOT CONFIRMED: alive but no ack" in out.stdout
        assert "act1" in out.stdout and "latched" in out.stdout
    finally:
        p["act2"].send_signal(signal.SIGCONT)


@pytest.mark.slow  # several processes (or key generation): the full suite's, not the editing tier's
def test_sigkill_removes_service_from_status_within_2s(procs, bare_router, lab):
    path, _ = bare_router
    p = start_actuators(procs, path, ["act1"])
    wait_for(lambda: "act1" in lab.alive(), 15, "act1 alive")
    out = subprocess.run([sys.executable, "-m", "rainbot", "status", "--config", str(path)],
                         capture_output=True, text=True, timeout=30)
    assert "act1" in out.stdout and "idle" in out.stdout
    p["act1"].kill()
    wait_for(lambda: "act1" not in lab.alive(), 2.0, "act1 gone from liveliness")
    out = subprocess.run([sys.executable, "-m", "rainbot", "status", "--config", str(path)],
                         capture_output=True, text=True, timeout=30)
    assert "act1" not in out.stdout


def test_sigterm_drives_safe_and_exits_zero(procs, bare_router, lab):
    path, _ = bare_router
    p = start_actuators(procs, path, ["act1"])
    wait_for(lambda: "act1" in lab.alive(), 15, "act1 alive")
    assert lab.state("act1").data["safe_calls"] == 1  # driven safe on start
    p["act1"].send_signal(signal.SIGUSR1)  # where every thread stands, in its log, and it runs on
    wait_for(lambda: "in _state_loop" in procs.log("act1") and "in _motion_worker" in procs.log("act1"), 10, "stacks")
    assert lab.call("act1", "ping") == {"pong": True}
    p["act1"].send_signal(signal.SIGTERM)
    try:
        code = p["act1"].wait(timeout=10)
    except subprocess.TimeoutExpired:  # seen once under the whole suite's load: say where it stood
        p["act1"].send_signal(signal.SIGUSR1)
        time.sleep(1)
        pytest.fail("act1 still running 10 s after SIGTERM; its threads:\n" + procs.log("act1")[-8000:])
    assert code == 0
    wait_for(lambda: "act1" not in lab.alive(), 3, "act1 undeclared")


def test_bad_inputs_get_named_errors_and_change_nothing(procs, bare_router, lab):
    path, _ = bare_router
    start_actuators(procs, path, ["act1"])
    wait_for(lambda: "act1" in lab.alive(), 15, "act1 alive")
    cases = [
        ({"level": "3"}, "args.level"),  # wrong type (no silent coercion)
        ({"level": 11}, "args.level"),  # out of range
        ({}, "args.level"),  # missing field
        ({"level": 1, "speed": 2}, "args.speed"),  # unknown field
    ]
    for args, field in cases:
        with pytest.raises(BadInput) as ei:
            lab.call("act1", "set", **args)
        assert ei.value.field == field, ei.value
        assert lab.state("act1").data["level"] == 0
    with pytest.raises(BadInput, match=r"unknown verb 'fly'.*known: .*set"):
        lab.call("act1", "fly")
    with pytest.raises(BadInput, match=r"args.seconds: Input should be a (valid|finite) number"):
        lab.call("act1", "spin", seconds=float("nan"))
    assert lab.call("act1", "set", level=2)["level"] == 2  # still serving


def _get(lab, key: str, payload: bytes | None, encoding: str | None = None) -> list:
    """A raw query as a generic tool sends it: the payload's bytes, with or without a declared encoding."""
    import zenoh

    kw = {"payload": payload} if payload is not None else {}
    if encoding is not None:
        kw["encoding"] = encoding
    return list(lab.session.get(key, timeout=5.0, target=zenoh.QueryTarget.ALL, **kw))


def test_json_is_read_and_answered_in_json_whatever_the_declared_encoding(procs, bare_router, lab):
    import json

    import msgpack

    path, _ = bare_router
    start_actuators(procs, path, ["act1"])
    wait_for(lambda: "act1" in lab.alive(), 15, "act1 alive")
    root = lab.keys.root
    for enc in (None, "text/plain", "application/json"):  # zenoh-cli declares nothing
        [r] = _get(lab, f"{root}/act1/cmd/set", b' {"op": "j1", "args": {"level": 3}}', enc)
        assert json.loads(r.ok.payload.to_bytes())["result"]["level"] == 3 and "json" in str(r.ok.encoding)
        [r] = _get(lab, f"{root}/act1/cmd/set", b'{"args": {"level": 30}}', enc)  # refused, in JSON, naming the field
        assert json.loads(r.err.payload.to_bytes())["field"] == "args.level"
        [r] = _get(lab, f"{root}/act1/state", b"{}", enc)
        assert json.loads(r.ok.payload.to_bytes())["data"]["level"] == 3
    [r] = _get(lab, f"{root}/act1/state", None)  # no payload: msgpack, as our own clients expect
    assert msgpack.unpackb(r.ok.payload.to_bytes())["service"] == "act1"
    [r] = _get(lab, f"{root}/act1/cmd/set", msgpack.packb({"args": {"level": 4}}))
    assert msgpack.unpackb(r.ok.payload.to_bytes())["result"]["level"] == 4
    [r] = _get(lab, f"{root}/act1/cmd/set", b"{not json")  # JSON-looking but broken: refused as JSON, no crash
    assert "not valid JSON" in json.loads(r.err.payload.to_bytes())["message"]
    [ack] = _get(lab, f"{root}/estop/act1", b'{"op": "stop-1"}')
    assert json.loads(ack.ok.payload.to_bytes()) | {"op": "stop-1", "latched": True} == json.loads(
        ack.ok.payload.to_bytes())
    lab.reset("act1")

    events: list = []
    lab.subscribe(lab.keys.event("act1"), lambda _k, ev: events.append(ev))
    lab.session.put(f"{root}/act1/cmd/set", b'{"args": {"level": 9}}')  # a put: commands are queries
    wait_for(lambda: any(e["kind"] == "not_a_query" for e in events), 5, "the not_a_query event")
    assert "commands are queries" in next(e for e in events if e["kind"] == "not_a_query")["data"]["message"]
    assert lab.state("act1").data["level"] == 4  # nothing was done


def test_an_estop_asked_again_is_judged_by_one_rule_the_silent_and_the_unlatched_unconfirmed():
    """One definition of confirmed for the CLI, the console and a fleet: every actuator latched (a later
    answer standing for its sender) and no live service silent; those down are never waited for."""
    from rainbot.lab import EStopResult, confirmed
    from rainbot.shared import messages as m

    def ack(name: str, latched: bool = True) -> m.EStopAck:
        return m.EStopAck(service=name, op="estop", latched=latched, halt_ms=0.1)

    first = EStopResult(acks={"gantry": ack("gantry"), "pipette": ack("pipette", latched=False)},
                        latency_ms={"gantry": 1.0, "pipette": 1.0}, missing={"sensor", "twin"},
                        down={"pump": "pump not running"}, actuators={"gantry", "pipette", "sensor", "pump"})
    assert first.waiting == {"pipette", "sensor", "twin"} and not first.ok  # the pump is down: not waited for
    later = EStopResult(acks={"pipette": ack("pipette"), "sensor": ack("sensor")},
                        latency_ms={"pipette": 2.0, "sensor": 2.0}, missing={"gantry", "twin"},
                        actuators={"gantry", "pipette", "sensor"})
    both = first.merged(later)
    assert both.waiting == {"twin"} and both.down == {"pump": "pump not running"} and not both.ok
    assert not confirmed({"bench": both}) and confirmed({})  # nothing asked of: nothing unconfirmed
    quiet = both.merged(EStopResult(acks={"twin": ack("twin"), "pump": ack("pump")}, latency_ms={"twin": 3.0,
                                                                                                 "pump": 3.0}))
    assert quiet.ok and confirmed({"bench": quiet}) and not quiet.waiting and not quiet.down
    undone = quiet.merged(EStopResult(acks={"gantry": ack("gantry", latched=False)}, latency_ms={"gantry": 4.0}))
    assert undone.unconfirmed == {"gantry"} and not confirmed({"a": quiet, "b": undone})  # the later answer stands
