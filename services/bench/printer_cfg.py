"""The simulated printer's Klipper configuration: read as klippy reads printer.cfg, reduced to what it simulates.

Files are parsed like klippy's configfile: `key: value` or `key = value`, indented continuation lines,
`#`/`;` comments, `[include FILE]` (relative to the including file, globs allowed) processed where it
stands, and repeated sections merged with the later value winning (so an include placed last overrides
[stepper_z]). The simulator reads the same `deploy/klipper/rainbot.cfg` a real printer includes.
"""

from __future__ import annotations

import configparser
import glob
import re
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from .printer_options import PrinterConfigError, check

_INCLUDE = re.compile(r"^\[include\s+(?P<file>[^\]]+)\]\s*$", re.MULTILINE)


@dataclass(frozen=True)
class Rail:
    """One axis: its travel, where and in which direction it homes, how fast."""

    name: str
    position_min: float
    position_max: float
    position_endstop: float
    homing_positive_dir: bool
    homing_speed: float
    homing_retract_dist: float
    second_homing_speed: float
    steps_per_mm: float
    endstop_pin: str


@dataclass(frozen=True)
class HomingOverride:
    axes: str
    set_position: dict[str, float]
    gcode: list[str]


@dataclass(frozen=True)
class SafeZHome:
    x: float
    y: float
    z_hop: float
    z_hop_speed: float
    speed: float


@dataclass
class PrinterConfig:
    rails: dict[str, Rail]  # "x", "y", "z"
    max_velocity: float
    max_accel: float
    max_z_velocity: float
    max_z_accel: float
    square_corner_velocity: float = 5.0
    homing_override: HomingOverride | None = None
    safe_z_home: SafeZHome | None = None
    respond: bool = False
    force_move: bool = False
    macros: dict[str, str] = field(default_factory=dict)  # upper-case name -> Jinja template
    settings: dict[str, dict[str, Any]] = field(default_factory=dict)  # printer.configfile.settings
    files: list[str] = field(default_factory=list)


def read_sections(path: str | Path) -> tuple[configparser.RawConfigParser, list[str]]:
    """Every section of `path` and its includes, merged in reading order; returns the parser and the files read."""
    parser = configparser.RawConfigParser(strict=False, inline_comment_prefixes=("#", ";"))
    files: list[str] = []
    _read(Path(path), parser, files, depth=0)
    return parser, files


def _read(path: Path, parser: configparser.RawConfigParser, files: list[str], depth: int) -> None:
    if depth > 8:
        raise PrinterConfigError(f"{path}: includes nested too deep (a cycle?)")
    try:
        text = path.read_text()
    except OSError as exc:
        raise PrinterConfigError(f"Unable to open config file {path}: {exc.strerror}") from exc
    files.append(str(path))
    pos = 0
    for mt in _INCLUDE.finditer(text):
        _parse(parser, text[pos:mt.start()], path)
        pattern = mt.group("file").strip()
        matches = sorted(glob.glob(str(path.parent / pattern)))
        if not matches and not glob.has_magic(pattern):
            raise PrinterConfigError(f"Include file '{path.parent / pattern}' does not exist")
        for inc in matches:
            _read(Path(inc), parser, files, depth + 1)
        pos = mt.end()
    _parse(parser, text[pos:], path)


def _parse(parser: configparser.RawConfigParser, chunk: str, path: Path) -> None:
    try:
        parser.read_string(chunk, source=str(path))
    except configparser.Error as exc:
        raise PrinterConfigError(f"{path}: {exc}") from exc


