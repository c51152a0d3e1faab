"""Bench configs for a simulated bench: every device port points into one run folder."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from ...shared.config import BenchConfig
from ..balance.config import BalanceConfig
from ..sensor.config import SensorConfig
from .config import SIM_LENS, SimConfig

# Simulated seconds per wall second, for one bench and for each cell of a fleet. What a job measures does
# not depend on it: a relay pulse's timer holds the shared time while it is late (shared/clock.py), and the
# demo gives the same trials with both cores busy as idle, one bench or two (tests/test_demo*.py).
SIM_SPEED = 80.0


def example_deck() -> Path:
    return Path(str(resources.files("rainbot.deploy") / "deck.example.toml"))


def sim_config(run_dir: str | Path, *, router_port: int = 7447, speed: float | None = None, seed: int = 0,
               cell: str = "bench", deck: str | Path | None = None, moonraker_port: int | None = None,
               services: list[str] | None = None, relay_port: int | None = None,
               camera: bool = False, relay_board: str = "ft245r") -> BenchConfig:
    """`speed`: simulated seconds per wall second (None: SIM_SPEED). `camera`: the bench also serves a simulated
    webcam over the deck (and `[camera]` points at it; add "camera" to `services` to run the camera service)."""
    from ...shared.ports import free_port

    run = Path(run_dir).resolve()
    relay_port = relay_port or free_port()
    camera_port = free_port() if camera else None
    ep = f"tcp/127.0.0.1:{router_port}"
    gantry = {"port": str(run / "klipper")}
    if moonraker_port is not None:
        gantry = {"driver": "moonraker", "url": f"http://127.0.0.1:{moonraker_port}"}
    return BenchConfig.model_validate({
        "cell": cell,
        "deck": str(deck or example_deck()),
        "services": services if services is not None else ["gantry", "pipette", "sensor", "run"],
        "zenoh": {"mode": "client", "connect": [ep]},
        "router": {"listen": [ep]},
        "gantry": gantry,
        # The relay board over a loopback datagram link (each write's kernel arrival time: datagram_device.py):
        # the FT245R's USB transfers through pyusb's lowest layer, or an LCUS board's serial frames.
        "pipette": ({"driver": "ft245r", "usb_bus": f"udp://127.0.0.1:{relay_port}"} if relay_board == "ft245r" else
                    {"driver": "lcus", "port": f"udp://127.0.0.1:{relay_port}"}),
        "sensor": {"gy33_port": str(run / "gy33"), "as7341_port": str(run / "as7341"),
                   "references": str(run / "sensor-refs.json")},
        "balance": {"port": str(run / "balance")},  # under the deck's "balance" vessel (add "balance" to services)
        # Simulated seconds per wall second, one time for every process of this bench (shared/clock.py).
        "clock": {"scale": SIM_SPEED if speed is None else speed, "shared": str(run / "clock")},
        "bench": {"run_dir": str(run), "seed": seed, "moonraker_port": moonraker_port,
                  "relay_port": relay_port, "relay_board": relay_board, "camera_port": camera_port},
        "base_dir": str(run),
        **({"camera": sim_camera(camera_port)} if camera_port else {}),
    })


# The simulated webcam 900 mm above the deck ([camera] lens: its true one, as if calibrated), and the
# calibration markers: six on the deck, three on a 300 mm stand (two heights pin down the camera's centre).
SIM_MARKERS = [(30, 30, 0), (400, 30, 0), (30, 400, 0), (400, 400, 0), (215, 30, 0), (215, 400, 0),
               (120, 215, 300), (310, 215, 300), (215, 215, 300)]


def sim_camera(port: int) -> dict:
    """The [camera] section for the bench's simulated webcam (served on `port`)."""
    return {"source": f"http://127.0.0.1:{port}/stream.mjpg", "lens": SIM_LENS.model_dump(), "mount": "frame",
            "marker_mm": 50.0,
            "carriage_marker_mm": 40.0,
            "deck_markers": [{"id": i, "x": x, "y": y, "z": z} for i, (x, y, z) in enumerate(SIM_MARKERS)]}


def sim_balance_port(cfg: BenchConfig) -> str | None:
    """Where the simulated bench serves its balance: [balance] port when it is a path (not a serial server's URL)."""
    port = BalanceConfig.of(cfg).port
    return port if port and "://" not in port else None


def sim_ports(cfg: BenchConfig) -> list[str]:
    """The pty paths the bench creates, so a supervisor can wait for them."""
    run, sensors, balance = cfg.path(SimConfig.of(cfg).run_dir), SensorConfig.of(cfg), sim_balance_port(cfg)
    ports = [str(run / "klipper")] + [str(run / n) for n, port in (("as7341", sensors.as7341_port),
                                                                   ("gy33", sensors.gy33_port)) if port]
    return ports + ([balance] if balance else [])


def fleet_configs(run_dir: Path, cells: int, router_port: int, camera: bool = False,
                  speed: float | None = None, deck: Path | None = None) -> list[BenchConfig]:
    """N simulated benches on one router: cells bench1..benchN, each its own folder, seed, plunger speed
    error (+-2 % steps), LED shift (+-3 nm steps) and dye bottles (red and blue +-3 % steps, opposite ways):
    cells that are not identical, as real ones are not."""
    if cells == 1:
        return [sim_config(run_dir, router_port=router_port, camera=camera, speed=speed, deck=deck)]
    out = []
    for k in range(1, cells + 1):
        cfg = sim_config(run_dir / f"bench{k}", router_port=router_port, seed=k, cell=f"bench{k}", camera=camera,
                         speed=speed, deck=deck)
        sim = cfg.section("bench")
        i = k - 1  # bench1 as designed, then +1 step, -1 step, +2 steps, ...
        step = (1 if i % 2 else -1) * ((i + 1) // 2)
        sim.plunger_speed_error = round(0.02 * step, 4)
        sim.led_shift_nm = 3.0 * step
        sim.stock_error = {"red": round(0.03 * step, 4), "blue": round(-0.03 * step, 4)} if step else {}
        out.append(cfg)
    return out
