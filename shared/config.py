"""The bench config: one TOML file (cell, Zenoh, and each device package's own section), validated at load."""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar, Literal, TypeVar

import tomli_w
from pydantic import Field, ValidationError, field_validator, model_validator
from pydantic_core import PydanticCustomError

from .errors import BadInput, from_validation
from .jsonlog import write_text_atomic
from .keys import check_name
from .model import Model, read_toml, validate
from .registry import section_model


class ZenohConfig(Model):
    # Client of a router by default: a peer with no reachable listener cannot be routed to (seen on 1.10).
    mode: Literal["peer", "client", "router"] = "client"
    listen: list[str] = Field(default_factory=list)
    connect: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    multicast_scouting: bool = False
    reconnect_max_ms: int = Field(500, ge=50, le=60000)  # the longest wait between attempts to reach the router
    # The dead-man time: a link silent this long is dropped (Zenoh's lease, on every session and the
    # router), and an actuator halts and latches when the run's driver or its router is gone this long.
    deadman_s: float = Field(2.0, ge=0.2, le=60)
    user: str | None = None
    password: str | None = None
    # Passed through to transport/link/tls/<key> (e.g. root_ca_certificate, connect_certificate).
    tls: dict[str, str | bool] = Field(default_factory=dict)
    # Any other Zenoh setting, as config path -> value (e.g. {"transport/unicast/max_links" = 2}).
    extra: dict[str, Any] = Field(default_factory=dict)


class ClockConfig(Model):
    """Device time: one device second per wall second on hardware; a simulated bench runs `scale` times
    faster, its processes sharing one time through the file `shared` (shared/clock.py says why)."""

    scale: float = Field(1.0, gt=0, le=1000)
    shared: str | None = None

    @model_validator(mode="after")
    def _simulated_only(self) -> ClockConfig:
        if self.scale != 1.0 and not self.shared:
            raise ValueError("scale: a bench runs faster than real time only when simulated, its processes sharing "
                             "one time (set shared to a file of the simulated bench's, as `up --sim` does)")
        return self


class RouterConfig(Model):
    listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    # Other routers this one links with (a site's router to another's): one Zenoh network, each cell
    # still its own key space; a link that drops is retried.
    connect: list[str] = Field(default_factory=list)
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


S = TypeVar("S", bound="Section")


class Section(Model):
    """A device package's settings: the [<SECTION>] table of the bench config, a model its package
    declares (ServiceInfo.config) so no central file lists the devices. Read with `Model.of(config)`."""

    SECTION: ClassVar[str]

    @classmethod
    def of(cls: type[S], config: BenchConfig) -> S:
        section = config.section(cls.SECTION)
        if not isinstance(section, cls):
            raise TypeError(f"[{cls.SECTION}] is declared as {type(section).__name__}, not {cls.__name__}")
        return section


def _device_section(name: str, section: Any) -> Model:
    if isinstance(section, Model):
        return section
    model = section_model(name)
    if model is None:
        raise PydanticCustomError("device_section", "{message}", {
            "message": f"{name}: unknown key: not a bench setting, and no service package declares a [{name}] section",
            "field": name})
    try:
        return model.model_validate(section)
    except ValidationError as exc:
        err = from_validation(exc, prefix=f"{name}.")
        # Carries the field, so the load error names gantry.speed rather than the file's root.
        raise PydanticCustomError("device_section", "{message}", {"message": err.message, "field": err.field}) from None


