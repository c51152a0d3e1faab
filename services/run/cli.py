"""`rainbot-svc run-service` (the service), and its clients: `run PROTOCOL` (submit and follow), `run-ctl`
(pause, resume, abort, state of the run in hand), `queue` (the queue's verbs) and `deck` (the tracked deck)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

EXIT_STOPPED = 3  # a run that ended short (aborted, failed, removed): its log resumable where it says so
EXIT_RYB = 4  # done, but its RYB check failed
FOLLOW_QUIET_S = 60.0  # how long a follower waits for a run service that stopped answering


def register(sub: argparse._SubParsersAction) -> None:
    from ...cli import add_config, add_service

    add_service(sub, "run")

    p = sub.add_parser("run", help="submit a protocol to the cell's run service and follow it (--dry-run: check it "
                       "against the deck as it is now)")
    add_config(p)
    p.add_argument("protocol", help="a protocol file (TOML, or Python with def run(lab): docs/protocols.md), or the "
                   "name of one shipped with rainbot: " + ", ".join(shipped_protocols()))
    p.add_argument("--dry-run", action="store_true", help="simulate against the deck only: volumes, tips, duration")
    p.add_argument("--resume", metavar="RUN", help="continue the run this log (or item id) records: no step repeated")
    p.add_argument("--log", help="the run log to write, on the run service's host (default: runs/<protocol>-<time>"
                   "-<item>.jsonl beside the bench config)")
    p.add_argument("--detach", action="store_true", help="submit and return at once (run-ctl and status show it)")
    p.set_defaults(func=cmd_run)

    c = sub.add_parser("run-ctl", help="operator control of the run in hand: pause, resume, abort, state")
    add_config(c)
    c.add_argument("verb", choices=["pause", "resume", "abort", "state"],
                   help="pause at the next step boundary, resume, abort (the log stays resumable), or show the state; "
                        "prints the state the command led to, and exits 2 with the reason if it was refused")
    c.add_argument("--wait", type=float, default=0.0, metavar="SECONDS",
                   help="wait up to SECONDS for a run to be live (one just submitted)")
    c.set_defaults(func=cmd_ctl)

    q = sub.add_parser("queue", help="the run service's queue: list it, remove, move or clear runs, hold or start it, "
                       "the history of what ran")
    add_config(q)
    q.add_argument("verb", nargs="?", default="list", choices=["list", "remove", "move", "clear", "hold", "start",
                                                               "history"],
                   help="list (default); remove ITEM; move ITEM --to N (0: next); clear (every queued run); hold (no "
                        "next run starts); start [ITEM] (the queue runs again, ITEM next); history")
    q.add_argument("item", nargs="?", help="a queued run's item id (remove, move, start)")
    q.add_argument("--to", type=int, help="with move: the place in the queue, from 0")
    q.add_argument("--limit", type=int, default=20, help="with history: how many")
    q.set_defaults(func=cmd_queue)

    d = sub.add_parser("deck", help="the tracked deck as it is now (tips left, volumes); refill-tips, reset or reload "
                       "it (the run service's verbs: it is the deck's one writer)")
    add_config(d)
    d.add_argument("action", nargs="?", choices=["show", "refill-tips", "reset", "reload"], default="show",
                   help="refill-tips after loading fresh racks; reset after refilling everything as the deck file "
                        "says; reload after editing the deck file")
    d.add_argument("--rack", help="with refill-tips: only this rack")
    d.set_defaults(func=cmd_deck)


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


def _connect(config: Any, offline_ok: bool) -> Any:
    """A lab on the bus; None when there is no router and `offline_ok` (a dry run reads the deck files)."""
    from ...lab import Lab
    from ...shared.errors import NotAlive

    try:
        return Lab.connect(config)
    except NotAlive:
        if offline_ok:
            return None
        raise


def cmd_run(args: argparse.Namespace) -> int:
    from ...lab.plans.protocol import plan
    from ...lab.plans.protocol.protocol import load_protocol
    from ...lab.plans.protocol.python import load_python_protocol
    from ...shared.clock import Clock
    from ...shared.config import load_config
    from ..gantry.config import bench_deck

    path = resolve_protocol(args.protocol)
    cfg = load_config(args.config)
    lab = _connect(cfg, offline_ok=args.dry_run)
    try:
        if lab is not None and not args.dry_run:
            lab.run.require()
        deck = lab.deck if lab is not None else bench_deck(cfg)
        resume = str(Path(args.resume).resolve()) if args.resume and Path(args.resume).exists() else args.resume
        if path.suffix == ".py":
            # A Python protocol is listed against the deck its run started with, to continue it (what it reads
            # of the deck then is what it read then); a new run against the deck as it is now.
            listed = deck
            if resume and lab is not None:
                listed = deck.clone()
                listed.restore(lab.call("run", "log", item=resume)["start"]["deck"])
            proto, digest = load_python_protocol(path, listed)
        else:
            proto, digest = load_protocol(path)
        dry = plan.dry_run(proto, deck, cfg)
        if args.dry_run or (dry.problems and not resume):
            where = "the run service's deck" if lab is not None and deck.frozen and "run service" in deck.source \
                else f"{cfg.deck} and its deck-state file"
            print(f"{proto.name}: {len(proto.steps)} steps (dry run against {where})")
            print(plan.describe(dry, proto.vessel, Clock.of(cfg)))
            for prob in dry.problems:
                print(f"PROBLEM {prob}")
            if dry.problems:
                print(f"{len(dry.problems)} problem(s): nothing runs")
                return 2
            return 0
        assert lab is not None
        return _submit_and_follow(lab, proto, digest, path, args, resume)
    finally:
        if lab is not None:
            lab.close()


def _submit_and_follow(lab: Any, proto: Any, digest: str, path: Path, args: argparse.Namespace,
                       resume: str | None) -> int:
    from ...lab.engine import Terminal
    from .client import Docs

    terminal = Terminal()
    docs = Docs(lab, terminal) if not args.detach else None  # listening before the run can start
    try:
        log = str(Path(args.log).resolve()) if args.log else None
        res = lab.run.submit(proto.model_dump(mode="json"), digest, source=str(path), log=log, resume=resume)
        item = res["item"]
        where = "next" if res["position"] == 0 else f"at place {res['position'] + 1} in the queue"
        print(f"{proto.name}: queued {where} as {item}; run log {res['log']} (resume with --resume {res['log']})",
              flush=True)
        if args.detach:
            print("  it runs in the run service: rainbot-svc run-ctl state | pause | abort; rainbot-svc queue",
                  flush=True)
            return 0
        assert docs is not None
        docs.follow(item)
        try:
            ended = _follow(lab, item)
        except KeyboardInterrupt:
            print(f"\nstopped following; run {item} goes on in the run service (rainbot-svc run-ctl state | pause "
                  "| abort; rainbot-svc queue)", flush=True)
            return 130
    finally:
        if docs is not None:
            docs.close()
    return exit_code(ended)


def _follow(lab: Any, item: str) -> dict[str, Any]:
    """Until the run has ended: how it ended (the terminal prints what it says meanwhile). A run service that
    stops answering holds the run where it stands: said, after a while, and the follower ends (exit 2)."""
    from ...shared.errors import CommandTimeout, NotAlive

    quiet_since = None
    while True:
        try:
            it = lab.run.item(item)
        except (NotAlive, CommandTimeout):
            quiet_since = quiet_since or time.monotonic()
            if time.monotonic() - quiet_since > FOLLOW_QUIET_S:
                raise NotAlive(f"the run service has not answered for {FOLLOW_QUIET_S:g} s: it holds run {item} where "
                               "it stands (rainbot-svc queue shows it once the service is back)") from None
            time.sleep(1.0)
            continue
        quiet_since = None
        if it["state"] not in ("queued", "running"):
            return it
        time.sleep(0.3)


def exit_code(item: dict[str, Any]) -> int:
    """0 done (and its RYB check passed), 3 ended short (the log resumable), 4 done but the check failed: from how
    the run service says the run ended, its RYB check read from the run's log there."""
    if item["state"] != "done":
        why = item.get("error") or item.get("note")
        if why:
            print(f"the run {item['state']}: {why}", flush=True)
        return EXIT_STOPPED
    ryb = item.get("ryb")
    return EXIT_RYB if ryb is not None and not ryb["passed"] else 0


