"""Sensor drivers against simulated devices (GY-33 on a real pty, I2C chips at register level), the optics, RYB."""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest
from rainbot.services.bench.clock import Clock
from rainbot.services.bench.gy33_sim import Gy33Sim
from rainbot.services.bench.i2c_chips import As7341Chip, SimBus, Tcs34725Chip
from rainbot.services.bench.optics import (
    WL,
    NoiseSpec,
    Optics,
    SimSensor,
    as7341_responses,
    load_optics,
    tcs34725_responses,
)
from rainbot.services.sensor import gy33_protocol as p
from rainbot.services.sensor import ryb
from rainbot.services.sensor.as7341_i2c import As7341I2c
from rainbot.services.sensor.gy33 import Gy33
from rainbot.services.sensor.tcs34725 import Tcs34725
from rainbot.shared.errors import BadInput, DeviceError, Refused

from .conftest import wait_for

DYES = {"red": ("red", 1.0), "yellow": ("yellow", 1.0), "blue": ("blue", 1.0), "water": ("water", 0.0)}


def optics(noise: bool = True) -> Optics:
    spec = load_optics()
    if not noise:
        spec.noise = NoiseSpec(dark_counts=0, read_noise=0, shot_factor=0)
    return Optics(spec)


def mix(o: Optics, **vols: float) -> np.ndarray:
    return o.transmission(vols, DYES)


# ----------------------------------------------------------------- GY-33 protocol, byte-exact
def test_gy33_frames_and_commands_byte_exact():
    example = bytes.fromhex("5A5A15080178019200 4C050533".replace(" ", ""))
    parser = p.FrameParser()
    (f,) = parser.feed(example)
    assert f.kind == p.RAW and f.values() == (376, 402, 76, 1285)
    assert p.frame(p.RAW, f.data) == example
    expected = {p.CONTINUOUS_RGB: "A58126", p.CONTINUOUS_RAW: "A58429", p.QUERY_RAW: "A551F6", p.QUERY_LUX: "A552F7",
                p.QUERY_RGB: "A554F9", p.BAUD_9600: "A5AE53", p.BAUD_115200: "A5AF54", p.WHITE_BALANCE: "A5BB60",
                0x58: "A558FD", 0x59: "A559FE", 0x5A: "A55AFF", 0x5B: "A55B00", 0x5C: "A55C01"}
    for cmd, hexs in expected.items():
        assert p.command(cmd) == bytes.fromhex(hexs)
    assert p.INTEGRATION[700.0] == 0x58 and p.INTEGRATION[2.4] == 0x5C
    assert p.led(0) == bytes.fromhex("A560 05".replace(" ", "")) and p.led(10) == bytes([0xA5, 0x6A, 0x0F])
    with pytest.raises(ValueError):
        p.led(11)
    rgb = p.frame(p.RGB, bytes([10, 200, 30]))
    assert p.FrameParser().feed(rgb)[0].values() == (10, 200, 30)
    lux = p.frame(p.LUX, bytes.fromhex("012C0FA00002"))
    assert p.FrameParser().feed(lux)[0].values() == (300, 4000, 2)


def test_gy33_parser_resynchronises_after_garbage_partial_and_bad_frames():
    example = bytes.fromhex("5A5A150801780192004C050533")
    bad_sum = example[:-1] + b"\x34"
    bad_len = bytes.fromhex("5A5A1509") + b"\x00" * 10
    parser = p.FrameParser()
    stream = b"\x00\xff\x5a garbage" + bad_sum + example[:5]
    assert parser.feed(stream) == []
    assert parser.bad_frames == 1 and "checksum" in parser.last_error
    out = parser.feed(example[5:] + bad_len + b"\x5a")  # the rest of a split frame, then a bad length
    assert [f.values() for f in out] == [(376, 402, 76, 1285)]
    out = parser.feed(example[1:] + example)  # a header split across reads
    assert [f.values() for f in out] == [(376, 402, 76, 1285)] * 2
    assert parser.bad_frames == 2 and "length 9" in parser.last_error
    assert parser.skipped_bytes > 0


