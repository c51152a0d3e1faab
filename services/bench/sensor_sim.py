"""Simulated sensors on ptys, reading the world's sensor vessel through the optics model."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from ...shared.config import BenchConfig
from ..sensor.bridge_protocol import GAINS, BridgeReading, format_reading
from ..sensor.config import SensorConfig
from .clock import STREAM_MIN_PERIOD_S
from .config import SimConfig
from .gy33_sim import Gy33Sim
from .optics import Optics, SimSensor, as7341_responses, load_optics, tcs34725_responses
from .pty import PtyDevice
from .world import World

REF_T_MS = (100 + 1) * (999 + 1) * 2.78e-3  # the bridge's defaults: ATIME 100, ASTEP 999
REF_GAIN = 128.0


class As7341BridgeSim:
    def __init__(self, path: str | Path, world: World, optics: Optics,
                 min_period_s: float = STREAM_MIN_PERIOD_S) -> None:
        self.world = world
        self.min_period_s = min_period_s
        self.optics = optics
        self.sensor = SimSensor(optics, as7341_responses(), world.noise("as7341"))
        self.atime, self.astep, self.gain_index = 100, 999, 8
        self.led = True
        self.streaming = False
        self.silent = False  # injected: the bridge stops answering
        self.corrupt = 0  # injected: this many next lines go out with a wrong checksum
        self.seq = 0
        self._buf = b""
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.pty = PtyDevice(path, self._on_bytes, name="as7341")
        threading.Thread(target=self._stream, name="as7341-sim", daemon=True).start()

    def integration_ms(self) -> float:
        return (self.atime + 1) * (self.astep + 1) * 2.78e-3

    def _reply(self, text: str) -> None:
        if self.silent:
            return
        if self.corrupt > 0 and text.startswith("AS7341"):
            self.corrupt -= 1
            text = text[:-2] + ("00" if text[-2:] != "00" else "11")
        self.pty.write((text + "\r\n").encode())

    def _on_bytes(self, data: bytes) -> None:
        self._buf += data
        while b"\n" in self._buf:
            raw, self._buf = self._buf.split(b"\n", 1)
            self._command(raw.decode("ascii", "replace").strip().upper())

    def _command(self, cmd: str) -> None:
        parts = cmd.split()
        try:
            if not parts:
                return
            if parts[0] == "MEASURE":
                threading.Thread(target=self._measure_once, daemon=True).start()
                return
            if parts[0] == "STREAM":
                self.streaming = parts[1] == "1"
            elif parts[0] == "LED":
                self.led = parts[1] == "1"
            elif parts[0] == "SET" and parts[1] in ("ATIME", "ASTEP", "GAIN"):
                v = int(parts[2])
                lim = {"ATIME": 255, "ASTEP": 65534, "GAIN": len(GAINS) - 1}[parts[1]]
                if not 0 <= v <= lim:
                    raise ValueError(f"{parts[1]} must be 0..{lim}")
                setattr(self, {"ATIME": "atime", "ASTEP": "astep", "GAIN": "gain_index"}[parts[1]], v)
            else:
                raise ValueError(f"unknown command {cmd!r}")
            self._reply("OK")
        except (IndexError, ValueError) as exc:
            self._reply(f"ERR {exc}")

    def reading(self) -> BridgeReading:
        w = self.world
        trans = vessel_transmission(w, self.optics) if self.led else None
        with w.lock:
            counts = self.sensor.counts(trans, self.integration_ms(), GAINS[self.gain_index],
                                        min(65535, (self.atime + 1) * (self.astep + 1)), REF_T_MS, REF_GAIN)
        self.seq += 1
        return BridgeReading(self.seq, self.atime, self.astep, self.gain_index, tuple(int(c) for c in counts))

    def _measure_once(self) -> None:
        with self._lock:
            self.world.clock.sleep(self.integration_ms() / 1000)
            self._reply(format_reading(self.reading()))

    def _stream(self) -> None:
        while not self._stop.is_set():
            if not self.streaming:
                self._stop.wait(0.02)
                continue
            t0 = time.monotonic()
            self._measure_once()
            self._stop.wait(max(0.0, self.min_period_s - (time.monotonic() - t0)))

    def close(self) -> None:
        self._stop.set()
        self.pty.close()


def vessel_transmission(world: World, optics: Optics) -> np.ndarray | None:
    """The transmission spectrum of the sensor's vessel as its light path sees it now (mid-mixing too); None:
    no light (the LED dead)."""
    if world.led_dead:
        return None
    x, y, _ = world.position()
    vessel = world.deck.sensor_vessel((x, y))
    contents = world.seen_contents(vessel) if vessel is not None else {}
    dyes = {k: (v.dye, v.stock) for k, v in world.deck.spec.liquids.items()}
    return optics.transmission(contents, dyes)


def open_sensor_sims(config: BenchConfig, world: World) -> dict[str, Any]:
    """The sensors the bench config names: an AS7341 bridge and a GY-33, each on its own pty."""
    sim, sensors = SimConfig.of(config), SensorConfig.of(config)
    spec = load_optics(config.path(sim.dyes) if sim.dyes else None)
    if sim.led_shift_nm:  # benches differ: this one's LED peaks elsewhere
        bands = [b.model_copy(update={"center": b.center + sim.led_shift_nm}) for b in spec.led.bands]
        spec = spec.model_copy(update={"led": spec.led.model_copy(update={"bands": bands})})
    optics = Optics(spec, strength={dye: 1.0 + err for dye, err in sim.stock_error.items()})
    run = config.path(sim.run_dir)
    out: dict[str, Any] = {}
    if sensors.as7341_port:
        out["as7341"] = As7341BridgeSim(run / "as7341", world, optics)
    if sensors.gy33_port:
        out["gy33"] = Gy33Sim(run / "gy33", lambda: vessel_transmission(world, optics),
                              SimSensor(optics, tcs34725_responses(), world.noise("gy33")), world.clock)
    return out

