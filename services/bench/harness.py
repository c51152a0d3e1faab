"""The simulated bench as a harness for a job (the demo, calibration on the simulator, benchmarks, tests): every
process of a bench (router, simulator, services) brought up under the supervisor, ready, and stopped by PID on
the way out."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

from ...lab import Lab
from ...shared.config import BenchConfig
from ...up import Supervisor, bring_up, signals_held


@contextlib.contextmanager
def simulated_bench(cfg: BenchConfig, out_dir: Path, *, watch: bool = False, router: bool = True,
                    **supervisor_kw: object) -> Iterator[tuple[Supervisor, Lab, Path]]:
    """A whole simulated bench for a job (the demo, calibration, a test): cfg saved to out_dir/bench.toml,
    every process up and ready, logs in out_dir/logs; every process stopped by PID on the way out."""
    path = out_dir / "bench.toml"
    cfg.save(path)
    sup = Supervisor(path, log_dir=out_dir / "logs", **supervisor_kw)
    try:
        bring_up(cfg, path, sup, sim=True, router=router)
        with Lab.connect(cfg) as lab:
            if watch:
                sup.watch_health(lab)
            yield sup, lab, path
    finally:
        with signals_held():
            sup.stop_all()


@contextlib.contextmanager
def simulated_fleet(cfgs: list[BenchConfig], out_dir: Path) -> Iterator[list[tuple[Supervisor, Lab, Path]]]:
    """Several simulated benches on one router (the first cell's), each in out_dir/<cell>."""
    with contextlib.ExitStack() as stack:
        yield [stack.enter_context(simulated_bench(cfg, out_dir / cfg.cell, router=k == 0))
               for k, cfg in enumerate(cfgs)]
