"""The person at a simulated bench, for `rainbot-svc doctor`: each answer is what a person looking at the bench
would see, read from the simulated world (the bench service's truth), not what the doctor expects."""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from typing import Any

ACTUATORS = {"plunger": "plunger_mm", "ejector": "ejector_mm"}
HEARD = {"stirrer": "stirrer", "drain pump": "drain", "rinse pump": "rinse"}


class SimPerson:
    """Says what moved since it was last told something; `then` runs a hook at a question (a person pressing the
    e-stop, say) before answering it."""

    def __init__(self, lab: Any, z_max: float, then: dict[str, Callable[[], None]] | None = None) -> None:
        self.lab, self.z_max, self.then = lab, z_max, dict(then or {})
        self.heard: list[str] = []
        self.asked: list[str] = []
        self.before = self._truth()

    def _truth(self) -> dict[str, Any]:
        return self.lab.call("bench", "truth")

    def say(self, text: str) -> None:
        self.heard.append(text)
        self.before = self._truth()  # told something: watching afresh

    def ask(self, key: str, question: str, choices: Sequence[str] | None = None, default: str | None = None) -> str:
        self.asked.append(key)
        if key in self.then:
            self.then.pop(key)()
        now = self._truth()
        answer = self._answer(key, now)
        self.heard.append(f"{question}\n  {key}> {answer}")
        self.before = self._truth()
        if choices is not None:
            assert answer in choices, (key, answer, choices)
        return answer

    def _answer(self, key: str, now: dict[str, Any]) -> str:
        if key.endswith(".go"):
            return "go"
        if key.endswith(".again"):
            return "next"
        if key.startswith("relays.channel"):
            return self._moved(now)
        if key == "printer.home.z_top":
            return "yes" if now["position"][2] >= self.z_max - 30 else "no"
        if key == "printer.home.xy":
            believed = self.lab.state("gantry").data["position"]
            return "yes" if all(abs(a - b) < 1.0 for a, b in zip(now["position"][:2], believed[:2], strict=True)) \
                else "no"
        if key.startswith("pipette.stroke.plunger_up"):
            return "yes" if now["plunger_mm"] <= 0.2 else "no"
        if key.startswith("pipette.stroke.plunger"):
            return "yes" if now["plunger_mm"] >= self.lab.config.section("pipette").stroke_mm - 0.2 else "no"
        if key == "sensor.blank_ready":
            mix = now["volumes"].get("mix", {})
            return "yes" if set(mix) == {"water"} and mix["water"] > 1000 else "no"
        if key.startswith("deck.") and key.count(".") == 1:
            seen = now["under_cone"]
            if seen is None:
                return "nudge 0 0"  # no well in sight: nothing to go by
            dx, dy = seen["dx"], seen["dy"]
            return "yes" if abs(dx) < 0.5 and abs(dy) < 0.5 else f"nudge {dx:.1f} {dy:.1f}"
        if key == "deck.tip.on":
            return "yes" if now["tip"] is not None else "no"
        if key in ("printer.home.ready", "pipette.gravimetric.write"):
            return "yes"
        raise AssertionError(f"the simulated person has no answer for {key}")

    def _moved(self, now: dict[str, Any]) -> str:
        before = self.before
        for name, field in ACTUATORS.items():
            d = now[field] - before[field]
            if abs(d) > 0.5:
                return f"{name} {'down' if d > 0 else 'up'}"
        for name, role in HEARD.items():
            if now["relays_switched_on"].get(role, 0) > before["relays_switched_on"].get(role, 0):
                return name
        return "nothing"


def said(person: SimPerson, pattern: str) -> list[str]:
    return [line for line in person.heard if re.search(pattern, line)]
