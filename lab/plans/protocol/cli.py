"""`rainbot-svc run PROTOCOL.toml` and `rainbot-svc run-ctl pause|resume|abort`."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from ....services.gantry.config import bench_deck


def register(sub: argparse._SubParsersAction) -> None:
    from ....cli import add_config

    p = sub.add_parser("run", help="run a protocol file on the bench (--dry-run: check it against the deck)")
    add_config(p)
    p.add_argument("protocol", help="a protocol file (TOML, or Python with def run(lab): docs/protocols.md), or the "
                   "name of one shipped with rainbot: " + ", ".join(shipped_protocols()))
    p.add_argument("--dry-run", action="store_true", help="simulate against the deck only: volumes, tips, duration")
    p.add_argument("--resume", metavar="RUNLOG", help="continue the run this log records (no step repeated)")
    p.add_argument("--log", help="run log to write (default: runs/<protocol file name>-<time>.jsonl beside the "
                   "bench config)")
    p.set_defaults(func=cmd_run)

    c = sub.add_parser("run-ctl", help="operator control of a protocol run: pause, resume, abort, state")
    add_config(c)
    c.add_argument("verb", choices=["pause", "resume", "abort", "state"],
                   help="pause at the next step boundary, resume, abort (the log stays resumable), or show the state; "
                        "prints the state the command led to, and exits 2 with the reason if it was refused")
    c.add_argument("--wait", type=float, default=0.0, metavar="SECONDS",
                   help="wait up to SECONDS for a run to be live (one just started)")
    c.set_defaults(func=cmd_ctl)


def shipped_protocols() -> list[str]:
    from importlib import resources

    return sorted(f.name.removesuffix(".toml") for f in (resources.files("rainbot.lab.plans.protocol") / "protocols")
                  .iterdir() if f.name.endswith(".toml"))


def resolve_protocol(name: str) -> Path:
    """A path, or the name of a protocol shipped with rainbot (lab/plans/protocol/protocols/<name>.toml)."""
    from importlib import resources

    path = Path(name)
    if path.exists() or path.suffix in (".toml", ".py"):
        return path
    return Path(str(resources.files("rainbot.lab.plans.protocol") / "protocols" / f"{name}.toml"))


def cmd_run(args: argparse.Namespace) -> int:
    from ....shared.clock import Clock
    from ....shared.config import load_config
    from . import plan
    from .protocol import load_protocol
    from .python import load_python_protocol

    path = resolve_protocol(args.protocol)
    cfg = load_config(args.config)
    deck = bench_deck(cfg)
    proto, digest = load_python_protocol(path, deck) if path.suffix == ".py" else load_protocol(path)
    dry = plan.dry_run(proto, deck, cfg)
    if args.dry_run or (dry.problems and not args.resume):
        print(f"{proto.name}: {len(proto.steps)} steps (dry run against {cfg.deck})")
        print(plan.describe(dry, proto.vessel, Clock.of(cfg)))
        for prob in dry.problems:
            print(f"PROBLEM {prob}")
        if dry.problems:
            print(f"{len(dry.problems)} problem(s): nothing runs")
            return 2
        return 0
    default_log = cfg.path("runs") / f"{path.stem}-{time.strftime('%Y%m%d-%H%M%S')}.jsonl"
    log_path = Path(args.resume or args.log or default_log)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    print(f"{proto.name}: run log {log_path} (resume with --resume {log_path})", flush=True)
    return _run(cfg, proto, digest, log_path, resume=bool(args.resume))


def _run(cfg, proto, digest, log_path: Path, resume: bool) -> int:
    from ... import Lab
    from ...engine import Terminal, run_plan
    from .runner import ProtocolPlan, RybVerdict, exit_code

    terminal = Terminal()
    verdict = RybVerdict(proto.ryb_tolerance_pp, say=lambda text: terminal({"kind": "say", "text": text}))
    with Lab.connect(cfg) as lab:
        state = run_plan(cfg, lab, ProtocolPlan(cfg, lab, proto, digest), log_path, resume,
                         subscribers=(terminal, verdict))
    return exit_code(state, log_path, proto.ryb_tolerance_pp)


def cmd_ctl(args: argparse.Namespace) -> int:
    from ....cli import operator_call

    return operator_call(args.config, "run", args.verb, "no protocol run is live on this bench", wait=args.wait)
