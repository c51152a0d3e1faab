"""The bench config: one TOML file (cell, Zenoh, per-service device settings), validated at load."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import tomli_w
from pydantic import Field, ValidationError, field_validator, model_validator

from .errors import from_validation
from .keys import check_name
from .model import Model, read_toml, validate
from .registry import section_model
from .vocab import SensorName


class ZenohConfig(Model):
    # Client of a router by default: a peer with no reachable listener cannot be routed to (seen on 1.10).
    mode: Literal["peer", "client", "router"] = "client"
    listen: list[str] = Field(default_factory=list)
    connect: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    multicast_scouting: bool = False
    reconnect_max_ms: int = Field(500, ge=50, le=60000)  # the longest wait between attempts to reach the router
    user: str | None = None
    password: str | None = None
    # Passed through to transport/link/tls/<key> (e.g. root_ca_certificate, connect_certificate).
    tls: dict[str, str | bool] = Field(default_factory=dict)
    # Any other Zenoh setting, as config path -> value (e.g. {"transport/unicast/max_links" = 2}).
    extra: dict[str, Any] = Field(default_factory=dict)


class RouterConfig(Model):
    listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    users_file: str | None = None  # lines user:password; enables transport/auth/usrpwd


class Axis(Model):
    min: float
    max: float

    @model_validator(mode="after")
    def _ordered(self) -> Axis:
        if self.min >= self.max:
            raise ValueError("min must be below max")
        return self


class Limits(Model):
    """The printer's soft limits; defaults are the Neptune 4 Max."""

    x: Axis = Axis(min=0, max=430)
    y: Axis = Axis(min=0, max=430)
    z: Axis = Axis(min=-5, max=505)
    max_velocity: float = Field(250.0, gt=0)
    max_z_velocity: float = Field(20.0, gt=0)
    max_accel: float = Field(3000.0, gt=0)
    max_z_accel: float = Field(200.0, gt=0)


class GantryConfig(Model):
    driver: Literal["klipper", "moonraker"] = "klipper"
    port: str = "/tmp/printer"
    baudrate: int = 250000
    url: str = "http://127.0.0.1:7125"
    api_key: str | None = None
    limits: Limits = Limits()
    travel_speed: float = Field(150.0, gt=0)  # mm/s for X/Y travel
    z_speed: float = Field(15.0, gt=0)  # mm/s for Z
    min_speed: float = Field(0.1, gt=0)  # mm/s: slower moves are refused (a typo, not a plan)
    # Bounded look-ahead: never more than this many seconds of motion queued in the printer, so a
    # gantry service that dies leaves the carriage stopping within it (long moves go out in pieces).
    lookahead_s: float = Field(1.0, gt=0.05, le=10)
    max_move_s: float = Field(600.0, gt=0)  # a move planned to take longer is refused
    home_timeout_s: float = Field(180.0, gt=0)  # G28 of all three axes at their homing speeds
    restart_timeout_s: float = Field(60.0, gt=0)  # FIRMWARE_RESTART until Ready
    timeout_margin_s: float = Field(5.0, gt=0)  # wall seconds added to every planned wait


class CalibrationPoint(Model):
    nominal_ul: float = Field(gt=0)
    factor: float = Field(gt=0.5, lt=1.5)  # actuation time multiplier at this volume


