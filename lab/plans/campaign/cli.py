"""`rainbot-svc ceid suggest` (stateless, any lab can drive it) and `rainbot-svc ceid campaign` (over the bus)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    from ....cli import add_config

    p = sub.add_parser("ceid", help="the CEID optimiser: suggest the next batch, or run a campaign")
    csub = p.add_subparsers(dest="ceid_command", required=True)
    s = csub.add_parser("suggest", help="print the next batch as CSV (header: the variables' names)")
    s.add_argument("--space", help="space TOML (default: the published 435-point space)")
    s.add_argument("--pool", help="candidate pool CSV instead of a space")
    s.add_argument("--mixture", action="store_true",
                   help="with --pool: the variables are volumes of mixed liquids (enables the proportion model)")
    s.add_argument("--observations", help="OBS.csv: variables, value, optional s415..s680 (missing = none yet)")
    s.add_argument("--target", help="TARGET.csv: one row of s415..s680 (enables the physics surrogate)")
    s.add_argument("--n", type=int, default=4)
    s.add_argument("--strategy", default="ceid", choices=["ceid", "random", "grid"])
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--n-init", type=int, default=8)
    s.add_argument("--objective", default="frechet", choices=["frechet", "l2", "linf"],
                   help="how OBS.csv's values were computed from the spectra (the model predicts the same)")
    s.set_defaults(func=cmd_suggest)

    c = csub.add_parser("campaign", help="run a campaign on the bench (CAMPAIGN.toml)")
    add_config(c)
    c.add_argument("campaign")
    c.add_argument("--out", default="campaign-out", help="output folder (log, CSV, PNG)")
    c.add_argument("--resume", help="campaign log to continue (observations kept, none repeated)")
    c.add_argument("--cells", help="run across these cells, comma-separated (a fleet: each cell's config is the "
                                   "one given, or CELL.toml or CELL/bench.toml beside its folder)")
    c.set_defaults(func=cmd_campaign)

    for verb, hlp in (("approve", "run the pending batch of an approve-mode campaign"),
                      ("reject", "discard the pending batch (its candidates are not proposed again)"),
                      ("edit", "replace one candidate of the pending batch"),
                      ("proposal", "show the pending batch")):
        v = csub.add_parser(verb, help=hlp)
        add_config(v)
        if verb == "edit":
            v.add_argument("--index", type=int, required=True, help="position in the batch, from 0")
            v.add_argument("--candidate", required=True, help="comma-separated values, e.g. 4,3,4,2")
        v.set_defaults(func=cmd_operator, verb=verb)


def cmd_suggest(args: argparse.Namespace) -> int:
    import csv

    from ....optimiser.observations import read_observations, read_target
    from ....optimiser.optimiser import Optimiser
    from ....optimiser.space import Space

    space = Space.pool(args.pool, args.mixture) if args.pool else Space.load(args.space)
    target = read_target(args.target) if args.target else None
    opt = Optimiser(space, args.strategy, args.seed, args.n_init, target=target, objective=args.objective)
    obs = read_observations(args.observations, space)
    opt.resume(obs)
    w = csv.writer(sys.stdout, lineterminator="\n")
    w.writerow(space.names)
    for cand in opt.ask(args.n):
        w.writerow(cand)
    return 0


def cmd_campaign(args: argparse.Namespace) -> int:
    """One campaign, on the bench of the config given or across --cells (a fleet of one, or of several)."""
    from ....shared.config import load_config
    from ... import Lab
    from .campaign import load_campaign
    from .coordinator import Campaign

    spec = load_campaign(args.campaign)
    log_path = Path(args.resume) if args.resume else Path(args.out) / "campaign.jsonl"
    cfgs = cell_configs(args.config, args.cells) if args.cells else [load_config(args.config)]
    labs = {cfg.cell: Lab.connect(cfg) for cfg in cfgs}
    try:
        camp = Campaign(labs, spec, args.out, log_path)
        print(camp.table_header, flush=True)
        state = camp.run(resume=bool(args.resume))
        csv_path, png = camp.write_results() if camp.trials else (None, None)
    finally:
        for lab in labs.values():
            lab.close()
    if camp.is_fleet:
        for cell, why in camp.lost.items():
            print(f"{cell}: given up ({why})", flush=True)
    if state != "done":
        cells = f" --cells {args.cells}" if args.cells else ""
        print(f"campaign {state} after {len(camp.trials)} observations; continue with: rainbot-svc ceid campaign "
              f"{args.campaign}{cells} --resume {log_path}", flush=True)
        return 130 if state == "interrupted" else 3  # interrupted: as Ctrl-C ends any command
    best = camp.best
    print(f"best {best.candidate} value {best.value:.4f} (trial {best.trial}"
          + (f", on {best.cell}" if camp.is_fleet else "") + f"); table {csv_path}; plot {png}")
    return 0


def cell_configs(config: str | None, cells: str) -> list:  # -> list[BenchConfig]
    """Each named cell's bench config: the one given (its cell), or CELL.toml / CELL/bench.toml beside it."""
    from ....cli import cell_names
    from ....shared.config import load_config
    from ....shared.errors import BadInput

    base = load_config(config)
    here = Path(base.base_dir)
    out = []
    for name in cell_names(cells):
        if name == base.cell:
            out.append(base)
            continue
        tried = [here / f"{name}.toml", here / name / "bench.toml", here.parent / name / "bench.toml"]
        found = next((p for p in tried if p.is_file()), None)
        if found is None:
            raise BadInput(f"--cells: no config for cell {name!r} (looked for {', '.join(map(str, tried))})",
                           field="cells")
        cfg = load_config(found)
        if cfg.cell != name:
            raise BadInput(f"--cells: {found} is cell {cfg.cell!r}, not {name!r}", field="cells")
        out.append(cfg)
    return out


def cmd_operator(args: argparse.Namespace) -> int:
    from ....cli import operator_call
    from .approval import parse_candidate

    extra: dict[str, object] = {}
    if args.verb == "edit":
        extra = {"index": args.index, "candidate": parse_candidate(args.candidate)}
    verb = "state" if args.verb == "proposal" else args.verb
    return operator_call(args.config, "ceid", verb, "no approve-mode campaign is live on this bench", **extra)
