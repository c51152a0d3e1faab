"""Bench configs for a simulated bench: every device port points into one run folder."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from ...shared.config import BenchConfig
from ..sensor.config import SensorConfig
from .config import SimConfig


def example_deck() -> Path:
    return Path(str(resources.files("rainbot.deploy") / "deck.example.toml"))


def sim_config(run_dir: str | Path, *, router_port: int = 7447, speed: float = 20.0, seed: int = 0,
               cell: str = "bench", deck: str | Path | None = None, moonraker_port: int | None = None,
               services: list[str] | None = None, relay_port: int | None = None) -> BenchConfig:
    from ...up import free_port

    run = Path(run_dir).resolve()
    relay_port = relay_port or free_port()
    ep = f"tcp/127.0.0.1:{router_port}"
    gantry = {"port": str(run / "klipper")}
    if moonraker_port is not None:
        gantry = {"driver": "moonraker", "url": f"http://127.0.0.1:{moonraker_port}"}
    return BenchConfig.model_validate({
        "cell": cell,
        "deck": str(deck or example_deck()),
        "services": services if services is not None else ["gantry", "pipette", "sensor"],
        "zenoh": {"mode": "client", "connect": [ep]},
        "router": {"listen": [ep]},
        "gantry": gantry,
        # An LCUS board, over a loopback datagram link (its frames' kernel arrival times: datagram_device.py).
        "pipette": {"driver": "lcus", "port": f"udp://127.0.0.1:{relay_port}"},
        "sensor": {"gy33_port": str(run / "gy33"), "as7341_port": str(run / "as7341"),
                   "references": str(run / "sensor-refs.json")},
        "bench": {"time_scale": speed, "run_dir": str(run), "seed": seed, "moonraker_port": moonraker_port,
                  "relay_port": relay_port},
        "base_dir": str(run),
    })


def sim_ports(cfg: BenchConfig) -> list[str]:
    """The pty paths the bench creates, so a supervisor can wait for them."""
    run, sensors = cfg.path(SimConfig.of(cfg).run_dir), SensorConfig.of(cfg)
    names = ["klipper"] + [n for n, port in (("as7341", sensors.as7341_port), ("gy33", sensors.gy33_port)) if port]
    return [str(run / n) for n in names]
