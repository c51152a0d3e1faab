"""A fleet of simulated benches on one loopback router (rainbot-svc up's fleet_configs: each cell its own seed,
pipette speed error, LED shift and dye bottles).

1. The same campaign (24 experiments, batches of 4, 8 initial, no early stop) on 1 cell and on 4 cells,
   same seed and targets: wall time from the first command to the last observation, the ratio, and
   whether the best found is the target formulation (or an optical twin: the same proportions).
2. The bus during the 4-cell runs: messages and bytes per second per cell by stream (a subscriber on
   rainbot/**), and the CEID process's CPU per cell (this process runs the campaign).
3. Cells that differ: two cells measure the same formulations; the Frechet distance between their
   readings as read, and once the second is corrected by the common reference (4/3/4/2).
4. The router under 16 cells' worth of that traffic from a bounded generator on loopback (a fresh router
   process, one subscriber that counts everything): the router's CPU (from /proc), and none lost.

    .venv/bin/python benchmarks/fleet.py --targets 3
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from collections import Counter
from fractions import Fraction
from math import gcd
from pathlib import Path

os.environ.setdefault("RERUN_ANALYTICS", "0")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rainbot.lab.plans.campaign.campaign import CampaignSpec
from rainbot.lab.plans.campaign.coordinator import Campaign
from rainbot.services.bench.harness import simulated_fleet
from rainbot.services.bench.simconfig import fleet_configs
from rainbot.shared.ports import free_port

TARGETS = [[4, 3, 4, 2], [2, 5, 3, 3], [6, 2, 1, 2], [1, 3, 5, 2], [3, 3, 2, 4]]
SPEED = 20.0
CLK = os.sysconf("SC_CLK_TCK")


def proportions(c: list[int] | tuple[int, ...]) -> tuple[Fraction, ...]:
    g = gcd(*c) or 1
    return tuple(Fraction(v, g) for v in c)


def stream(key: str) -> str:
    parts = key.split("/")[2:]
    return "/".join(parts[:2]) if parts else key


def campaign(cells: int, target: list[int], seed: int, out: Path) -> dict:
    cfgs = fleet_configs(out / "run", cells, free_port(), speed=SPEED)
    counts: Counter = Counter()
    nbytes: Counter = Counter()
    with simulated_fleet(cfgs, out) as benches:
        labs = {b[1].config.cell: b[1] for b in benches}
        lab0 = benches[0][1]

        def count(sample) -> None:
            k = str(sample.key_expr)
            where = (k.split("/")[1], stream(k))
            counts[where] += 1
            nbytes[where] += len(sample.payload.to_bytes())

        sub = lab0.session.declare_subscriber("rainbot/**", count)
        spec = CampaignSpec(target_formulation=target, budget=24, batch=4, n_init=8, seed=seed)
        fleet = Campaign(labs, spec, out, out / "campaign.jsonl", say=lambda _t: None)
        cpu0, t0 = time.process_time(), time.monotonic()
        state = fleet.run()
        wall, cpu = time.monotonic() - t0, time.process_time() - cpu0
        sub.undeclare()
    best = fleet.best
    return {"state": state, "wall": wall, "cpu": cpu, "trials": len(fleet.trials), "lost": fleet.lost,
            "hit": proportions(best.candidate) == proportions(target), "best": best.candidate,
            "counts": counts, "bytes": nbytes}


def rates(runs: list[dict]) -> dict[str, tuple[float, float]]:
    """Messages/s and bytes/s per cell, by stream, averaged over the runs' cells."""
    per: Counter = Counter()
    per_b: Counter = Counter()
    cell_seconds = 0.0
    for r in runs:
        cells = {c for c, _ in r["counts"]}
        cell_seconds += r["wall"] * len(cells)
        for (_c, s), n in r["counts"].items():
            per[s] += n
            per_b[s] += r["bytes"][(_c, s)]
    return {s: (per[s] / cell_seconds, per_b[s] / cell_seconds) for s in per}


BIAS_FORMULATIONS = [(4, 4, 3, 2), (2, 5, 3, 3), (1, 1, 5, 5), (6, 2, 1, 2)]


def bias(out: Path) -> dict:
    from tests.support.cells import cross_cell_distances

    with simulated_fleet(fleet_configs(out / "run", 2, free_port(), speed=SPEED), out) as benches:
        one, two = benches[0][1], benches[1][1]
        one.gantry.home()
        two.gantry.home()
        return cross_cell_distances(one, two, (4, 3, 4, 2), BIAS_FORMULATIONS)


