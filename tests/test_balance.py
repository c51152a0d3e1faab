"""The MT-SICS balance driver over a real pseudo-terminal with pyserial: against the simulated balance (the
level-0 answers in docs/devices.md, "Analytical balance") and against a device answering whatever a test says, so each
answer the reference manual lists, and each a wrong or broken device might give, gets its own outcome."""

from __future__ import annotations

import contextlib
import re
from collections.abc import Iterator

import pytest
from rainbot.services.balance.sics import SicsBalance
from rainbot.services.bench.pty import PtyDevice
from rainbot.services.bench.sics_sim import SERIAL_NUMBER, SicsBalanceSim
from rainbot.shared.errors import CommandTimeout, DeviceError


@pytest.fixture
def simulated(tmp_path):
    pan = {"mg": 0.0}
    sim = SicsBalanceSim(tmp_path / "balance", lambda: pan["mg"])
    bal = SicsBalance(str(tmp_path / "balance"), timeout_s=2.0, stable_s=1.0)
    bal.open()
    yield bal, pan, sim
    bal.close()
    sim.close()


def test_the_simulated_balance_weighs_zeroes_and_names_itself(simulated):
    bal, pan, sim = simulated
    assert bal.serial_number == SERIAL_NUMBER  # I4 at open
    pan["mg"] = 498.768
    assert bal.weigh_mg() == pytest.approx(498.77, abs=1e-6)  # 0.01 mg readability, read as g with 5 decimals
    bal.zero()
    pan["mg"] += 200.0
    assert bal.weigh_mg() == pytest.approx(200.0, abs=0.011)  # net of what it was zeroed at
    pan["mg"] = 0.0
    with pytest.raises(DeviceError, match="underloaded"):  # the pan emptied below its zero
        bal.weigh_mg()
    pan["mg"] = 250_000.0
    with pytest.raises(DeviceError, match="overloaded"):
        bal.weigh_mg()
    with pytest.raises(DeviceError, match="did not recognise the command: 'XYZ'"):
        bal.ask("XYZ")
    assert sim.received == ["I4", "S", "Z", "S", "S", "S", "XYZ"]  # upper case, one command a line


class Scripted:
    """A device on a pty that answers each command line with the next of `answers` (bytes, CR LF its own)."""

    def __init__(self, path, answers: list[bytes]) -> None:
        self.answers = list(answers)
        self.got = b""
        self.pty = PtyDevice(path, self._on)

    def _on(self, data: bytes) -> None:
        self.got += data
        while b"\r\n" in self.got:
            _, self.got = self.got.split(b"\r\n", 1)
            if self.answers:
                self.pty.write(self.answers.pop(0))


@contextlib.contextmanager
def scripted(tmp_path, answers: list[bytes]) -> Iterator[SicsBalance]:
    """The driver (not yet open) on a device answering `answers` in turn; both closed after."""
    dev = Scripted(tmp_path / "bal", answers)
    bal = SicsBalance(str(tmp_path / "bal"), timeout_s=0.3, stable_s=0.2)
    try:
        yield bal
    finally:
        bal.close()
        dev.pty.close()


IDENTIFIED = b'I4 A "0123456789"\r\n'


@pytest.mark.parametrize("answer,outcome", [
    (b"S S     100.00 g\r\n", 100_000.0),  # the reference manual's example: 100.00 g
    (b"S S   12.3456 mg\r\n", 12.3456),
    (b"S I\r\n", "cannot do it now"),
    (b"S +\r\n", "overloaded"),
    (b"S -\r\n", "underloaded"),
    (b"ES\r\n", "did not recognise"),
    (b"ET\r\n", "garbled"),
    (b"EL\r\n", "cannot carry it out"),
    (b"S S   1.000 lb\r\n", "weighs in 'lb'"),
    (b"S S   abc g\r\n", "'abc' is not a number"),
    (b"S S   nan g\r\n", "'nan' is not a number"),
    (b"S D   1.000 g\r\n", "not S S <value> <unit>"),  # a dynamic value is not a stable one
    (b"\xff\xfe\r\n", "not ASCII"),
    (b"\r\n", "empty line"),
    (b"ok\r\n", "answered 'ok'"),  # another device on the port (a printer's host says ok)
    (b"S S 1" * 60, "more than a line"),
    (b"S S 1.0", CommandTimeout),  # the line never ends
    (b"", CommandTimeout),  # nothing there answers
])
def test_each_answer_to_a_weighing_is_a_weight_or_an_error_naming_what_came(tmp_path, answer, outcome):
    with scripted(tmp_path, [IDENTIFIED, answer]) as bal:
        bal.open()
        assert bal.serial_number == "0123456789"
        if isinstance(outcome, float):
            assert bal.weigh_mg() == pytest.approx(outcome)
        elif outcome is CommandTimeout:
            with pytest.raises(CommandTimeout, match=r"no answer to 'S' within 0\.5 s"):
                bal.weigh_mg()
        else:
            with pytest.raises(DeviceError, match=re.escape(outcome)):
                bal.weigh_mg()


@pytest.mark.parametrize("answer,outcome", [
    (b"Z A\r\n", None),  # zeroed, as the manuals list it
    (b"Z I\r\n", "cannot zero: it cannot do it now"),
    (b"Z +\r\n", "cannot zero: it is overloaded"),
    (b"Z -\r\n", "cannot zero: it is underloaded"),
    (b"EL\r\n", "cannot carry it out"),
    (b"S S 0.0 g\r\n", "'Z' answered 'S S 0.0 g', not Z A"),  # an answer to something else
])
def test_each_answer_to_zeroing_is_done_or_an_error_naming_what_came(tmp_path, answer, outcome):
    with scripted(tmp_path, [IDENTIFIED, answer]) as bal:
        bal.open()
        if outcome is None:
            bal.zero()
        else:
            with pytest.raises(DeviceError, match=re.escape(outcome)):
                bal.zero()


def test_a_device_that_does_not_answer_I4_as_a_balance_is_refused_at_open(tmp_path):
    with scripted(tmp_path, [b"ok\r\n"]) as bal, pytest.raises(DeviceError, match="'I4' answered 'ok'"):
        bal.open()