def cmd_ctl(args: argparse.Namespace) -> int:
    from ...lab.states import LIVE
    from ...shared.errors import NotAlive

    lab = _connect(args.config, offline_ok=False)
    with lab:
        deadline = time.monotonic() + max(0.0, args.wait)
        while True:
            st = lab.run.state() if "run" in lab.alive() else None
            if st is not None and (args.verb == "state" or st.get("state") in LIVE):
                break
            if time.monotonic() >= deadline:
                if st is None:
                    raise NotAlive(f"no run service on cell {lab.config.cell!r}" +
                                   (f" (waited {args.wait:g} s)" if args.wait else ""))
                if args.verb != "state":
                    raise NotAlive("no protocol run is live on this bench" +
                                   (f" (waited {args.wait:g} s)" if args.wait else ""))
                break
            time.sleep(0.2)
        out = st if args.verb == "state" else lab.call("run", args.verb, timeout=10.0)
    print(", ".join(f"{k}={v}" for k, v in out.items() if v not in (None, "", []) and k not in ("queue", "last")))
    return 0


def _line(it: dict[str, Any]) -> str:
    why = it.get("error") or it.get("note") or ""
    return (f"  {it['item']}  {it['state']:8s} {it['kind']:8s} {it['name']}" + (f"  ({why})" if why else "")
            + (f"  log {it['log']}" if it.get("log") else ""))


