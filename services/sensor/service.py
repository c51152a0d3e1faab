"""`rainbot-svc sensor`: the colour sensor(s) over the mixing vessel; readings streamed and measured."""

from __future__ import annotations

import collections
import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field

from ...shared import messages as m
from ...shared.clock import Clock
from ...shared.config import BenchConfig
from ...shared.errors import BadInput, CommandTimeout, DeviceError, Refused
from ...shared.jsonlog import write_json_atomic
from ...shared.service import Context, Service, command
from ...shared.vocab import DyeName, SensorName
from . import ryb
from .config import SensorConfig
from .driver import SensorDriver
from .reading import Reading, normalise

FRESH_S = 0.3  # device seconds after a request before a reading counts as fresh light (not one begun before)


class Measure(m.Args):
    n: int = Field(5, ge=1, le=100)
    sensor: SensorName | None = None  # default: the config's `default`, else the first present


class ReferenceDye(m.Args):
    dye: DyeName
    fraction: float = Field(gt=0, le=1, description="the stock's volume fraction in the vessel now")
    n: int = Field(10, ge=1, le=100)
    sensor: SensorName | None = None


def make_drivers(cfg: SensorConfig) -> dict[str, SensorDriver]:
    out: dict[str, SensorDriver] = {}
    if cfg.as7341_port:
        from .as7341_bridge import As7341Bridge

        out["as7341"] = As7341Bridge(cfg.as7341_port)
    elif cfg.as7341_i2c_bus is not None:
        from .as7341_i2c import As7341I2c

        out["as7341"] = As7341I2c(_smbus(cfg.as7341_i2c_bus))
    if cfg.gy33_port:
        from .gy33 import Gy33

        out["gy33"] = Gy33(cfg.gy33_port, integration_ms=cfg.gy33_integration_ms)
    if cfg.tcs34725_i2c_bus is not None:
        from .tcs34725 import Tcs34725

        out["tcs34725"] = Tcs34725(_smbus(cfg.tcs34725_i2c_bus))
    return out


def _smbus(bus: int) -> Any:
    try:
        from smbus2 import SMBus  # optional extra: rainbot[i2c]
    except ImportError as exc:
        raise DeviceError("I2C sensors need smbus2: pip install 'rainbot[i2c]'") from exc
    try:
        return SMBus(bus)
    except OSError as exc:
        raise DeviceError(f"/dev/i2c-{bus}: {exc.strerror} (is I2C enabled?)") from exc


