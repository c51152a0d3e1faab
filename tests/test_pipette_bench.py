"""Pipette and gantry services against the simulated bench over real ptys and a real router."""

from __future__ import annotations

import pytest
from rainbot.services.bench.relay_sim import LcusSim
from rainbot.services.pipette.relay import LcusBoard, lcus_frame
from rainbot.shared.errors import BadInput, EStopped, Refused

from .conftest import VOL_REL, wait_for


def test_lcus_frames_byte_exact_and_status_query(tmp_path):
    assert lcus_frame(1, True) == bytes.fromhex("A00101A2")
    assert lcus_frame(1, False) == bytes.fromhex("A00100A1")
    assert lcus_frame(2, True) == bytes.fromhex("A00201A3")
    with pytest.raises(BadInput):
        lcus_frame(9, True)
    sim = LcusSim(tmp_path / "relay", 4)
    board = LcusBoard(str(tmp_path / "relay"), 4)
    board.open()
    try:
        board.set(2, True)
        board.set(4, True)
        wait_for(lambda: sim.state == {1: False, 2: True, 3: False, 4: True}, 2, "relays set")
        assert board.query() == {1: False, 2: True, 3: False, 4: True}
        board.all_off()
        wait_for(lambda: not any(sim.state.values()), 2, "all off")
        assert sim.frames[-4:] == [lcus_frame(c, False) for c in (1, 2, 3, 4)]
        with pytest.raises(BadInput):
            board.set(5, True)
    finally:
        board.close()
        sim.close()


def test_ft245r_bit_map_from_config_and_its_validation():
    from rainbot.services.pipette.relay import make_board
    from rainbot.shared.config import PipetteConfig

    board = make_board(PipetteConfig(driver="ft245r", board_channels=4, bit_map={1: 3, 4: 0}))
    assert board.bit_map == {1: 3, 2: 1, 3: 2, 4: 0}
    assert board.byte_for({1: True, 2: False, 3: True, 4: False}) == 0b1100
    assert board.byte_for(dict.fromkeys(range(1, 5), False)) == 0
    with pytest.raises(ValueError, match="two channels drive one bit"):
        PipetteConfig(driver="ft245r", board_channels=4, bit_map={1: 1})
    with pytest.raises(ValueError, match=r"bits 0\.\.7"):
        PipetteConfig(driver="ft245r", bit_map={1: 8})


def start_bench(procs, path, lab, services=("gantry", "pipette")):
    procs.rainbot("bench", "--config", str(path), name="bench")
    wait_for(lambda: "bench" in lab.alive(), 20, "bench")
    for s in services:
        procs.rainbot(s, "--config", str(path), name=s)
    wait_for(lambda: set(services) <= lab.alive(), 20, "services")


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
    assert lab.deck.well("mix").contents == {"red": 300}
    st = lab.state("pipette")
    # The measured on-time is reported; in simulated ms at x20, 200 ms is 10 ms of wall time on a loaded machine.
    assert st.data["tip"] is False and st.data["last_actuation"]["error_ms"] == pytest.approx(0, abs=200)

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
    lab.pipette.press(200)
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
    assert after["actuations"] == before["actuations"] + 2  # only the press and the release
    assert not any(after["relays"].values())
    assert after["tip_volume_ul"] == pytest.approx(200) and after["tip_liquid"] == "red"
    assert lab.call("bench", "truth")["tip"]["liquid"]["red"] == pytest.approx(200, rel=VOL_REL)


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
