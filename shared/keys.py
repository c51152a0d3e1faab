"""Every key expression of the bus contract, built in one place (documented in docs/keys.md)."""

from __future__ import annotations

import re
from dataclasses import dataclass

PREFIX = "rainbot"
# Every cell on the network at once (a fleet of benches: `estop --all-cells`).
ALL_CELLS_ESTOPS = f"{PREFIX}/*/estop/**"
ALL_CELLS_ALIVE = f"{PREFIX}/*/alive/**"
NAME_PATTERN = r"^[a-z][a-z0-9_-]{0,31}$"  # a cell, service or verb: one lower-case key chunk
_NAME = re.compile(NAME_PATTERN)


def check_name(kind: str, value: str) -> str:
    """Cells, services and verbs are single key chunks: lower-case, no wildcards or slashes."""
    if not isinstance(value, str) or not _NAME.match(value):
        raise ValueError(f"{kind} {value!r} must match {_NAME.pattern} (one lower-case key chunk)")
    return value


@dataclass(frozen=True)
class Keys:
    """Key builder for one cell (one bench): `Keys("bench").cmd("gantry", "home")`."""

    cell: str = "bench"

    def __post_init__(self) -> None:
        check_name("cell", self.cell)

    @property
    def root(self) -> str:
        return f"{PREFIX}/{self.cell}"

    def state(self, service: str) -> str:
        return f"{self.root}/{check_name('service', service)}/state"

    def event(self, service: str) -> str:
        return f"{self.root}/{check_name('service', service)}/event"

    def cmd(self, service: str, verb: str) -> str:
        return f"{self.root}/{check_name('service', service)}/cmd/{check_name('verb', verb)}"

    def commands(self, service: str) -> str:
        """Every command key of one service (its queryable, and the subscriber that answers puts)."""
        return f"{self.root}/{check_name('service', service)}/cmd/*"

    def estop(self, service: str) -> str:
        return f"{self.root}/estop/{check_name('service', service)}"

    def alive(self, service: str) -> str:
        return f"{self.root}/alive/{check_name('service', service)}"

    def lease(self, holder: str) -> str:
        """A run driver's dead-man lease (shared/deadman.py)."""
        return f"{self.root}/lease/{check_name('holder', holder)}"

    def gcode(self) -> str:
        """The gantry's G-code traffic log (every line sent and every response)."""
        return f"{self.root}/gantry/gcode"

    def sensor_reading(self) -> str:
        """Continuous sensor readings, at the sensor's own rate."""
        return f"{self.root}/sensor/reading"

    def camera_frame(self) -> str:
        """The camera's JPEG frames (payload: the JPEG itself, encoding image/jpeg), at its frame rate."""
        return f"{self.root}/camera/frame"

    def camera_position(self) -> str:
        """The carriage's measured position in each frame, beside the commanded one."""
        return f"{self.root}/camera/position"

    def proposal(self) -> str:
        """Each batch the CEID campaign proposes."""
        return f"{self.root}/ceid/proposal"

    def observation(self) -> str:
        """Each measured experiment of a CEID campaign (candidate, value, best so far)."""
        return f"{self.root}/ceid/observation"

    def target(self) -> str:
        """The spectrum a CEID campaign matches, once measured (again when a campaign resumes)."""
        return f"{self.root}/ceid/target"

    def deck(self) -> str:
        """The tracked deck (tips used, every well's contents): put by its owner, the run service, after each change,
        and answered by it to a get."""
        return f"{self.root}/run/deck"

    def run_doc(self) -> str:
        """What the run service's engine says as a run goes (each unit, its lines, its records, its end)."""
        return f"{self.root}/run/doc"

    def run_client(self, client: str) -> str:
        """A live run's client: its liveliness token (the run pauses when it is gone)."""
        return f"{self.root}/client/{check_name('client', client)}"

    @property
    def all_run_clients(self) -> str:
        return f"{self.root}/client/*"

    # Wildcards used by clients.
    @property
    def everything(self) -> str:
        return f"{self.root}/**"

    @property
    def all_estops(self) -> str:
        return f"{self.root}/estop/**"

    @property
    def all_alive(self) -> str:
        return f"{self.root}/alive/**"

    @property
    def all_leases(self) -> str:
        return f"{self.root}/lease/*"

    @property
    def all_states(self) -> str:
        return f"{self.root}/*/state"

    @property
    def all_events(self) -> str:
        return f"{self.root}/*/event"

    def service_of(self, key: str) -> str:
        """The service chunk of an alive, estop, state or event key of this cell."""
        parts = str(key).split("/")
        if len(parts) < 3 or parts[0] != PREFIX or parts[1] != self.cell:
            raise ValueError(f"key {key!r} is not under {self.root}/")
        if parts[2] in ("alive", "estop"):
            return parts[3]
        return parts[2]