class SensorService(Service):
    name = "sensor"
    actuator = False

    def __init__(self, config: BenchConfig, drivers: dict[str, SensorDriver] | None = None,
                 clock: Clock | None = None) -> None:
        super().__init__(config, clock)
        self.cfg = SensorConfig.of(config)
        self.drivers = drivers if drivers is not None else make_drivers(self.cfg)
        if not self.drivers:
            raise DeviceError("no sensor configured: set sensor.as7341_port, as7341_i2c_bus, gy33_port or "
                              "tcs34725_i2c_bus in the bench config")
        self.readings: dict[str, collections.deque[tuple[float, Reading]]] = {
            n: collections.deque(maxlen=500) for n in self.drivers}
        self._cond = threading.Condition()
        self.refs_path = config.path(self.cfg.references)
        self.refs: dict[str, dict[str, Any]] = self._load_refs()
        self.last: dict[str, Any] | None = None

    # ----------------------------------------------------------------- references (blank, dark, dyes)
    def _load_refs(self) -> dict[str, dict[str, Any]]:
        try:
            data = json.loads(Path(self.refs_path).read_text())
        except FileNotFoundError:
            return {}
        except ValueError as exc:
            self.fault = f"{self.refs_path}: unreadable references ({exc}); take blank and dark again"
            return {}
        out: dict[str, dict[str, Any]] = {}
        for name, refs in (data.items() if isinstance(data, dict) else []):
            if name not in self.drivers or not isinstance(refs, dict):
                continue
            kept: dict[str, Any] = {}
            for k in ("blank", "dark"):
                v = refs.get(k)
                if isinstance(v, list) and all(isinstance(x, (int, float)) for x in v):
                    kept[k] = [float(x) for x in v]
            dyes = refs.get("dyes")
            if isinstance(dyes, dict):
                kept["dyes"] = {d: [float(x) for x in v] for d, v in dyes.items()
                                if d in ryb.DYES and isinstance(v, list) and all(isinstance(x, (int, float))
                                                                                 for x in v)}
            out[name] = kept
        return out

    def _save_refs(self) -> None:
        write_json_atomic(self.refs_path, self.refs, indent=1)

    # ----------------------------------------------------------------- hooks
    def open(self) -> None:
        for name, d in self.drivers.items():
            d.on_reading = lambda r, n=name: self._on_reading(n, r)
            d.open()
            d.light(True)
            d.stream(True)

    def close(self) -> None:
        for d in self.drivers.values():
            try:
                d.stream(False)
            except DeviceError:
                pass
            d.close()

    def state_data(self) -> dict[str, Any]:
        return {
            "sensors": sorted(self.drivers),
            "default": self._pick(None),
            "readings": {n: len(q) for n, q in self.readings.items()},
            "bad_frames": {n: d.bad_frames for n, d in self.drivers.items()},
            "last_error": {n: d.last_error for n, d in self.drivers.items()},
            "identity": {n: d.identity for n, d in self.drivers.items()},
            "references": {n: sorted(r) for n, r in self.refs.items()},
            "normalisation": self.cfg.normalisation,
            "last": self.last,
        }

    def _on_reading(self, name: str, r: Reading) -> None:
        with self._cond:
            self.readings[name].append((time.monotonic(), r))
            self._cond.notify_all()
        if self.session is not None:
            msg = m.SensorReading(sensor=name, seq=r.seq, channels=list(r.channels), counts=list(r.counts),
                                  saturated=r.saturated)
            self.session.put(self.keys.sensor_reading(), m.encode(msg), encoding=m.MSGPACK)

    # ----------------------------------------------------------------- measuring
    def _pick(self, sensor: str | None) -> str:
        if sensor is None:
            return self.cfg.default if self.cfg.default in self.drivers else next(iter(self.drivers))
        if sensor not in self.drivers:
            raise BadInput(f"args.sensor: {sensor!r} is not configured (present: {', '.join(sorted(self.drivers))})",
                           field="args.sensor")
        return sensor

    def collect(self, name: str, n: int) -> list[Reading]:
        """The next n readings of one sensor that start after this call (fresh light, not a cached one)."""
        t0 = time.monotonic()
        per = self.clock.wall(FRESH_S)
        d = self.drivers[name]
        # twice the readings' own time (the device's, as its driver says), and the link's slack
        deadline = t0 + self.cfg.timeout_s + self.clock.wall(FRESH_S + n * d.reading_s) * 2
        with self._cond:
            while True:
                fresh = [r for (t, r) in self.readings[name] if t > t0 + per]
                if len(fresh) >= n:
                    return fresh[:n]
                left = deadline - time.monotonic()
                if left <= 0:
                    raise CommandTimeout(f"{name} gave {len(fresh)} of {n} readings within {deadline - t0:.1f} s "
                                         f"(bad frames: {d.bad_frames}; last error: {d.last_error})")
                self._cond.wait(min(left, 0.2))
                self.check_abort()

    @staticmethod
    def _stats(name: str, rs: list[Reading]) -> dict[str, Any]:
        sat = sorted({ch for r in rs for ch in r.saturated})
        if sat:
            raise Refused(f"{name}: saturated reading ({', '.join(sat)} at full scale {rs[0].full_scale}): "
                          "lower the gain or the integration time", code="saturated")
        counts = np.array([r.counts for r in rs], dtype=float)
        mean = counts.mean(axis=0)
        sd = counts.std(axis=0, ddof=1) if len(rs) > 1 else np.zeros_like(mean)
        return {"sensor": name, "channels": list(rs[0].channels), "wavelengths": list(rs[0].wavelengths),
                "counts": mean.tolist(), "counts_sd": sd.tolist(),
                "n": len(rs), "full_scale": rs[0].full_scale, "integration_ms": rs[0].integration_ms,
                "gain": rs[0].gain}

    def _normalised(self, name: str, rs: list[Reading]) -> np.ndarray:
        refs = self.refs.get(name, {})
        k = len(rs[0].wavelengths)
        dark = np.array(refs["dark"][:k]) if "dark" in refs else None
        blank = np.array(refs["blank"][:k]) if "blank" in refs else None
        return np.array([normalise(np.array(r.spectral, dtype=float), self.cfg.normalisation, dark, blank,
                                   clear=r.clear) for r in rs])

    @command("measure", Measure)
    def measure(self, args: Measure, ctx: Context) -> dict[str, Any]:
        """N readings averaged, with per-channel SD, the normalised spectrum and (with dye references) RYB %."""
        name = self._pick(args.sensor)
        rs = self.collect(name, args.n)
        out = self._stats(name, rs)
        per = self._normalised(name, rs)
        spectrum = per.mean(axis=0)
        out.update({
            "normalised": spectrum.tolist(),
            "normalised_sd": (per.std(axis=0, ddof=1) if len(rs) > 1 else np.zeros(per.shape[1])).tolist(),
            "normalisation": self.cfg.normalisation,
        })
        dyes = self.refs.get(name, {}).get("dyes", {})
        if self.cfg.normalisation == "blank" and set(ryb.DYES) <= set(dyes):
            out["ryb"] = ryb.measured(out["normalised"], dyes)
        self.last = {"sensor": name, "normalised": out["normalised"], "ryb": out.get("ryb"), "ts": m.utcnow()}
        ctx.emit("measurement", **out)
        return out

    @command("blank", Measure)
    def blank(self, args: Measure, ctx: Context) -> dict[str, Any]:
        """Take the blank (clear water) reference; stored beside the bench config."""
        name = self._pick(args.sensor)
        out = self._stats(name, self.collect(name, args.n))
        self.refs.setdefault(name, {})["blank"] = out["counts"]
        self._save_refs()
        ctx.emit("blank", **out)
        return out

    @command("dark", Measure)
    def dark(self, args: Measure, ctx: Context) -> dict[str, Any]:
        """Take the dark reference with the light off; stored beside the bench config."""
        name = self._pick(args.sensor)
        d = self.drivers[name]
        d.light(False)
        try:
            out = self._stats(name, self.collect(name, args.n))
        finally:
            d.light(True)
        self.refs.setdefault(name, {})["dark"] = out["counts"]
        self._save_refs()
        ctx.emit("dark", **out)
        return out

    @command("reference_dye", ReferenceDye)
    def reference_dye(self, args: ReferenceDye, ctx: Context) -> dict[str, Any]:
        """Store a dye's absorbance per unit fraction from the vessel's known dilution of its stock (for RYB)."""
        name = self._pick(args.sensor)
        if self.cfg.normalisation != "blank" or "blank" not in self.refs.get(name, {}):
            raise Refused("dye references need the blank normalisation and a blank: run 'blank' first",
                          code="no_blank")
        rs = self.collect(name, args.n)
        self._stats(name, rs)  # refuses a saturated reading
        entry = ryb.basis_entry(self._normalised(name, rs).mean(axis=0).tolist(), args.fraction)
        self.refs[name].setdefault("dyes", {})[args.dye] = entry
        self._save_refs()
        ctx.emit("reference_dye", dye=args.dye, fraction=args.fraction, absorbance_per_fraction=entry)
        return {"sensor": name, "dye": args.dye, "absorbance_per_fraction": entry}