def cmd_queue(args: argparse.Namespace) -> int:
    from ...shared.errors import BadInput

    needs_item = {"remove", "move"}
    if args.verb in needs_item and not args.item:
        raise BadInput(f"ITEM: {args.verb} needs the queued run's item id (rainbot-svc queue lists them)", field="item")
    if args.verb == "move" and args.to is None:
        raise BadInput("--to: move needs the place to move it to (0: next)", field="to")
    with _connect(args.config, offline_ok=False) as lab:
        lab.run.require()
        if args.verb == "list":
            q = lab.call("run", "queue")
            run = q["run"]
            cur = q["current"]
            print(f"in hand: {run['plan']} ({run['state']}, step {run['step']}/{run['steps']}) item {cur['item']}"
                  if cur else "in hand: nothing")
            print(f"queue{' (held: rainbot-svc queue start)' if q['held'] else ''}: "
                  + ("empty" if not q["queue"] else ""))
            for it in q["queue"]:
                print(_line(it))
            if q["history"]:
                print("ended:")
                for it in q["history"]:
                    print(_line(it))
            return 0
        if args.verb == "history":
            for it in lab.call("run", "history", limit=args.limit)["history"]:
                print(_line(it))
            return 0
        verb_args: dict[str, Any] = {}
        if args.verb in ("remove", "move") or (args.verb == "start" and args.item):
            verb_args["item"] = args.item
        if args.verb == "move":
            verb_args["to"] = args.to
        out = lab.call("run", args.verb, **verb_args)
    print(", ".join(f"{k}={v}" for k, v in out.items() if not isinstance(v, (list, dict))) or "done")
    return 0


def cmd_deck(args: argparse.Namespace) -> int:
    """The deck as its owner (the run service) has it; a change is its verb (nothing else writes the deck)."""
    from ...shared.config import load_config
    from ...shared.errors import NotAlive
    from ..gantry.config import bench_deck

    cfg = load_config(args.config)
    lab = _connect(cfg, offline_ok=args.action == "show")
    try:
        alive = lab is not None and "run" in lab.alive()
        if args.action != "show":
            if not alive:
                raise NotAlive(f"no run service on cell {cfg.cell!r}: the deck is its to change (rainbot-svc up starts "
                               "it, or rainbot-svc run-service -c BENCH.toml)")
            done = lab.run.deck(args.action, args.rack)
            if args.action == "refill-tips":
                print(f"{done['freed']} tips fresh again, {done['tips_left']} left"
                      + (" (the run in hand booked it in its log)" if done.get("run") else ""))
            elif args.action == "reset":
                print(f"the deck is as its file says: every rack full ({done['tips_left']} tips)"
                      + (f"; the stopped runs {', '.join(done['ended'])} can no longer be resumed" if done["ended"]
                         else ""))
            else:
                print("the deck file was read again")
            lab.reload_deck()
        deck = lab.deck if alive else bench_deck(cfg)
        if not alive:
            print(f"(no run service on cell {cfg.cell!r}: the deck as its files say)", file=sys.stderr)
        for r in (r.name for r in deck.of_kind("tiprack")):
            wells = deck.wells[r]
            left = sum(1 for w in wells.values() if w.ref not in deck.used_tips)
            print(f"{r}: {left} of {len(wells)} tips left")
        for w in deck.all_wells():
            if w.contents:
                print(f"{w.ref}: " + ", ".join(f"{k} {v:.0f} uL" for k, v in w.contents.items()))
    finally:
        if lab is not None:
            lab.close()
    return 0
