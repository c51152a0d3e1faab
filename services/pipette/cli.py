"""`rainbot-svc pipette` and `rainbot-svc calibrate gravimetric`."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from ...cli import add_config

    p = sub.add_parser("pipette", help="run the pipette service (relay board: plunger, eject, stirrer, pumps)")
    add_config(p)
    p.set_defaults(func=run)

    cal = sub.add_parser("calibrate", help="calibrations")
    csub = cal.add_subparsers(dest="what", required=True)
    g = csub.add_parser("gravimetric", help="dispensing accuracy from weighed dispenses (CSV volume_ul,mass_mg)")
    add_config(g)
    g.add_argument("readings", nargs="?", help="CSV with header volume_ul,mass_mg, one row per weighed dispense")
    g.add_argument("--simulate", action="store_true", help="dispense on a simulated bench and weigh the truth")
    g.add_argument("--replicates", type=int, default=5, help="with --simulate: dispenses per volume (default 5)")
    g.add_argument("--volumes", default="200,500,1000", help="with --simulate: nominal volumes, uL")
    g.add_argument("--density", type=float, default=None, help="mg/uL (default 0.998, or from --temperature)")
    g.add_argument("--temperature", type=float, default=None, help="water temperature in deg C, sets the density")
    g.add_argument("--out", default="gravimetric.csv", help="where the table is written as CSV")
    g.add_argument("--write-config", action="store_true", help="write the fitted time correction into --config")
    g.set_defaults(func=run_gravimetric)


def run(args: argparse.Namespace) -> int:
    from ...shared.config import load_config
    from .service import PipetteService

    return PipetteService(load_config(args.config)).run()


def run_gravimetric(args: argparse.Namespace) -> int:
    from .calibrate import cli

    return cli(args)
