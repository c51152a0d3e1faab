"""Is the printer set up as the gantry needs it? Every mismatch between its configuration and ours, named.

The gantry runs this at connect and after each firmware restart; while any problem stands it refuses
to home or move. What it demands is what deploy/klipper/rainbot.cfg sets up (docs/klipper.md).
"""

from __future__ import annotations

import re

from ...shared.config import Limits
from ...shared.deck import Deck
from .driver import PrinterSetup

_G28 = re.compile(r"^\s*G28\b(?P<axes>[^;#]*)", re.IGNORECASE)
INSTALL = "install deploy/klipper/rainbot.cfg (docs/klipper.md)"


def problems(setup: PrinterSetup | None, limits: Limits, deck: Deck | None = None) -> list[str]:
    if setup is None:
        return [f"the printer does not know RAINBOT_REPORT: {INSTALL}"]
    out: list[str] = []
    for i, ax in enumerate("xyz"):
        ours, lo, hi = getattr(limits, ax), setup.axis_minimum[i], setup.axis_maximum[i]
        if ours.min < lo - 1e-6 or ours.max > hi + 1e-6:
            out.append(f"bench config gantry.limits.{ax} {ours.min:g}..{ours.max:g} is not inside the printer's "
                       f"{ax.upper()} {lo:g}..{hi:g}")
    z_top = setup.axis_maximum[2]
    positive = setup.z_homing_positive_dir
    endstop = setup.z_position_endstop
    if positive is None and endstop is not None:  # klippy infers it from where the endstop lies
        positive = endstop >= z_top - (z_top - setup.axis_minimum[2]) / 4
    if not positive:
        pin = f" ({setup.z_endstop_pin})" if setup.z_endstop_pin else ""
        out.append(f"Z homes down, towards the deck{pin}: it must home to the top of travel ({INSTALL})")
    elif endstop is None or abs(endstop - z_top) > 0.01:
        out.append(f"Z's position_endstop is {endstop}, not the top of travel ({z_top:g})")
    if setup.safe_z_home:
        out.append("[safe_z_home] is set: remove it (it homes X and Y first, and Klipper refuses it beside "
                   "[homing_override])")
    if setup.homing_override is None:
        out.append(f"no [homing_override]: a plain G28 homes X, then Y, then Z, dragging a low tip through the "
                   f"labware ({INSTALL})")
    else:
        first = next((m for ln in setup.homing_override.splitlines() if (m := _G28.match(ln))), None)
        axes = set(first.group("axes").upper().split()) if first else set()
        if first is None or not axes or axes - {"Z", "Z0"}:
            shown = first.group(0).strip() if first else "no G28"
            out.append(f"[homing_override] does not home Z alone first (its first homing is {shown!r}): it must "
                       "begin with 'G28 Z'")
    if not setup.respond:
        out.append(f"[respond] is missing: the link check echoes its marker with RESPOND ({INSTALL})")
    if deck is not None:
        for name, lw in deck.labware.items():
            x0, y0, x1, y1 = lw.footprint
            if x0 < setup.axis_minimum[0] or x1 > setup.axis_maximum[0] or y0 < setup.axis_minimum[1] or \
                    y1 > setup.axis_maximum[1]:
                out.append(f"labware {name} ({x0:g}..{x1:g} x {y0:g}..{y1:g}) lies outside the printer's travel")
    return out
