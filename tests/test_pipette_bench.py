"""Pipette and gantry services against the simulated bench over real ptys and a real router."""

from __future__ import annotations

import time

import pytest
from rainbot.services.bench.relay_sim import LcusSim
from rainbot.services.pipette.relay import LcusBoard, lcus_frame, parse_lcus_status
from rainbot.shared.errors import BadInput, DeviceError, EStopped, Refused

from .conftest import VOL_REL, wait_for


def test_lcus_frames_byte_exact_and_status_query(tmp_path):
    assert lcus_frame(1, True) == bytes.fromhex("A00101A2")
    assert lcus_frame(1, False) == bytes.fromhex("A00100A1")
    assert lcus_frame(2, True) == bytes.fromhex("A00201A3")
    with pytest.raises(BadInput):
        lcus_frame(9, True)
    assert parse_lcus_status("CH1: ON \r\nCH2: OFF\r\nCH9: ON\r\njunk\r\nCH3: MAYBE\r\n", 4) == {1: True, 2: False}
    sim = LcusSim(4)
    board = LcusBoard(sim.endpoint, 4)
    board.open()  # it answers the status query: the right kind of board
    try:
        board.set(2, True)
        board.set(4, True)
        wait_for(lambda: sim.state == {1: False, 2: True, 3: False, 4: True}, 2, "relays set")
        assert board.read_back() == {1: False, 2: True, 3: False, 4: True}
        sim.state[3] = True  # the board has a relay on that we believe off (say, after our restart)
        board.all_off()
        assert not any(sim.state.values()) and sim.dropped == 0
        # The relays believed on first, then those the board's own read-back still shows on; frames spaced.
        assert sim.frames[-3:] == [lcus_frame(c, False) for c in (2, 4, 3)]
        assert board.last_all_off_s >= 3 * board.frame_gap_s
        with pytest.raises(BadInput):
            board.set(5, True)
    finally:
        board.close()
        sim.close()


def test_lcus_board_drops_a_frame_sent_while_busy_and_all_off_catches_it(tmp_path):
    """The board handles one frame at a time: frames back to back (as our all-off once sent them) lose
    all but the first, leaving relays on after an e-stop. The driver spaces them, reads back, retries."""
    from rainbot.shared.serialport import open_serial

    sim = LcusSim(8)
    raw = open_serial(sim.endpoint, 9600, "relay board", timeout=0.2)
    try:
        raw.write(lcus_frame(1, True) + lcus_frame(2, True) + lcus_frame(3, True))
        wait_for(lambda: sim.frames, 2, "a frame")
        time.sleep(0.05)
        assert sim.state[1] and not sim.state[2] and not sim.state[3] and sim.dropped == 2
    finally:
        raw.close()
    for gap, lost in ((0.0, True), (None, False)):  # a driver that does not space frames, then ours
        time.sleep(0.02)  # the board may still be busy with the last frame of the loop before
        board = LcusBoard(sim.endpoint, 8, frame_gap_s=gap)
        board.open()
        try:
            for ch in range(1, 9):
                board.set(ch, True)
                time.sleep(0.01)
            assert all(sim.state.values())
            dropped = sim.dropped
            if lost:  # frames lost: the read-back finds the relays still on and says so, by channel
                with pytest.raises(DeviceError, match=r"channel\(s\) .* still ON after all-off"):
                    board.all_off()
                assert any(sim.state.values()) and sim.dropped > dropped
            else:
                board.all_off()
                assert not any(sim.state.values()) and sim.dropped == dropped
        finally:
            board.close()
    board = LcusBoard(sim.endpoint, 8)
    board.open()
    try:
        sim.stuck = {6}  # a relay welded on: reported as a fault, never a silent success
        board.set(6, True)
        with pytest.raises(DeviceError, match=r"channel\(s\) 6 still ON after all-off"):
            board.all_off()
    finally:
        board.close()
        sim.close()


