"""The gantry: its drivers against the simulated printer over a real pty and real HTTP, its setup check,
a link that stays in step, bounded look-ahead, and the service on the simulated bench."""

from __future__ import annotations

import contextlib
import subprocess
import sys
import threading
import time

import pytest
from rainbot.services.bench.clock import Clock
from rainbot.services.bench.config import SimConfig
from rainbot.services.bench.klipper_pty import KlipperPty
from rainbot.services.bench.klipper_sim import KlipperSim
from rainbot.services.bench.moonraker_sim import MoonrakerSim
from rainbot.services.bench.printer_cfg import stock_printer, write_bench_printer
from rainbot.services.gantry import setup_check
from rainbot.services.gantry.config import GantryConfig
from rainbot.services.gantry.driver import PrinterSetup
from rainbot.services.gantry.klipper import KlipperDriver
from rainbot.services.gantry.moonraker import MoonrakerDriver
from rainbot.shared.config import Limits
from rainbot.shared.errors import BadInput, CommandTimeout, DeviceError, EStopped, Refused

from .conftest import wait_for
from .test_pipette_bench import start_bench

TOP = (0.0, 0.0, 505.0)  # powered on where homing ends: homing takes no time


def bench_printer(tmp_path, scale: float = 50.0, include: bool = True, **kw) -> KlipperSim:
    """The bench's simulated printer: a stock Neptune 4 Max, with (or without) rainbot.cfg included."""
    return KlipperSim(write_bench_printer(tmp_path / "cfg", include=include), clock=Clock(scale), **kw)


@contextlib.contextmanager
def pty_link(sim: KlipperSim, where, **driver_kw):
    """The printer on a real pseudo-terminal and our driver on the other end; all three closed after."""
    pty = KlipperPty(sim, where)
    d = KlipperDriver(str(where), **driver_kw)
    try:
        d.open()
        yield d, pty
    finally:
        d.close()
        pty.close()
        sim.close()


def test_klipper_sim_response_formats(tmp_path):
    sim = bench_printer(tmp_path)
    assert sim.execute("G1 X10") == ["!! Must home axis first: 10.000 0.000 0.000 [0.000]", "ok"]
    assert sim.execute("FOO") == ['// Unknown command:"FOO"', "ok"]
    assert sim.execute("G20") == ["!! Machine does not support G20 (inches) command", "ok"]
    assert sim.execute("G28") == ["ok"]
    assert sim.execute("G1 X100 Y9999") == ["!! Move out of range: 100.000 9999.000 505.000 [0.000]", "ok"]
    assert sim.execute("G1 X1 F0") == ["!! Invalid speed in 'G1 X1 F0'", "ok"]
    assert sim.execute("M114") == ["X:0.000 Y:0.000 Z:505.000 E:0.000", "ok"]
    assert sim.execute("M112") == ["ok"]
    assert sim.execute("G1 X5")[-2:] == ["!! Shutdown due to M112 command", "ok"]
    assert sim.execute("M114") == ["X:0.000 Y:0.000 Z:505.000 E:0.000", "ok"]  # still answers while shut down


def test_stock_printer_homes_x_y_then_z_down_and_the_include_lifts_z_first(tmp_path):
    """Without rainbot.cfg, G28 homes X, then Y, then Z DOWN to its probe (klippy's order): a tip left low
    is dragged through the labware, then driven into the deck. With it, Z goes to the top first."""
    stock = KlipperSim(stock_printer(), clock=Clock(1000), position=(240.0, 200.0, 30.0))
    assert stock.execute("G28") == ["ok"]
    assert stock.homing_log == [("x", False), ("y", False), ("z", False)]
    assert stock.position()[2] == pytest.approx(0.65)  # the probe's trigger height: the tip is in the deck
    ours = bench_printer(tmp_path, 1000, position=(240.0, 200.0, 30.0))
    assert ours.execute("G28") == ["ok"]
    assert ours.homing_log == [("z", True), ("x", False), ("y", False)]
    assert ours.position() == pytest.approx((0, 0, 505))


def test_setup_check_names_every_mismatch():
    good = PrinterSetup((0, 0, -5), (430, 430, 505), True, 505.0, "tmc2209_stepper_z:virtual_endstop",
                        "\nG28 Z\nG28 X Y", False, True)
    assert setup_check.problems(good, Limits()) == []
    stock = PrinterSetup((0, 0, -5), (400, 430, 505), None, None, "probe:z_virtual_endstop", None, True, False)
    found = setup_check.problems(stock, Limits())
    assert any("gantry.limits.x 0..430 is not inside the printer's X 0..400" in p for p in found)
    assert any("Z homes down" in p and "probe:z_virtual_endstop" in p for p in found)
    assert any("no [homing_override]" in p for p in found)
    assert any("[safe_z_home]" in p for p in found)
    assert any("[respond] is missing" in p for p in found)
    xy_first = PrinterSetup((0, 0, -5), (430, 430, 505), True, 500.0, "", "G28 X Y\nG28 Z", False, True)
    found = setup_check.problems(xy_first, Limits())
    assert any("position_endstop is 500.0, not the top of travel (505)" in p for p in found)
    assert any("does not home Z alone first" in p and "G28 X Y" in p for p in found)
    assert setup_check.problems(None, Limits()) == ["the printer does not know RAINBOT_REPORT: install "
                                                    "deploy/klipper/rainbot.cfg (docs/klipper.md)"]


