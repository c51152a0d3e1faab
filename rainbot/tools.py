"""Operator tools on the bus: router, status, estop, reset."""

from __future__ import annotations

import argparse
import signal
import threading
import time
from pathlib import Path

from .shared.config import load_config


def register(sub: argparse._SubParsersAction) -> None:
    from .cli import add_config

    p = sub.add_parser("router", help="run a Zenoh router (Python zenoh in router mode)")
    add_config(p)
    p.add_argument("--listen", action="append", help="endpoint to listen on (repeatable); default from config")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="another router to link with (repeatable; a site's router to another's); default from config")
    p.add_argument("--secure", metavar="DIR", help="the TLS router `rainbot-svc secure init DIR` made (its "
                   "router.toml: TLS only, its users only)")
    p.set_defaults(func=cmd_router)

    p = sub.add_parser("status", help="every live service with its state, one line each; exit 1 if a declared "
                       "service is down")
    add_config(p)
    p.add_argument("--wait", type=float, default=0.0, metavar="SECONDS",
                   help="first wait up to SECONDS for every declared service to answer (a bench starting up)")
    _add_cells(p)
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("estop", help="e-stop every service; exit 1 unless every actuator (declared or alive) "
                       "confirmed it latched")
    add_config(p)
    p.add_argument("--timeout", type=float, default=1.0, help="seconds to wait for acks (default 1)")
    _add_cells(p)
    p.set_defaults(func=cmd_estop)

    p = sub.add_parser("reset", help="clear e-stop latches, saying what each reset did (the gantry comes back "
                       "unhomed)")
    add_config(p)
    p.add_argument("services", nargs="+", metavar="SERVICE",
                   help="gantry, pipette, sensor, bench, run, ceid (any live service), or all: every latched one")
    p.set_defaults(func=cmd_reset)