def test_gy33_driver_over_pty_streams_raw_readings_led_and_integration(tmp_path):
    o = optics()
    clock = Clock(20)
    blue = mix(o, blue=300, water=700)
    sim = Gy33Sim(tmp_path / "gy33", lambda: blue, SimSensor(o, tcs34725_responses(), np.random.default_rng(1)), clock)
    drv = Gy33(str(tmp_path / "gy33"))
    got = []
    drv.on_reading = got.append
    drv.open()
    try:
        drv.stream(True)
        wait_for(lambda: len(got) >= 5, 10, "five GY-33 readings")
        r = got[-1]
        assert r.sensor == "gy33" and r.channels == ("r", "g", "b", "clear") and r.full_scale == 43008
        red, _green, bl, clear = r.counts
        assert bl > 1.5 * red  # blue dye absorbs red light
        # Streaming left over from before is stopped first; each command then gets the module's ~100 ms.
        assert sim.commands[:4] == [p.STOP, p.INTEGRATION[100.0], p.LED_BASE, p.CONTINUOUS_RAW]
        assert drv.reading_s == pytest.approx(0.1)  # 100 ms integrations at the module's ~10 Hz
        assert sim.dropped == 0
        drv.light(False)
        wait_for(lambda: sim.led_level == 10, 5, "LED off")
        n = len(got)
        wait_for(lambda: len(got) >= n + 3, 10, "dark readings")
        assert max(got[-1].counts) < 200  # dark: only the dark counts remain
        drv.light(True)
        drv.set_integration(24.0)
        wait_for(lambda: sim.integration_ms == 24.0, 5, "integration set")
        n = len(got)
        wait_for(lambda: len(got) >= n + 3, 10, "24 ms readings")
        assert got[-1].full_scale == 10240 and got[-1].counts[3] == pytest.approx(clear * 0.24, rel=0.15)
        assert drv.reading_s == pytest.approx(0.1)  # 24 ms integrations, still ~10 frames a second
        sim.corrupt = 2  # two frames with a wrong checksum: counted, never a crash
        n = len(got)
        wait_for(lambda: drv.bad_frames >= 2 and len(got) >= n + 2, 10, "bad frames counted, readings resumed")
        assert "checksum" in drv.last_error
        drv.stream(False)
        wait_for(lambda: sim.mode is None, 5, "continuous output ended")
    finally:
        drv.close()
        sim.close()


@pytest.mark.slow  # waits out real device timings
def test_gy33_module_streams_until_a5_80_keeps_it_and_loses_commands_sent_too_soon(tmp_path):
    import serial

    o = optics()
    clock = Clock(1)
    blue = mix(o, blue=300, water=700)
    sim = Gy33Sim(tmp_path / "gy33", lambda: blue, SimSensor(o, tcs34725_responses(), np.random.default_rng(1)), clock)
    raw = serial.Serial(str(tmp_path / "gy33"), 9600, timeout=0.05)
    parser = p.FrameParser()
    frames: list = []

    def read_for(seconds: float) -> list:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            frames.extend(parser.feed(raw.read(64)))
        return frames

    try:
        raw.write(p.command(p.OUTPUT | p.OUT_RAW | p.OUT_LUX))  # raw and lux/colour frames, continuously
        time.sleep(0.15)
        raw.write(p.command(p.QUERY_RGB))  # one RGB frame; the streaming goes on
        got = read_for(0.6)
        kinds = [f.kind for f in got]
        assert kinds.count(p.RGB) == 1 and kinds.count(p.RAW) >= 3 and kinds.count(p.LUX) >= 3
        lux = next(f for f in got if f.kind == p.LUX)
        assert p.colours(lux.values()[2]) == ["blue"]  # the colour field is a bit field: bit 7 blue
        raw.write(p.set_address(0x33))
        time.sleep(0.15)
        raw.write(p.command(p.QUERY_ADDRESS, p.ADDRESS_HEADER))
        got = read_for(0.3)
        assert [f.values() for f in got if f.kind == p.ADDRESS][-1] == (0x66,)  # the 8-bit form of 0x33
        raw.close()
        raw = serial.Serial(str(tmp_path / "gy33"), 9600, timeout=0.05)  # the host reopens: still streaming
        frames.clear()
        assert any(f.kind == p.RAW for f in read_for(0.4))
        raw.write(p.command(p.STOP) + p.led(10))  # back to back: the LED command comes too soon and is lost
        time.sleep(0.3)
        assert sim.mode is None and sim.led_level == 3 and sim.dropped == 1
        frames.clear()
        assert read_for(0.4) == []  # A5 80: silent
    finally:
        raw.close()
        sim.close()


