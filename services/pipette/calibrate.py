"""`rainbot-svc calibrate gravimetric`: statistics from a readings file, or the whole procedure (dispenses
weighed on the balance service) on the bench a config names or on a simulated one."""

from __future__ import annotations

import argparse
import contextlib
import tempfile
from pathlib import Path

from ...shared.errors import BadInput, DeviceError
from ...shared.jsonlog import file_stamp
from . import gravimetric as g
from .config import PipetteConfig


def register(sub: argparse._SubParsersAction) -> None:
    from ...cli import add_config, sim_speed

    cal = sub.add_parser("calibrate", help="pipette calibration")
    kinds = cal.add_subparsers(dest="kind", metavar="KIND", required=True)
    p = kinds.add_parser("gravimetric", help="accuracy and precision from weighed dispenses; fits the time correction",
                         description="Give READINGS.csv (header volume_ul,mass_mg, one row per weighed dispense), "
                         "or --bench to run the procedure on the bench --config names (its balance service "
                         "weighs), or --simulate to run it on a simulated bench and its simulated balance.")
    p.add_argument("readings", nargs="?", help="CSV with the header volume_ul,mass_mg")
    p.add_argument("--bench", action="store_true", help="dispense into the vessel on this bench's balance "
                   "(--config; its gantry, pipette and balance services running)")
    p.add_argument("--simulate", action="store_true", help="dispense onto the simulated bench's balance vessel")
    dens = p.add_mutually_exclusive_group()
    dens.add_argument("--density", type=float, help=f"mg/uL (default {g.DEFAULT_DENSITY}, or from --temperature)")
    dens.add_argument("--temperature", type=float, help="water temperature in C; the density is computed from it")
    p.add_argument("--out", help="write the statistics as CSV here")
    add_config(p)
    p.add_argument("--write-config", action="store_true",
                   help="write the fitted correction into the bench config given by --config")
    p.add_argument("--volumes", default="200,500,1000", help="with --bench/--simulate: nominal volumes in uL")
    p.add_argument("--replicates", type=int, default=10, help="with --bench/--simulate: dispenses per volume")
    p.add_argument("--source", default="water", help="with --bench: the labware the water is taken from")
    p.add_argument("--vessel", default="balance", help="with --bench: the labware on the balance's pan")
    p.add_argument("--speed", type=sim_speed, default=None,
                   help="with --simulate: the bench runs this fast (x real time; default: the simulator's own, x80)")
    p.add_argument("--seed", type=int, default=0, help="with --simulate: the simulated world's seed")
    p.add_argument("--keep", metavar="DIR", help="with --simulate: keep the simulated bench's files (readings.csv, "
                   "config, logs) in DIR; by default they go in a temporary folder removed at the end")
    p.add_argument("--speed-error", type=float, default=0.0,
                   help="with --simulate: the simulated plunger's speed error (fraction, e.g. -0.02)")
    p.set_defaults(func=cmd_gravimetric)


