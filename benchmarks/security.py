"""What a forged message costs its receiver, and how fast a password can be guessed through the gate.

Forged: a state on the sensor's own key naming the gantry (shared/identity.py: decoded, found to name
another sender, dropped and counted), timed per message over N messages; beside it the same for an
honest state, which is kept.

Guessing: the operators' gate (its own process, on a loopback router), asked `login` with wrong
passwords for one name as fast as it answers for `--seconds`; counted: the attempts whose password was
checked at all (the gate's `login` events without `why: throttled`), per minute.

    .venv/bin/python benchmarks/security.py --messages 20000 --seconds 120
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rainbot.lab import Lab
from rainbot.services.bench.simconfig import sim_config
from rainbot.services.gate.passwords import hash_password
from rainbot.shared import messages as m
from rainbot.shared.errors import Refused
from rainbot.shared.identity import FORGERIES, received
from rainbot.shared.ports import free_port

from tests.conftest import Procs, wait_for


def forged_cost(n: int) -> dict[str, float]:
    logging.getLogger("rainbot.security").setLevel(logging.ERROR)  # the benchmark's own flood, not news
    honest = m.encode(m.State(service="sensor", seq=1, actuator=False, estopped=False, busy=False))
    forged = json.dumps({"service": "gantry", "seq": 1, "actuator": True, "estopped": False, "busy": False,
                         "data": {}}).encode()
    out = {}
    for what, payload, enc in (("forged", forged, m.JSON), ("honest", honest, m.MSGPACK)):
        took = []
        for _ in range(n):
            t0 = time.perf_counter()
            received("rainbot/bench/sensor/state", payload, m.State, enc)
            took.append(time.perf_counter() - t0)
        us = np.asarray(took) * 1e6
        out[what] = {"p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99))}
    out["dropped"] = FORGERIES.by_key["rainbot/bench/sensor/state"]
    return out


def guessing(seconds: float, tmp: Path) -> dict[str, float]:
    port = free_port()
    cfg = sim_config(tmp / "run", router_port=port, services=[])
    cfg.section("gate").operators = {"alice": hash_password("the right one")}
    path = tmp / "bench.toml"
    cfg.save(path)
    procs = Procs(tmp)
    try:
        procs.router(path, port)
        procs.rainbot("gate", "--config", str(path), name="gate")
        with Lab.connect(path) as lab:
            wait_for(lambda: "gate" in lab.alive(), 30, "the gate")
            events: list[dict] = []
            lab.subscribe("rainbot/bench/gate/event", lambda _k, d: events.append(d))
            t0, asked = time.monotonic(), 0
            while time.monotonic() - t0 < seconds:
                try:
                    lab.call("gate", "login", user="alice", password=f"guess{asked}", source="192.0.2.7")
                except Refused:
                    pass
                asked += 1
            time.sleep(0.5)
            checked = [e for e in events if e["kind"] == "login" and e["data"].get("why") != "throttled"]
            first_minute = sum(1 for e in checked if e["ts"] <= _iso(t0 + 60))
    finally:
        procs.stop_all()
    return {"asked": asked, "checked": len(checked), "seconds": seconds,
            "checked_per_minute": len(checked) / seconds * 60, "checked_in_first_minute": first_minute}


def _iso(monotonic_t: float) -> str:
    from datetime import UTC, datetime

    wall = time.time() - (time.monotonic() - monotonic_t)
    return datetime.fromtimestamp(wall, UTC).isoformat(timespec="microseconds").replace("+00:00", "Z")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--messages", type=int, default=20000)
    ap.add_argument("--seconds", type=float, default=120.0)
    a = ap.parse_args()
    cost = forged_cost(a.messages)
    print(f"a forged state dropped: p50 {cost['forged']['p50_us']:.1f} us, p99 {cost['forged']['p99_us']:.1f} us "
          f"({cost['dropped']} counted); an honest one kept: p50 {cost['honest']['p50_us']:.1f} us, "
          f"p99 {cost['honest']['p99_us']:.1f} us")
    with tempfile.TemporaryDirectory(prefix="rainbot-security-") as d:
        g = guessing(a.seconds, Path(d))
    print(f"password guessing for one name, {g['seconds']:g} s as fast as the gate answers: {g['asked']} asked, "
          f"{g['checked']} checked ({g['checked_in_first_minute']} in the first minute; "
          f"{g['checked_per_minute']:.1f} a minute over the run)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