# ----------------------------------------------------------------- I2C chips at register level
def test_tcs34725_driver_against_the_register_level_chip():
    o = optics(noise=False)
    sensor = SimSensor(o, tcs34725_responses(), np.random.default_rng(0))
    green = mix(o, blue=300, yellow=300, water=400)
    bus = SimBus()
    chip = Tcs34725Chip(lambda lit: green if lit else None, sensor, Clock(200))
    bus.attach(0x29, chip)
    with pytest.raises(OSError):
        bus.read_byte_data(0x29, 0x12)  # no command bit: not acknowledged
    drv = Tcs34725(bus, integration_ms=50.4, gain_index=0)
    drv.open()
    try:
        assert chip.regs[0x00] == 0x03 and chip.regs[0x01] == 256 - 21 and chip.regs[0x0F] == 0
        r = drv.read()
        want = sensor.observe(sensor.expected(green), 50.4 / 100.8, 1.0, 21504)
        assert r.counts == tuple(int(v) for v in want)  # R, G, B, C each from its own register
        assert r.counts[1] > r.counts[0] and r.counts[1] > r.counts[2]  # blue + yellow reads green
        assert r.full_scale == 21504 and r.gain == 1.0 and max(r.counts) < r.full_scale
        drv.light(False)
        drv.read()
        assert max(drv.read().counts) == 0  # LED off (interrupt enabled), no dark counts in this model
    finally:
        drv.close()
    assert drv.identity == "TCS34725 family, ID register 0x44"  # as read at open (the bring-up shows it)
    bus.chips[0x29] = Tcs34725Chip(lambda lit: green, sensor, Clock(200), chip_id=0x10)
    variant = Tcs34725(bus)
    variant.open()  # the 0x10 variant (Adafruit's driver accepts it too)
    assert variant.identity == "TCS34725 family, ID register 0x10"
    bus.chips[0x29] = Tcs34725Chip(lambda lit: green, sensor, Clock(200), chip_id=0x12)
    with pytest.raises(DeviceError, match="expected one of 0x44, 0x4D, 0x10"):
        Tcs34725(bus).open()
    with pytest.raises(DeviceError, match="no answer"):
        Tcs34725(SimBus()).open()


def test_as7341_driver_two_smux_passes_against_the_register_level_chip():
    o = optics(noise=False)
    sensor = SimSensor(o, as7341_responses(), np.random.default_rng(0))
    red = mix(o, red=300, water=700)
    bus = SimBus()
    chip = As7341Chip(lambda lit: red if lit else None, sensor, Clock(1000))
    bus.attach(0x39, chip)
    # LED_ACT alone (what our driver once wrote) does not light it: the LED driver needs CONFIG.LED_SEL.
    bus.write_byte_data(0x39, 0xA9, 0x10)
    bus.write_byte_data(0x39, 0x74, 0x83)
    assert not chip.led_on()
    bus.write_byte_data(0x39, 0xA9, 0x00)
    drv = As7341I2c(bus, atime=50, astep=999, gain_index=7)
    drv.open()
    try:
        assert drv.identity.startswith("AS7341, WHOAMI 0x2")  # bits 7:2 = 0b001001
        assert chip.led_on() and chip.regs[0x70] & 0x08 and chip.atime == 50 and chip.astep == 999
        r = drv.read()
        assert chip.smux_writes == 2 and chip.smux_block_writes == 0  # the RAM one register at a time
        # a reading's time: two integrations of (ATIME+1)(ASTEP+1) x 2.78 us each (the datasheet: docs/devices.md)
        assert drv.reading_s == pytest.approx(2 * 51 * 1000 * 2.78e-6)
        t_ratio = 51 * 1000 * 2.78e-3 / 280.78
        want = sensor.observe(sensor.expected(red), t_ratio, 64 / 128, 51000)
        assert r.counts == pytest.approx(tuple(int(v) for v in want), abs=1)  # F1..F8, clear, NIR in order
        f = r.counts[:8]
        assert f[3] < f[0] and f[3] < f[7]  # red dye: 515 nm absorbed, 415 and 680 pass
        assert r.wavelengths == (415, 445, 480, 515, 555, 590, 630, 680)
        drv.light(False)
        assert not chip.led_on()
        assert max(drv.read().counts) == 0
    finally:
        drv.close()
    bus.chips[0x39].regs[0x92] = 0x00
    with pytest.raises(DeviceError, match="WHOAMI"):
        As7341I2c(bus).open()


