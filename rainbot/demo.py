"""`rainbot-svc demo`: the whole bench simulated, the published campaign over the bus, its files."""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="simulated bench + the published closed-loop CEID campaign (target 4/3/4/2)")
    p.add_argument("--budget", type=int, default=24, help="experiments (default 24)")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--seed", type=int, default=0, help="fixes the simulated world and the optimiser")
    p.add_argument("--strategy", default="ceid", choices=["ceid", "random", "grid"])
    p.add_argument("--stop-noise", type=float, default=0.002,
                   help="stop early once no candidate left may beat the best by more than this (0: spend the budget)")
    p.add_argument("--speed", type=float, default=40.0, help="the simulated bench runs this many times real time")
    p.add_argument("--out", default="out/demo", help="output folder")
    p.set_defaults(func=cmd_demo)


def cmd_demo(args: argparse.Namespace) -> int:
    from .lab.engine import run_plan
    from .services.bench.simconfig import sim_config
    from .services.ceid.campaign import HEADER, CampaignPlan, CampaignSpec
    from .up import free_port, simulated_bench, start_console, start_twin

    t0 = time.monotonic()
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    log = out / "campaign.jsonl"
    log.unlink(missing_ok=True)  # a fresh campaign, not a resume
    cfg = sim_config(out / "run", router_port=free_port(), speed=args.speed, seed=args.seed)
    shutil.rmtree(cfg.path(cfg.state_dir), ignore_errors=True)  # a fresh simulated bench: no e-stop latches kept
    shutil.rmtree(out / "twin", ignore_errors=True)  # this demo's recording and bus log only
    print(f"rainbot demo: simulated bench at x{args.speed:g} time, logs in {out / 'logs'}", flush=True)
    with simulated_bench(cfg, out) as (sup, lab, _path):
        url = start_twin(sup, lab, out / "twin")
        if url:
            print(f"  twin: open {url}", flush=True)
        console = start_console(sup)
        if console:
            print(f"  console: open {console}   (E-STOP, pause and abort from any browser)", flush=True)
        print("  up: " + ", ".join(f"{c.name} (pid {c.proc.pid})" for c in sup.children), flush=True)
        spec = CampaignSpec(target_formulation=[4, 3, 4, 2], budget=args.budget, batch=args.batch,
                            seed=args.seed, strategy=args.strategy, stop_noise=args.stop_noise or None)
        camp = CampaignPlan(lab, spec, out)
        print(HEADER, flush=True)
        # Unattended: a failure stops the campaign (its log resumable) instead of waiting for an operator.
        run_plan(cfg, lab, camp, log, resume=False, subscribers=(_print_said,), wait_on_failure=False)
        csv_path, png = camp.write_results()
    best = camp.best
    print(f"\nbest formulation vR/vY/vB/vW = {'/'.join(map(str, best.candidate))}, distance {best.value:.4f}, "
          f"found at trial {best.trial} of {len(camp.trials)}")
    print(f"files: trajectory {csv_path}\n       plot {png}\n       log {log}")
    if url:
        print(f"       twin recording {out / 'twin' / 'bench.rrd'} (open it: rerun {out / 'twin' / 'bench.rrd'}); "
              f"every bus sample in {out / 'twin' / 'buslog'}")
    else:
        print("       (no twin recording: pip install 'rainbot[twin]')")
    print(f"       services' logs {out / 'logs'}")
    print(f"demo took {time.monotonic() - t0:.0f} s; every process it started has stopped.")
    return 0


def _print_said(doc: dict) -> None:
    """The campaign's own lines (the trial table), without the engine's progress bar."""
    if doc["kind"] == "say":
        print(doc["text"], flush=True)
