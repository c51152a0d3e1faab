"""The dead-man on loopback: a run's driver killed, or the router gone, halts and latches the actuators.

(The same across real network links, cut with `ip link set down`: tests/test_multihost.py.)
"""

from __future__ import annotations

import os
import signal
import sys
import textwrap
import time

import pytest
from rainbot.shared.errors import EStopped, RainbotError
from rainbot.shared.ports import free_port, port_open

from .conftest import bench_truth, dead_man_tripped, start_long_move, wait_for
from .test_pipette_bench import start_bench

DEADMAN_S = 0.5

DRIVER = textwrap.dedent("""
    import sys, time
    from rainbot.lab import Lab
    from rainbot.shared.deadman import LeaseHolder
    with Lab.connect(sys.argv[1]) as lab:
        lease = LeaseHolder(lab.session, lab.keys, "run", "deadman-test", lab.config.zenoh.deadman_s)
        lab.gantry.home()
        print("homed", flush=True)
        if sys.argv[2] == "release":
            lease.release()
            print("released", flush=True)
            time.sleep(60)
        lab.gantry.move_to(420, 420, 500, speed=5)
""")


@pytest.fixture
def bench(procs, tmp_path):
    """Router, bench, gantry and pipette (x20 bench time), with a dead-man time of 0.5 s (wall time)."""
    from rainbot.lab import Lab
    from rainbot.services.bench.simconfig import sim_config

    port = free_port()
    cfg = sim_config(tmp_path / "run", router_port=port, speed=20.0, services=["gantry", "pipette"])
    cfg.zenoh.deadman_s = DEADMAN_S
    path = tmp_path / "bench.toml"
    cfg.save(path)
    router = procs.rainbot("router", "--config", str(path), name="router")
    wait_for(port_open(f"tcp/127.0.0.1:{port}"), 10, "router")
    with Lab.connect(path) as lab:
        start_bench(procs, path, lab)
        yield path, lab, router


def _driver(procs, path, mode: str):
    p = procs.start([sys.executable, "-c", DRIVER, str(path), mode], name=f"driver-{mode}")
    wait_for(lambda: "homed" in procs.log(f"driver-{mode}"), 30, "the driver homed")
    return p


def _position(lab) -> list[float]:
    return bench_truth(lab)["position"]


@pytest.mark.slow  # several processes (or key generation): the full suite's, not the editing tier's
def test_a_killed_driver_halts_and_latches_every_actuator_and_nothing_moves_after(procs, bench):
    path, lab, _ = bench
    driver = _driver(procs, path, "move")
    wait_for(lambda: lab.state("gantry").data["moving"], 10, "the gantry moving")
    driver.send_signal(signal.SIGKILL)
    t_kill = time.monotonic()
    driver.wait(5)
    dead_man_tripped(lab, ("gantry", "pipette"), timeout=5)
    tripped_after = time.monotonic() - t_kill
    assert tripped_after < DEADMAN_S + 1.0, tripped_after  # the ttl plus the state's way here, not Zenoh's 10 s
    assert lab.call("bench", "truth")["printer_state"] == "shutdown"  # the halt was the printer's M112
    assert lab.call("bench", "truth")["printer_queued_s"] == 0  # nothing left queued to move it after
    with pytest.raises(EStopped, match="latched"):
        lab.gantry.move_to(100, 100, 400)
    lab.reset("gantry")
    lab.reset("pipette")
    assert lab.latched() == []


@pytest.mark.slow
def test_a_lost_router_stops_a_move_and_its_return_resumes_nothing(procs, bench):
    _path, lab, router = bench
    mover = start_long_move(lab, 5, timeout=10, expected=(RainbotError,))
    os.kill(router.pid, signal.SIGSTOP)  # silent, as a cut cable is: no FIN, no RST, just nothing
    time.sleep(DEADMAN_S + 1.0)
    os.kill(router.pid, signal.SIGCONT)
    mover.join(30)
    wait_for(lambda: {"gantry", "pipette"} <= lab.alive(), 10, "the services back on the router")
    gantry = lab.state("gantry")
    assert gantry.estopped and gantry.latched_why.startswith("dead-man: lost the router"), gantry.latched_why
    assert not lab.state("pipette").estopped  # idle, and no run held: nothing to stop, nothing latched
    assert _position(lab) != [420, 420, 500]
    assert lab.call("bench", "truth")["printer_queued_s"] == 0  # the return of the link resumed nothing
    with pytest.raises(EStopped):
        lab.gantry.move_to(420, 420, 500)


@pytest.mark.slow
def test_a_released_lease_and_a_bad_one_trip_nothing(procs, bench):
    path, lab, _ = bench
    lab.session.put(lab.keys.lease("run"), b"\x92\x01", encoding="application/msgpack")  # not a lease
    lab.session.put(lab.keys.lease("run"), b'{"holder": "run", "run_id": "x", "ttl_s": -1}',
                    encoding="application/json")  # a lease that breaks the rules
    _driver(procs, path, "release")
    wait_for(lambda: "released" in procs.log("driver-release"), 10, "released")
    time.sleep(DEADMAN_S * 3)
    assert lab.latched() == []
    lab.gantry.move_to(100, 100, 400)  # still free to move