def test_as7341_saturation_from_the_chip_flags_the_reading_and_forbidden_settings_are_refused():
    """ASTATUS and the data in one burst; STATUS2's digital and analog saturation bits reach the reading;
    ATIME = ASTEP = 0 (the datasheet forbids it) is refused by name."""
    from rainbot.services.sensor.service import SensorService

    o = optics(noise=False)
    sensor = SimSensor(o, as7341_responses(), np.random.default_rng(0))
    water = mix(o, water=1000)
    bus = SimBus()
    chip = As7341Chip(lambda lit: water if lit else None, sensor, Clock(1000))
    bus.attach(0x39, chip)
    drv = As7341I2c(bus, atime=255, astep=9999, gain_index=10)  # long and at 512x: clear water saturates
    drv.open()
    try:
        r = drv.read()
        assert "digital saturation (the chip's status)" in r.saturated and r.flags == ("digital",)
        with pytest.raises(Refused, match=r"saturated reading .*lower the gain or the integration time"):
            SensorService._stats("as7341", [r])
        drv.gain_index = 0
        bus.write_byte_data(0x39, 0xAA, 0)
        drv.astep = 99
        bus.write_i2c_block_data(0x39, 0xCA, [99, 0])
        assert drv.read().saturated == []  # in range: nothing flagged
        chip.analog_saturation = True  # light beyond the ADCs' analog range: no count shows it
        r = drv.read()
        assert max(r.counts) < r.full_scale and r.saturated == ["analog saturation (the chip's status)"]
    finally:
        drv.close()
    with pytest.raises(BadInput, match="atime, astep: must not both be 0"):
        As7341I2c(bus, atime=0, astep=0)


def test_tcs34725_ripple_saturation_below_150_ms_is_saturation():
    """ams DN40: integrating under 150 ms, counts stop meaning light at 75 % of 1024 x cycles."""
    from rainbot.services.sensor import gy33_protocol as p
    from rainbot.services.sensor.reading import Reading

    assert p.full_scale(50.4) == 21504 and p.saturates_at(50.4) == 16128
    assert p.saturates_at(153.6) == p.full_scale(153.6) == 65535
    r = Reading("gy33", 1, p.CHANNELS, p.WAVELENGTHS, (100, 16200, 50, 20000), 50.4, 1.0, p.full_scale(50.4),
                p.saturates_at(50.4))
    assert r.saturated == ["g", "clear"]  # under full scale (21504), yet past the ripple limit


# ----------------------------------------------------------------- optics
def _rgb(o: Optics, **vols: float) -> np.ndarray:
    s = SimSensor(o, tcs34725_responses(), np.random.default_rng(0))
    return s.expected(mix(o, **vols))[:3] / s.expected(np.ones_like(WL))[:3]


def test_optics_monotonic_additive_and_the_colours_of_mixtures():
    o = optics(noise=False)
    s = SimSensor(o, as7341_responses(), np.random.default_rng(0))
    sig = [s.expected(mix(o, red=v, water=1000 - v))[3] for v in (0, 20, 40, 80, 160)]
    assert all(a > b for a, b in itertools.pairwise(sig))  # more dye, less light at 515 nm
    a_red = -np.log10(mix(o, red=50, water=950))
    a_blue = -np.log10(mix(o, blue=30, water=970))
    a_both = -np.log10(mix(o, red=50, blue=30, water=920))
    assert a_both == pytest.approx(a_red + a_blue, rel=1e-9)  # absorbances add
    # Campaign-like mixtures (1-5 units of each stock, sum <= 13): the colours a person would name.
    r, g, b = _rgb(o, blue=300, yellow=300, water=400)
    assert g > 1.5 * max(r, b)  # green
    r, g, b = _rgb(o, red=300, yellow=300, water=400)
    assert r > 2 * g and g > 2 * b  # orange
    r, g, b = _rgb(o, red=300, blue=300, water=400)
    assert b > g and max(r, g, b) < 0.5  # dark violet (this blue dye also takes the TCS's red channel)
    brown = _rgb(o, red=400, yellow=300, blue=400, water=200)
    assert brown.max() < 0.35 and min(brown[0], brown[1]) > 1.5 * brown[2]  # dark and warm: brown