def test_the_wrong_relay_driver_fails_loudly_at_open(tmp_path):
    from rainbot.services.bench.pty import PtyDevice
    from rainbot.services.pipette.relay import Ft245rBoard

    silent = PtyDevice(tmp_path / "ttyUSB0", lambda data: None)  # a port where no LCUS board answers
    try:
        with pytest.raises(DeviceError, match=r"no LCUS relay board answers .* pipette.driver = 'ft245r'"):
            LcusBoard(str(tmp_path / "ttyUSB0"), 8).open()
    finally:
        silent.close()
    with pytest.raises(DeviceError, match=r"no FTDI FT245R board at ftdi:///1 .* pipette.driver = 'lcus'"):
        Ft245rBoard("ftdi:///1", 8).open()  # nothing FTDI on this machine: as with a CH340 board plugged in


def test_ft245r_bit_map_from_config_and_its_validation():
    from rainbot.services.pipette.config import PipetteConfig
    from rainbot.services.pipette.relay import make_board

    board = make_board(PipetteConfig(driver="ft245r", board_channels=4, bit_map={1: 3, 4: 0}))
    assert board.bit_map == {1: 3, 2: 1, 3: 2, 4: 0}
    assert board.byte_for({1: True, 2: False, 3: True, 4: False}) == 0b1100
    assert board.byte_for(dict.fromkeys(range(1, 5), False)) == 0
    with pytest.raises(ValueError, match="two channels drive one bit"):
        PipetteConfig(driver="ft245r", board_channels=4, bit_map={1: 1})
    with pytest.raises(ValueError, match=r"bits 0\.\.7"):
        PipetteConfig(driver="ft245r", bit_map={1: 8})


def start_bench(procs, path, lab, services=("gantry", "pipette", "run")):
    """The simulated bench and `services` (the run service among them: every transfer runs there), each its own
    process, started by its own command (the run service's is `run-service`)."""
    from rainbot.shared.registry import service_info

    procs.rainbot("bench", "--config", str(path), name="bench")
    wait_for(lambda: "bench" in lab.alive(), 20, "bench")
    for s in services:
        procs.rainbot(service_info(s).process, "--config", str(path), name=s)
    wait_for(lambda: set(services) <= lab.alive(), 20, "services")


