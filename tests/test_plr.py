"""PyLabRobot on the bench: a protocol written in PyLabRobot's own API (LiquidHandler, pick_up_tips, aspirate,
dispense, discard_tips) runs on the simulated bench through the lab layer, volumes checked against the simulated
world and PyLabRobot's own trackers; what one timed-relay channel cannot do is refused with PyLabRobot's errors
before anything moves; an e-stop mid-protocol reaches the script as an error it catches."""

from __future__ import annotations

import asyncio
import json
import threading
from datetime import UTC, datetime

import pytest

pytest.importorskip("pylabrobot", reason="the plr extra: pip install 'rainbot[plr]'")

from pylabrobot.liquid_handling import LiquidHandler
from pylabrobot.resources.errors import NoTipError, TooLittleLiquidError
from rainbot.shared.deck import load_deck
from rainbot.shared.errors import EStopped, Refused

from rainbot.plr import PlrView, RainbotBackend

from .conftest import DRAWN_DECK, TRACK_REL, VOL_REL, wait_for
from .test_pipette_bench import start_bench


def test_the_plr_deck_is_the_rainbot_deck_where_it_has_each_well_and_its_trackers_agree():
    deck = load_deck(DRAWN_DECK)
    deck.used_tips = {"tips:A1", "tips:A2"}
    view = PlrView(deck)
    plate = view.deck.get_resource("plate")
    b3 = plate.get_item("B3")
    c = b3.get_absolute_location(x="c", y="c", z="b")
    w = deck.well("plate:B3")
    assert (c.x, c.y, c.z) == pytest.approx((w.x, w.y, w.z_bottom))  # PyLabRobot's deck is in printer mm
    assert view.well(b3.name) == "plate:B3" and view.well("red") == "red"
    red = view.deck.get_resource("red")
    assert red.tracker.get_used_volume() == pytest.approx(deck.well("red").volume_ul)
    tips = view.deck.get_resource("tips")
    assert not tips.get_item("A1").tracker.has_tip and tips.get_item("B1").tracker.has_tip
    assert view.deck.get_trash_area().name == "trash" and view.well("trash") == "waste"


def _run(coro):
    return asyncio.run(coro)


@pytest.mark.slow  # a bench, a gantry and a pipette, and a protocol in PyLabRobot's API
def test_a_plr_protocol_runs_on_the_bench_and_refuses_what_one_channel_cannot_do(procs, router, lab, tmp_path):
    path, cfg = router
    start_bench(procs, path, lab)
    backend = RainbotBackend(path)
    lh = LiquidHandler(backend=backend, deck=RainbotBackend.deck_for(path))
    logs = []

    async def protocol() -> None:
        await lh.setup()
        logs.append(backend.log_path)  # the run's log, the run service's
        tips, plate, red = lh.deck.get_resource("tips"), lh.deck.get_resource("plate"), lh.deck.get_resource("red")
        with pytest.raises(RuntimeError, match=r"Cannot pick up tips on channels \[1\]"):  # PyLabRobot's own
            await lh.pick_up_tips(tips["A1:B1"], use_channels=[0, 1])  # check, asking can_pick_up_tip
        await lh.pick_up_tips(tips["A1"])
        with pytest.raises(NotImplementedError, match="flow rate"):
            await lh.aspirate([red], vols=[300], flow_rates=[50])
        await lh.aspirate([red], vols=[300])
        with pytest.raises(NotImplementedError, match="delivers all it drew"):
            await lh.dispense(plate["A1"], vols=[100])
        await lh.dispense(plate["A1"], vols=[300])
        await lh.discard_tips()
        await lh.pick_up_tips(tips["A2"])
        with pytest.raises(TooLittleLiquidError, match="too little"):
            await lh.aspirate(plate["B1"], vols=[200])  # empty
        await lh.aspirate([lh.deck.get_resource("blue")], vols=[500])
        await lh.dispense(plate["A2"], vols=[500])
        with pytest.raises(NotImplementedError, match="ejects into the waste"):
            await lh.return_tips()
        await lh.discard_tips()
        with pytest.raises(NoTipError, match="tips:A1 was used"):
            await lh.pick_up_tips(tips["A1"])
        with pytest.raises(NotImplementedError, match="96-head"):  # (PyLabRobot 0.2 itself fails on its own
            await backend.pick_up_tips96(None)  # head96 lookup first: the backend's answer, asked directly)

    async def guarded() -> None:
        try:
            await protocol()
        finally:
            await lh.stop()  # the run ends, and the bus session with it

    _run(guarded())
    truth = lab.call("bench", "truth")
    assert truth["volumes"]["plate:A1"] == {"red": pytest.approx(300, rel=VOL_REL)}
    assert truth["volumes"]["plate:A2"] == {"blue": pytest.approx(500, rel=VOL_REL)}
    assert sorted(truth["used_tips"]) == ["tips:A1", "tips:A2"] and truth["tip"] is None
    tracked = load_deck(cfg.path(cfg.deck), state=cfg.path(cfg.deck_state)).volumes()
    plate = lh.deck.get_resource("plate")
    for well in ("A1", "A2"):  # rainbot's tracked deck and PyLabRobot's trackers agree with the world
        ul = sum(truth["volumes"][f"plate:{well}"].values())
        assert sum(tracked[f"plate:{well}"].values()) == pytest.approx(ul, rel=TRACK_REL)
        assert plate.get_item(well).tracker.get_used_volume() == pytest.approx(ul, rel=0.03)
    records = [json.loads(x) for x in logs[0].read_text().splitlines()]
    assert [r["unit"] for r in records if r["kind"] == "done"] == [f"op {i}" for i in range(1, 9)]
    assert records[0]["kind"] == "start" and records[-1] == {**records[-1], "kind": "finished", "state": "done"}


