"""The relay board: found as the configured kind with every relay off, then each channel pulsed briefly, one at
a time, the person saying what moved; the map learned is written into the bench config."""

from __future__ import annotations

from ..services.pipette.config import PipetteConfig
from .core import Bench, Failed, Outcome, Result, step
from .edits import write_pipette

JOG_S = 0.3  # a brief pulse: a few mm of an actuator's travel, a moment of a pump
END_S = 0.15  # past full travel, so an actuator sits on its end stop (as the pipette drives them)
# What a person can see move, and the channel role it names.
SEEN = {"plunger down": "plunger", "plunger up": "plunger_up", "ejector down": "eject", "ejector up": "eject_up",
        "stirrer": "stirrer", "drain pump": "drain", "rinse pump": "rinse"}
PAIRS = {"plunger": "plunger_up", "eject": "eject_up"}  # an actuator's out and back channels
NAMES = {"plunger": "plunger", "eject": "ejector"}
NEEDED = ("plunger", "plunger_up", "eject", "eject_up")


@step("relays.board", "The relay board: the configured kind, every relay off", moves="nothing")
def board(bench: Bench) -> Result:
    pc = PipetteConfig.of(bench.config)
    data = bench.state_of("pipette", "the relay board (its USB device, ftdi_url or port)")
    on = [k for k, v in data["relays"].items() if v]
    if on:
        raise Failed(f"relay channel(s) {', '.join(on)} are on at rest: `rainbot-svc estop`, then check the board")
    if data.get("tip"):
        raise Failed("the pipette believes a tip is on the cone: eject it (`rainbot-svc reset pipette`) first")
    kind = {"ft245r": "FT245R (SainSmart, bit-bang)", "lcus": "LCUS (CH340)"}.get(pc.driver, pc.driver)
    readback = pc.driver == "ft245r" or (pc.driver == "lcus" and pc.status_query)
    said = (f"{kind}, {pc.board_channels} channels, every relay off"
            + ("" if readback else "; this board has no read-back: all-off is as commanded, not confirmed"))
    return Result(Outcome.PASSED if readback else Outcome.UNVERIFIED, said, {"driver": pc.driver})


def _what_moved(bench: Bench, ch: int, key: str, question: str) -> str:
    bench.lab.pipette.jog(ch, JOG_S)
    return bench.ask(key, question, [*SEEN, "nothing"])


@step("relays.map", "Which channel drives what", needs=("relays.board",),
      moves=f"each relay channel on for {JOG_S:g} s, one at a time (the plunger and ejector a few mm, then back "
            "to rest)")
def channel_map(bench: Bench) -> Result:
    pc = PipetteConfig.of(bench.config)
    bench.say("   Watch the pipette, the stirrer and the pumps; after each pulse, say what moved.")
    found: dict[str, int] = {}
    silent: list[int] = []
    for ch in range(1, pc.board_channels + 1):
        seen = _what_moved(bench, ch, f"relays.channel{ch}", f"Channel {ch} was on for {JOG_S:g} s: what moved?")
        if seen == "nothing":
            silent.append(ch)
        elif SEEN[seen] in found:
            raise Failed(f"channel {ch} and channel {found[SEEN[seen]]} both moved the {seen}: check the board's "
                         "wiring (two relays on one actuator)")
        else:
            found[SEEN[seen]] = ch
    # An actuator at rest does not move back any further: its back channel is found by moving it out first.
    for out, back in PAIRS.items():
        if out in found and back not in found:
            for ch in list(silent):
                bench.lab.pipette.jog(found[out], JOG_S)
                bench.say(f"   (channel {found[out]}: the {NAMES[out]} pushed down a little)")
                seen = _what_moved(bench, ch, f"relays.channel{ch}.after_{out}",
                                   f"Then channel {ch} was on for {JOG_S:g} s: what moved?")
                if SEEN.get(seen) == back:
                    found[back] = ch
                    silent.remove(ch)
                    break
    _rest(bench, pc, found)
    learned = {"channels": found, "unused": silent}
    missing = [r for r in NEEDED if r not in found]
    if missing:
        raise Failed(f"no channel drives {', '.join(missing)}: check those actuators' wiring to the board (and their "
                     "power), then repeat", learned)
    configured = {r: c for r, c in pc.channels.items() if r in found or r in NEEDED}
    wrong = {r: (configured.get(r), c) for r, c in found.items() if configured.get(r) != c}
    if not wrong:
        return Result(Outcome.PASSED, "each channel drives what the config says: "
                      + ", ".join(f"{r} {c}" for r, c in sorted(found.items(), key=lambda kv: kv[1])), learned)
    raise Failed(_why(wrong, found, configured) + ". The map as wired is "
                 + write_pipette(bench, channels=dict(sorted({**{r: c for r, c in pc.channels.items()
                                                                  if c not in found.values()}, **found}.items(),
                                                                key=lambda kv: kv[1])))
                 + ": restart the pipette service so it drives it (or rewire the board as the old map said), then "
                 "repeat this step to confirm", learned)


def _why(wrong: dict[str, tuple[int | None, int]], found: dict[str, int], configured: dict[str, int]) -> str:
    """Each difference from the config, a swapped pair said as one."""
    said, left = [], dict(wrong)
    for a in list(left):
        for b in list(left):
            if a < b and a in left and b in left and found[a] == configured.get(b) and found[b] == configured.get(a):
                pair = next(((o, k) for o, k in PAIRS.items() if {o, k} == {a, b}), None)
                if pair:
                    said.append(f"the {NAMES[pair[0]]} runs the other way round ({pair[0]} is channel "
                                f"{found[pair[0]]}, {pair[1]} is {found[pair[1]]}): its leads are reversed, or its "
                                "two channels swapped")
                else:
                    said.append(f"{a} and {b} are swapped (channels {found[a]} and {found[b]})")
                del left[a], left[b]
    said += [f"{r} is on channel {c}, not {was}" for r, (was, c) in left.items()]
    return "; ".join(said)


def _rest(bench: Bench, pc: PipetteConfig, found: dict[str, int]) -> None:
    """Each actuator back on its upper end stop (full travel and a little more)."""
    for out, back in PAIRS.items():
        if back in found:
            stroke = pc.stroke_mm if out == "plunger" else pc.eject_stroke_mm
            bench.lab.pipette.jog(found[back], min(5.0, stroke / pc.speed_mm_s + END_S))
