"""An actuator's e-stop latch, kept in a small fsynced file so it survives a crash and a restart.

Like Klipper, which after a shutdown accepts nothing until FIRMWARE_RESTART, a service that was
latched, or that did not shut down cleanly (killed, crashed, halted by the guardian), starts latched
and says why; only `reset` clears it. The file is also where the guardian records that it stopped the
hardware of a service that died.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from .jsonlog import write_json_atomic
from .messages import utcnow


@dataclass
class Latch:
    latched: bool = False
    reason: str | None = None
    clean: bool = True  # the last run ended with a clean shutdown (False while running)
    since: str | None = None


class LatchFile:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    @classmethod
    def of(cls, config, service: str) -> LatchFile:  # config: BenchConfig
        return cls(config.path(config.state_dir) / f"{config.cell}-{service}.latch.json")

    def read(self) -> Latch | None:
        try:
            data = json.loads(self.path.read_text())
            return Latch(bool(data["latched"]), data.get("reason"), bool(data["clean"]), data.get("since"))
        except FileNotFoundError:
            return None
        except (ValueError, KeyError, TypeError):  # unreadable: assume the worst
            return Latch(True, f"{self.path} is unreadable: check the device, then reset", False, None)

    def write(self, latch: Latch) -> None:
        write_json_atomic(self.path, asdict(latch))

    def starting(self) -> Latch:
        """At start: the latch to start with (latched after a latch or an unclean end), now marked running."""
        prev = self.read()
        if prev is None:
            now = Latch()
        elif prev.latched:
            now = Latch(True, prev.reason, False, prev.since)
        elif not prev.clean:
            now = Latch(True, "the service did not shut down cleanly (killed or crashed): check the device, "
                        "then reset", False, utcnow())
        else:
            now = Latch()
        now.clean = False
        self.write(now)
        return now

    def latch(self, reason: str) -> None:
        prev = self.read() or Latch()
        self.write(Latch(True, reason, prev.clean, utcnow()))

    def clear(self) -> None:
        prev = self.read() or Latch()
        self.write(Latch(False, None, prev.clean, None))

    def stopped_cleanly(self) -> None:
        prev = self.read() or Latch()
        prev.clean = True
        self.write(prev)
