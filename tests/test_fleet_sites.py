"""A fleet across sites (network namespaces: tests/support/netns.py): two site routers linked with each other
and with the lab's, two simulated cells behind each, the campaign and the twin on the lab's host. Cutting
one site's cable mid-campaign moves its cells' trials to the other site, and the campaign finishes with
every trial observed once. Needs root: skipped with the reason on a user's machine, failed under CI."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

from .conftest import DRAWN_DECK, wait_for
from .support.netns import Lan, why_not

pytestmark = pytest.mark.slow

HOSTS = {"hq": 1, "site1": 2, "site2": 3}
SITE_OF = {"bench1": "site1", "bench2": "site1", "bench3": "site2", "bench4": "site2"}
PORT = 7447


def _endpoint(net: Lan, host: str) -> str:
    return f"tcp/{net.addr(host)}:{PORT}"


def _configs(net: Lan) -> None:
    """Each cell's config twice: as its site runs it (its site's router) and as the lab's host sees it."""
    from rainbot.services.bench.simconfig import fleet_configs

    for cfg in fleet_configs(net.tmp / "run", 4, PORT, deck=DRAWN_DECK):
        site = SITE_OF[cfg.cell]
        for host, folder in ((site, net.tmp / site / cfg.cell), ("hq", net.tmp / "hq" / cfg.cell)):
            cfg.zenoh.connect = [_endpoint(net, host)]
            cfg.router.listen = [_endpoint(net, host)]
            folder.mkdir(parents=True, exist_ok=True)
            cfg.save(folder / "bench.toml")


def _up(net: Lan, cell: str) -> bool:
    res = subprocess.run(["ip", "netns", "exec", net.ns["hq"], sys.executable, "-m", "rainbot", "status", "-c",
                          str(net.tmp / "hq" / cell / "bench.toml")], capture_output=True, text=True, timeout=60,
                         stdin=subprocess.DEVNULL, env=dict(os.environ, RERUN_ANALYTICS="0"))
    return res.returncode == 0


@pytest.fixture
def sites(tmp_path):
    why = why_not()
    if why:
        (pytest.fail if os.environ.get("CI") else pytest.skip)(f"no network namespaces here: {why}")
    net = Lan(tmp_path, HOSTS)
    try:
        _configs(net)
        hq_cfg = net.tmp / "hq" / "bench1" / "bench.toml"
        net.rainbot("hq", "router", "-c", str(hq_cfg), name="router-hq")
        net.rainbot("site2", "router", "-c", str(net.tmp / "site2" / "bench3" / "bench.toml"),
                    "--connect", _endpoint(net, "hq"), name="router-site2")
        net.rainbot("site1", "router", "-c", str(net.tmp / "site1" / "bench1" / "bench.toml"),
                    "--connect", _endpoint(net, "hq"), "--connect", _endpoint(net, "site2"), name="router-site1")
        for host in HOSTS:  # a simulator started before its router listens exits at once (no_router)
            wait_for(net.listening(host, PORT), 30, f"{host}'s router")
        for cell, site in SITE_OF.items():
            cfg = str(net.tmp / site / cell / "bench.toml")
            net.rainbot(site, "bench", "-c", cfg, name=f"{cell}-bench")
        for cell, site in SITE_OF.items():
            wait_for(lambda c=cell, s=site: all(Path(p).exists() for p in _ptys(net, c, s)), 180, f"{cell}'s simulator")
            for svc in ("gantry", "pipette", "sensor", "run-service"):  # the run service beside the devices
                net.rainbot(site, svc, "-c", str(net.tmp / site / cell / "bench.toml"), name=f"{cell}-{svc}")
        for cell in SITE_OF:
            wait_for(lambda c=cell: _up(net, c), 180, f"{cell}'s services seen from hq")
        yield net
    finally:
        net.close()


def _ptys(net: Lan, cell: str, site: str) -> list[str]:
    from rainbot.services.bench.simconfig import sim_ports
    from rainbot.shared.config import load_config

    return sim_ports(load_config(net.tmp / site / cell / "bench.toml"))


def _records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def test_cutting_one_sites_cable_moves_its_trials_to_the_other_site_and_the_campaign_finishes(sites):
    net = sites
    hq_cfg = net.tmp / "hq" / "bench1" / "bench.toml"
    spec = net.tmp / "campaign.toml"
    spec.write_text("target_formulation = [4, 3, 4, 2]\nbudget = 12\nbatch = 4\nn_init = 4\n")
    log = net.tmp / "out" / "campaign.jsonl"
    twin = net.rainbot("hq", "twin", "-c", str(hq_cfg), "--all-cells", "--no-serve", "--out", str(net.tmp / "twin"),
                       name="twin")
    camp = net.rainbot("hq", "ceid", "campaign", str(spec), "--cells", ",".join(SITE_OF), "-c", str(hq_cfg),
                       "--out", str(net.tmp / "out"), name="campaign")

    def site1_busy() -> bool:
        recs = _records(log)
        observed = {r["trial"] for r in recs if r["kind"] == "observation"}
        return any(r["kind"] == "dispatch" and r["trial"] > 4 and SITE_OF[r["cell"]] == "site1"
                   and r["trial"] not in observed for r in recs)

    wait_for(site1_busy, 300, "a site1 cell working on a trial of the second batch")
    net.cut("site1")
    assert camp.wait(timeout=400) == 0, net.log("campaign")[-3000:]

    recs = _records(log)
    lost = {r["cell"]: r for r in recs if r["kind"] == "cell_lost"}
    assert set(lost) == {"bench1", "bench2"}, lost  # the cut site's cells, and only those
    # the cut site's cells are gone from the bus: seen by the watch, by a call no one answered, or by a call
    # that found the service's liveliness already gone
    assert all(any(why in r["why"] for why in ("left the bus", "no reply", "is not running on cell"))
               for r in lost.values()), lost
    obs = [r for r in recs if r["kind"] == "observation"]
    assert Counter(r["trial"] for r in obs) == Counter(range(1, 13))  # every trial once: none lost, none twice
    for cell, r in lost.items():  # what each lost cell had in hand (until the loss it may still get work)
        before = recs[:recs.index(r)]
        seen = {x["trial"] for x in before if x["kind"] == "observation"}
        open_ = [x["trial"] for x in before if x["kind"] == "dispatch" and x["cell"] == cell and x["trial"] not in seen]
        assert r["requeued"] == (open_[-1] if open_ else None), (cell, r, open_)
    requeued = {r["requeued"] for r in lost.values() if r["requeued"] is not None}
    assert requeued  # the cut came while a site1 cell was busy
    by_trial = {r["trial"]: r["cell"] for r in obs}
    assert all(SITE_OF[by_trial[t]] == "site2" for t in requeued)  # rerun on the other site
    cut_at = min(recs.index(r) for r in lost.values())
    assert not [r for r in recs[cut_at:] if r["kind"] == "dispatch" and SITE_OF[r["cell"]] == "site1"]
    twin.send_signal(signal.SIGTERM)
    assert twin.wait(timeout=30) == 0
    logged = {p.name.split("-")[0] for p in (net.tmp / "twin" / "buslog").glob("*.rblog")}
    assert set(SITE_OF) <= logged, logged  # the twin on hq heard every cell of both sites
