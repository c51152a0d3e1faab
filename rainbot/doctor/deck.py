"""The deck: each labware's reference well visited at safe height and confirmed, the person nudging the cone
to where it truly is (saved into the deck file); then the tip pick-up depth tried on one tip."""

from __future__ import annotations

import re

from .core import Bench, Failed, Outcome, Result, step
from .edits import shift_labware

ABOVE_MM = 5.0  # the cone stops this far above a reference well's top, for the person to judge
NUDGE_MAX_MM = 20.0  # one nudge at most this far: more is the wrong labware, not a small error
NUDGES = 8
_NUDGE = re.compile(r"^nudge\s+(-?\d+(?:\.\d+)?)\s+(-?\d+(?:\.\d+)?)$", re.IGNORECASE)


def _reference(bench: Bench, name: str) -> tuple[float, float] | None:
    """Visit one labware's reference well; the person nudges until the cone is over its centre: the offset."""
    deck = bench.lab.deck
    well = next(iter(deck.wells[name].values()))
    g = bench.lab.gantry
    g.to_well(name, well.name, "above")
    g.to_well(name, well.name, "top", offset=ABOVE_MM)
    dx = dy = 0.0
    for _ in range(NUDGES):
        answer = bench.ask(f"deck.{name}", f"Is the cone over the centre of {well.ref}, {ABOVE_MM:g} mm above its "
                           f"top? ('yes', or 'nudge DX DY' in mm, +X right, +Y back)")
        if answer.lower() == "yes":
            g.to_well(name, well.name, "above")
            return (dx, dy) if (dx, dy) != (0.0, 0.0) else None
        m = _NUDGE.match(answer.strip())
        if not m or max(abs(float(m[1])), abs(float(m[2]))) > NUDGE_MAX_MM:
            bench.say(f"   'yes', or 'nudge DX DY' with each at most {NUDGE_MAX_MM:g} mm (not {answer!r})")
            continue
        dx, dy = dx + float(m[1]), dy + float(m[2])
        g.to_well(name, well.name, "above")
        g.move_to(well.x + dx, well.y + dy, bench.lab.deck.safe_z)
        g.move_to(well.x + dx, well.y + dy, well.z_top + ABOVE_MM)
    g.to_well(name, well.name, "above")
    raise Failed(f"{well.ref}: no agreement on where it is after {NUDGES} nudges: check the labware sits square in "
                 "its place, then repeat")


@step("deck.references", "Each labware where the deck file says", needs=("printer.home", "printer.limits"),
      moves=f"the carriage over each labware's first well at safe height, then down to {ABOVE_MM:g} mm above it "
            "(and where the person nudges it)")
def references(bench: Bench) -> Result:
    st = bench.lab.state("gantry", timeout=5.0)
    if st is None or st.data["homed_axes"] != "xyz":
        raise Failed("the gantry is not homed (an e-stop or a restart since printer.home): home it again with "
                     "`rainbot-svc doctor --repeat printer.home`")
    bench.lab.reload_deck()  # the deck file as it is now (a sitting before may have moved labware in it)
    bench.say("   With a tip-less cone: for each labware, say whether the cone is over its first well's centre.")
    moved = {}
    for name in bench.lab.deck.wells:
        off = _reference(bench, name)
        if off is not None:
            moved[name] = off
    if not moved:
        return Result(Outcome.PASSED, f"every labware where the deck file says ({', '.join(bench.lab.deck.wells)})")
    wrote = [shift_labware(bench, name, *off) for name, off in moved.items()]
    said = "; ".join(f"{n} stood {dx:+.1f}, {dy:+.1f} mm from where the deck file put it" for n, (dx, dy) in
                     moved.items())
    raise Failed(f"{said}. {'; '.join(wrote)}: restart the gantry, pipette and run services (they read the deck "
                 "at start), then repeat this step to confirm", {"moved_mm": {n: list(o) for n, o in moved.items()}})


@step("deck.tip", "A tip picked at the rack's pick-up depth", needs=("deck.references", "pipette.stroke"),
      moves="the carriage home (the run service's start), the cone down onto one tip of the first rack, up, then to "
            "the waste to eject it")
def tip(bench: Bench) -> Result:
    lab = bench.lab
    well = lab.deck.next_tip()
    # The tip is the deck's: the run service takes it (and books it), as one live run of two operations.
    with lab.run.live("doctor: deck.tip", touches=[]) as run:  # a tip, and no liquid
        run.do({"kind": "pick_up_tip", "tip": well.ref})
        on = bench.yes("deck.tip.on", f"Is the tip from {well.ref} on the cone, straight and firm?")
        run.do({"kind": "drop_tip"})
    if not on:
        raise Failed(f"the cone did not take {well.ref}: check that the rack is where deck.references put it, then "
                     f"raise the {well.labware!r} rack's pick_depth_mm by 0.5-1 mm in the deck file and repeat")
    return Result(Outcome.PASSED, f"{well.ref} picked and ejected into the waste", {"tip": well.ref})
