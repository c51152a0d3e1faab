"""The pipette: the plunger's full stroke each way in the time its config gives it."""

from __future__ import annotations

from ..services.pipette.config import PipetteConfig
from .core import Bench, Failed, Outcome, Result, step
from .relays import END_S


def _running_map(bench: Bench, pc: PipetteConfig) -> None:
    running = bench.state_of("pipette").get("channels")
    if running != dict(pc.channels):
        raise Failed(f"the pipette service drives {running}, but the config says {dict(pc.channels)}: restart the "
                     "pipette service (it reads the config at start), then repeat")


@step("pipette.stroke", "The plunger's full stroke each way", needs=("relays.map",),
      moves="the plunger all the way down, then all the way up")
def stroke(bench: Bench) -> Result:
    pc = PipetteConfig.of(bench.config)
    _running_map(bench, pc)
    t = pc.stroke_mm / pc.speed_mm_s
    times = {}
    for role, where in (("plunger", "bottom"), ("plunger_up", "top")):
        bench.lab.pipette.jog(pc.channels[role], t)
        if not bench.yes(f"pipette.stroke.{role}", f"The plunger was driven {t:.2f} s ({pc.stroke_mm:g} mm at "
                         f"{pc.speed_mm_s:g} mm/s): did it reach the {where} of its travel?"):
            bench.lab.pipette.jog(pc.channels["plunger_up"], t + END_S)  # back to rest, whatever it did
            raise Failed(f"the plunger is slower than [pipette] speed_mm_s = {pc.speed_mm_s:g} says (or its stroke "
                         f"is longer than stroke_mm = {pc.stroke_mm:g}): time a full stroke and set speed_mm_s to "
                         "stroke_mm / seconds, then repeat")
        times[role] = t
    return Result(Outcome.PASSED, f"full stroke in {t:.2f} s each way ({pc.stroke_mm:g} mm at {pc.speed_mm_s:g} mm/s)",
                  {"stroke_s": times})
