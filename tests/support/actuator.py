"""A test-only actuator service on the real base: `spin` is a long command an e-stop must cut short."""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from pydantic import Field
from rainbot.shared import messages as m
from rainbot.shared.config import load_config
from rainbot.shared.service import Context, NoArgs, Service, command


class Spin(m.Args):
    seconds: float = Field(gt=0, le=600)


class Set(m.Args):
    level: int = Field(ge=0, le=10)


class TestActuator(Service):
    actuator = True

    def __init__(self, config, name: str) -> None:
        self.name = name  # type: ignore[misc]
        super().__init__(config)
        self.level = 0
        self.energised = False
        self.safe_calls = 0

    def make_safe(self) -> None:
        self.energised = False
        self.safe_calls += 1

    def state_data(self) -> dict[str, Any]:
        return {"level": self.level, "energised": self.energised, "safe_calls": self.safe_calls}

    @command("spin", Spin)
    def spin(self, args: Spin, ctx: Context) -> dict[str, Any]:
        self.energised = True
        t0 = time.monotonic()
        try:
            self.sleep(args.seconds)
        finally:
            self.energised = False
        return {"spun_s": time.monotonic() - t0}

    @command("set", Set)
    def set(self, args: Set, ctx: Context) -> dict[str, Any]:
        self.level = args.level
        return {"level": self.level}

    @command("ping", motion=False)
    def ping(self, args: NoArgs, ctx: Context) -> dict[str, Any]:
        return {"pong": True}


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--config")
    p.add_argument("--name", required=True)
    a = p.parse_args()
    return TestActuator(load_config(a.config), a.name).run()


if __name__ == "__main__":
    sys.exit(main())
