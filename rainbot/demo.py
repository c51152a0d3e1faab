"""`rainbot-svc demo`: the whole bench simulated, the published campaign over the bus, its files."""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:
    from .cli import sim_speed

    p = sub.add_parser("demo", help="simulated bench + the published closed-loop CEID campaign (target 4/3/4/2)")
    p.add_argument("--budget", type=int, default=24, help="experiments (default 24)")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--seed", type=int, default=0, help="fixes the simulated world and the optimiser")
    p.add_argument("--strategy", default="ceid", choices=["ceid", "random", "grid"])
    p.add_argument("--stop-noise", type=float, default=0.002,
                   help="stop early once no candidate left may beat the best by more than this (0: spend the budget)")
    p.add_argument("--speed", type=sim_speed, default=None,
                   help="the simulated benches run this many times real time (default: the simulator's own, x80)")
    p.add_argument("--cells", type=int, default=1, metavar="N",
                   help="run the campaign across N simulated benches (1-16), each its own optics and pipette")
    p.add_argument("--out", default="out/demo", help="output folder")
    p.set_defaults(func=cmd_demo)


def cmd_demo(args: argparse.Namespace) -> int:
    from .services.bench.harness import simulated_bench
    from .services.bench.simconfig import sim_config
    from .shared.ports import free_port
    from .up import start_console, start_twin

    if not 1 <= args.cells <= 16:
        from .shared.errors import BadInput

        raise BadInput(f"--cells: {args.cells} is not 1-16", field="cells")
    if args.cells > 1:
        return _fleet_demo(args)
    t0 = time.monotonic()
    out, log = _fresh(args)
    cfg = sim_config(out / "run", router_port=free_port(), speed=args.speed, seed=args.seed)
    shutil.rmtree(cfg.path(cfg.state_dir), ignore_errors=True)  # a fresh simulated bench: no e-stop latches kept
    print(f"rainbot demo: simulated bench at x{cfg.clock.scale:g} time, logs in {out / 'logs'}", flush=True)
    with simulated_bench(cfg, out) as (sup, lab, _path):
        url = start_twin(sup, lab, out / "twin")
        if url:
            print(f"  twin: open {url}", flush=True)
        console = start_console(sup, lab)
        if console:
            print(f"  console: open {console}   (E-STOP, pause and abort from any browser)", flush=True)
        print("  up: " + ", ".join(f"{c.name} (pid {c.proc.pid})" for c in sup.children), flush=True)
        state, camp, files = _campaign(args, {cfg.cell: lab}, out, log)
    if url:
        files.append(f"twin recording {out / 'twin' / 'bench.rrd'} (open it: rerun {out / 'twin' / 'bench.rrd'}); "
                     f"every bus sample in {out / 'twin' / 'buslog'}")
    else:
        files.append("(no twin recording: pip install 'rainbot[twin]')")
    return _report(state, camp, [*files, f"services' logs {out / 'logs'}"], t0)


def _campaign(args: argparse.Namespace, labs: dict, out: Path, log: Path) -> tuple[str, Any, list[str]]:
    """The published campaign on the simulated cells, unattended (a failure ends a cell's part, the log
    resumable, rather than waiting for an operator): its end state, the campaign, the files it wrote."""
    from .lab.plans.campaign.coordinator import Campaign

    camp = Campaign(labs, _spec(args), out, log, wait_on_failure=False)
    print(camp.table_header, flush=True)
    state = camp.run()
    if not camp.trials:
        return state, camp, []
    csv_path, png = camp.write_results()
    return state, camp, [f"trajectory {csv_path}", f"plot {png}",
                         f"log {log}" + (" (which cell measured what)" if camp.is_fleet else "")]


def _report(state: str, camp: Any, files: list[str], t0: float) -> int:
    """What the demo found, where its files are, how long it took."""
    if state == "interrupted":  # Ctrl-C or a stop signal: every process stopped, as for any command
        print(f"\nthe campaign was interrupted after {len(camp.trials)} observations; log {camp.log.path}")
        return 130
    if not camp.trials:
        print(f"\nthe campaign {state} before any observation; log {camp.log.path}")
        return 3
    best, fleet = camp.best, camp.is_fleet
    print(f"\nbest formulation vR/vY/vB/vW = {'/'.join(map(str, best.candidate))}, distance {best.value:.4f}, "
          f"found at trial {best.trial} of {len(camp.trials)}" + (f" on {best.cell}" if fleet else ""))
    for cell, why in camp.lost.items():
        print(f"  {cell} was given up: {why}")
    print("files: " + "\n       ".join(files))
    print(f"demo took {time.monotonic() - t0:.0f} s; every process it started has stopped.")
    return 0 if state == "done" else 3


def _fresh(args: argparse.Namespace) -> tuple[Path, Path]:
    """The output folder, without an earlier campaign log (a fresh campaign, not a resume) or recording."""
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    log = out / "campaign.jsonl"
    log.unlink(missing_ok=True)
    shutil.rmtree(out / "twin", ignore_errors=True)  # this demo's recording and bus log only
    return out, log


def _spec(args: argparse.Namespace):  # -> CampaignSpec
    """The published campaign: target 4/3/4/2, as the command line shapes it."""
    from .lab.plans.campaign.campaign import CampaignSpec

    return CampaignSpec(target_formulation=[4, 3, 4, 2], budget=args.budget, batch=args.batch, seed=args.seed,
                        strategy=args.strategy, stop_noise=args.stop_noise or None)


def _fleet_demo(args: argparse.Namespace) -> int:
    """The same campaign across N simulated cells on one router, one twin and one console for all."""
    from .services.bench.harness import simulated_fleet
    from .services.bench.simconfig import fleet_configs
    from .shared.ports import free_port
    from .up import start_console, start_twin

    t0 = time.monotonic()
    out, log = _fresh(args)
    shutil.rmtree(out / "run", ignore_errors=True)  # fresh simulated benches: no latches or deck state kept
    cfgs = fleet_configs(out / "run", args.cells, free_port(), speed=args.speed)
    cells = [c.cell for c in cfgs]
    print(f"rainbot demo: {args.cells} simulated benches at x{cfgs[0].clock.scale:g} time, logs in {out}/<cell>/logs",
          flush=True)
    with simulated_fleet(cfgs, out) as benches:
        sup, lab, _path = benches[0]
        url = start_twin(sup, lab, out / "twin", cells=cells)
        if url:
            print(f"  twin: open {url}   (an overview and a tab per cell)", flush=True)
        console = start_console(sup, lab, cells=cells)
        if console:
            print(f"  console: open {console}   (a panel per cell; E-STOP stops every cell)", flush=True)
        state, camp, files = _campaign(args, {b[1].config.cell: b[1] for b in benches}, out, log)
    if url:
        files.append(f"twin recording {out / 'twin' / 'bench.rrd'}; each cell's bus log in {out / 'twin' / 'buslog'}")
    return _report(state, camp, files, t0)
