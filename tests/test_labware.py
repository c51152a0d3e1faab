"""Labware from Opentrons definitions: the Labware Library's load names and Labware Creator files, placed on the
deck, each well where the definition (read here straight from opentrons-shared-data) puts it; bad input refused
at load with the labware's name and the reason."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest
from opentrons_shared_data.labware import load_definition
from rainbot.services.bench.simconfig import example_deck
from rainbot.shared.deck import load_deck
from rainbot.shared.errors import BadInput

from .conftest import REPO, TRACK_REL, VOL_REL

CUSTOM = REPO / "tests" / "data" / "labware" / "rainbot_6_vialrack_20ml.json"
HEAD = '[liquids]\nred = { dye = "red" }\nwater = { dye = "water" }\n'


def _deck(tmp_path: Path, body: str):
    p = tmp_path / "deck.toml"
    p.write_text(HEAD + body)
    return load_deck(p)


def _entry(name: str, load: str, at: tuple[float, float, float], **kw: object) -> str:
    import tomli_w

    return "\n" + tomli_w.dumps({"labware": [{"name": name, "load": load, "at": list(at), **kw}]})


def test_a_round_96_well_plate_lands_where_its_definition_says(tmp_path):
    at = (100.0, 50.0, 10.0)
    raw = load_definition("corning_96_wellplate_360ul_flat", 2)
    deck = _deck(tmp_path, _entry("p96", "corning_96_wellplate_360ul_flat", at, version=2))
    assert len(deck.wells["p96"]) == 96
    for name in ("A1", "H1", "A12", "H12", "D7"):
        w, want = deck.well("p96", name), raw["wells"][name]
        assert (w.x, w.y) == pytest.approx((at[0] + want["x"], at[1] + want["y"]))
        assert w.z_bottom == pytest.approx(at[2] + want["z"]) and w.z_top == pytest.approx(at[2] + want["z"]
                                                                                            + want["depth"])
        assert w.diameter == want["diameter"] and w.capacity_ul == want["totalLiquidVolume"]
    lw = deck.labware["p96"]
    assert lw.footprint == pytest.approx((at[0], at[1], at[0] + raw["dimensions"]["xDimension"],
                                          at[1] + raw["dimensions"]["yDimension"]))
    assert lw.kind == "plate" and lw.title == raw["metadata"]["displayName"]
    a1 = deck.well("p96", "A1")
    assert deck.well_at(a1.x + 3.0, a1.y) is a1 and deck.well_at(a1.x + 4.0, a1.y) is None  # radius 3.43
    assert deck.floor_at(a1.x + 4.5, a1.y) == pytest.approx(at[2] + raw["dimensions"]["zDimension"])  # between
    assert deck.safe_z >= at[2] + raw["dimensions"]["zDimension"] + deck.spec.clearance_mm


def test_a_tube_rack_holds_two_sizes_and_its_tubes_go_by_their_own_names(tmp_path):
    raw = load_definition("opentrons_10_tuberack_falcon_4x50ml_6x15ml_conical", 2)
    deck = _deck(tmp_path, _entry("rack", "opentrons_10_tuberack_falcon_4x50ml_6x15ml_conical", (20, 20, 0),
                                  version=2, wells={"A3": {"name": "stock", "liquid": "red", "volume_ul": 45000.0},
                                                    "A1": {"liquid": "water", "volume_ul": 10000.0}}))
    small, big = deck.well("rack:A1"), deck.well("stock")
    assert (small.diameter, big.diameter) == (raw["wells"]["A1"]["diameter"], raw["wells"]["A3"]["diameter"])
    assert (small.capacity_ul, big.capacity_ul) == (15000, 50000)
    assert big is deck.well("rack", "A3") and big.ref == "stock" and small.ref == "rack:A1"
    assert deck.volumes() == {"stock": {"red": 45000.0}, "rack:A1": {"water": 10000.0}}
    assert big.level_z() == pytest.approx(big.z_bottom + 45000 / (math.pi * (big.diameter / 2) ** 2))


def test_a_reservoir_s_troughs_are_rectangles(tmp_path):
    raw = load_definition("nest_12_reservoir_15ml", 1)
    deck = _deck(tmp_path, _entry("trough", "nest_12_reservoir_15ml", (50, 50, 5), version=1))
    w, want = deck.well("trough:A2"), raw["wells"]["A2"]
    assert w.diameter is None and w.size == (want["xDimension"], want["yDimension"])
    assert w.area_mm2 == pytest.approx(want["xDimension"] * want["yDimension"])
    assert deck.well_at(w.x, w.y + want["yDimension"] / 2 - 1) is w  # a long thin opening along Y
    assert deck.well_at(w.x + want["xDimension"] / 2 + 0.2, w.y) is None


def test_a_quarter_turn_turns_every_well_and_the_outline_about_the_corner(tmp_path):
    raw = load_definition("nest_12_reservoir_15ml", 1)
    deck = _deck(tmp_path, _entry("trough", "nest_12_reservoir_15ml", (200, 50, 5), version=1, rotation=90))
    w, want = deck.well("trough:A1"), raw["wells"]["A1"]
    assert (w.x, w.y) == pytest.approx((200 - want["y"], 50 + want["x"]))  # (x, y) -> (-y, x)
    assert w.size == (want["yDimension"], want["xDimension"])
    dims = raw["dimensions"]
    outline = (200 - dims["yDimension"], 50, 200, 50 + dims["xDimension"])
    assert deck.labware["trough"].footprint == pytest.approx(outline)


def test_a_tip_rack_is_picked_below_its_seat_by_the_bench_s_depth_in_the_definition_s_order(tmp_path):
    raw = load_definition("opentrons_96_tiprack_1000ul", 1)
    deck = _deck(tmp_path, _entry("tips", "opentrons_96_tiprack_1000ul", (10, 10, 10), pick_depth_mm=2.5))
    a1 = deck.well("tips:A1")
    assert a1.z_bottom == pytest.approx(10 + raw["wells"]["A1"]["z"] - 2.5)
    assert deck.labware["tips"].tip_length_mm == raw["parameters"]["tipLength"]
    taken = []
    for _ in range(3):
        tip = deck.next_tip()
        deck.use_tip(tip)
        taken.append(tip.name)
    assert taken == raw["ordering"][0][:3]  # down the first column, as the definition orders them


def test_a_labware_creator_file_is_read_beside_the_deck_and_carried_by_it(tmp_path):
    shutil.copy(CUSTOM, tmp_path / "vials.json")
    deck = _deck(tmp_path, '\n[[labware]]\nname = "vials"\ndefinition = "vials.json"\nat = [200.0, 200.0, 10.0]\n'
                 'liquid = "water"\nvolume_ul = 5000.0\n')
    assert len(deck.wells["vials"]) == 6 and deck.well("vials:B3").capacity_ul == 20000
    carried = deck.spec.labware[0].definition
    assert isinstance(carried, dict) and carried["parameters"]["loadName"] == "rainbot_6_vialrack_20ml"
    (tmp_path / "vials.json").unlink()  # what goes on the bus is the deck with its definition, not a path
    from rainbot.shared.deck import Deck, DeckSpec

    again = Deck(DeckSpec.model_validate(deck.spec.model_dump(mode="json")), deck.limits)
    assert [(w.x, w.y, w.z_bottom) for w in again.all_wells()] == [(w.x, w.y, w.z_bottom) for w in deck.all_wells()]


def _custom(tmp_path: Path, change) -> str:
    raw = json.loads(CUSTOM.read_text())
    change(raw)
    (tmp_path / "bad.json").write_text(json.dumps(raw))
    return '\n[[labware]]\nname = "vials"\ndefinition = "bad.json"\nat = [200.0, 200.0, 10.0]\n'


@pytest.mark.parametrize("body, match", [
    (_entry("p", "corning_96_wellplate_360ul_flt", (10, 10, 0)),
     r"labware\[0\]: p: load: 'corning_96_wellplate_360ul_flt' is not in the Opentrons Labware Library "
     r"\(did you mean corning_96_wellplate_360ul_flat"),
    (_entry("p", "corning_96_wellplate_360ul_flat", (10, 10, 0), version=99), "versions 1, 2, 3, 4, 5, not 99"),
    (_entry("p", "corning_96_wellplate_360ul_flat", (380, 10, 0)), r"p: footprint x 380.0..507.8.*outside"),
    (_entry("p", "corning_96_wellplate_360ul_flat", (10, 10, 0))
     + _entry("q", "nest_12_reservoir_15ml", (100, 60, 0)), r"labware\[1\]: q overlaps p \(labware\[0\]\)"),
    (_entry("t", "opentrons_96_tiprack_1000ul", (10, 10, 0)), "pick_depth_mm: a tip rack needs it"),
    (_entry("t", "opentrons_96_tiprack_1000ul", (10, 10, 0), kind="plate", pick_depth_mm=1),
     "is a tip rack, so it cannot be a plate"),
    (_entry("p", "corning_96_wellplate_360ul_flat", (10, 10, 0), kind="vessel"), "a vessel has one well"),
    (_entry("p", "corning_96_wellplate_360ul_flat", (10, 10, 0), wells={"Z9": {"liquid": "red"}}),
     r"wells.Z9: no such well \(wells A1..H12\)"),
    (_entry("p", "corning_96_wellplate_360ul_flat", (10, 10, 0), liquid="red", volume_ul=400.0),
     "volume_ul 400 exceeds A1's capacity"),
    (_entry("p", "corning_96_wellplate_360ul_flat", (10, 10, 0), wells={"A1": {"name": "p"}}),
     "well name 'p' is also a labware's name"),
    (_entry("p", "corning_96_wellplate_360ul_flat", (10, 10, 0), definition="x.json"),
     "give exactly one of load"),
    (_entry("p", "corning_96_wellplate_360ul_flat", (10, 10, 0), rotation=45), r"labware.0.rotation"),
])
def test_bad_labware_is_refused_at_load_with_its_name_and_the_reason(tmp_path, body, match):
    with pytest.raises(BadInput, match=match):
        _deck(tmp_path, body)


@pytest.mark.parametrize("change, match", [
    (lambda d: d.pop("wells"), r"vials: definition: .*bad.json: \(top level\): 'wells' is a required property"),
    (lambda d: d["wells"]["A1"].update(depth="deep"), r"wells.A1.depth: 'deep' is not of type 'number'"),
    (lambda d: d["wells"]["A1"].update(shape="hexagonal"), r"wells.A1.shape: 'circular' was expected"),
    (lambda d: d.update(schemaVersion=3), r"expected an Opentrons labware definition with schemaVersion 2, got 3"),
    (lambda d: d["ordering"][0].append("C1"), "ordering names well 'C1', which wells does not define"),
])
def test_a_labware_creator_file_that_fails_the_schema_is_refused_naming_the_field(tmp_path, change, match):
    with pytest.raises(BadInput, match=match):
        _deck(tmp_path, _custom(tmp_path, change))


def test_a_missing_or_broken_definition_file_says_which(tmp_path):
    entry = '\n[[labware]]\nname = "vials"\ndefinition = "nowhere.json"\nat = [200.0, 200.0, 10.0]\n'
    with pytest.raises(BadInput, match=r"labware\[0\]: vials: definition: no such file .*nowhere.json"):
        _deck(tmp_path, entry)
    (tmp_path / "nowhere.json").write_text("{not json")
    with pytest.raises(BadInput, match="is not JSON"):
        _deck(tmp_path, entry)


def test_the_shipped_deck_takes_library_labware_where_the_library_has_it():
    deck = load_deck(example_deck())
    loads = {lw.name: lw.load for lw in deck.spec.labware if getattr(lw, "load", None)}
    assert loads == {"sources": "opentrons_6_tuberack_falcon_50ml_conical", "plate": "corning_48_wellplate_1.6ml_flat",
                     "tips": "opentrons_96_tiprack_1000ul", "tips2": "opentrons_96_tiprack_1000ul"}
    assert {deck.well(n).labware for n in ("red", "yellow", "blue", "water")} == {"sources"}
    assert deck.tips_left() == 192 and deck.sensor_vessel().ref == "mix"


def test_a_well_s_own_name_is_one_well_as_a_vessel_is(tmp_path):
    deck = _deck(tmp_path, _entry("rack", "opentrons_6_tuberack_falcon_50ml_conical", (20, 20, 0), version=2,
                                  wells={"B2": {"name": "stock"}}))
    assert deck.well("stock", "A1") is deck.well("rack:B2")  # the gantry's to_well names a vessel's well A1
    with pytest.raises(BadInput, match=r"stock names one well \(rack:B2\): it has no well 'B3'"):
        deck.well("stock", "B3")


def test_the_twin_draws_each_well_as_its_definition_has_it(tmp_path):
    from rainbot.services.twin.scene import Scene
    from rainbot.services.twin.service import open_recording
    from rainbot.shared.config import Limits

    from .test_twin import rrd_rows

    deck = _deck(tmp_path, _entry("rack", "opentrons_10_tuberack_falcon_4x50ml_6x15ml_conical", (20, 20, 0), version=2)
                 + _entry("trough", "nest_12_reservoir_15ml", (200, 20, 0), version=1)
                 + _entry("tips", "opentrons_96_tiprack_300ul", (20, 200, 0), version=1, pick_depth_mm=1.0))
    rec = open_recording("bench", tmp_path / "d.rrd", None)
    Scene(rec, Limits(), deck.spec).set_deck(deck.spec)
    rec.flush()
    del rec
    rows = rrd_rows(tmp_path / "d.rrd")
    tubes = rows["/bench/deck/rack"][-1]["Cylinders3D:radii"]
    assert sorted(set(tubes)) == pytest.approx([14.9 / 2, 27.81 / 2]) and len(tubes) == 10  # 6 of 15 mL, 4 of 50
    troughs = rows["/bench/deck/trough"][-1]["Boxes3D:half_sizes"]
    a1 = load_definition("nest_12_reservoir_15ml", 1)["wells"]["A1"]
    assert len(troughs) == 12 and troughs[0][:2] == pytest.approx([a1["xDimension"] / 2, a1["yDimension"] / 2])
    tips = rows["/bench/deck/tips/tips"][-1]["Cylinders3D:lengths"]
    length = load_definition("opentrons_96_tiprack_300ul", 1)["parameters"]["tipLength"]
    assert len(tips) == 96 and tips == pytest.approx([length] * 96)


@pytest.mark.slow  # a bench, a gantry and a pipette, and real transfers
def test_library_labware_is_reached_where_its_definition_says_on_the_simulated_bench(procs, router, lab, tmp_path):
    from .test_pipette_bench import start_bench

    path, cfg = router
    deck = tmp_path / "deck.toml"
    deck.write_text(example_deck().read_text()
                    + _entry("p96", "corning_96_wellplate_360ul_flat", (10, 320, 10), version=2)
                    + _entry("trough", "nest_12_reservoir_15ml", (295, 20, 10), version=1,
                             wells={"A1": {"name": "trough1", "liquid": "blue", "volume_ul": 12000.0}}))
    cfg.deck = str(deck)
    cfg.save(path)
    start_bench(procs, path, lab)
    from rainbot.lab import Lab

    with Lab.connect(path) as on_it:  # a client of this deck
        on_it.gantry.home()
        on_it.transfer("red", "p96:A1", 300)  # a 50 mL tube to a round 360 uL well
        on_it.transfer("trough1", "p96:H12", 200)  # a rectangular trough to the plate's far corner
        tracked = on_it.deck.volumes()
    truth = lab.call("bench", "truth")
    vols = truth["volumes"]
    assert vols["p96:A1"] == {"red": pytest.approx(300, rel=VOL_REL)}  # in the well the definition places, and
    assert vols["p96:H12"] == {"blue": pytest.approx(200, rel=VOL_REL)}  # nowhere else
    assert sorted(truth["used_tips"]) == ["tips:A1", "tips:B1"]  # down the rack's first column
    for ref in ("p96:A1", "p96:H12", "trough1", "red"):
        for liquid, ul in vols[ref].items():
            assert tracked[ref][liquid] == pytest.approx(ul, rel=TRACK_REL), ref
