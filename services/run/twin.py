"""How the twin draws the run service: the deck it owns (every well's liquid, the racks' tips), and which run is in
hand (an event each time the run, its state or its unit changes, not every state it publishes)."""

from __future__ import annotations

from typing import Any


def draw(scene: Any, kind: str, data: dict[str, Any], t_s: float) -> bool:
    if kind == "deck":
        scene.draw_deck(data)
        return True
    if kind == "doc":
        return True  # what the engine says is in the run's log and in its state: drawn from those
    if kind != "state":
        return False
    d = data["data"]
    float(d["progress"])  # a malformed state is an unknown sample, not a silent one
    now = (d.get("item"), d.get("state"), d.get("step"))
    if getattr(scene, "run_in_hand", None) != now:
        scene.run_in_hand = now
        queued = len(d.get("queue") or [])
        if d.get("item"):
            text = (f"{d.get('plan')}: {d.get('state')}, step {d.get('step')}/{d.get('steps')} {d.get('kind') or ''}"
                    + (f" ({d['message']})" if d.get("message") else "") + (f"; {queued} queued" if queued else ""))
        else:
            text = "no run in hand" + (f"; {queued} queued" if queued else "")
        level = "WARN" if d.get("state") in ("paused", "waiting") else "INFO"
        scene.note_run(text, level)
    return True
