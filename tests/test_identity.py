"""The sender of a message is the key it arrived on (shared/identity.py), on a real router: a reply or a
sample naming another service confirms nothing and shows nothing, and says so. The throttle of the
operators' gate and the console's edge, as functions."""

from __future__ import annotations

import json
import sys

from rainbot.services.console.edge import Edge
from rainbot.services.gate.throttle import Throttle
from rainbot.shared import messages as m
from rainbot.shared.identity import FORGERIES, Sender, received, sender

from .conftest import wait_for


def test_the_sender_is_the_key_and_a_payload_naming_another_is_dropped_and_counted():
    assert sender("rainbot/bench/gantry/state") == Sender("bench", "gantry")
    assert sender("rainbot/b2/estop/pipette") == Sender("b2", "pipette")
    assert sender("rainbot/bench/lease/run") == Sender("bench", "run")
    assert sender("rainbot/bench/estop") is None and sender("other/bench/gantry/state") is None
    state = m.State(service="gantry", seq=1, actuator=True, estopped=True, busy=False)
    ok = received("rainbot/bench/gantry/state", m.encode(state), m.State)
    assert ok is not None and ok[0] == Sender("bench", "gantry")
    before = FORGERIES.by_key["rainbot/bench/sensor/state"]
    assert received("rainbot/bench/sensor/state", m.encode(state), m.State) is None
    assert FORGERIES.by_key["rainbot/bench/sensor/state"] == before + 1
    lease = m.Lease(holder="run", run_id="r1", ttl_s=2.0, held=False)
    assert received("rainbot/bench/lease/other", m.encode(lease), m.Lease) is None  # lets go of nobody's


def test_a_forged_ack_and_a_forged_state_on_the_bus_confirm_and_show_nothing(procs, bare_router, lab):
    path, _ = bare_router
    procs.start([sys.executable, "-m", "tests.support.actuator", "--config", str(path), "--name", "act1"], "act1")
    wait_for(lambda: "act1" in lab.alive(), 20, "the actuator")
    # Another session (any holder of a credential) answers its own e-stop and state keys, naming act1.
    forged_ack = m.encode(m.EStopAck(service="act1", op="x", latched=True, halt_ms=0.1))
    forged_state = m.encode(m.State(service="act1", seq=9, actuator=True, estopped=False, busy=False,
                                    data={"level": 7}))
    qs = [lab.session.declare_queryable("rainbot/bench/estop/forger",
                                        lambda q: q.reply("rainbot/bench/estop/forger", forged_ack)),
          lab.session.declare_queryable("rainbot/bench/forger/state",
                                        lambda q: q.reply("rainbot/bench/forger/state", forged_state))]
    try:
        res = lab.estop()
        assert set(res.acks) == {"act1"} and res.acks["act1"].latched  # its own ack, and only that
        assert res.dropped == ["rainbot/bench/estop/forger"]
        assert lab.state("act1").estopped and "forger" not in lab.status()
        assert lab.status()["act1"].data["level"] == 0
        lab.reset("act1")
        # Now the real one is not latched; the forgery says it is (and the key says it is not act1's).
        forged_latched = m.encode(m.State(service="act1", seq=10, actuator=True, estopped=True, busy=False))
        qs.append(lab.session.declare_queryable("rainbot/bench/forger2/state",
                                                lambda q: q.reply("rainbot/bench/forger2/state", forged_latched)))
        assert not lab.state("act1").estopped and lab.latched() == []
    finally:
        for q in qs:
            q.undeclare()


def test_the_throttle_waits_longer_after_each_failure_and_refuses_the_right_password_inside_the_wait():
    now = [0.0]
    t = Throttle(free=3, first_s=2.0, max_s=8.0, clock=lambda: now[0])
    for _ in range(3):
        assert t.wait_s("user:alice") == 0
        t.failed("user:alice", "source:a")
    assert t.wait_s("user:alice") == 2.0 and t.wait_s("source:a") == 2.0 and t.wait_s("user:bob") == 0
    now[0] = 2.0
    t.failed("user:alice")
    assert t.wait_s("user:alice") == 4.0
    for _ in range(5):
        t.failed("user:alice")
    assert t.wait_s("user:alice") == 8.0  # capped
    t.succeeded("user:alice")
    assert t.wait_s("user:alice") == 0


def test_the_console_answers_at_its_own_addresses_and_pages_only():
    e = Edge("http://127.0.0.1:8080/", ["https://bench.lab.example"], tls=False)
    for host in ("127.0.0.1:8080", "localhost:8080", "10.0.0.5:8080", "[::1]:8080", "bench.lab.example:443"):
        assert e.host_ok(host), host
    for host in ("evil.example:8080", "127.0.0.1:9999", "10.0.0.5", "", "a:b:c", "bench.lab.example:8080"):
        assert not e.host_ok(host), host
    assert e.origin_ok("http://10.0.0.5:8080") and e.origin_ok("https://bench.lab.example")
    for origin in ("null", "http://evil.example:8080", "https://127.0.0.1:8080", "http://bench.lab.example", None,
                   "http://127.0.0.1:8080/x"):
        assert not e.origin_ok(origin), origin
    csp = Edge.page_headers("http://127.0.0.1:5555/?url=x")["Content-Security-Policy"]
    assert "frame-src http://127.0.0.1:5555;" in csp and "connect-src 'self';" in csp
    assert "frame-src 'none'" in Edge.page_headers(None)["Content-Security-Policy"]
    assert "Strict-Transport-Security" in Edge("https://x:1/", [], tls=True).headers()
    assert json.dumps(e.headers())  # plain strings
