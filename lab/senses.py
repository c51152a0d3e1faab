"""The tracked deck and the senses agree, or the run stops. A reading of a vessel the deck says holds dye, which
cannot be told from the blank (or from the reading before the dye went in), did not see that dye: the liquid was
not delivered (an empty tip, an empty or missing source, a tip that was never taken, a racks' refill the bench
did not get), or the light path is blocked. That is a fault that stops the unit (the run waits for the operator,
saying what it suspects), never a measurement a campaign scores or a protocol reports.

Figures from the simulated bench's AS7341 (5 readings): a blank re-read is within 0.003 of 1 on every channel;
100 uL of any dye in 1.3 mL of water takes its strongest channel below 0.75.
"""

from __future__ import annotations

from collections.abc import Sequence

from ..shared.deck import Deck, Well
from ..shared.errors import Refused

MIN_DYE_FRACTION = 0.02  # below this share of dye in the vessel a reading may rightly look like the blank
SAME = 0.02  # two normalised readings closer than this on every channel (or 5 SD) cannot be told apart
SD_K = 5.0


def dye_fraction(deck: Deck, well: Well) -> float:
    """The share of the well's volume that is dye (water and undyed liquids not counted)."""
    if well.volume_ul <= 0:
        return 0.0
    dyed = sum(v for liquid, v in well.contents.items()
               if (deck.spec.liquids[liquid].dye if liquid in deck.spec.liquids else liquid) != "water")
    return dyed / well.volume_ul


def _alike(a: Sequence[float], b: Sequence[float], sd: Sequence[float]) -> bool:
    sds = list(sd) if len(sd) == len(a) else [0.0] * len(a)
    return all(abs(x - y) <= max(SAME, SD_K * s) for x, y, s in zip(a, b, sds, strict=True))


def _what(deck: Deck, well: Well) -> str:
    parts = ", ".join(f"{k} {v:.0f} uL" for k, v in well.contents.items() if v >= 1)
    return f"{parts} ({dye_fraction(deck, well):.1%} dye)"


def check_reading(deck: Deck, well: Well, normalised: Sequence[float], sd: Sequence[float] = (),
                  before: tuple[Sequence[float], float] | None = None) -> None:
    """Refuse (code `senses_disagree`) a reading of `well` that cannot have seen the dye the tracked deck says it
    holds: like the blank (every channel 1), or like `before` (an earlier reading of it, with the dye fraction
    then) although dye went in since."""
    frac = dye_fraction(deck, well)
    suspects = ("suspect no liquid was delivered (an empty tip, an empty or missing source, a tip that was not "
                "taken, racks refilled on the deck but not on the bench) or a blocked light path: check the vessel "
                "and the sources, correct the deck (rainbot-svc deck ...), then resume")
    if frac >= MIN_DYE_FRACTION and _alike(normalised, [1.0] * len(normalised), sd):
        raise Refused(f"the reading of {well.ref} cannot be told from the blank, yet the tracked deck says it holds "
                      f"{_what(deck, well)}: {suspects}", code="senses_disagree")
    if before is not None and frac - before[1] >= MIN_DYE_FRACTION and _alike(normalised, before[0], sd):
        raise Refused(f"the reading of {well.ref} is the one before its last addition, yet the tracked deck says "
                      f"dye went in ({before[1]:.1%} -> {frac:.1%}: {_what(deck, well)}): {suspects}",
                      code="senses_disagree")