@pytest.mark.slow  # bench, gantry and pipette processes, and real transfers
def test_transfer_moves_true_volume_and_refusals(procs, router, lab):
    path, _ = router
    start_bench(procs, path, lab)
    truth0 = lab.call("bench", "truth")
    with pytest.raises(Refused, match="no tip"):
        lab.pipette.press(300)
    with pytest.raises(Refused, match="not homed"):
        lab.gantry.move_to(100, 100, 200)
    lab.gantry.home()
    with pytest.raises(BadInput, match="range"):
        lab.transfer("red", "mix", 50)
    with pytest.raises(Refused, match="overflow"):
        lab.transfer("red", "plate:A1", 1700)
    assert lab.call("bench", "truth")["volumes"] == truth0["volumes"]  # refused before anything moved

    res = lab.transfer("red", "mix", 300)
    truth = lab.call("bench", "truth")
    moved = truth["volumes"]["mix"]["red"]
    assert moved == pytest.approx(300, rel=VOL_REL), truth
    assert truth0["volumes"]["red"]["red"] - truth["volumes"]["red"]["red"] == pytest.approx(moved, rel=1e-6)
    assert truth["tip"] is None and truth["used_tips"] == [res["tip"]]
    # The tracked deck books what the pipette measured it did: the world truth, within 3 % at x20 time.
    assert set(lab.deck.well("mix").contents) == {"red"}
    assert lab.deck.well("mix").contents["red"] == pytest.approx(moved, rel=0.03)
    st = lab.state("pipette")
    # The measured on-time is reported: on a simulated bench every pulse is as long as asked, however busy.
    assert st.data["tip"] is False and st.data["last_actuation"]["error_ms"] == pytest.approx(0, abs=0.01)

    with pytest.raises(Refused, match="no tip to eject"):
        lab.pipette.eject()
    g = lab.gantry
    tip = lab.deck.next_tip()
    lab.gantry.to_well(tip.labware, tip.name, "bottom")
    lab.pipette.pick_tip(tip.ref)
    with pytest.raises(Refused, match="already holding"):
        lab.pipette.pick_tip("x")
    with pytest.raises(BadInput, match="outside the pipette's range"):
        lab.pipette.press(1200)
    with pytest.raises(Refused, match="nothing to dispense"):
        lab.pipette.dispense()

    # Bad input and refusals switch no relay: the actuation count and every channel stay as they were.
    before = lab.state("pipette").data
    g.to_well("red", "A1", "bottom", offset=10)
    attempts = lab.pipette.press(200)["attempts"]  # a press measured off is retracted and pressed again
    lab.pipette.release(source="red")
    g.to_well("red", "A1", "above")
    with pytest.raises(Refused, match="dispense first or force"):
        lab.pipette.eject()
    with pytest.raises(Refused, match="cannot dispense 900 uL"):
        lab.call("pipette", "dispense", volume_ul=900.0)
    with pytest.raises(BadInput, match="unknown channel role 'heater'"):
        lab.pipette.switch("heater", "seconds", 1)
    with pytest.raises(BadInput, match="driven by its own verbs"):
        lab.pipette.switch("plunger", "on")
    with pytest.raises(BadInput, match=r"args\.volume_ul"):
        lab.call("pipette", "press", volume_ul="lots")
    with pytest.raises(BadInput, match=r"args\.volume_ul"):
        lab.call("pipette", "press", volume_ul=float("nan"))
    after = lab.state("pipette").data
    assert after["actuations"] == before["actuations"] + 2 * attempts  # only the presses, retractions, release
    assert not any(after["relays"].values())
    held = lab.call("bench", "truth")["tip"]["liquid"]["red"]
    assert held == pytest.approx(200, rel=VOL_REL) and after["tip_liquid"] == "red"
    assert after["tip_volume_ul"] == pytest.approx(held, rel=0.03)  # what it measured it drew is what is in the tip


def test_estop_during_actuation_drops_every_channel_and_latches(procs, router, lab):
    import threading

    path, _ = router
    start_bench(procs, path, lab, services=("pipette",))
    box = {}
    th = threading.Thread(target=lambda: box.setdefault("r", _catch(lambda: lab.pipette.switch("stirrer", "seconds",
                                                                                           600))))
    th.start()
    wait_for(lambda: (st := lab.state("pipette")) is not None and st.data["relays"]["5"], 5, "stirrer on")
    res = lab.estop()
    assert "pipette" in res.acks and res.acks["pipette"].latched
    th.join(10)
    assert isinstance(box["r"], EStopped)
    st = lab.state("pipette")
    assert st.estopped and not any(st.data["relays"].values())
    with pytest.raises(EStopped):
        lab.pipette.stir("on")
    lab.reset("pipette")
    lab.pipette.stir("off")


def _catch(fn):
    try:
        return fn()
    except Exception as exc:
        return exc


def test_a_stale_status_answer_cannot_hide_a_relay_left_on(tmp_path):
    """An LCUS board's status answer lags its relays (the first answer after a frame is often stale). A
    relay switched on a moment before our process (re)started must still be found on and switched off."""
    from rainbot.shared.serialport import open_serial

    sim = LcusSim(8, status_lag_s=0.05)
    try:
        before = open_serial(sim.endpoint, 9600, "relay board", timeout=0.2)  # the process that died
        before.write(lcus_frame(3, True))
        before.close()
        wait_for(lambda: sim.state[3], 2, "relay 3 on")
        board = LcusBoard(sim.endpoint, 8)
        board.open()
        try:
            assert sim.reported(sim.clock.now())[3] is False  # what an early query would be told
            board.all_off()
            assert not any(sim.state.values()), sim.state
            assert board.last_all_off_s >= board.settle_s  # asked once settled
        finally:
            board.close()
    finally:
        sim.close()