class BenchConfig(Model):
    cell: str = "bench"
    deck: str = "deck.toml"
    deck_state: str = "deck-state.json"  # used tips and contents, shared by every process (beside this file)
    state_dir: str = "state"  # the actuators' e-stop latches (survive crashes), beside this file
    services: list[str] = Field(default_factory=lambda: ["gantry", "pipette", "sensor", "run"])
    zenoh: ZenohConfig = ZenohConfig()
    router: RouterConfig = RouterConfig()
    clock: ClockConfig = ClockConfig()
    # Every other [<name>] table of the file is a device package's section ([gantry], [pipette],
    # [sensor], the simulator's [bench], ...), validated at load by the model that package declares.
    devices: dict[str, Any] = Field(default_factory=dict)
    # Where the file was read from: relative paths in it resolve against this folder.
    base_dir: str = "."

    @model_validator(mode="before")
    @classmethod
    def _device_sections(cls, data: Any) -> Any:
        """A table no field names is a device package's own section, validated by the model it declares."""
        if not isinstance(data, dict):
            return data
        sections = dict(data.get("devices") or {})
        sections.update({k: v for k, v in data.items() if k not in cls.model_fields})
        devices, problems = {}, []
        for name, section in sections.items():
            try:
                devices[name] = _device_section(name, section)
            except PydanticCustomError as exc:
                problems.append(exc.context or {})
        if problems:  # every bad section at once, the first one's field named
            raise PydanticCustomError("device_section", "{message}", {
                "message": "; ".join(p["message"] for p in problems), "field": problems[0]["field"]})
        return {**{k: v for k, v in data.items() if k in cls.model_fields}, "devices": devices}

    def section(self, name: str) -> Model:
        """A device package's settings from its [<name>] section (its defaults when the file has none).
        The same object each time, so a change to it is what every later reader sees and what save writes."""
        if name not in self.devices:
            model = section_model(name)
            if model is None:
                raise KeyError(f"no service package declares a [{name}] section")
            self.devices[name] = model()
        return self.devices[name]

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
        # Each device's section as its own [<name>] table, as the user wrote it.
        data.update({name: s.model_dump(mode="json", exclude_none=True) for name, s in self.devices.items()})
        write_text_atomic(path, tomli_w.dumps(data))  # a crash mid-save leaves the old file whole
        self.base_dir = str(Path(path).resolve().parent)


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


# The Zenoh TLS settings that name files, and the router's users file: a config file's own credentials.
TLS_FILES = ("root_ca_certificate", "connect_certificate", "connect_private_key", "listen_certificate",
             "listen_private_key")


def _own_files(data: dict[str, Any], folder: Path) -> dict[str, Any]:
    """The credentials a file names relative to itself, made absolute: a role file (`secure init`) keeps its
    own key and certificate beside it, wherever it is copied to (systemd's credentials folder), whatever
    folder the bench config it includes is in."""
    out = dict(data)
    if isinstance(out.get("zenoh"), dict) and isinstance(out["zenoh"].get("tls"), dict):
        tls = dict(out["zenoh"]["tls"])
        for k in TLS_FILES:
            if isinstance(tls.get(k), str) and not Path(tls[k]).expanduser().is_absolute():
                tls[k] = str(folder / tls[k])
        out["zenoh"] = {**out["zenoh"], "tls": tls}
    router = out.get("router")
    if isinstance(router, dict) and isinstance(router.get("users_file"), str) \
            and not Path(router["users_file"]).expanduser().is_absolute():
        out["router"] = {**router, "users_file": str(folder / router["users_file"])}
    return out


def load_config(path: str | Path | None) -> BenchConfig:
    """Read and validate a bench config; None gives the embedded loopback default. A file whose `include`
    names another bench config is that config with this file's tables laid over it (a role's credentials
    over the bench's settings: `rainbot-svc secure init`); relative paths keep the included file's meaning."""
    if path is None:
        return BenchConfig()
    p = Path(path).resolve()
    data = _own_files(read_toml(p), p.parent)
    base_dir = p.parent
    if "include" in data:
        inc = data.pop("include")
        if not isinstance(inc, str):
            raise BadInput(f"{p}: include: must be the path of a bench config", field="include")
        q = (p.parent / inc).resolve()
        included = _own_files(read_toml(q), q.parent)
        if "include" in included:
            raise BadInput(f"{p}: include: {q} includes another file; one level only", field="include")
        data, base_dir = _merge(included, data), q.parent
    data.setdefault("base_dir", str(base_dir))
    return validate(BenchConfig, data, str(p))
