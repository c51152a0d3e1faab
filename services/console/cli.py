"""`rainbot-svc console`: the gateway (needs the [console] extra). Operators log in through the gate
(`rainbot-svc gate`; their hashes from `rainbot-svc gate-password`)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from ...cli import add_config

    p = sub.add_parser("console", help="the browser console: E-STOP, run control and approvals on one page",
                       description="Serves one page and one WebSocket (loopback unless --bind or [console] bind "
                       "says otherwise) and prints its URL. Operators log in through the operators' gate "
                       "(rainbot-svc gate, [gate] operators: hashes from `rainbot-svc gate-password`).")
    add_config(p)
    p.add_argument("--bind", help="address to serve on (default [console] bind, 127.0.0.1)")
    p.add_argument("--port", type=int, help="HTTP port (default [console] port, 8080)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--cells", help="a fleet: a panel for each of these cells, comma-separated (E-STOP stops all)")
    g.add_argument("--all-cells", action="store_true", help="a fleet: a panel for every cell on the network")
    p.set_defaults(func=cmd_console)


def cmd_console(args: argparse.Namespace) -> int:
    from ...shared.config import load_config
    from ...shared.errors import DeviceError

    try:
        import aiohttp  # noqa: F401
    except ImportError as exc:
        raise DeviceError("the console needs aiohttp: pip install 'rainbot[console]'") from exc
    from ...cli import fleet_cells
    from .gateway import ConsoleService

    return ConsoleService(load_config(args.config), bind=args.bind, port=args.port, cells=fleet_cells(args)).run()
