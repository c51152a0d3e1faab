"""The press's time per microlitre, from water dispensed onto the bench's balance and weighed (after the deck's
steps: it takes tips and goes to the water and the balance's vessel)."""

from __future__ import annotations

from .core import Bench, Failed, Outcome, Result, step
from .edits import write_pipette


@step("pipette.gravimetric", "The press's time per microlitre, weighed", safety=False, needs=("deck.tip",),
      moves="transfers of water into the balance's vessel (a fresh tip each)")
def gravimetric(bench: Bench) -> Result:
    if "balance" not in bench.config.services:
        return Result(Outcome.UNVERIFIED, "no balance on this bench: weigh some dispenses by hand and run "
                      "`rainbot-svc calibrate gravimetric readings.csv --write-config` (docs/bring-up.md)")
    from ..services.pipette import gravimetric as g
    from ..services.pipette.calibrate import weigh_dispenses

    answer = bench.ask("pipette.gravimetric.temperature", "The water's temperature (C), for its density?",
                       default="21")
    try:
        temp = float(answer)
    except ValueError:
        temp = float("nan")
    if not 4.0 <= temp <= 40.0:
        raise Failed(f"the water's temperature: {answer!r} is not a number of degrees C from 4 to 40; repeat")
    pairs = weigh_dispenses(bench.lab, [500.0], 3)
    stats = g.summarise(pairs, g.water_density(temp))
    points = g.fit_calibration(stats)
    said = ", ".join(f"{p.nominal_ul:g} uL x{p.factor:.4f}" for p in points)
    if not bench.yes("pipette.gravimetric.write", f"Weighed: time correction {said}. Write it to the config?"):
        return Result(Outcome.UNVERIFIED, f"weighed ({said}), not written", {"calibration": said})
    return Result(Outcome.PASSED, f"time correction {said}, {write_pipette(bench, calibration=points)}",
                  {"calibration": said})