class PipetteConfig(Model):
    # The published bench's SainSmart 8-channel board is an FTDI FT245R; LCUS (CH340) boards also work.
    driver: Literal["lcus", "ft245r"] = "ft245r"
    port: str = "/dev/ttyUSB0"
    ftdi_url: str = "ftdi:///1"
    # Each actuator is on two relays (extend, retract), wired for polarity reversal.
    channels: dict[str, int] = Field(
        default_factory=lambda: {
            "plunger": 1, "plunger_up": 2, "eject": 3, "eject_up": 4, "stirrer": 5, "drain": 6, "rinse": 7
        }
    )
    bit_map: dict[int, int] = Field(default_factory=dict)  # FT245R: channel -> bit (default n-1)
    board_channels: int = Field(8, ge=1, le=8)
    frame_gap_s: float | None = Field(None, ge=0, le=1)  # LCUS: time between frames (default: the board's 10 ms)
    status_query: bool = True  # LCUS: the board answers the 0xFF status query (checked at open, read after all-off)
    min_ul: float = Field(100.0, gt=0)
    max_ul: float = Field(1000.0, gt=0)
    stroke_mm: float = Field(30.0, gt=0)
    speed_mm_s: float = Field(15.0, gt=0)
    eject_stroke_mm: float = Field(50.0, gt=0)
    calibration: list[CalibrationPoint] = Field(default_factory=list)
    # A press the pipette measured off by more than this (a descheduled process, a late relay frame) is
    # released and pressed again before the tip enters the liquid; press_attempts in all, then an error.
    press_tolerance_pct: float = Field(5.0, gt=0, le=50)
    press_attempts: int = Field(3, ge=1, le=10)
    pump_ul_s: float = Field(4000.0, gt=0)  # drain and rinse pumps on the mixing vessel (spare channels)

    @field_validator("channels")
    @classmethod
    def _channels(cls, v: dict[str, int]) -> dict[str, int]:
        for role in ("plunger", "plunger_up", "eject", "eject_up"):
            if role not in v:
                raise ValueError(f"must map '{role}' to a relay channel")
        for role, ch in v.items():
            if not 1 <= ch <= 16:
                raise ValueError(f"channel of {role!r} must be 1..16, got {ch}")
        if len(set(v.values())) != len(v):
            raise ValueError("two roles share one relay channel")
        return v

    @model_validator(mode="after")
    def _range(self) -> PipetteConfig:
        if self.min_ul >= self.max_ul:
            raise ValueError("min_ul must be below max_ul")
        for ch, bit in self.bit_map.items():
            if not 1 <= ch <= self.board_channels or not 0 <= bit <= 7:
                raise ValueError(f"bit_map: channel {ch} -> bit {bit}: channels are 1..{self.board_channels}, "
                                 "bits 0..7")
        if len(set(self.ft245r_bits().values())) != self.board_channels:
            raise ValueError("bit_map: two channels drive one bit")
        return self

    def ft245r_bits(self) -> dict[int, int]:
        """Channel -> FT245R data bit: channel n on bit n-1 unless the bit map says otherwise."""
        return {ch: self.bit_map.get(ch, ch - 1) for ch in range(1, self.board_channels + 1)}

    @property
    def full_stroke_s(self) -> float:
        return self.stroke_mm / self.speed_mm_s


class SensorConfig(Model):
    """Each sensor is present when its port or I2C bus is set; `measure` picks one by name."""

    as7341_port: str | None = None  # the AS7341 serial bridge
    as7341_i2c_bus: int | None = Field(None, ge=0)  # or the chip directly on /dev/i2c-N
    gy33_port: str | None = None  # GY-33 module over UART
    gy33_integration_ms: float = 100.0
    tcs34725_i2c_bus: int | None = Field(None, ge=0)  # a bare TCS34725 on /dev/i2c-N
    default: SensorName = "as7341"
    normalisation: Literal["blank", "max", "sum", "l2", "clear"] = "blank"
    references: str = "sensor-refs.json"  # blank and dark references, beside the bench config
    readings: int = Field(5, ge=1, le=100)
    timeout_s: float = Field(5.0, gt=0)

    @model_validator(mode="after")
    def _one_as7341(self) -> SensorConfig:
        if self.as7341_port and self.as7341_i2c_bus is not None:
            raise ValueError("as7341_port and as7341_i2c_bus: give one (the bridge or the chip on I2C)")
        return self

    def present(self) -> list[str]:
        return [n for n, on in (("as7341", self.as7341_port or self.as7341_i2c_bus is not None),
                                ("gy33", self.gy33_port), ("tcs34725", self.tcs34725_i2c_bus is not None)) if on]