def load_printer_config(path: str | Path) -> PrinterConfig:
    parser, files = read_sections(path)
    settings = check(parser)  # typed, with klippy's defaults; or klippy's own refusal

    def get(section: str, option: str, default: Any = None, kind: type = float) -> Any:
        sec = settings.get(section, {})
        if option not in sec:
            if default is None:
                raise PrinterConfigError(f"Option '{option}' in section '{section}' must be specified")
            return default
        return kind(sec[option])

    if "homing_override" in settings and "safe_z_home" in settings:
        raise PrinterConfigError("homing_override and safe_z_homing cannot be used simultaneously")
    rails = {ax: _rail(ax, settings, get) for ax in "xyz"}
    cfg = PrinterConfig(
        rails=rails,
        max_velocity=get("printer", "max_velocity"),
        max_accel=get("printer", "max_accel"),
        max_z_velocity=get("printer", "max_z_velocity", get("printer", "max_velocity")),
        max_z_accel=get("printer", "max_z_accel", get("printer", "max_accel")),
        square_corner_velocity=get("printer", "square_corner_velocity", 5.0),
        respond="respond" in settings,
        force_move=bool(settings.get("force_move", {}).get("enable_force_move", False)),
        settings=settings,
        files=files,
    )
    if "homing_override" in settings:
        ho = settings["homing_override"]
        cfg.homing_override = HomingOverride(
            axes=str(ho.get("axes", "XYZ")).upper(),
            set_position={a: float(ho[f"set_position_{a}"]) for a in "xyz" if f"set_position_{a}" in ho},
            gcode=[ln.strip() for ln in str(ho.get("gcode", "")).splitlines() if ln.strip()],
        )
    if "safe_z_home" in settings:
        sz = settings["safe_z_home"]
        x, y = sz["home_xy_position"]
        cfg.safe_z_home = SafeZHome(x, y, sz["z_hop"], sz["z_hop_speed"], sz["speed"])
    for section in parser.sections():
        name, _, macro = section.partition(" ")
        if name.lower() == "gcode_macro" and macro:
            cfg.macros[macro.strip().upper()] = str(parser.get(section, "gcode", fallback=""))
    return cfg


def _rail(ax: str, settings: dict[str, dict[str, Any]], get: Any) -> Rail:
    s = f"stepper_{ax}"
    pmin, pmax = get(s, "position_min", 0.0), get(s, "position_max")
    pin = str(settings[s].get("endstop_pin", ""))
    # With the probe as Z's endstop, Z homes to the probe's offset above the bed.
    endstop = get("probe", "z_offset", 0.0) if "probe:z_virtual_endstop" in pin else get(s, "position_endstop")
    if not pmin <= endstop <= pmax:
        raise PrinterConfigError(f"position_endstop in section '{s}' must be between position_min and position_max")
    positive = settings[s].get("homing_positive_dir")
    if positive is None:  # klippy's rule: an endstop in the top quarter of travel homes upwards
        length = pmax - pmin
        if endstop <= pmin + length / 4:
            positive = False
        elif endstop >= pmax - length / 4:
            positive = True
        else:
            raise PrinterConfigError(f"Unable to infer homing_positive_dir in section '{s}'")
    steps = get(s, "microsteps", 16.0) * get(s, "full_steps_per_rotation", 200.0) / get(s, "rotation_distance")
    speed = get(s, "homing_speed", 5.0)
    return Rail(s, pmin, pmax, endstop, bool(positive), speed, get(s, "homing_retract_dist", 5.0),
                get(s, "second_homing_speed", speed / 2), steps, pin)


def rainbot_include() -> Path:
    """The project's printer include (deploy/klipper/rainbot.cfg), as a real printer installs it."""
    return Path(str(resources.files("rainbot.deploy") / "klipper" / "rainbot.cfg"))


def stock_printer() -> Path:
    """The simulated printer's own printer.cfg: a Neptune 4 Max as its users publish it, less [safe_z_home]."""
    return Path(str(resources.files("rainbot.services.bench") / "printer" / "neptune4max.cfg"))


def write_bench_printer(run_dir: Path, base: Path | None = None, include: bool = True) -> Path:
    """printer.cfg for a simulated bench: the stock printer, then (last, as the docs say) the rainbot include."""
    run_dir.mkdir(parents=True, exist_ok=True)
    out = run_dir / "printer.cfg"
    lines = [f"[include {base or stock_printer()}]"]
    if include:
        lines.append(f"[include {rainbot_include()}]")
    out.write_text("\n".join(lines) + "\n")
    return out
