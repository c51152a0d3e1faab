"""`rainbot-svc recorder`: record the bench's bus into a Rerun .rrd file (needs the [twin] extra)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    from ...cli import add_config

    p = sub.add_parser("recorder", help="record every bus message into a Rerun .rrd (open with `rerun FILE`)")
    add_config(p)
    p.add_argument("--out", default="bench.rrd", help="the .rrd to write (a .jsonl of raw messages beside it)")
    p.set_defaults(func=cmd_recorder)


def cmd_recorder(args: argparse.Namespace) -> int:
    from ...shared.config import load_config
    from ...shared.errors import DeviceError
    from .recorder import Recorder

    try:
        import rerun  # noqa: F401
    except ImportError as exc:
        raise DeviceError("the recorder needs rerun-sdk: pip install 'rainbot[twin]'") from exc
    return Recorder(load_config(args.config), args.out).run()
