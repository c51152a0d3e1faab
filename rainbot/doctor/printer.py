"""The printer: its link, the rainbot include, homing (Z to the top first), and the axis limits against the
deck file."""

from __future__ import annotations

from ..services.gantry.config import GantryConfig, bench_deck
from ..shared.errors import RainbotError
from .core import Bench, Failed, Outcome, Result, step


@step("printer.link", "The printer answers, and runs the rainbot include", moves="nothing")
def link(bench: Bench) -> Result:
    data = bench.state_of("gantry", "the printer's port or Moonraker's address")
    if data.get("printer_state") != "ready":
        raise Failed(f"the printer is {data.get('printer_state')!r}, not ready: see its console (a config error, "
                     "or an MCU not connected), FIRMWARE_RESTART, then repeat")
    problems = data.get("printer_setup")
    if problems is None:
        raise Failed("the gantry has not yet read the printer's setup (RAINBOT_REPORT): repeat in a few seconds")
    if problems:
        raise Failed("the printer is not set up as the gantry needs (docs/klipper.md): " + "; ".join(problems))
    gc = GantryConfig.of(bench.config)
    link = "Moonraker at " + gc.url if gc.driver == "moonraker" else f"Klipper's pty {gc.port}"
    return Result(Outcome.PASSED, f"{link}: ready, and its report (RAINBOT_REPORT) is as the gantry needs")


@step("printer.home", "Homing: Z rises to the top of travel first, then X and Y go home",
      moves="Z up until it stalls at the top (sensorless), then X and Y to their endstops", needs=("printer.link",))
def home(bench: Bench) -> Result:
    bench.say("   Before it homes: take the pipette off the carriage (a wrong Z direction would drive it into the "
              "deck), and with the steppers off move the carriage down by hand, to about a third of its height.")
    if not bench.yes("printer.home.ready", "Pipette off, carriage low?"):
        raise Failed("not homed: take the pipette off and lower the carriage, then repeat")
    pos = bench.lab.gantry.home()
    if not bench.yes("printer.home.z_top", "Did the carriage rise and stop at the TOP of its travel?"):
        raise Failed("Z homed the wrong way (towards the deck): the Z motor turns the other way. In printer.cfg "
                     "invert [stepper_z] dir_pin (add or remove its '!'), FIRMWARE_RESTART, and repeat. Nothing "
                     "moves on this bench until Z homes up.", {"homed_at": pos})
    if not bench.yes("printer.home.xy", "Then did X and Y each go to their endstop and stop?"):
        raise Failed("X or Y did not home: check that axis's endstop (or its sensorless threshold, "
                     "driver_SGTHRS, docs/klipper.md) and its dir_pin, then repeat", {"homed_at": pos})
    return Result(Outcome.PASSED, f"homed, Z first, at {', '.join(f'{v:g}' for v in pos)}", {"homed_at": pos})


@step("printer.limits", "The axis limits hold the deck, with travel at a safe height", moves="nothing",
      needs=("printer.link",))
def limits(bench: Bench) -> Result:
    gc = GantryConfig.of(bench.config)
    try:
        deck = bench_deck(bench.config, state=False)  # refused at load when anything lies outside the limits
    except RainbotError as exc:
        raise Failed(f"the deck file does not fit the printer: {exc.message}") from None
    lim = gc.limits
    xs = [v for lw in deck.labware.values() for v in (lw.footprint[0], lw.footprint[2])]
    ys = [v for lw in deck.labware.values() for v in (lw.footprint[1], lw.footprint[3])]
    if deck.safe_z > lim.z.max:
        raise Failed(f"the safe travel height {deck.safe_z:g} mm is above Z's limit {lim.z.max:g}: lower the "
                     "clearance or the tallest labware")
    said = (f"the deck spans X {min(xs):g}..{max(xs):g}, Y {min(ys):g}..{max(ys):g} inside the limits X "
            f"{lim.x.min:g}..{lim.x.max:g}, Y {lim.y.min:g}..{lim.y.max:g}; safe height {deck.safe_z:g} "
            f"(Z max {lim.z.max:g})")
    return Result(Outcome.PASSED, said, {"safe_z": deck.safe_z})
