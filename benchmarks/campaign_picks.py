"""Twelve campaigns, each on a fresh simulated bench (x40, the world's seed 0): the candidates each picks and
the distances it measures, written as JSON, so that a change to how a campaign is coordinated can be shown
to pick and measure the same (three targets x two strategies x two optimiser seeds; six experiments in
batches of two). The campaign is run as a user runs it: `rainbot-svc ceid campaign FILE -c bench.toml`.

    python benchmarks/campaign_picks.py --out before.json      # on the old code
    python benchmarks/campaign_picks.py --out after.json       # on the new
    python benchmarks/campaign_picks.py --compare before.json after.json
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("RERUN_ANALYTICS", "0")

from rainbot.services.bench.harness import simulated_bench
from rainbot.services.bench.simconfig import sim_config
from rainbot.shared.ports import free_port

TARGETS = ([4, 3, 4, 2], [2, 5, 3, 3], [6, 2, 1, 2])
STRATEGIES = ("ceid", "random")
SEEDS = (0, 1)
SPEC = {"budget": 6, "batch": 2, "n_init": 2, "readings": 3, "stir_s": 5.0, "rinse_ul": 1000.0}


def campaign(tmp: Path, target: list[int], strategy: str, seed: int) -> dict:
    """One campaign on a fresh simulated bench: its trials (candidate, value) and its exit code."""
    spec = tmp / "campaign.toml"
    spec.write_text("\n".join(f"{k} = {json.dumps(v)}" for k, v in
                              {"target_formulation": target, "strategy": strategy, "seed": seed, **SPEC}.items()))
    cfg = sim_config(tmp / "run", router_port=free_port(), speed=40.0, seed=0)
    with simulated_bench(cfg, tmp) as (_sup, _lab, path):
        t0 = time.monotonic()
        run = subprocess.run([sys.executable, "-m", "rainbot", "ceid", "campaign", str(spec), "-c", str(path),
                              "--out", str(tmp / "out")], capture_output=True, text=True, timeout=900,
                             stdin=subprocess.DEVNULL)
        wall = time.monotonic() - t0
    with (tmp / "out" / "trajectory.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    return {"target": target, "strategy": strategy, "seed": seed, "rc": run.returncode, "wall_s": round(wall, 1),
            "picks": [[int(r[k]) for k in ("vR", "vY", "vB", "vW")] for r in rows],
            "values": [float(r["value"]) for r in rows]}


def compare(a_path: str, b_path: str) -> int:
    a, b = (json.loads(Path(p).read_text()) for p in (a_path, b_path))
    same = 0
    for x, y in zip(a, b, strict=True):
        name = f"{'/'.join(map(str, x['target']))} {x['strategy']} seed {x['seed']}"
        dv = max((abs(u - v) for u, v in zip(x["values"], y["values"], strict=True)), default=0.0)
        ok = x["picks"] == y["picks"] and x["rc"] == y["rc"] == 0
        same += ok
        print(f"{name:24s} picks {'identical' if ok else 'DIFFER'}; largest value difference {dv:.2e}; "
              f"wall {x['wall_s']:.0f} s / {y['wall_s']:.0f} s")
    print(f"{same} of {len(a)} campaigns pick the same candidates")
    return 0 if same == len(a) else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", help="write the twelve campaigns' picks here (JSON)")
    ap.add_argument("--compare", nargs=2, metavar=("A", "B"))
    ap.add_argument("--only", metavar="T/STRATEGY/SEED", help="one of the twelve, e.g. 6,2,1,2/ceid/0: how much "
                    "it varies from run to run (the simulated bench is not bit-reproducible)")
    ap.add_argument("--repeat", type=int, default=1)
    a = ap.parse_args()
    if a.compare:
        return compare(*a.compare)
    if not a.out:
        ap.error("--out FILE or --compare A B")
    runs = list(itertools.product(TARGETS, STRATEGIES, SEEDS))
    if a.only:
        t, strategy, seed = a.only.split("/")
        runs = [([int(x) for x in t.split(",")], strategy, int(seed))]
    results = []
    for target, strategy, seed in runs * a.repeat:
        with tempfile.TemporaryDirectory(prefix="rainbot-picks-") as tmp:
            r = campaign(Path(tmp), target, strategy, seed)
        print(f"{'/'.join(map(str, target))} {strategy} seed {seed}: rc {r['rc']}, {r['wall_s']:.0f} s, "
              f"picks {' '.join('/'.join(map(str, p)) for p in r['picks'])}", flush=True)
        results.append(r)
    Path(a.out).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
