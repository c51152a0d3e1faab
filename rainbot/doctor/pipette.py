"""The pipette: the plunger's full stroke each way in the time its config gives it."""

from __future__ import annotations

from ..services.pipette.config import PipetteConfig
from .core import Bench, Failed, Outcome, Result, step
from .edits import write_pipette
from .relays import END_S


def _running_map(bench: Bench, pc: PipetteConfig) -> None:
    running = bench.state_of("pipette").get("channels")
    if running != dict(pc.channels):
        raise Failed(f"the pipette service drives {running}, but the config says {dict(pc.channels)}: restart the "
                     "pipette service (it reads the config at start), then repeat")


STEP = 0.05  # of the configured stroke time: what a plunger short of its end is driven on by, per look
MAX_EXTRA = 0.6  # more than this much longer than the config says is no slow plunger but a stuck one


def _to_end(bench: Bench, channel: int, t: float, key: str, where: str) -> float | None:
    """Drive on until the person sees the plunger at its end: the time it took, or None (it never got there)."""
    bench.lab.pipette.jog(channel, t)
    total, looks = t, 0
    question = f"The plunger was driven {t:.2f} s: did it reach the {where} of its travel?"
    while not bench.yes(key if looks == 0 else f"{key}.more{looks}", question):
        if total >= t * (1 + MAX_EXTRA) - 1e-9:
            return None
        bench.lab.pipette.jog(channel, t * STEP)
        total, looks = total + t * STEP, looks + 1
        question = f"Driven {t * STEP:.2f} s further ({total:.2f} s in all): is it at the {where} now?"
    return total


@step("pipette.stroke", "The plunger's full stroke each way, timed", needs=("relays.map",),
      moves="the plunger all the way down, then all the way up (a little further each time, until you see it at "
            "its end)")
def stroke(bench: Bench) -> Result:
    pc = PipetteConfig.of(bench.config)
    _running_map(bench, pc)
    t = pc.stroke_mm / pc.speed_mm_s
    took = {}
    for role, where in (("plunger", "bottom"), ("plunger_up", "top")):
        got = _to_end(bench, pc.channels[role], t, f"pipette.stroke.{role}", where)
        if got is None:
            bench.lab.pipette.jog(pc.channels["plunger_up"], min(5.0, t * (1 + MAX_EXTRA) + END_S))  # to rest
            raise Failed(f"the plunger did not reach its {where} in {t * (1 + MAX_EXTRA):.2f} s ({MAX_EXTRA:.0%} "
                         "longer than the config says): it is stuck, or its stroke is longer than stroke_mm = "
                         f"{pc.stroke_mm:g}; check it, then repeat")
        took[role] = round(got, 3)
    slowest = max(took.values())
    if slowest <= t + 1e-9:
        return Result(Outcome.PASSED, f"full stroke within {t:.2f} s each way ({pc.stroke_mm:g} mm at "
                      f"{pc.speed_mm_s:g} mm/s)", {"stroke_s": took})
    speed = round(pc.stroke_mm / slowest, 2)
    raise Failed(f"the plunger takes {slowest:.2f} s for its stroke, not {t:.2f}: it is slower than speed_mm_s = "
                 f"{pc.speed_mm_s:g} says (each press would draw too little); measured {speed:g} mm/s, "
                 + write_pipette(bench, speed_mm_s=speed)
                 + ": restart the pipette service, then repeat this step to confirm", {"stroke_s": took})