def test_the_driver_reads_the_printers_setup_over_both_links(tmp_path):
    sim = bench_printer(tmp_path)
    srv = MoonrakerSim(sim)
    try:
        with pty_link(sim, tmp_path / "printer") as (d, _pty):
            over_pty, over_http = d.setup(), MoonrakerDriver(srv.url).setup()
    finally:
        srv.close()
    assert over_pty == over_http
    assert over_pty.axis_maximum == (430, 430, 505) and over_pty.z_homing_positive_dir is True
    assert over_pty.homing_override.split() == ["G28", "Z", "G28", "X", "Y"]
    assert setup_check.problems(over_pty, Limits()) == []
    stock = KlipperSim(stock_printer(), clock=Clock(50))
    with pty_link(stock, tmp_path / "stock", sync_timeout=1.0) as (d, _pty):
        # no RESPOND: the link is proven with an unknown command's echo instead
        assert d.synced and d.respond is False
        assert d.setup() is None  # no RAINBOT_REPORT either: the include is not installed
        assert d.position() == (0, 0, 0)


@pytest.mark.slow  # waits out real device timings
def test_klipper_driver_over_pty_m400_and_mid_sequence_error(tmp_path):
    sim = bench_printer(tmp_path, 20)
    with pty_link(sim, tmp_path / "printer") as (d, pty):
        d.run(["G28"], 60)
        t0 = time.monotonic()
        d.run(["G1 X200 Y0 Z505 F6000", "M400"], 30)
        assert time.monotonic() - t0 > 0.9 * (200 / 100 + 0.03) / 20  # M400 waited for the motion
        assert sim.position() == pytest.approx((200, 0, 505))
        msg = r"Move out of range: 210.000 500.000 505.000 \[0.000\] \(after .G1 Y500.\)"
        with pytest.raises(DeviceError, match=msg):
            d.run(["G1 X210", "G1 Y500", "G1 X5"], 5)
        assert "G1 X5" not in pty.received  # the sequence stopped at the error


@pytest.mark.slow
def test_link_stays_in_step_through_a_slow_restart_and_a_timeout(tmp_path):
    """The scenario seen with real klippy paused 3 s after a restart: the old driver's fixed 2 s STATUS
    timeout left a late ok in the buffer, G28 'completed' in 0 ms, M114 found no position, and every
    M400 returned early. Here the driver re-synchronises and each answer belongs to its line."""
    scale = 10.0
    sim = bench_printer(tmp_path, scale, restart_s=30.0, position=TOP)  # deaf for 3 s of wall time after the restart
    with pty_link(sim, tmp_path / "printer") as (d, _pty):
        d.run(["G28", "G1 X100 Z300 F6000", "M400"], 120)
        d.run(["M112"], 5)
        t0 = time.monotonic()
        d.firmware_restart(timeout=30)  # deaf for 3 s, then it answers what queued up
        assert time.monotonic() - t0 > 2.9
        t0 = time.monotonic()
        d.run(["G28"], 120)
        homing = (time.monotonic() - t0) * scale
        assert homing > 0.9 * (205 / 10 + 100 / 50)  # Z from 300 to the top at 10 mm/s, X from 100 at 50 mm/s
        assert d.position() == pytest.approx((0, 0, 505))
        t0 = time.monotonic()
        d.run(["G1 X200 F6000", "M400"], 30)
        assert (time.monotonic() - t0) * scale > 0.9 * 200 / 100  # M400 waited for the 2 s move
        sim.deafen(20.0)  # the host reads nothing for 2 s of wall time
        with pytest.raises(CommandTimeout, match="re-synchronised"):
            d.run(["M114"], 0.5)
        assert d.position() == pytest.approx((200, 0, 505))  # the late ok was not taken for this one
        t0 = time.monotonic()
        d.run(["G1 X400 F6000", "M400"], 30)
        assert (time.monotonic() - t0) * scale > 0.9 * 200 / 100
        assert sim.position() == pytest.approx((400, 0, 505))
        assert d.resyncs >= 3


