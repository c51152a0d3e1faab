"""`rainbot-svc doctor`: the guided bring-up, on a terminal or with its answers from a file."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from ..cli import add_config

    p = sub.add_parser("doctor", help="guided bring-up: each part checked in turn, at the bench (docs/bring-up.md)",
                       description="Step by step, each saying what it will move before it moves: the printer, "
                       "the relay board, the pipette, the sensor, the camera, the deck. What a step learns is "
                       "written into the bench config or the deck file; the bring-up log beside the config keeps "
                       "what passed, so a second sitting goes on from there. Exit 0 when every safety step has "
                       "passed, 1 when not.")
    add_config(p)
    p.add_argument("--answers", help="the person's answers from a TOML file ([answers], keyed as the questions "
                   "print them) instead of the terminal")
    p.add_argument("--console", action="store_true",
                   help="answer at the console page (the doctor on the bus as the 'doctor' service)")
    p.add_argument("--only", action="append", default=[], metavar="STEP", help="only this step (repeatable)")
    p.add_argument("--repeat", action="append", default=[], metavar="STEP",
                   help="do this step again though it passed before (repeatable)")
    p.add_argument("--list", action="store_true", help="list the steps and exit")
    p.set_defaults(func=cmd_doctor)


def cmd_doctor(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ..lab import Lab
    from ..shared.config import load_config
    from ..shared.errors import BadInput
    from . import steps
    from .core import Bench, bring_up_log, check_names, report, run
    from .person import Person, Scripted, Terminal

    if args.list:
        for st in steps():
            print(f"{st.name:20s} {'safety ' if st.safety else '       '}{st.title}")
        return 0
    if not args.config:
        raise BadInput("--config: the bench config to bring up (its channel map and deck file are written to)",
                       field="config")
    check_names({*args.only, *args.repeat})  # before anything connects or moves
    if args.console and args.answers:
        raise BadInput("--console, --answers: the answers come from one place", field="answers")
    cfg = load_config(args.config)
    desk = None
    if args.console:
        from .desk import AtConsole, Desk

        desk = Desk(cfg)
        desk.start()
        person: Person = AtConsole(desk)
    else:
        person = Scripted.load(args.answers) if args.answers else Terminal()
    try:
        with Lab.connect(cfg) as lab:
            bench = Bench(cfg, Path(args.config), lab, person)
            ready, rows = run(bench, only=set(args.only) or None, repeat=set(args.repeat))
            person.say(report(rows, ready, bring_up_log(cfg)))  # the page shows it too
    finally:
        if desk is not None:
            desk.stop()
    return 0 if ready else 1
