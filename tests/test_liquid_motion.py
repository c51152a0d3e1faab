"""Liquid on a moving printer: the Neptune 4's bed moves in Y under every open vessel, the carriage in X and
Z under the tip (services/bench/slosh.py). The gantry holds its liquid limits (Klipper's SET_VELOCITY_LIMIT)
over each command's motion; at the printer's stock limits liquid leaves a full tube and a tip's drop falls."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from rainbot.services.bench.slosh import G_MM_S2, Mode, Shape, _run
from rainbot.services.bench.toolhead_sim import Segment

from .conftest import DRAWN_DECK, wait_for
from .test_pipette_bench import start_bench


def test_a_steady_acceleration_tilts_the_surface_to_l_a_over_g_after_overshooting_at_most_twice():
    shape = Shape(13.5, None)  # a 27 mm tube
    w = shape.natural_w(70.0)
    assert w == pytest.approx(math.sqrt(G_MM_S2 * 1.841 / 13.5 * math.tanh(1.841 * 70 / 13.5)))
    mode = Mode(t=0.0)
    peak = _run(mode, w, shape.half_y, 1000.0, 0.5 * 2 * math.pi / w)  # half a period from rest: the overshoot
    steady = 13.5 * 1000.0 / G_MM_S2
    assert 1.8 * steady < peak <= 2 * steady
    _run(mode, w, shape.half_y, 1000.0, 20.0)  # held: the ringing dies away
    assert mode.eta == pytest.approx(steady, rel=1e-3)


def test_what_rises_over_the_rim_is_the_tilted_surfaces_volume_above_it():
    tube = Shape(13.5, None)
    assert tube.overflow_ul(5.0, 5.0) == 0.0
    # a plane tilted to rise 13.5 mm at the wall of a radius-13.5 cylinder, rim at the mean level: half the
    # wedge, 2/3 r^3 tan(theta) (the cylindrical hoof's volume)
    assert tube.overflow_ul(13.5, 0.0) == pytest.approx(2 / 3 * 13.5**3, rel=1e-3)
    trough = Shape(40.0, 60.0)  # rectangular: the triangle's area times its width
    assert trough.overflow_ul(4.0, 2.0) == pytest.approx(0.5 * 2.0 * 20.0 * 60.0, rel=1e-2)


def test_a_y_move_shakes_the_bed_and_an_x_move_the_tip():
    from rainbot.services.bench.slosh import Slosh
    from rainbot.shared.deck import load_deck

    deck = load_deck(DRAWN_DECK)
    deck.well("water").contents["water"] = 45000.0  # full: 1.4 mm below the rim
    slosh = Slosh(deck, drop_accel=2000.0, drop_ul=2.0)
    along_y = Segment((300, 60, 100), (300, 200, 100), 0.0, 150.0, 3000.0)
    along_x = Segment((100, 60, 100), (300, 60, 100), 10.0, 150.0, 3000.0)
    assert slosh.spills(along_y).get("water", 0) > 10
    assert slosh.spills(along_x) == {}  # the bed stood still
    assert slosh.drop_falls(along_x) and not slosh.drop_falls(along_y)
    gentle = Segment((300, 200, 100), (300, 60, 100), 100.0, 100.0, 1500.0)
    assert Slosh(load_deck(DRAWN_DECK), 2000.0, 2.0).spills(gentle) == {}  # 40 mL: 10 mm below the rim


def _bench_files(tmp: Path, cfg, liquid: bool) -> Path:
    """The router's bench config with a full water tube, a drop that the stock acceleration shakes off, and
    the gantry's liquid limits on or off."""
    from rainbot.services.gantry.config import GantryConfig

    deck = tmp / "deck-full.toml"
    text = DRAWN_DECK.read_text()
    deck.write_text(text.replace("volume_ul = 40000.0          # 10 mm", "volume_ul = 45000.0          # 1 mm"))
    cfg.deck = str(deck)
    cfg.section("bench").drop_accel = 1000.0  # the water-to-mix travel: 1170 mm/s^2 along X at the stock 3000
    g = GantryConfig.of(cfg)
    # a tube full to 1.4 mm below its rim needs gentler limits than the default 1500 mm/s^2, 100 mm/s
    g.liquid_limits, g.liquid_accel, g.liquid_speed = liquid, 300.0, 40.0
    path = tmp / f"bench-{'liquid' if liquid else 'stock'}.toml"
    cfg.save(path)
    return path


def _changes(before: dict, after: dict) -> dict[str, float]:
    wells = set(before) | set(after)
    return {w: sum(after.get(w, {}).values()) - sum(before.get(w, {}).values()) for w in wells}


@pytest.mark.slow  # a bench, a pipette and two gantries, two transfers
def test_a_transfer_at_the_stock_limits_spills_and_at_the_liquid_limits_the_tracked_deck_agrees(procs, router,
                                                                                                  tmp_path):
    from rainbot.lab import Lab

    _, cfg = router
    careful = _bench_files(tmp_path, cfg, liquid=True)
    stock = _bench_files(tmp_path, cfg, liquid=False)
    with Lab.connect(careful) as lab:
        start_bench(procs, careful, lab)
        lab.gantry.home()
        for gantry_cfg, lost in ((careful, False), (stock, True)):
            if gantry_cfg is stock:  # the same bench, its gantry restarted without the liquid limits
                gantry = next(p for p in procs.procs if "gantry" in p.args)
                gantry.terminate()
                gantry.wait(10)
                wait_for(lambda: "gantry" not in lab.alive(), 10, "the gantry gone")
                procs.rainbot("gantry", "--config", str(stock), name="gantry-stock")
                wait_for(lambda: "gantry" in lab.alive(), 20, "the stock gantry")
                lab.gantry.home()
            truth0, tracked0 = lab.call("bench", "truth"), lab.deck.volumes()
            lab.transfer("water", "mix", 300)
            truth, tracked = lab.call("bench", "truth"), lab.deck.volumes()
            world, ours = _changes(truth0["volumes"], truth["volumes"]), _changes(tracked0, tracked)
            losses = truth["losses"][len(truth0["losses"]):]
            if not lost:
                assert losses == [], losses
                for well in world:  # what the pipette measured it moved, within its 3 % at x20 time
                    assert world[well] == pytest.approx(ours[well], abs=0.03 * 300), (well, world, ours)
            else:
                kinds = {e["kind"] for e in losses}
                assert {"sloshed_out", "drop_fell"} <= kinds, losses
                sloshed = sum(e["ul"] for e in losses if e["kind"] == "sloshed_out")
                assert sloshed > 10 and world["water"] < ours["water"] - 10, (world, ours, losses)
