"""The published bench's relay board (SainSmart, FTDI FT245R) driven through the real pyftdi and pyusb.

Only pyusb's lowest layer is replaced: its backend hands every control and bulk transfer to a chip that
answers as an FT245R does (services/bench/ft245r_sim.py: descriptors, FTDI's vendor requests, bit-bang
pins, the device vanishing from the bus). So pyftdi's enumeration, device cache, bit-mode set-up, pin
writes and reads, and its errors are its own.
"""

from __future__ import annotations

import pytest
from rainbot.services.bench.ft245r_sim import BITBANG, Ft245rSim
from rainbot.services.pipette.relay import Ft245rBoard
from rainbot.shared.errors import DeviceError, EStopped

from .conftest import wait_for
from .test_pipette_bench import start_bench


@pytest.fixture
def board():
    sim = Ft245rSim(8)
    b = Ft245rBoard("ftdi:///1", usb_bus=sim.endpoint)
    b.open()
    yield sim, b
    b.close()
    sim.close()


def test_the_chip_model_speaks_pyftdis_protocol_table():
    """The model's request numbers, modem status and identity are the independent library's, not ours: pyftdi
    names the FTDI vendor requests, the transmitter-empty bit and the FT232R/FT245R family's bcdDevice."""
    from pyftdi.ftdi import Ftdi
    from rainbot.services.bench import ft245r_sim as chip

    assert (chip.RESET, chip.MODEM_CTRL, chip.FLOW_CTRL, chip.BAUDRATE, chip.DATA, chip.POLL_MODEM_STATUS,
            chip.EVENT_CHAR, chip.ERROR_CHAR, chip.SET_LATENCY, chip.GET_LATENCY, chip.SET_BITMODE,
            chip.READ_PINS, chip.READ_EEPROM) == (
        Ftdi.SIO_REQ_RESET, Ftdi.SIO_REQ_SET_MODEM_CTRL, Ftdi.SIO_REQ_SET_FLOW_CTRL, Ftdi.SIO_REQ_SET_BAUDRATE,
        Ftdi.SIO_REQ_SET_DATA, Ftdi.SIO_REQ_POLL_MODEM_STATUS, Ftdi.SIO_REQ_SET_EVENT_CHAR,
        Ftdi.SIO_REQ_SET_ERROR_CHAR, Ftdi.SIO_REQ_SET_LATENCY_TIMER, Ftdi.SIO_REQ_GET_LATENCY_TIMER,
        Ftdi.SIO_REQ_SET_BITMODE, Ftdi.SIO_REQ_READ_PINS, Ftdi.SIO_REQ_READ_EEPROM)
    assert chip.BITBANG == Ftdi.BitMode.BITBANG
    assert int.from_bytes(chip.MODEM_STATUS, "little") & Ftdi.MODEM_TEMT
    assert Ftdi.DEVICE_NAMES[chip.BCD_DEVICE] == "ft232r" and (chip.VENDOR, chip.PRODUCT) == (0x0403, 0x6001)


def test_every_relay_switches_by_its_channel_and_the_pins_read_back(board):
    sim, b = board
    assert b._gpio.ftdi.ic_name == "ft232r"  # pyftdi took the model for the chip it is
    assert sim.chip.mode == BITBANG and sim.chip.direction == 0xFF and sim.chip.latch == 0  # nothing energised
    for ch in range(1, 9):
        b.set(ch, True)
        assert sim.state == {c: c == ch for c in range(1, 9)}, ch
        assert b.read_back() == sim.state  # READ_PINS: the chip's own pins
        b.set(ch, False)
    b.set(2, True)
    b.set(7, True)
    assert sim.chip.latch == 0b0100_0010
    b.all_off()  # one byte, confirmed by the pins
    assert not any(sim.state.values()) and b.read_back() == dict.fromkeys(range(1, 9), False)


def test_a_scrambled_bit_map_drives_the_pins_it_names():
    sim = Ft245rSim(4, bit_map={1: 3, 2: 2, 3: 1, 4: 0})
    b = Ft245rBoard("ftdi:///1", 4, bit_map={1: 3, 2: 2, 3: 1, 4: 0}, usb_bus=sim.endpoint)
    b.open()
    try:
        b.set(1, True)
        assert sim.chip.latch == 0b1000 and sim.state == {1: True, 2: False, 3: False, 4: False}
    finally:
        b.close()
        sim.close()


def test_an_unplugged_board_is_a_link_error_at_once_and_a_replugged_one_is_found_again(board):
    sim, b = board
    b.set(1, True)
    sim.unplug()
    assert not any(sim.state.values())  # its relays drop with its USB power
    for act in (lambda: b.set(2, True), b.all_off, b.read_back):
        with pytest.raises(DeviceError) as ei:
            act()
        assert ei.value.code == "link", ei.value
    b.close()  # a vanished board closes without raising
    sim.plug()  # back, at a new bus address, reset: pyftdi's cache would still hold the old one
    assert sim.undriven == list(range(1, 9))
    b.open()
    assert sim.undriven == [] and not any(sim.state.values())
    b.set(3, True)
    assert sim.state[3]


def test_closing_leaves_the_pins_driven_low_not_floating(board, tmp_path):
    """pyftdi's close() resets the bit mode (the pins then float: pyftdi #132); ours keeps them driven."""
    sim, b = board
    b.set(5, True)
    b.all_off()
    b.close()
    assert sim.chip.mode == BITBANG and sim.undriven == [] and sim.chip.pins() == 0
    # the guardian's halt (the service dead or hung) opens the board itself, all off, and closes it
    from rainbot.services.bench.simconfig import sim_config
    from rainbot.services.pipette.halt import halt

    cfg = sim_config(tmp_path / "run", relay_port=sim.port, speed=20.0)
    b.open()
    b.set(4, True)
    b.close()
    assert sim.state[4]  # frozen as it was: only an all-off switches it off
    assert "every relay off" in halt(cfg)
    assert sim.undriven == [] and not any(sim.state.values())


@pytest.mark.slow  # a bench and the pipette service
def test_the_pipette_latches_the_moment_its_board_is_unplugged_mid_pulse(procs, router, lab):
    path, _ = router
    start_bench(procs, path, lab, services=("pipette",))
    lab.pipette.stir("on")
    assert lab.call("bench", "truth")["stirring"]
    lab.pipette.stir("off")
    lab.call("bench", "inject", unplug="relay", unplug_s=3.0)
    with pytest.raises(DeviceError, match="link"):
        lab.pipette.switch("stirrer", "seconds", 0.5)
    st = lab.state("pipette")  # latched by the failed write itself, not by the next idle check
    assert st.estopped and st.latched_why == "the device link was lost", st
    wait_for(lambda: "back" in (lab.state("pipette").fault or ""), 20, "the board found again")
    with pytest.raises(EStopped):
        lab.pipette.stir("on")
    lab.reset("pipette")
    lab.pipette.stir("on")
    assert lab.call("bench", "truth")["stirring"] and lab.call("bench", "truth")["relays_undriven"] == []
    lab.pipette.stir("off")