def proc_cpu(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK


def router_load(per_cell: dict[str, tuple[float, float]], cells: int, seconds: float) -> dict:
    """A fresh router; `cells` cells' worth of each stream's rate and size put by one bounded generator per
    cell; one subscriber counts what arrives."""
    import subprocess

    import zenoh
    from rainbot.shared.bus import open_session
    from rainbot.shared.config import ZenohConfig

    from tests.conftest import port_open, wait_for

    port = free_port()
    router = subprocess.Popen([sys.executable, "-m", "rainbot", "router", "--listen", f"tcp/127.0.0.1:{port}"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
    try:
        wait_for(port_open(f"tcp/127.0.0.1:{port}"), 20, "router")
        zc = ZenohConfig(connect=[f"tcp/127.0.0.1:{port}"])
        rx, tx = open_session(zc), open_session(zc)
        got = Counter()
        sub = rx.declare_subscriber("rainbot/**", lambda s: got.update([1]))
        time.sleep(0.5)
        pubs = {(c, s): tx.declare_publisher(f"rainbot/load{c}/{s}",
                                             congestion_control=zenoh.CongestionControl.BLOCK)
                for c in range(cells) for s in per_cell}
        sent = Counter()
        stop = time.monotonic() + seconds
        cpu0 = proc_cpu(router.pid)
        t0 = time.monotonic()

        def cell_gen(c: int) -> None:
            # Each stream at its own rate, its messages of its mean size; bounded in time and count.
            due = {s: t0 for s in per_cell}
            while (now := time.monotonic()) < stop and sent[c] < 10_000_000:
                for s, (hz, bps) in per_cell.items():
                    if hz > 0 and now >= due[s]:
                        pubs[(c, s)].put(b"x" * max(1, int(bps / hz)))
                        sent[c] += 1
                        due[s] += 1.0 / hz
                time.sleep(0.002)

        threads = [threading.Thread(target=cell_gen, args=(c,)) for c in range(cells)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        elapsed = time.monotonic() - t0
        time.sleep(1.0)
        cpu = proc_cpu(router.pid) - cpu0
        sub.undeclare()
        rx.close()
        tx.close()
        return {"sent": sum(sent.values()), "got": got[1], "rate": sum(sent.values()) / elapsed,
                "router_cpu": cpu / elapsed}
    finally:
        router.terminate()
        router.wait(timeout=10)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--targets", type=int, default=3)
    ap.add_argument("--load-cells", type=int, default=16)
    ap.add_argument("--load-s", type=float, default=20.0)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="rainbot-fleet-"))
    ones, fours = [], []
    for i, target in enumerate(TARGETS[: a.targets]):
        ones.append(campaign(1, target, i, tmp / f"one-{i}"))
        fours.append(campaign(4, target, i, tmp / f"four-{i}"))
        for name, r in (("1 cell ", ones[-1]), ("4 cells", fours[-1])):
            print(f"target {'/'.join(map(str, target))} {name}: {r['state']}, {r['trials']} trials in "
                  f"{r['wall']:.1f} s, "
                  f"best {'/'.join(map(str, r['best']))} ({'hit' if r['hit'] else 'miss'}), CEID CPU {r['cpu']:.1f} s"
                  + (f", lost {r['lost']}" if r["lost"] else ""), flush=True)
    w1, w4 = sum(r["wall"] for r in ones), sum(r["wall"] for r in fours)
    print(f"\nwall time, 4 cells / 1 cell: {w4:.0f} s / {w1:.0f} s = {w4 / w1:.3f} (goal <= 0.35); hits "
          f"{sum(r['hit'] for r in fours)}/{len(fours)} on 4 cells, {sum(r['hit'] for r in ones)}/{len(ones)} on 1")
    cpu_per_cell = sum(r["cpu"] for r in fours) / sum(r["wall"] * 4 for r in fours)
    print(f"CEID process CPU per cell: {100 * cpu_per_cell:.1f} % of a core -> one process serves "
          f"~{int(0.5 / cpu_per_cell)} cells at half a core")
    per_cell = rates(fours)
    total_hz = sum(hz for hz, _ in per_cell.values())
    total_bps = sum(b for _, b in per_cell.values())
    print(f"\nbus per cell (4-cell runs): {total_hz:.0f} messages/s, {total_bps / 1000:.1f} kB/s")
    for s, (hz, bps) in sorted(per_cell.items(), key=lambda kv: -kv[1][0]):
        if hz >= 0.05:
            print(f"  {s:22s} {hz:8.2f}/s  {bps / max(hz, 1e-9):7.0f} B each")
    print("\nthe same formulation on bench1 and bench2 (Frechet distance between their readings):")
    for c, (raw, corrected) in bias(tmp / "bias").items():
        print(f"  {'/'.join(map(str, c))}: raw {raw:.4f}, corrected {corrected:.4f}")
    load = router_load(per_cell, a.load_cells, a.load_s)
    print(f"\nrouter with {a.load_cells} cells' traffic for {a.load_s:g} s: {load['rate']:.0f} messages/s put, "
          f"{load['got']}/{load['sent']} received, router CPU {100 * load['router_cpu']:.1f} % of a core -> "
          f"~{int(0.5 / (load['router_cpu'] / a.load_cells))} cells at half a core")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