class ManualClock:
    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t


@pytest.mark.parametrize("stirring", [True, False])
def test_a_fresh_addition_settles_faster_with_the_stirrer(stirring):
    from rainbot.services.bench.simconfig import example_deck
    from rainbot.services.bench.world import World
    from rainbot.shared.deck import load_deck

    clock = ManualClock()
    world = World(load_deck(example_deck()), clock)
    mixw = world.deck.sensor_vessel()
    world.add(mixw, {"water": 1000.0})
    clock.t = 600
    world.set_stirrer(stirring)
    world.add(mixw, {"blue": 100.0})
    seen = []
    for t in (0.0, 3.0, 10.0, 60.0, 300.0):
        clock.t = 600 + t
        seen.append(world.seen_contents(mixw).get("blue", 0.0) / 100.0)
    assert seen[0] == pytest.approx(0.0, abs=1e-9)  # not yet in the light path
    assert all(a <= b for a, b in itertools.pairwise(seen)) and seen[-1] == pytest.approx(1, abs=0.01)
    if stirring:
        assert seen[2] > 0.95  # mixed within seconds
    else:
        assert 0.05 < seen[2] < 0.3 and seen[3] < 0.7  # still streaky after a minute


# ----------------------------------------------------------------- RYB
def test_ryb_measured_from_the_simulated_sensor_matches_expected_from_volumes():
    o = optics(noise=False)
    s = SimSensor(o, as7341_responses(), np.random.default_rng(0))
    blank = s.expected(np.ones_like(WL))[:8]

    def normalised(**vols):
        return (s.expected(mix(o, **vols))[:8] / blank).tolist()

    basis = {d: ryb.basis_entry(normalised(**{d: 50, "water": 950}), 0.05) for d in ryb.DYES}
    for vols in ({"red": 40, "yellow": 30, "blue": 20, "water": 910}, {"red": 10, "yellow": 60, "blue": 5,
                                                                         "water": 925}):
        meas = ryb.measured(normalised(**vols), basis)
        exp = ryb.expected(vols, {"water": "water"})
        assert sum(exp.values()) == pytest.approx(100)
        assert max(abs(v) for v in ryb.error_pp(meas, exp).values()) < 2.0, (meas, exp)
    assert ryb.expected({"red": 1, "yellow": 1, "blue": 2, "water": 5}) == {"red": 25.0, "yellow": 25.0,
                                                                           "blue": 50.0}
    with pytest.raises(Exception, match="no reference absorbance for blue"):
        ryb.measured(normalised(red=10, water=990), {"red": basis["red"], "yellow": basis["yellow"]})


def test_a_carriage_mounted_sensor_reads_the_well_under_it():
    from rainbot.services.bench.sensor_sim import vessel_transmission
    from rainbot.services.bench.simconfig import example_deck
    from rainbot.services.bench.world import World
    from rainbot.shared.deck import Deck, DeckSpec, load_deck
    from rainbot.shared.model import read_toml

    raw = read_toml(example_deck())
    for lw in raw["labware"]:
        lw.pop("sensor", None)
    raw["carriage_sensor"] = {"dx": 30.0, "dy": 0.0}
    deck = Deck(DeckSpec.model_validate(raw), load_deck(example_deck()).limits)
    clock = ManualClock()
    world = World(deck, clock)
    a1, a2 = deck.well("plate", "A1"), deck.well("plate", "A2")
    world.add(a1, {"blue": 100.0, "water": 100.0})
    clock.t = 600.0  # mixed by diffusion
    o = optics(noise=False)
    world.position = lambda: (a1.x - 30.0, a1.y, 300.0)
    over_blue = vessel_transmission(world, o)
    world.position = lambda: (a2.x - 30.0, a2.y, 300.0)
    over_empty = vessel_transmission(world, o)
    i630 = int(np.argmin(abs(WL - 630)))
    assert over_blue[i630] < 0.1 and over_empty[i630] == pytest.approx(1.0)
    assert deck.sensor_vessel() is None  # no fixed sensor vessel on this deck