@pytest.mark.slow  # a bench, a gantry and a pipette, an e-stop mid-protocol
def test_an_estop_mid_protocol_stops_the_bench_and_the_script_catches_it(procs, router, lab, tmp_path):
    path, _cfg = router
    start_bench(procs, path, lab)
    backend = RainbotBackend(path)
    lh = LiquidHandler(backend=backend, deck=RainbotBackend.deck_for(path))
    caught: list[BaseException] = []

    async def protocol() -> None:
        await lh.setup()
        tips, plate = lh.deck.get_resource("tips"), lh.deck.get_resource("plate")
        for k, tip in enumerate(["A1", "A2", "A3"], start=1):
            try:
                await lh.pick_up_tips(tips[tip])
                await lh.aspirate([lh.deck.get_resource("water")], vols=[400])
                await lh.dispense(plate[f"C{k}"], vols=[400])
                await lh.discard_tips()
            except EStopped as exc:  # what a script catches
                caught.append(exc)
                break

    async def guarded() -> None:
        try:
            await protocol()
        finally:
            await lh.stop()

    def stop_when_moving() -> None:
        wait_for(lambda: (st := lab.state("gantry")) is not None and st.data["moving"]
                 and lab.call("bench", "truth")["tip"] is not None, 120, "the first transfer under way")
        assert lab.estop().ok

    stopper = threading.Thread(target=stop_when_moving, daemon=True)
    stopper.start()
    _run(guarded())
    stopper.join(10)
    assert len(caught) == 1 and isinstance(caught[0], EStopped), caught  # whichever service the stop met first
    assert set(lab.latched()) >= {"gantry", "pipette"}  # made safe, and it stays so until a reset
    state = lab.call("bench", "truth")
    assert "plate:C2" not in state["volumes"] and "plate:C3" not in state["volumes"]  # nothing after the stop


@pytest.mark.slow  # a bench, a gantry and a pipette, and run-ctl on a PyLabRobot script's run
def test_run_ctl_holds_a_plr_script_between_operations_and_an_abort_ends_it_with_an_error_it_can_catch(
        procs, router, lab, tmp_path):
    path, _cfg = router
    start_bench(procs, path, lab)
    backend = RainbotBackend(path)
    lh = LiquidHandler(backend=backend, deck=RainbotBackend.deck_for(path))
    resumed_at: list[datetime] = []
    caught: list[BaseException] = []
    logs = []

    def records() -> list[dict]:
        return [json.loads(x) for x in logs[0].read_text().splitlines()]

    def resume_once_paused() -> None:
        wait_for(lambda: (st := lab.state("run")) is not None and st.data["state"] == "paused", 60, "paused")
        resumed_at.append(datetime.now(UTC))
        lab.call("run", "resume")

    async def protocol() -> None:
        await lh.setup()
        logs.append(backend.log_path)
        tips, plate, red = lh.deck.get_resource("tips"), lh.deck.get_resource("plate"), lh.deck.get_resource("red")
        await lh.pick_up_tips(tips["A1"])
        lab.call("run", "pause")  # as `rainbot-svc run-ctl pause` does, from another process or here
        resumer = threading.Thread(target=resume_once_paused, daemon=True)
        resumer.start()
        await lh.aspirate([red], vols=[300])  # held at the boundary until the resume
        resumer.join(60)
        await lh.dispense(plate["A1"], vols=[300])
        lab.call("run", "abort")
        try:
            await lh.discard_tips()
        except Refused as exc:  # what a script catches: the run has ended
            caught.append(exc)

    async def guarded() -> None:
        try:
            await protocol()
        finally:
            await lh.stop()

    _run(guarded())
    assert resumed_at, "the run never paused"
    recs = records()
    aspirated = [datetime.fromisoformat(r["ts"]) for r in recs if r.get("unit") == "op 2"]
    assert aspirated and min(aspirated) > resumed_at[0], (aspirated, resumed_at)  # nothing done while paused
    assert len(caught) == 1 and "aborted" in str(caught[0]), caught
    assert recs[-1]["kind"] == "finished" and recs[-1]["state"] == "aborted"
    assert [r["unit"] for r in recs if r["kind"] == "done"] == ["op 1", "op 2", "op 3"]  # the discard never ran
    truth = lab.call("bench", "truth")
    assert truth["volumes"]["plate:A1"] == {"red": pytest.approx(300, rel=VOL_REL)} and truth["tip"] is not None
