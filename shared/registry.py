"""What every service is, declared by its own package (`services/<name>/__init__.py` sets SERVICE).

The bus tools use it to know which services a bench config declares are actuators (their silence at
an e-stop is a failure, with what it means for the hardware), where each service's class is, how
to halt its hardware directly when the service itself is dead (the guardian's path), which
frontend the lab client offers for it (`lab.gantry`), and how the twin draws what it publishes. No
central list names the services: a package under services/ that declares SERVICE is one, and its
cli.py registers its commands. Importing a package's `__init__` is cheap: the service and its drivers
load only when run.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class ServiceInfo:
    name: str
    target: str  # "module:Class" of the service
    help: str
    actuator: bool = False
    halt: str | None = None  # "module:function(config)": stop the device directly, the service aside
    when_down: str = ""  # what it means for the hardware when this service does not answer an e-stop
    client: str | None = None  # "module:Class" of its frontend in the lab client, reached as lab.<name>
    config: str | None = None  # "module:Class": the model of its own [<name>] section of the bench config
    # "module:function(scene, kind, data, t_s) -> bool": how the twin draws what it publishes (its state, its
    # streams), True when it drew the sample's kind (services/twin/scene.py gives it the scene's primitives)
    twin: str | None = None
    # On a secured bench (shared/roles.py) each service connects as its own role. A device holds the dead-man
    # leases and may send no command; the others (the console, the gate, the twin) watch every key and may
    # send what `sends` names, as (service, verb) pairs ("*": any). `watches`: other services' keys of this
    # cell a device also subscribes to.
    device: bool = True
    sends: tuple[tuple[str, str], ...] = ()
    watches: tuple[str, ...] = ()
    holds_lease: bool = False  # puts the run's dead-man lease (`lease/<name>`) the actuators watch
    # The rainbot-svc command that runs the service (default: its name; the run service's is `run-service`, as
    # `rainbot-svc run` is the client that submits a protocol to it).
    command: str = ""

    @property
    def process(self) -> str:
        return self.command or self.name


def service_info(name: str) -> ServiceInfo | None:
    """The service a bench config names, or None for a name no package declares."""
    if not isinstance(name, str) or not name.isidentifier():
        return None
    try:
        pkg = importlib.import_module(f"rainbot.services.{name}")
    except ImportError:
        return None
    info = getattr(pkg, "SERVICE", None)
    return info if isinstance(info, ServiceInfo) else None


def all_services() -> list[ServiceInfo]:
    """Every service a package under services/ declares, by name."""
    import pkgutil

    from .. import services

    found = (service_info(m.name) for m in pkgutil.iter_modules(services.__path__) if m.ispkg)
    return sorted((info for info in found if info is not None), key=lambda i: i.name)


def is_actuator(name: str) -> bool:
    info = service_info(name)
    return bool(info and info.actuator)


def resolve(ref: str) -> Any:
    """What a declaration names, "module:name" (a service class, a halt path, a frontend, a model, a drawer),
    imported only now."""
    module, _, name = ref.partition(":")
    return getattr(importlib.import_module(module), name)


def twin_drawer(name: str) -> Any:
    """The function a package declares to draw its samples in the twin, or None."""
    info = service_info(name)
    return None if info is None or info.twin is None else resolve(info.twin)


def section_model(name: str) -> type | None:
    """The settings model a package declares for its [<name>] section of the bench config, or None."""
    info = service_info(name)
    return None if info is None or info.config is None else resolve(info.config)