class SimConfig(Model):
    run_dir: str = "/tmp/rainbot-sim"
    seed: int = 0
    moonraker_port: int | None = None  # also serve the simulated printer over Moonraker's HTTP API
    relay_port: int | None = Field(None, ge=1, le=65535)  # the relay board's loopback UDP port (datagram_device)
    dyes: str | None = None  # dye optics TOML; default: the one shipped with the bench
    tip_blockage: float = Field(0.0, ge=0, lt=0.5)  # mean fraction lost per aspiration, erratic (mis-dispense)
    plunger_speed_error: float = Field(0.0, gt=-0.3, lt=0.3)  # the real actuator's speed vs nominal (fraction)
    # The simulated printer's printer.cfg; default: a stock Neptune 4 Max with deploy/klipper/rainbot.cfg included.
    printer_cfg: str | None = None
    power_on_position: tuple[float, float, float] = (0.0, 0.0, 0.0)  # where the carriage is when the bench starts


def _device_section(name: str, section: Any) -> dict[str, Any]:
    model = section_model(name)
    if model is None:
        raise ValueError(f"unknown key {name!r}: not a bench setting, and no service package declares a "
                         f"[{name}] section")
    try:
        return model.model_validate(section).model_dump(mode="json")
    except ValidationError as exc:
        err = from_validation(exc)
        raise ValueError(f"[{name}] {err.message}") from None


class BenchConfig(Model):
    cell: str = "bench"
    time_scale: float = Field(1.0, gt=0, le=1000)  # simulated seconds per wall second (1 on real hardware)
    deck: str = "deck.toml"
    deck_state: str = "deck-state.json"  # used tips and contents, shared by every process (beside this file)
    state_dir: str = "state"  # the actuators' e-stop latches (survive crashes), beside this file
    services: list[str] = Field(default_factory=lambda: ["gantry", "pipette", "sensor"])
    zenoh: ZenohConfig = ZenohConfig()
    router: RouterConfig = RouterConfig()
    gantry: GantryConfig = GantryConfig()
    pipette: PipetteConfig = PipetteConfig()
    sensor: SensorConfig = SensorConfig()
    sim: SimConfig = SimConfig()
    # The sections of device packages that declare their own settings model (ServiceInfo.config), as
    # [<name>] tables of the file: validated by that model at load, read with section(name).
    devices: dict[str, dict[str, Any]] = Field(default_factory=dict)
    # Where the file was read from: relative paths in it resolve against this folder.
    base_dir: str = "."

    @model_validator(mode="before")
    @classmethod
    def _device_sections(cls, data: Any) -> Any:
        """A table no field names is a device package's own section, validated by the model it declares."""
        if not isinstance(data, dict) or all(k in cls.model_fields for k in data):
            return data
        devices = dict(data.get("devices") or {})
        for name, section in data.items():
            if name not in cls.model_fields:
                devices[name] = _device_section(name, section)
        return {**{k: v for k, v in data.items() if k in cls.model_fields}, "devices": devices}

    def section(self, name: str) -> Model:
        """A device package's settings from its [<name>] section (its defaults when the file has none)."""
        model = section_model(name)
        if model is None:
            raise KeyError(f"no service package declares a [{name}] section")
        return model.model_validate(self.devices.get(name, {}))

    @field_validator("cell")
    @classmethod
    def _cell(cls, v: str) -> str:
        return check_name("cell", v)

    def path(self, p: str) -> Path:
        q = Path(p).expanduser()
        return q if q.is_absolute() else Path(self.base_dir) / q

    def save(self, path: str | Path) -> None:
        """Write as TOML; relative paths then mean what they mean to every process loading this file."""
        data = self.model_dump(mode="json", exclude={"base_dir", "devices"}, exclude_none=True)
        data.update(self.devices)  # each device's section as its own [<name>] table, as the user wrote it
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(tomli_w.dumps(data))
        self.base_dir = str(Path(path).resolve().parent)


def load_config(path: str | Path | None) -> BenchConfig:
    """Read and validate a bench config; None gives the embedded loopback default."""
    if path is None:
        return BenchConfig()
    p = Path(path).resolve()
    data = read_toml(p)
    data.setdefault("base_dir", str(p.parent))
    return validate(BenchConfig, data, str(p))
