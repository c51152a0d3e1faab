"""`rainbot-svc console` (the gateway; needs the [console] extra) and `console-password` (an operator's hash)."""

from __future__ import annotations

import argparse
import sys


def register(sub: argparse._SubParsersAction) -> None:
    from ...cli import add_config

    p = sub.add_parser("console", help="the browser console: E-STOP, run control and approvals on one page",
                       description="Serves one page and one WebSocket (loopback unless --bind or [console] bind "
                       "says otherwise) and prints its URL. Operators are the [console] operators of the bench "
                       "config (hashes from `rainbot-svc console-password`).")
    add_config(p)
    p.add_argument("--bind", help="address to serve on (default [console] bind, 127.0.0.1)")
    p.add_argument("--port", type=int, help="HTTP port (default [console] port, 8080)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--cells", help="a fleet: a panel for each of these cells, comma-separated (E-STOP stops all)")
    g.add_argument("--all-cells", action="store_true", help="a fleet: a panel for every cell on the network")
    p.set_defaults(func=cmd_console)
    h = sub.add_parser("console-password", help="hash an operator's password for [console] operators",
                       description="Reads the password from standard input (one line); prints the salted hash.")
    h.set_defaults(func=cmd_password)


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


def cmd_password(args: argparse.Namespace) -> int:
    import getpass

    from ...shared.errors import BadInput
    from .auth import hash_password

    pw = getpass.getpass("password: ") if sys.stdin.isatty() else sys.stdin.readline().rstrip("\n")
    if len(pw) < 8:
        raise BadInput("password: at least 8 characters", field="password")
    print(hash_password(pw))
    return 0
