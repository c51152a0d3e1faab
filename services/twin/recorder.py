"""`rainbot-svc recorder`: every message on the bench's bus into a Rerun recording (.rrd) and a JSON-lines log.

The recording is the bench's twin after the fact: the deck as boxes, the tip's path, the G-code
traffic, every service's state and events, the sensor's channels and the campaign's values over
time. Open it with `rerun out/demo/bench.rrd`. The JSONL log keeps the raw messages (replayable).
"""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from ...shared import messages as m
from ...shared.config import BenchConfig
from ...shared.errors import RainbotError
from ...shared.service import Service

READING_PERIOD_S = 0.2


class Recorder(Service):
    name = "recorder"
    actuator = False

    def __init__(self, config: BenchConfig, rrd: str | Path, log: str | Path | None = None) -> None:
        super().__init__(config)
        self.rrd = Path(rrd)
        self.jsonl = Path(log) if log else self.rrd.with_suffix(".jsonl")
        self.count = 0
        self._lock = threading.Lock()
        self._fh: Any = None
        self._t0 = time.time()
        self._last_reading: dict[str, float] = {}

    def open(self) -> None:
        os.environ.setdefault("RERUN_ANALYTICS", "0")
        import rerun as rr  # the [twin] extra

        self.rr = rr
        self.rrd.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream("rainbot", recording_id=f"{self.config.cell}-{int(self._t0)}")
        self.rec.save(str(self.rrd))
        self._fh = self.jsonl.open("a")
        self._log_deck()

    def start(self) -> None:
        super().start()
        assert self.session is not None
        self._declared.append(self.session.declare_subscriber(self.keys.everything, self._on_sample))

    def close(self) -> None:
        with self._lock:
            if self._fh is not None:
                self._fh.close()
                self._fh = None
            self.rec.flush()
            self.rec.disconnect()

    def state_data(self) -> dict[str, Any]:
        return {"rrd": str(self.rrd), "log": str(self.jsonl), "messages": self.count}

    # ----------------------------------------------------------------- the deck, once
    def _log_deck(self) -> None:
        from ...shared.deck import load_deck

        rr = self.rr
        deck = load_deck(self.config.path(self.config.deck), self.config.gantry.limits)
        centers, sizes, labels, colors = [], [], [], []
        for name, lw in deck.labware.items():
            x0, y0, x1, y1 = lw.footprint()
            centers.append([(x0 + x1) / 2, (y0 + y1) / 2, lw.z_bottom + lw.depth / 2])
            sizes.append([x1 - x0, y1 - y0, lw.depth])
            labels.append(name)
            colors.append(_rgb(deck.spec.liquids[lw.liquid].color) if lw.liquid in deck.spec.liquids
                          else [160, 160, 160])
        self.rec.log("bench/deck", rr.Boxes3D(centers=centers, sizes=sizes, labels=labels, colors=colors), static=True)

    # ----------------------------------------------------------------- every sample
    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            data = m.raw_decode(sample.payload.to_bytes(), str(sample.encoding))
        except RainbotError:
            return
        now = time.time()
        if key.endswith("/sensor/reading"):  # sensors stream fast (x40 simulated time): keep 5 per second each
            name = str(data.get("sensor"))
            if now - self._last_reading.get(name, 0.0) < READING_PERIOD_S:
                return
            self._last_reading[name] = now
        with self._lock:
            if self._fh is None:
                return
            self.count += 1
            self._fh.write(json.dumps({"t": now, "key": key, "data": data}, default=str) + "\n")
            self._fh.flush()
            try:
                self._log(key.split("/")[2:], data, now)
            except (KeyError, TypeError, ValueError, IndexError):
                pass  # a message of an unexpected shape stays in the JSONL log

    def _log(self, parts: list[str], d: dict[str, Any], now: float) -> None:
        rr = self.rr
        self.rec.set_time("time", timestamp=now)
        service, kind = parts[0], "/".join(parts[1:])
        if service == "gantry" and kind == "state":
            x, y, z = d["data"]["position"]
            self.rec.log("bench/tip", rr.Points3D([[x, y, z]], radii=3.0, colors=[[255, 80, 40]]))
            for axis, v in zip("xyz", (x, y, z), strict=True):
                self.rec.log(f"gantry/position/{axis}", rr.Scalars(v))
        elif service == "gantry" and kind == "gcode":
            self.rec.log("gantry/gcode", rr.TextLog(f"{d['dir']} {d['line']}"))
        elif service == "sensor" and kind == "reading":
            for ch, c in zip(d["channels"], d["counts"], strict=True):
                self.rec.log(f"sensor/{d['sensor']}/{ch}", rr.Scalars(float(c)))
        elif service == "ceid" and kind == "observation":
            self.rec.log("ceid/value", rr.Scalars(d["value"]))
            self.rec.log("ceid/best", rr.Scalars(d["best"]))
            self.rec.log("ceid/log", rr.TextLog(f"trial {d['trial']}: {'/'.join(map(str, d['candidate']))} "
                                          f"-> {d['value']:.4f} (best {d['best']:.4f})"))
        elif service == "ceid" and kind == "proposal":
            self.rec.log("ceid/log", rr.TextLog(f"proposal ({d.get('status', '')}) from trial {d['trial']}: "
                                          + "  ".join("/".join(map(str, c)) for c in d["batch"])))
        elif kind == "event":
            text = f"{d['kind']} {json.dumps(d.get('data', {}), default=str)[:200]}"
            self.rec.log(f"events/{service}", rr.TextLog(text))
        elif kind == "state" and service == "run":
            self.rec.log("run/state", rr.TextLog(f"{d['data']['state']} step {d['data']['step']}/{d['data']['steps']}: "
                                           f"{d['data']['message']}"))
        elif kind == "state" and service == "pipette":
            relays = d["data"]["relays"]
            for ch, on in relays.items():
                self.rec.log(f"pipette/relay/{ch}", rr.Scalars(1.0 if on else 0.0))


def _rgb(color: str) -> list[int]:
    c = color.lstrip("#")
    return [int(c[i:i + 2], 16) for i in (0, 2, 4)] if len(c) == 6 else [160, 160, 160]