@pytest.mark.slow
def test_sim_holds_a_g1_ok_while_a_second_of_motion_is_queued_and_a_pending_m400_ends_plain_at_m112(tmp_path):
    sim = bench_printer(tmp_path, 1.0, position=TOP)
    with pty_link(sim, tmp_path / "printer") as (d, _pty):
        d.run(["G28"], 120)
        t0 = time.monotonic()
        d.run(["G1 X250 F6000"], 30)  # 2.5 s of motion: klippy answers when about 1 s is left
        assert 1.2 < time.monotonic() - t0 < 2.3
        d.run(["G1 X0 F6000"], 30)
        box: dict = {}
        th = threading.Thread(target=lambda: box.setdefault("r", _catch(lambda: d.run(["M400"], 30))))
        th.start()
        time.sleep(0.3)
        d.emergency_stop()
        th.join(5)
        assert isinstance(box["r"], EStopped)  # the driver knows it sent M112 ...
        wait_for(lambda: sim.state == "shutdown", 2, "the printer read the M112")  # its pty reader is a thread
        assert "ok" in sim.execute("STATUS")[-1]
        assert sim.halted_at[0] > 10  # ... and the carriage stopped mid-move
    raw = bench_printer(tmp_path, 1.0, position=TOP)
    raw.execute("G28")
    raw.execute("G1 X250 F6000")
    fut = raw.submit("M400")
    time.sleep(0.2)
    raw.emergency_stop()
    assert fut.result(5).lines == ["ok"]  # a pending M400 ends with a plain ok, as klippy answers
    raw.close()


def test_moonraker_driver_over_http_decides_shutdown_from_printer_info(tmp_path):
    sim = bench_printer(tmp_path, 50)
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
        assert d.query("toolhead=homed_axes")["toolhead"]["homed_axes"] == "xyz"
        # A move in flight when the printer stops answers 200: the driver still reports the stop.
        box: dict = {}
        th = threading.Thread(target=lambda: box.setdefault("r", _catch(lambda: d.run(["G1 X400 F600", "M400"], 60))))
        th.start()
        wait_for(lambda: sim.toolhead.queued_s() > 0, 5, "moving")
        t0 = time.perf_counter()
        d.emergency_stop()
        assert time.perf_counter() - t0 < 0.05  # the POST runs on the driver's own thread
        th.join(10)
        assert isinstance(box["r"], EStopped), box
        wait_for(lambda: (d.estop_report or {}).get("sent"), 5, "the e-stop confirmed")
        assert d.printer_state() == "shutdown" and "webhooks request" in sim.state_message
        fresh = MoonrakerDriver(srv.url, "k3y")  # knows nothing of the stop: reads it from /printer/info
        with pytest.raises(EStopped, match="Shutdown due to webhooks request"):
            fresh.run(["G1 X10"], 5)  # Moonraker says "Unknown" for the multi-line shutdown error
        d.firmware_restart(10)
        assert d.query("toolhead=homed_axes")["toolhead"]["homed_axes"] == ""
    finally:
        srv.close()
        sim.close()


