"""`rainbot-svc`: one command, a subcommand per process or tool.

Each module in COMMANDS registers its own subcommands (as Klipper's extras register G-codes), and
keeps heavy imports inside its handlers so `--help` and the device services start fast on a Pi.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import logging
import os
import signal
import sys

from .shared.errors import RainbotError

TOOLS = ["rainbot.tools", "rainbot.guardian", "rainbot.up", "rainbot.demo", "rainbot.secure", "rainbot.doctor.cli",
         "rainbot.lab.plans.campaign.cli"]  # the campaign's commands (a protocol's: the run service's cli.py)


def command_modules() -> list[str]:
    """The tools, then every service package's cli.py (found, not listed: a new package needs no edit here)."""
    import pkgutil

    from . import services

    found = [f"rainbot.services.{m.name}.cli" for m in pkgutil.iter_modules(services.__path__) if m.ispkg]
    return TOOLS + [m for m in found if importlib.util.find_spec(m) is not None]


def add_config(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config", "-c", default=os.environ.get("RAINBOT_CONFIG"),
        help="bench config TOML (default: $RAINBOT_CONFIG, else the embedded loopback default)",
    )


def sim_speed(text: str) -> float:
    """`--speed X` for a simulated bench: the rule of ClockConfig's `scale` field, as argparse's error."""
    from typing import Annotated

    from pydantic import TypeAdapter, ValidationError

    from .shared.config import ClockConfig

    field = ClockConfig.model_fields["scale"]
    try:
        return TypeAdapter(Annotated[float, *field.metadata]).validate_python(text)
    except ValidationError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: {exc.errors()[0]['msg'].lower()} (the simulated "
                                         "bench's [clock] scale)") from None


def cell_names(text: str) -> list[str]:
    """`--cells a,b,c` as a list of distinct, valid cell names."""
    from .shared.errors import BadInput
    from .shared.keys import check_name

    names = [c.strip() for c in str(text).split(",") if c.strip()]
    if not names or len(set(names)) != len(names):
        raise BadInput(f"--cells: {text!r} must name distinct cells, comma-separated", field="cells")
    try:
        return [check_name("cell", n) for n in names]
    except ValueError as exc:
        raise BadInput(f"--cells: {exc}", field="cells") from None


def fleet_cells(args: argparse.Namespace) -> list[str] | None:
    """A fleet watcher's `--cells a,b` or `--all-cells`: these cells, [] for every cell on the network, or
    None for the config's one cell."""
    if args.all_cells:
        return []
    return cell_names(args.cells) if args.cells else None


def add_service(sub: argparse._SubParsersAction, name: str) -> None:
    """`rainbot-svc <name> [--config]`: run the service its package declares (imported lazily)."""
    from .shared.registry import resolve, service_info

    info = service_info(name)
    assert info is not None, f"rainbot.services.{name} declares no SERVICE"

    def run(args: argparse.Namespace) -> int:
        from .shared.config import load_config

        return resolve(info.target)(load_config(args.config)).run()

    p = sub.add_parser(info.process, help=info.help)
    add_config(p)
    p.set_defaults(func=run)


def operator_call(config: str | None, service: str, verb: str, absent: str, wait: float = 0.0,
                  **args: object) -> int:
    """An operator's verb on a live run or campaign (`state`: its current state); prints the state it led to.
    `wait`: seconds to wait for the run or campaign to be live first. A refusal raises (exit 2, with why)."""
    import time

    from .lab import Lab
    from .shared.config import load_config
    from .shared.errors import NotAlive

    with Lab.connect(load_config(config)) as lab:
        deadline = time.monotonic() + max(0.0, wait)
        while service not in lab.alive():
            if time.monotonic() >= deadline:
                raise NotAlive(absent + (f" (waited {wait:g} s)" if wait else ""))
            time.sleep(0.2)
        if verb == "state":
            st = lab.state(service)
            out = st.data if st is not None else {}
        else:
            out = lab.call(service, verb, timeout=10.0, **args)
    print(", ".join(f"{k}={v}" for k, v in out.items() if v not in (None, "")))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rainbot-svc",
        description="rainbot: a self-driving liquid-handling lab on a consumer 3D printer.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for mod in command_modules():
        importlib.import_module(mod).register(sub)
    return parser


def interrupt_on_signals() -> None:
    """SIGTERM (systemd, a CI timeout, `kill`) and SIGHUP (the terminal closed) interrupt a command as Ctrl-C
    does, so whatever it started is stopped on the way out. Long-running commands install their own."""
    def interrupt(*_: object) -> None:
        raise KeyboardInterrupt

    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, interrupt)


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("RERUN_ANALYTICS", "0")
    interrupt_on_signals()
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        return int(args.func(args) or 0)
    except RainbotError as exc:
        print(f"rainbot-svc {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `rainbot-svc status | head`: the reader left; nothing to say to it
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
