"""The guardian: stop an actuator's hardware directly when its service died or hangs (`rainbot-svc halt`).

Run by the `up` supervisor the moment a child exits abnormally or stops answering, and by systemd's
`ExecStopPost=` (with `--unless-clean`). It uses the service's own halt path (declared in its package),
never the bus, and records in the service's latch file that the hardware was stopped and why, so the
restarted service comes up latched.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

from .shared.latch import LatchFile
from .shared.registry import resolve, service_info


@dataclass(frozen=True)
class Halted:
    service: str
    ok: bool
    ms: float
    detail: str


def halt_service(config, name: str, why: str) -> Halted:  # config: BenchConfig
    """Stop `name`'s hardware now and latch it; never raises (a failure is reported, the latch still set)."""
    t0 = time.perf_counter()
    info = service_info(name)
    ok, detail = False, "no halt path: not an actuator"
    if info is not None and info.halt:
        try:
            detail = resolve(info.halt)(config)
            ok = True
        except Exception as exc:  # the device may be gone too: say so, and latch anyway
            detail = f"halt failed: {exc}"
    ms = (time.perf_counter() - t0) * 1000
    if info is not None and info.actuator:
        LatchFile.of(config, name).latch(f"halted by the guardian ({why}): {detail}")
    return Halted(name, ok, ms, detail)


def register(sub: argparse._SubParsersAction) -> None:
    from .cli import add_config

    p = sub.add_parser("halt", help="stop a service's hardware directly (the service itself aside) and latch it")
    add_config(p)
    p.add_argument("service", help="gantry or pipette")
    p.add_argument("--unless-clean", action="store_true",
                   help="do nothing when the service's last run ended cleanly (systemd's ExecStopPost=)")
    p.add_argument("--why", default="rainbot-svc halt", help="recorded as the latch's reason")
    p.set_defaults(func=cmd_halt)


def cmd_halt(args: argparse.Namespace) -> int:
    from .shared.config import load_config
    from .shared.errors import BadInput

    cfg = load_config(args.config)
    info = service_info(args.service)
    if info is None or not info.actuator:
        raise BadInput(f"service: {args.service!r} is not an actuator (gantry, pipette)", field="service")
    if args.unless_clean:
        latch = LatchFile.of(cfg, args.service).read()
        if latch is not None and latch.clean:
            print(f"{args.service}: ended cleanly; nothing to halt")
            return 0
    res = halt_service(cfg, args.service, args.why)
    print(f"{args.service}: {'halted' if res.ok else 'HALT FAILED'} in {res.ms:.0f} ms: {res.detail}")
    return 0 if res.ok else 1