@pytest.mark.slow  # a bench, a homing and real moves at x20
def test_gantry_service_refuses_bad_moves_without_sending_bytes(procs, router, lab):
    path, _ = router
    start_bench(procs, path, lab, services=("gantry",))
    gcode: list[str] = []
    lab.subscribe(lab.keys.gcode(), lambda k, d: gcode.append(d["line"]) if d["dir"] == "tx" else None)

    def received() -> dict[str, int]:
        """What the printer was given, by command, but the gantry's own STATUS polls. The gantry answers a
        command only after each line it sent was answered, so a count read after a refusal is final."""
        return {k: n for k, n in lab.call("bench", "truth")["printer_received"].items() if k != "STATUS"}

    before = received()
    with pytest.raises(Refused, match="not homed"):
        lab.gantry.move_to(100, 100, 300)
    assert received() == before
    lab.gantry.home()
    # the bus shows what was sent: home() ends with the M114 that reads where it stopped, delivered later
    wait_for(lambda: "M114" in gcode[gcode.index("G28"):] if "G28" in gcode else False, 2, "G28 .. M114 on the bus")
    assert received()["G28"] == before.get("G28", 0) + 1
    before, sent = received(), len(gcode)
    bad = [
        (dict(x=500, y=10, z=300), BadInput, "args.x: 500 is outside"),
        (dict(x=10, y=10, z=300, speed=0.0), BadInput, "args.speed: 0 mm/s is outside"),
        (dict(x=10, y=10, z=300, speed=1e-9), BadInput, "args.speed: 1e-09 mm/s is outside"),
        (dict(x=10, y=10, z=300, speed=900.0), BadInput, "max_velocity"),
        (dict(x=400, y=400, z=500, speed=0.2), Refused, "over gantry.max_move_s"),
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
    assert received() == before  # nothing reached the printer
    assert lab.call("bench", "truth")["position"] == pytest.approx([0, 0, 505])
    pos = lab.gantry.to_well("plate", "B3", "top")
    assert pos == pytest.approx([176.0, 313.0, 29.0])
    assert lab.gantry.to_well("plate", "B3", z=20.0) == pytest.approx([176.0, 313.0, 20.0])  # an absolute height
    with pytest.raises(Refused, match=r"plate:B3: z 11 would be below the well's bottom \(12\)"):
        lab.gantry.to_well("plate", "B3", z=11.0)
    with pytest.raises(BadInput, match="give z, or where with an offset, not both"):
        lab.gantry.to_well("plate", "B3", "bottom", z=20.0)
    wait_for(lambda: any(g.startswith("G1") for g in gcode[sent:]), 2, "a valid move seen on the bus")  # control


@pytest.mark.slow  # several processes (or key generation): the full suite's, not the editing tier's
@pytest.mark.parametrize("link", ["klipper", "moonraker"])
def test_gantry_refuses_a_printer_not_set_up_for_it(procs, tmp_path, link):
    """The stock printer.cfg (Z homes down with its probe, no override, no rainbot.cfg): the gantry says why
    (over Moonraker it can read the whole config and names each problem) and never homes."""
    from rainbot.lab import Lab
    from rainbot.services.bench.simconfig import sim_config
    from rainbot.shared.ports import free_port, port_open

    cfg = sim_config(tmp_path / "run", router_port=free_port(), speed=20.0,
                     moonraker_port=free_port() if link == "moonraker" else None)
    SimConfig.of(cfg).printer_cfg = str(stock_printer())
    path = tmp_path / "bench.toml"
    cfg.save(path)
    procs.rainbot("router", "--config", str(path), name="router")
    wait_for(port_open(cfg.router.listen[0]), 10, "router")
    with Lab.connect(path) as lab:
        start_bench(procs, path, lab, services=("gantry",))
        assert "printer setup" in lab.state("gantry").fault
        with pytest.raises(Refused, match="not set up as the gantry needs") as ei:
            lab.gantry.home()
        assert ei.value.code == "printer_setup"
        expected = (["RAINBOT_REPORT", "docs/klipper.md"] if link == "klipper" else
                    ["Z homes down, towards the deck (probe:z_virtual_endstop)", "no [homing_override]",
                     "[respond] is missing"])
        for problem in expected:
            assert problem in str(ei.value)
        assert lab.call("bench", "truth")["position"] == pytest.approx([0, 0, 0])  # nothing moved


@pytest.mark.slow  # waits out real device timings
def test_long_move_goes_out_in_pieces_with_bounded_lookahead_and_an_estop_cuts_it(procs, router, lab):
    path, cfg = router
    start_bench(procs, path, lab, services=("gantry",))
    lab.gantry.home()
    lines: list[str] = []
    lab.subscribe(lab.keys.gcode(), lambda k, d: lines.append(d["line"]) if d["dir"] == "tx" else None)
    box = {}
    th = threading.Thread(target=lambda: box.setdefault("r", _catch(lambda: lab.gantry.move_to(
        420, 420, 500, speed=5.0))))
    th.start()
    wait_for(lambda: (st := lab.state("gantry")) is not None and st.data["moving"], 5, "moving")
    # Pieces go out as earlier ones finish: by the fourth the lookahead has been full and drained.
    wait_for(lambda: sum(ln.startswith("G1") for ln in lines) >= 4, 20, "four pieces of the move sent")
    # Never more than the bound queued in the printer (+0.1 s: at x20 the pty's millisecond latency is 20x).
    queued = lab.call("bench", "truth")["printer_max_queued_s"]
    assert queued <= GantryConfig.of(cfg).lookahead_s + 0.1, queued
    out = subprocess.run([sys.executable, "-m", "rainbot", "estop", "--config", str(path)], capture_output=True,
                         text=True, timeout=30, stdin=subprocess.DEVNULL)
    assert "gantry" in out.stdout and "latched" in out.stdout, out.stdout + out.stderr
    th.join(10)
    assert isinstance(box["r"], EStopped)
    assert sum(ln.startswith("G1") for ln in lines) > 3  # one 84 s move went out as many pieces
    truth = lab.call("bench", "truth")
    # the simulated motion stopped where it was, with nothing left queued to move it further
    assert truth["printer_state"] == "shutdown" and truth["printer_queued_s"] == 0, truth
    assert truth["position"][0] < 400
    st = lab.state("gantry")
    assert st.estopped and st.data["printer_state"] == "shutdown"  # the printer's state, after our own M112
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
