"""The colour sensor: its chip answered as itself, a dark reading with the LED off, the LED lighting a blank of
clear water, saturation margins at the configured integration and gain, and its noise over 10 readings. The
dark and blank it takes are the sensor service's references (stored beside the bench config)."""

from __future__ import annotations

import numpy as np

from ..shared.errors import RainbotError
from .core import Bench, Failed, Outcome, Result, step

READINGS = 10
DARK_MAX = 0.05  # of full scale: more is light leaking in (or an offset)
LED_MIN = 0.02  # of full scale: the LED must add at least this through clear water
SATURATION = 0.90  # of full scale: a blank above it leaves no room for a paler sample
NOISE_MAX = 0.02  # a channel's SD over its mean, through the blank


def _check(bench: Bench, name: str) -> str:
    try:
        dark = bench.lab.sensor.dark(n=READINGS, sensor=name)
        lit = bench.lab.sensor.blank(n=READINGS, sensor=name)
    except RainbotError as exc:
        if exc.code == "saturated":
            raise Failed(f"{name}: the blank saturates ({exc.message})") from None
        raise
    fs = float(lit["full_scale"])
    d, b, sd = (np.array(x, dtype=float) for x in (dark["counts"], lit["counts"], lit["counts_sd"]))
    if d.max() > DARK_MAX * fs:
        raise Failed(f"{name}: with the LED off it reads {d.max() / fs:.1%} of full scale (dark should be under "
                     f"{DARK_MAX:.0%}): light leaks in; cover the sensor and the vessel, then repeat")
    if (b - d).max() < LED_MIN * fs:
        raise Failed(f"{name}: the LED does not light (on, it reads {b.max():.0f} counts; off, {d.max():.0f}; full "
                     f"scale {fs:.0f}): check the LED's wiring and supply (the GY-33's LED pin, the AS7341's LDR "
                     "pin), then repeat")
    if b.max() > SATURATION * fs:
        raise Failed(f"{name}: the blank reads {b.max() / fs:.0%} of full scale: lower the gain or the integration "
                     "time in [sensor], then repeat")
    lit_ch = b > LED_MIN * fs
    noise = float((sd[lit_ch] / b[lit_ch]).max())
    if noise > NOISE_MAX:
        raise Failed(f"{name}: readings vary {noise:.1%} (SD over mean, {READINGS} readings): steady the light path "
                     "(stirrer off, nothing moving) or raise the integration time, then repeat")
    return (f"{name}: dark {d.max() / fs:.1%}, blank {b.max() / fs:.0%} of full scale (margin "
            f"{1 - b.max() / fs:.0%}), noise {noise:.2%}, at {lit['integration_ms']:g} ms x{lit['gain']:g}")


@step("sensor.light", "The colour sensor: dark, LED, blank, saturation and noise", safety=False,
      moves="the sensor's LED off, then on")
def light(bench: Bench) -> Result:
    data = bench.state_of("sensor", "a chip that does not answer as itself (refused there, with what it read)")
    names = data["sensors"]
    if not names:
        raise Failed("the sensor service has no sensor open: check [sensor] in the bench config")
    if not bench.yes("sensor.blank_ready", "Is the sensor's vessel filled with clear water (the blank)?"):
        raise Failed("fill the sensor's vessel with clear water, then repeat")
    said = [f"{_check(bench, name)} [{data['identity'][name]}]" for name in names]
    return Result(Outcome.PASSED, "; ".join(said), {"sensors": names, "identity": data["identity"]})