def cmd_gravimetric(args: argparse.Namespace) -> int:
    from ...shared.config import load_config

    if (args.simulate, args.bench, bool(args.readings)).count(True) != 1:
        raise BadInput("give READINGS.csv, --bench or --simulate (one of them)", field="readings")
    if args.bench and not args.config:
        raise BadInput("--bench needs --config BENCH.toml (the bench to weigh on)", field="config")
    if args.write_config and not args.config:
        raise BadInput("--write-config needs --config BENCH.toml (the file to update)", field="config")
    cfg = load_config(args.config) if args.config else None
    if args.density is not None:
        density = args.density
    elif args.temperature is not None or args.simulate:  # the simulated bench's water is at 20 C
        density = g.water_density(args.temperature if args.temperature is not None else 20.0)
    else:
        density = g.DEFAULT_DENSITY
    if args.simulate or args.bench:
        volumes = _volumes(args.volumes)
        if args.replicates < 2:
            raise BadInput(f"--replicates: at least 2 are needed for a sample SD, got {args.replicates}",
                           field="replicates")
    if args.bench:
        from ...lab import Lab

        with Lab.connect(cfg) as lab:
            readings = weigh_dispenses(lab, volumes, args.replicates, args.source, args.vessel)
        path = cfg.path(f"gravimetric-{file_stamp()}.csv")
        g.write_readings(readings, path)
        print(f"{len(readings)} dispenses weighed: readings in {path}")
    elif args.simulate:
        with contextlib.ExitStack() as stack:
            if args.keep:
                out_dir = Path(args.keep)
                out_dir.mkdir(parents=True, exist_ok=True)
            else:
                out_dir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="rainbot-gravimetric-")))
            readings = simulate(out_dir, volumes, args.replicates, args.speed, args.seed, args.speed_error,
                                calibration=PipetteConfig.of(cfg).calibration if cfg else None)
            g.write_readings(readings, out_dir / "readings.csv")
            where = f"readings in {out_dir / 'readings.csv'}" if args.keep else "(--keep DIR keeps the readings)"
            print(f"simulated bench: {len(readings)} dispenses weighed {where}")
    else:
        readings = g.read_readings(args.readings)
    prior = PipetteConfig.of(cfg).calibration if cfg else []
    stats = g.summarise(readings, density, prior)
    print(f"density {density:.5f} mg/uL")
    print(g.table(stats))
    if args.out:
        g.write_stats(stats, args.out)
        print(f"statistics written to {args.out}")
    points = g.fit_calibration(stats)
    print("fitted time correction: " + ", ".join(f"{p.nominal_ul:g} uL x{p.factor:.5f}" for p in points))
    if args.write_config:
        PipetteConfig.of(cfg).calibration = points
        cfg.save(args.config)
        print(f"written to {args.config} [pipette].calibration")
    return 0


def _volumes(text: str) -> list[float]:
    try:
        vols = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise BadInput(f"--volumes: {text!r} is not a comma-separated list of numbers", field="volumes") from None
    if not vols or any(not v > 0 for v in vols):
        raise BadInput(f"--volumes: need one or more volumes > 0, got {text!r}", field="volumes")
    return vols


def weigh_dispenses(lab, volumes: list[float], replicates: int, source: str = "water",
                    vessel: str = "balance") -> list[tuple[float, float]]:
    """The procedure: dispense `source` into the vessel on the balance (the balance service: a bench's
    own balance, real or simulated) and read the increase, per replicate."""
    if "balance" not in lab.alive():
        raise DeviceError("gravimetric calibration weighs on the balance service: add 'balance' to services and "
                          "set [balance] port in the bench config, and start it")
    readings = []
    # The transfers are the deck's: a live run of the run service (homed at its start), drawing from the source
    # and filling the balance's vessel alone.
    with lab.run.live("gravimetric calibration", touches=[source, vessel]) as run:
        for v in volumes:
            for _ in range(replicates):
                before = lab.call("balance", "weigh")["mass_mg"]
                run.do({"kind": "step", "step": {"kind": "transfer", "source": source, "destination": vessel,
                                                 "volume_ul": float(v)}})
                after = lab.call("balance", "weigh")["mass_mg"]
                readings.append((v, round(after - before, 2)))
    return readings


def simulate(out_dir: Path, volumes: list[float], replicates: int, speed: float | None, seed: int,
             speed_error: float = 0.0, calibration=None) -> list[tuple[float, float]]:
    """Bring up a simulated bench (router, bench, gantry, pipette) and weigh every dispense on its balance
    (`speed` None: the simulator's own)."""
    from ...shared.ports import free_port
    from ..bench.config import SimConfig
    from ..bench.harness import simulated_bench
    from ..bench.simconfig import sim_config

    cfg = sim_config(out_dir / "run", router_port=free_port(), speed=speed, seed=seed,
                     services=["gantry", "pipette", "balance", "run"])
    SimConfig.of(cfg).plunger_speed_error = speed_error
    if calibration:
        PipetteConfig.of(cfg).calibration = list(calibration)
    need = sum(volumes) * replicates
    with simulated_bench(cfg, out_dir) as (_sup, lab, _path):
        water = lab.deck.well("water")
        if water.volume_ul < need + 2000:
            raise BadInput(f"--volumes/--replicates: {need:.0f} uL is more water than the deck holds "
                           f"({water.volume_ul:.0f} uL)", field="replicates")
        return weigh_dispenses(lab, volumes, replicates)
