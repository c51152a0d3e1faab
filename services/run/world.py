"""The tracked deck against what the bench can know of itself. On a simulated bench that is the simulator's own
truth (`bench/truth`): before a run starts, every tip the deck has as used must be used there and every well the
run will draw from or fill must hold what the deck says, within a tolerance; a disagreement holds the run, saying
where (a rack refilled by hand and not told, a world started afresh under an old deck-state file). A real bench has
no such truth yet (a camera or a pressure sensor would be one): the senses check a reading against the deck instead
(lab/senses.py).
"""

from __future__ import annotations

from typing import Any

from ...shared.deck import Deck
from ...shared.errors import CommandTimeout, NotAlive

MIN_UL = 20.0  # below this a difference in a well is the actuator's error or a drained vessel's dead volume
SHOWN = 3  # how many wells or tips a message names


def disagreement(deck: Deck, truth: dict[str, Any], tolerance: float, wells: set[str] | None = None) -> str | None:
    """What the tracked deck and the truth disagree on, in words; None when they agree. `wells`: the wells (refs)
    the run will draw from or fill, whose volumes are compared (None: every well); the tips always are."""
    problems = []
    used, real = deck.used_tips, set(truth.get("used_tips", []))
    if used - real:
        extra = sorted(used - real)
        problems.append(f"{len(extra)} tips the deck has as used are in their racks ({', '.join(extra[:SHOWN])}"
                        f"{', ...' if len(extra) > SHOWN else ''}): if you put full racks back, say so (rainbot-svc "
                        "deck refill-tips)")
    if real - used:
        gone = sorted(real - used)
        problems.append(f"{len(gone)} tips the deck has as fresh are gone ({', '.join(gone[:SHOWN])}"
                        f"{', ...' if len(gone) > SHOWN else ''})")
    tracked, seen = deck.volumes(), truth.get("volumes", {})
    off = []
    for ref in sorted((set(tracked) | set(seen)) & (wells if wells is not None else set(tracked) | set(seen))):
        a, b = sum(tracked.get(ref, {}).values()), sum(seen.get(ref, {}).values())
        if abs(a - b) > max(MIN_UL, tolerance * max(a, b)):
            off.append(f"{ref} {a:.0f} uL tracked, {b:.0f} uL there")
    if off:
        problems.append(f"{len(off)} wells hold other volumes than the deck says ({'; '.join(off[:SHOWN])}"
                        f"{'; ...' if len(off) > SHOWN else ''})")
    if not problems:
        return None
    return ("the tracked deck and the bench disagree: " + "; ".join(problems)
            + ". Tell the deck what was done (rainbot-svc deck refill-tips | reset: every rack full, every well as "
              "the deck file says), then resume")


def simulated_truth(lab: Any) -> dict[str, Any] | None:
    """The simulator's truth when this cell's bench is simulated (a `bench` service alive), else None."""
    if "bench" not in lab.alive():
        return None
    try:
        return lab.call("bench", "truth", timeout=5.0)
    except (NotAlive, CommandTimeout):
        return None
