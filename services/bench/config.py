"""The simulated bench's [bench] section: its seed, run folder and injected imperfections (its speed: [clock])."""

from __future__ import annotations

from typing import Annotated, ClassVar, Literal

from pydantic import Field

from ...shared.config import Section
from ...shared.vocab import DyeName
from ..camera.config import Lens

# A C270-class webcam at 640x480: about 60 degrees across, a little barrel distortion.
SIM_LENS = Lens(fx=554.0, fy=554.0, cx=320.0, cy=240.0, k1=-0.08, k2=0.01)


class SimConfig(Section):
    SECTION: ClassVar[str] = "bench"

    run_dir: str = "/tmp/rainbot-sim"
    seed: int = 0
    moonraker_port: int | None = None  # also serve the simulated printer over Moonraker's HTTP API
    relay_port: int | None = Field(None, ge=1, le=65535)  # the relay board's loopback UDP port (datagram_device)
    # The relay board it plays: the published bench's SainSmart FT245R (USB transfers on that port, driven
    # through pyftdi: ft245r_sim.py) or an LCUS (CH340) board (its serial frames: relay_sim.py).
    relay_board: Literal["ft245r", "lcus"] = "ft245r"
    dyes: str | None = None  # dye optics TOML; default: the one shipped with the bench
    tip_blockage: float = Field(0.0, ge=0, lt=0.5)  # mean fraction lost per aspiration, erratic (mis-dispense)
    plunger_speed_error: float = Field(0.0, gt=-0.3, lt=0.3)  # the real actuator's speed vs nominal (fraction)
    led_shift_nm: float = Field(0.0, ge=-30, le=30)  # this bench's LED spectrum shifted (another LED batch)
    # This bench's dye stocks vs their labels (its own bottles): dye -> fraction, e.g. {red = 0.03}.
    stock_error: dict[DyeName, Annotated[float, Field(gt=-0.5, lt=0.5)]] = Field(default_factory=dict)
    # The simulated printer's printer.cfg; default: a stock Neptune 4 Max with deploy/klipper/rainbot.cfg included.
    printer_cfg: str | None = None
    # A tip's hanging drop falls when the carriage accelerates harder than this (mm/s^2; above the stock
    # Neptune 4's 3000: a guess until measured on hardware, docs/devices.md), `drop_ul` of what it holds.
    drop_accel: float = Field(5000.0, gt=0)
    drop_ul: float = Field(2.0, ge=0, le=50)
    power_on_position: tuple[float, float, float] = (0.0, 0.0, 0.0)  # where the carriage is when the bench starts
    # The labware on the simulated balance's pan ([balance] port is where the balance answers).
    balance_vessel: str = "balance"
    # A webcam over the deck ([camera] holds its lens and markers): served as MJPEG on this loopback port.
    camera_port: int | None = Field(None, ge=0, le=65535)
    camera_at: tuple[float, float, float] = (215.0, 215.0, 900.0)  # its pinhole, printer coordinates (mm)
    camera_tilt_deg: float = Field(2.0, ge=-20, le=20)  # about X: nobody mounts one perfectly level
    camera_fps: float = Field(10.0, gt=0, le=30)
    # The simulated webcam's true lens (what it renders with), a C270-class one at 640x480: [camera] lens is
    # what the camera service believes, so a wrong lens there shows, as it would on a real bench.
    camera_lens: Lens = Field(default_factory=lambda: SIM_LENS)
    # Where the simulated webcam is fixed ([camera] mount is what the camera service believes): the frame,
    # over a bed that moves in Y (the Neptune 4's), or the bed itself.
    camera_mount: Literal["frame", "bed"] = "frame"
