"""`rainbot-svc gate` (the operators' gate) and `gate-password` (an operator's hash for [gate] operators)."""

from __future__ import annotations

import argparse
import sys


def register(sub: argparse._SubParsersAction) -> None:
    from ...cli import add_config

    p = sub.add_parser("gate", help="the operators' gate: the console's logins and the commands it asks for them",
                       description="Checks operators' passwords against [gate] operators (hashes from "
                       "`rainbot-svc gate-password`) and runs the console's operator verbs for a live login.")
    add_config(p)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--cells", help="a fleet's console: also act on these cells, comma-separated")
    g.add_argument("--all-cells", action="store_true", help="a fleet's console: act on any cell")
    p.set_defaults(func=cmd_gate)
    h = sub.add_parser("gate-password", help="hash an operator's password for [gate] operators",
                       description="Reads the password from standard input (one line); prints the salted hash.")
    h.set_defaults(func=cmd_password)


def cmd_gate(args: argparse.Namespace) -> int:
    from ...cli import fleet_cells
    from ...shared.config import load_config
    from .service import GateService

    return GateService(load_config(args.config), cells=fleet_cells(args)).run()


def cmd_password(args: argparse.Namespace) -> int:
    import getpass

    from ...shared.errors import BadInput
    from .passwords import hash_password

    pw = getpass.getpass("password: ") if sys.stdin.isatty() else sys.stdin.readline().rstrip("\n")
    if len(pw) < 8:
        raise BadInput("password: at least 8 characters", field="password")
    print(hash_password(pw))
    return 0