def _add_cells(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--cell", help="another cell (bench) on the network than the config's")
    g.add_argument("--all-cells", action="store_true", help="every cell with a live service on the network")


def _cells(lab, args: argparse.Namespace) -> list:  # -> list[Lab]
    """The cells a command acts on: the config's, the one named, or every one alive."""
    from .shared.errors import BadInput
    from .shared.keys import check_name

    if args.all_cells:
        return [lab.for_cell(c) for c in lab.cells()]
    if args.cell:
        try:
            return [lab.for_cell(check_name("cell", args.cell))]
        except ValueError as exc:
            raise BadInput(f"--cell: {exc}", field="cell") from None
    return [lab]


def cmd_router(args: argparse.Namespace) -> int:
    from .shared.bus import open_router
    from .shared.sdnotify import Watchdog, notify

    cfg = load_config(Path(args.secure) / "router.toml" if args.secure else args.config)
    router = cfg.router.model_copy(update={k: v for k, v in (("listen", args.listen), ("connect", args.connect))
                                           if v})
    session = open_router(router, cfg.zenoh)
    print(f"router listening on {', '.join(router.listen)}"
          + (f", linked with {', '.join(router.connect)}" if router.connect else ""), flush=True)
    notify("READY=1")
    watchdog = Watchdog()
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    while not done.wait(0.5):
        watchdog.ping()
    notify("STOPPING=1")
    session.close()
    return 0


def _summary(data: dict) -> str:
    parts = []
    for k, v in data.items():
        if isinstance(v, float):
            parts.append(f"{k}={v:.2f}")
        elif isinstance(v, list) and v and all(isinstance(x, float) for x in v):
            parts.append(f"{k}=[{', '.join(f'{x:.1f}' for x in v)}]")
        elif isinstance(v, (str, int, bool)) or v is None:
            parts.append(f"{k}={v}")
    return " ".join(parts)


def _connect_within(config: str | None, seconds: float):
    """Lab.connect, retried while the router is not up yet (a bench starting) for up to `seconds`."""
    from .lab import Lab
    from .shared.errors import NotAlive

    deadline = time.monotonic() + max(0.0, seconds)
    while True:
        try:
            return Lab.connect(config)
        except NotAlive:
            if time.monotonic() >= deadline:
                raise
            time.sleep(0.5)


def cmd_status(args: argparse.Namespace) -> int:
    deadline = time.monotonic() + max(0.0, args.wait)
    with _connect_within(args.config, args.wait) as lab:
        cells = _cells(lab, args)
        codes = [_status(cell, deadline, f"{cell.config.cell}/" if args.all_cells else "") for cell in cells]
    return max(codes)


def _status(lab, deadline: float, prefix: str) -> int:  # lab: Lab
    from .shared.registry import service_info

    while True:
        states = lab.status()
        down = [n for n in lab.config.services if states.get(n) is None]
        if not down or time.monotonic() >= deadline:
            break
        time.sleep(0.2)
    down = [n for n in lab.config.services if n not in states]
    if not states and not down:
        print(f"no live services on cell {lab.config.cell!r}")
        return 1
    for name, st in states.items():
        label = f"{prefix}{name}"
        if st is None:
            print(f"{label:10s} alive, state not answering")
            continue
        flags = "ESTOPPED" if st.estopped else ("busy" if st.busy else "idle")
        why = f" ({st.latched_why})" if st.estopped and st.latched_why else ""
        fault = f" FAULT: {st.fault}" if st.fault else ""
        print(f"{label:10s} {flags:8s}{why}{fault} {_summary(st.data)}")
    for name in down:
        info = service_info(name)
        meaning = f": {info.when_down}" if info and info.when_down else ""
        print(f"{prefix + name:10s} DOWN     declared in the bench config, not running{meaning}")
    return 1 if down else 0


def cmd_estop(args: argparse.Namespace) -> int:
    from .lab import Lab, confirmed

    with Lab.connect(args.config) as lab:
        if args.all_cells:  # one query reaches every actuator of every cell
            results = lab.estop_all_cells(timeout=args.timeout)
        else:
            cell = _cells(lab, args)[0]
            results = {cell.config.cell: cell.estop(timeout=args.timeout)}
        for cell, res in sorted(results.items()):
            _print_estop(res, args.timeout, f"{cell}/" if args.all_cells else "")
    return 0 if confirmed(results) else 1


def _print_estop(res, timeout: float, prefix: str) -> None:  # res: EStopResult
    for name in sorted(res.acks):
        ack, label = res.acks[name], f"{prefix}{name}"
        timing = f"ack in {res.latency_ms[name]:6.1f} ms (halt {ack.halt_ms:.2f} ms)"
        if ack.latched:
            print(f"{label:10s} latched    {timing}")
        elif name in res.actuators:
            print(f"{label:10s} NOT LATCHED {timing}: it answered but did not latch")
        else:
            print(f"{label:10s} confirmed  {timing} (not an actuator: nothing to latch)")
    for name in sorted(res.missing):  # alive but silent: whatever it drives, assume it still runs
        print(f"{prefix + name:10s} NOT CONFIRMED: alive but no ack within {timeout:g} s")
    for name, meaning in sorted(res.down.items()):
        print(f"{prefix + name:10s} NOT CONFIRMED: {meaning}")
    for key in sorted(set(res.dropped)):  # a security event: whoever sent it, it stopped nothing
        print(f"{prefix}dropped a reply on {key}: not an ack of the service its key names (forged?)")
    if not res.acks and not res.missing and not res.down:
        print(f"{prefix}no service answered, and the bench config declares no actuator")
    if not res.ok:
        print(f"E-STOP NOT CONFIRMED by: {', '.join(prefix + n for n in sorted(res.unconfirmed | res.missing))}")


def cmd_reset(args: argparse.Namespace) -> int:
    from .lab import Lab
    from .shared.errors import BadInput, RainbotError
    from .shared.keys import check_name

    with Lab.connect(args.config) as lab:
        live = lab.alive()
        if "all" in args.services:
            names = lab.latched()
            if not names:
                print("nothing is latched: nothing to reset")
                return 0
        else:
            names = list(dict.fromkeys(args.services))
            for n in names:
                try:
                    check_name("service", n)
                except ValueError as exc:
                    raise BadInput(f"SERVICE: {exc}", field="service") from exc
        failed = 0
        for name in names:
            if name not in live:
                print(f"{name:10s} NOT RESET: not running (live: {', '.join(sorted(live)) or 'none'})")
                failed += 1
                continue
            try:
                did = lab.reset(name).get("did", "latch cleared")
            except RainbotError as exc:
                print(f"{name:10s} NOT RESET: {exc}")
                failed += 1
            else:
                print(f"{name:10s} reset: {did}")
    return 1 if failed else 0


