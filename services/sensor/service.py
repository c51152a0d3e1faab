"""`rainbot-svc sensor`: the colour sensor(s) over the mixing vessel; readings streamed and measured."""

from __future__ import annotations

import collections
import json
import os
import threading
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field

from ...shared import messages as m
from ...shared.config import BenchConfig
from ...shared.errors import CommandTimeout, DeviceError, Refused
from ...shared.service import Context, Service, command
from .as7341_bridge import As7341Bridge
from .bridge_protocol import WAVELENGTHS, BridgeReading
from .reading import normalise

N_SPECTRAL = len(WAVELENGTHS)


class Measure(m.Args):
    n: int = Field(5, ge=1, le=100)
    sensor: Literal["as7341"] = "as7341"


class SensorService(Service):
    name = "sensor"
    actuator = False

    def __init__(self, config: BenchConfig) -> None:
        super().__init__(config)
        self.cfg = config.sensor
        if not self.cfg.as7341_port:
            raise DeviceError("sensor.as7341_port is not set in the bench config")
        self.bridge = As7341Bridge(self.cfg.as7341_port)
        self.readings: collections.deque[tuple[float, BridgeReading]] = collections.deque(maxlen=500)
        self._cond = threading.Condition()
        self.refs_path = config.path(self.cfg.references)
        self.refs: dict[str, list[float]] = self._load_refs()
        self.last: dict[str, Any] | None = None

    def _load_refs(self) -> dict[str, list[float]]:
        try:
            data = json.loads(Path(self.refs_path).read_text())
        except FileNotFoundError:
            return {}
        except ValueError as exc:
            self.fault = f"{self.refs_path}: unreadable references ({exc}); take blank and dark again"
            return {}
        out = {}
        for k in ("blank", "dark"):
            v = data.get(k)
            if isinstance(v, list) and len(v) == 10 and all(isinstance(x, (int, float)) for x in v):
                out[k] = [float(x) for x in v]
        return out

    def _save_refs(self) -> None:
        tmp = Path(str(self.refs_path) + ".tmp")
        tmp.write_text(json.dumps(self.refs, indent=1))
        os.replace(tmp, self.refs_path)

    # ----------------------------------------------------------------- hooks
    def open(self) -> None:
        self.bridge.on_reading = self._on_reading
        self.bridge.open()
        self.bridge.command("LED 1")
        self.bridge.command("STREAM 1")

    def close(self) -> None:
        try:
            self.bridge.command("STREAM 0", timeout=0.5)
        except DeviceError:
            pass
        self.bridge.close()

    def state_data(self) -> dict[str, Any]:
        return {
            "sensors": ["as7341"],
            "readings": len(self.readings),
            "bad_frames": self.bridge.bad_frames,
            "last_error": self.bridge.last_error,
            "has_blank": "blank" in self.refs,
            "has_dark": "dark" in self.refs,
            "normalisation": self.cfg.normalisation,
            "last": self.last,
        }

    def _on_reading(self, r: BridgeReading) -> None:
        with self._cond:
            self.readings.append((time.monotonic(), r))
            self._cond.notify_all()
        if self.session is not None:
            msg = {"v": m.SCHEMA_VERSION, "ts": m.utcnow(), "sensor": "as7341", "seq": r.seq,
                   "counts": list(r.counts), "saturated": max(r.counts[:N_SPECTRAL]) >= r.full_scale}
            self.session.put(self.keys.sensor_reading(), m.msgpack.packb(msg), encoding=m.MSGPACK)

    # ----------------------------------------------------------------- measuring
    def collect(self, n: int) -> list[BridgeReading]:
        """The next n readings that start after this call (fresh light, not a cached one)."""
        t0 = time.monotonic()
        per = 0.3 / self.config.time_scale
        deadline = t0 + self.cfg.timeout_s + n * per * 2
        with self._cond:
            while True:
                fresh = [r for (t, r) in self.readings if t > t0 + per]
                if len(fresh) >= n:
                    return fresh[:n]
                left = deadline - time.monotonic()
                if left <= 0:
                    raise CommandTimeout(f"sensor gave {len(fresh)} of {n} readings within "
                                         f"{deadline - t0:.1f} s (bad frames: {self.bridge.bad_frames})")
                self._cond.wait(min(left, 0.2))
                self.check_abort()

    def _stats(self, rs: list[BridgeReading]) -> dict[str, Any]:
        counts = np.array([r.counts for r in rs], dtype=float)
        fs = rs[0].full_scale
        if (counts[:, :N_SPECTRAL] >= fs).any():
            chans = sorted({int(i) + 1 for i in np.nonzero((counts[:, :N_SPECTRAL] >= fs).any(axis=0))[0]})
            raise Refused(f"saturated reading (F{', F'.join(map(str, chans))} at full scale {fs}): "
                          "lower the gain or the integration time", code="saturated")
        mean = counts.mean(axis=0)
        sd = counts.std(axis=0, ddof=1) if len(rs) > 1 else np.zeros_like(mean)
        return {"counts": mean.tolist(), "counts_sd": sd.tolist(), "n": len(rs), "full_scale": fs,
                "integration_ms": rs[0].integration_ms, "gain": rs[0].gain}

    @command("measure", Measure)
    def measure(self, args: Measure, ctx: Context) -> dict[str, Any]:
        """N readings averaged, with per-channel SD and the normalised spectrum."""
        rs = self.collect(args.n)
        out = self._stats(rs)
        counts = np.array([r.counts for r in rs], dtype=float)
        dark = np.array(self.refs["dark"]) if "dark" in self.refs else None
        blank = np.array(self.refs["blank"]) if "blank" in self.refs else None
        method = self.cfg.normalisation
        per = np.array([normalise(c[:N_SPECTRAL], method, None if dark is None else dark[:N_SPECTRAL],
                                  None if blank is None else blank[:N_SPECTRAL], clear=c[8]) for c in counts])
        out.update({
            "wavelengths": WAVELENGTHS,
            "normalised": per.mean(axis=0).tolist(),
            "normalised_sd": (per.std(axis=0, ddof=1) if len(rs) > 1 else np.zeros(N_SPECTRAL)).tolist(),
            "normalisation": method,
        })
        self.last = {"normalised": out["normalised"], "ts": m.utcnow()}
        ctx.emit("measurement", **out)
        return out

    @command("blank", Measure)
    def blank(self, args: Measure, ctx: Context) -> dict[str, Any]:
        """Take the blank (clear water) reference; stored beside the bench config."""
        out = self._stats(self.collect(args.n))
        self.refs["blank"] = out["counts"]
        self._save_refs()
        ctx.emit("blank", **out)
        return out

    @command("dark", Measure)
    def dark(self, args: Measure, ctx: Context) -> dict[str, Any]:
        """Take the dark reference with the LED off; stored beside the bench config."""
        self.bridge.command("LED 0")
        try:
            out = self._stats(self.collect(args.n))
        finally:
            self.bridge.command("LED 1")
        self.refs["dark"] = out["counts"]
        self._save_refs()
        ctx.emit("dark", **out)
        return out
