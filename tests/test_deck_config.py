"""Deck and bench config files: validation names the field and the rule."""

from __future__ import annotations

import pytest
from rainbot.shared.config import load_config
from rainbot.shared.deck import load_deck
from rainbot.shared.errors import BadInput, Refused

from .conftest import DRAWN_DECK

BASE = '''
[liquids]
red = { dye = "red" }
[[labware]]
name = "a"
kind = "vessel"
x = 50.0
y = 50.0
z_bottom = 10.0
depth = 40.0
diameter = 20.0
capacity_ul = 10000.0
liquid = "red"
volume_ul = 5000.0
'''


def deck(tmp_path, extra: str):
    p = tmp_path / "deck.toml"
    p.write_text(extra + BASE if extra.startswith("\nsafe_z") else BASE + extra)
    return load_deck(p)


def lw(name, x, y, **kw):
    fields = {"kind": '"vessel"', "z_bottom": 10.0, "depth": 40.0, "diameter": 20.0, **kw}
    body = "".join(f"{k} = {v}\n" for k, v in fields.items())
    return f'\n[[labware]]\nname = "{name}"\nx = {x}\ny = {y}\n{body}'


def test_drawn_deck_queries():
    d = load_deck(DRAWN_DECK)
    assert d.safe_z == pytest.approx(115.0)
    w = d.well("plate:B3")
    assert (w.x, w.y, w.z_top, w.z_bottom) == (176.0, 313.0, 29.0, 12.0)
    assert d.well("red").level_z() == pytest.approx(20 + 40000 / (3.14159265 * 13.5**2), rel=1e-6)
    assert d.sensor_vessel().ref == "mix" and d.tips_left() == 144


def test_a_straight_move_below_a_labware_top_is_refused_and_one_at_or_above_every_floor_is_not():
    d = load_deck(DRAWN_DECK)
    assert d.highest_floor() == 100.0  # the 50 mL tubes' rims (bottom 20 + depth 80), above every well's bottom
    # From inside the red tube, diagonally out through its rack corner (outside the round opening, inside the
    # footprint): 0.1 mm below the rim is through labware, at the rim it is clear.
    with pytest.raises(Refused, match=r"through labware at \(189\.8, 69\.8, z 99\.9 < 100\.0\)") as e:
        d.check_path((180.0, 60.0, 99.9), (220.0, 100.0, 99.9))
    assert e.value.code == "collision"
    d.check_path((180.0, 60.0, 100.0), (220.0, 100.0, 100.0))
    d.check_path((180.0, 60.0, d.safe_z), (300.0, 400.0, d.safe_z))  # travel at safe height, across the deck
    with pytest.raises(Refused, match="the bottom of red"):  # down inside a tube, past its bottom
        d.check_path((180.0, 60.0, 100.0), (181.0, 60.0, 19.0))


@pytest.mark.parametrize("extra, match", [
    (lw("a", 200, 200), "duplicate labware name 'a'"),
    (lw("b", 60, 55), "b overlaps a"),
    (lw("c", 425, 200), "outside the gantry's travel"),
    (lw("d", 200, 200, liquid='"green"', volume_ul=10.0), "unknown liquid 'green'"),
    (lw("e", 200, 200, volume_ul=10.0), "volume_ul given without a liquid"),
    (lw("f", 200, 200, depth=-1.0), r"labware.1.depth"),
    ("\nsafe_z = 20.0\n", "safe_z 20 is below"),
])
def test_bad_decks_name_the_problem(tmp_path, extra, match):
    with pytest.raises(BadInput, match=match):
        deck(tmp_path, extra)


@pytest.mark.parametrize("text, match", [
    ('cell = "Bad Cell"', "cell"),
    ('[zenoh]\nmode = "satellite"', "zenoh.mode"),
    ("[gantry]\nspeed = 3", "gantry.speed: Extra inputs are not permitted"),
    ("[pipette]\nmin_ul = 900.0\nmax_ul = 100.0", "min_ul must be below max_ul"),
    ('[pipette.channels]\nplunger = 1\nplunger_up = 1\neject = 3\neject_up = 4', "share one relay channel"),
    ("[clock]\nscale = 0", "clock.scale: Input should be greater than 0"),
    ("[clock]\nscale = 20", "a bench runs faster than real time only when simulated"),
    ("time_scale = 20", "time_scale: unknown key"),
    ("cell = [", "not valid TOML"),
])
def test_bad_bench_configs_name_the_field(tmp_path, text, match):
    p = tmp_path / "bench.toml"
    p.write_text(text)
    with pytest.raises(BadInput, match=match):
        load_config(p)
