"""The gantry service against the Klipper simulator over a real pty, and Moonraker over real HTTP."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import pytest
from rainbot.services.bench.clock import Clock
from rainbot.services.bench.klipper_sim import KlipperPty, KlipperSim
from rainbot.services.bench.moonraker_sim import MoonrakerSim
from rainbot.services.gantry.klipper import KlipperDriver
from rainbot.services.gantry.moonraker import MoonrakerDriver
from rainbot.shared.errors import BadInput, DeviceError, EStopped, Refused

from .conftest import wait_for
from .test_pipette_bench import start_bench


def test_klipper_sim_response_formats(tmp_path):
    sim = KlipperSim(clock=Clock(50))
    assert sim.execute("G1 X10") == ["!! Must home axis first: 10.000 0.000 0.000 [0.000]", "ok"]
    assert sim.execute("FOO") == ['// Unknown command:"FOO"', "ok"]
    assert sim.execute("G20") == ["!! Machine does not support G20 (inches) command", "ok"]
    assert sim.execute("G28") == ["ok"]
    assert sim.execute("G1 X100 Y9999") == ["!! Move out of range: 100.000 9999.000 505.000 [0.000]", "ok"]
    assert sim.execute("G1 X1 F0") == ["!! Invalid speed in 'G1 X1 F0'", "ok"]
    assert sim.execute("M114") == ["X:0.000 Y:0.000 Z:505.000 E:0.000", "ok"]
    assert sim.execute("M112") == ["// Klipper state: Shutdown", "ok"]
    assert sim.execute("G1 X5")[-2:] == ["!! Shutdown due to M112 command", "ok"]


def test_klipper_driver_over_pty_m400_and_mid_sequence_error(tmp_path):
    sim = KlipperSim(clock=Clock(20))
    pty = KlipperPty(sim, tmp_path / "printer")
    d = KlipperDriver(str(tmp_path / "printer"))
    d.open()
    try:
        d.run(["G28"], 60)
        t0 = time.monotonic()
        d.run(["G1 X200 Y0 Z505 F6000", "M400"], 30)
        assert time.monotonic() - t0 > 0.9 * (200 / 100 + 0.03) / 20  # M400 waited for the motion
        assert sim.position() == pytest.approx((200, 0, 505))
        msg = r"Move out of range: 210.000 500.000 505.000 \[0.000\] \(after .G1 Y500.\)"
        with pytest.raises(DeviceError, match=msg):
            d.run(["G1 X210", "G1 Y500", "G1 X5"], 5)
        assert "G1 X5" not in pty.received  # the sequence stopped at the error
    finally:
        d.close()
        pty.close()


def test_moonraker_driver_over_http():
    sim = KlipperSim(clock=Clock(50))
    srv = MoonrakerSim(sim, api_key="k3y")
    try:
        with pytest.raises(DeviceError, match="API key"):
            MoonrakerDriver(srv.url, "wrong").printer_state()
        d = MoonrakerDriver(srv.url, "k3y")
        assert d.printer_state() == "ready"
        with pytest.raises(DeviceError, match="Must home axis first"):
            d.run(["G1 X10"], 5)
        d.run(["G28", "G1 X20 Y30 F6000", "M400"], 30)
        assert d.position() == pytest.approx((20, 30, 505))
        assert d.query()["homed_axes"] == "xyz"
        d.emergency_stop()
        assert d.printer_state() == "shutdown"
        d.firmware_restart(10)
        assert d.query()["homed_axes"] == ""
    finally:
        srv.close()


def test_gantry_service_refuses_bad_moves_without_sending_bytes(procs, router, lab):
    path, _ = router
    start_bench(procs, path, lab, services=("gantry",))
    gcode: list[str] = []
    lab.subscribe(lab.keys.gcode(), lambda k, d: gcode.append(d["line"]) if d["dir"] == "tx" else None)
    time.sleep(0.3)
    with pytest.raises(Refused, match="not homed"):
        lab.gantry.move_to(100, 100, 300)
    assert not any(g.startswith("G1") for g in gcode)
    lab.gantry.home()
    sent = len(gcode)
    bad = [
        (dict(x=500, y=10, z=300), BadInput, "args.x: 500 is outside"),
        (dict(x=10, y=10, z=300, speed=0.0), BadInput, "speed must be > 0"),
        (dict(x=10, y=10, z=300, speed=900.0), BadInput, "exceeds the printer's limit"),
        (dict(x=240, y=200, z=5), Refused, "through the bottom of mix"),
        (dict(x=180, y=60, z=50, direct=True), Refused, "through"),
    ]
    for args, exc, match in bad:
        with pytest.raises(exc, match=match):
            lab.gantry.move_to(**args)
    with pytest.raises(BadInput):
        lab.call("gantry", "move_to", x="ten", y=1.0, z=300.0)
    with pytest.raises(BadInput, match="unknown labware 'nope'"):
        lab.gantry.to_well("nope")
    with pytest.raises(BadInput, match="no well 'Z9'"):
        lab.gantry.to_well("plate", "Z9")
    time.sleep(0.2)
    assert len(gcode) == sent  # nothing reached the printer
    assert lab.call("bench", "truth")["position"] == pytest.approx([0, 0, 505])
    pos = lab.gantry.to_well("plate", "B3", "top")
    assert pos == pytest.approx([176.0, 313.0, 29.0])


def test_long_move_interrupted_by_estop_then_reset_requires_homing(procs, router, lab):
    path, _ = router
    start_bench(procs, path, lab, services=("gantry",))
    lab.gantry.home()
    box = {}
    th = threading.Thread(target=lambda: box.setdefault("r", _catch(lambda: lab.gantry.move_to(
        420, 420, 500, speed=5.0))))
    th.start()
    wait_for(lambda: (st := lab.state("gantry")) is not None and st.data["moving"], 5, "moving")
    time.sleep(0.2)
    out = subprocess.run([sys.executable, "-m", "rainbot", "estop", "--config", str(path)], capture_output=True,
                         text=True, timeout=30, stdin=subprocess.DEVNULL)
    assert out.returncode == 0 and "gantry" in out.stdout, out.stdout + out.stderr
    th.join(10)
    assert isinstance(box["r"], EStopped)
    p1 = lab.call("bench", "truth")["position"]
    time.sleep(0.5)
    p2 = lab.call("bench", "truth")["position"]
    assert p1 == p2 and p1[0] < 400  # the simulated motion stopped where it was
    assert lab.state("gantry").estopped
    with pytest.raises(EStopped):
        lab.gantry.move_to(10, 10, 400)
    lab.reset("gantry")
    with pytest.raises(Refused, match="not homed"):
        lab.gantry.move_to(10, 10, 400)
    lab.gantry.home()
    assert lab.gantry.move_to(10, 10, 400) == pytest.approx([10, 10, 400])


def _catch(fn):
    try:
        return fn()
    except Exception as exc:
        return exc
