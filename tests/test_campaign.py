"""CEID campaigns over the bus: approve mode with an edit and a reject, and a killed campaign resumed."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys

import pytest

from .conftest import DRAWN_DECK, TRACK_REL, VOL_REL, at_sim_speed, wait_for
from .test_pipette_bench import start_bench

ALL = ("gantry", "pipette", "sensor", "run")


def _campaign_file(tmp_path, **kw) -> str:
    spec = {"target_formulation": [4, 3, 4, 2], "budget": 8, "batch": 4, "n_init": 4, "seed": 3, "readings": 3,
            "stir_s": 5.0, "rinse_ul": 1000.0, **kw}
    path = tmp_path / "campaign.toml"
    path.write_text("\n".join(f"{k} = {json.dumps(v)}" for k, v in spec.items()) + "\n")
    return str(path)


def _ceid(path, *args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rainbot", "ceid", *args, "-c", str(path)], capture_output=True,
                          text=True, timeout=30, stdin=subprocess.DEVNULL)


def _pending(lab):
    st = lab.state("ceid")
    return None if st is None else st.data["pending"]


@pytest.mark.slow
def test_approve_mode_two_batches_with_an_edit_and_a_reject(procs, router, lab, tmp_path):
    path = at_sim_speed(router)
    start_bench(procs, path, lab, services=ALL)
    proposals = []
    lab.subscribe(lab.keys.proposal(), lambda k, d: proposals.append(d))
    out = tmp_path / "out"
    spec = _campaign_file(tmp_path, mode="approve", budget=4, batch=2, n_init=2)  # two batches of two
    run = procs.rainbot("ceid", "campaign", spec, "-c", str(path), "--out", str(out), name="campaign")
    wait_for(lambda: "ceid" in lab.alive() and _pending(lab), 120, "the first batch pending")
    first = [tuple(c) for c in _pending(lab)]
    assert len(first) == 2
    edit = next(c for c in [(2, 2, 2, 2), (1, 2, 3, 4), (5, 1, 1, 1)] if c not in first)
    bad = _ceid(path, "edit", "--index", "0", "--candidate", "5,5,5,5")
    assert bad.returncode == 2 and "violates constraints[0]" in bad.stderr
    dup = _ceid(path, "edit", "--index", "0", "--candidate", ",".join(map(str, first[1])))
    assert dup.returncode == 2 and "already in the batch" in dup.stderr
    assert _ceid(path, "edit", "--index", "0", "--candidate", ",".join(map(str, edit))).returncode == 0
    assert [tuple(c) for c in _pending(lab)] == [edit, *first[1:]]
    assert _ceid(path, "approve").returncode == 0

    wait_for(lambda: _pending(lab) and [tuple(c) for c in _pending(lab)] != [edit, *first[1:]], 180,
             "the second batch pending")
    second = [tuple(c) for c in _pending(lab)]
    assert _ceid(path, "reject").returncode == 0
    wait_for(lambda: _pending(lab) and [tuple(c) for c in _pending(lab)] != second, 60, "a new second batch")
    third = [tuple(c) for c in _pending(lab)]
    assert not set(third) & set(second)  # rejected candidates are not proposed again
    assert _ceid(path, "approve").returncode == 0
    assert run.wait(timeout=240) == 0, procs.log("campaign")

    with (out / "trajectory.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    ran = [tuple(int(r[k]) for k in ("vR", "vY", "vB", "vW")) for r in rows]
    assert ran == [edit, *first[1:], *third]
    log = [json.loads(line) for line in (out / "campaign.jsonl").read_text().splitlines()]
    assert [d["action"] for d in log if d["kind"] == "decision"] == ["approved", "rejected", "approved"]
    assert any(p["status"] == "pending" for p in proposals)
    assert _ceid(path, "approve").returncode == 2  # the campaign is gone: a clear error, not a hang


@pytest.mark.slow
def test_killed_campaign_resumes_without_repeating_an_experiment(procs, router, lab, tmp_path):
    path = at_sim_speed(router)
    start_bench(procs, path, lab, services=ALL)
    out = tmp_path / "out"
    camp = _campaign_file(tmp_path, budget=6)
    run = procs.rainbot("ceid", "campaign", camp, "-c", str(path), "--out", str(out), name="campaign")
    log = out / "campaign.jsonl"

    def observations():
        if not log.exists():
            return []
        return [json.loads(x) for x in log.read_text().splitlines() if '"observation"' in x]

    wait_for(lambda: len(observations()) >= 2, 180, "two observations")
    run.send_signal(signal.SIGKILL)
    run.wait(timeout=10)
    # The cell's run is the run service's: its client gone, it finishes the experiment in hand and pauses, and
    # nothing more moves; the operator ends it (the resumed campaign opens a run of its own).
    wait_for(lambda: lab.state("run").data["state"] == "paused", 120, "the cell's run paused")
    assert "went silent" in lab.state("run").data["message"]
    assert not lab.latched()  # no dead-man: the run service, which holds the lease, is alive
    ended = subprocess.run([sys.executable, "-m", "rainbot", "run-ctl", "abort", "-c", str(path)],
                           capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
    assert ended.returncode == 0, ended.stdout + ended.stderr
    before = [tuple(o["candidate"]) for o in observations()]
    res = subprocess.run([sys.executable, "-m", "rainbot", "ceid", "campaign", camp, "-c", str(path), "--out",
                          str(out), "--resume", str(log)], capture_output=True, text=True, timeout=300,
                         stdin=subprocess.DEVNULL)
    assert res.returncode == 0, res.stdout + res.stderr
    assert f"resumed with {len(before)} observations" in res.stdout
    after = [tuple(o["candidate"]) for o in observations()]
    assert after[:len(before)] == before and len(after) == 6 and len(set(after)) == 6
    records = [json.loads(x) for x in log.read_text().splitlines()]
    assert sum(1 for r in records if r["kind"] == "target") == 1  # the target was not re-made
    with (out / "trajectory.csv").open() as fh:
        assert [int(r["trial"]) for r in csv.DictReader(fh)] == [1, 2, 3, 4, 5, 6]
    # The resumed process knew which tips the killed one had used: the tracking matches the world's racks.
    tracked = set(json.loads((tmp_path / "deck-state.json").read_text())["used"])
    assert tracked == set(lab.call("bench", "truth")["used_tips"]) and len(tracked) >= 28



@pytest.mark.slow
def test_wells_mode_prepares_each_formulation_in_a_fresh_well_read_by_a_carriage_sensor(procs, router, lab,
                                                                                         tmp_path):
    import tomli_w
    from rainbot.shared.model import read_toml

    path, cfg = router
    deck = read_toml(DRAWN_DECK)
    for lw in deck["labware"]:
        lw.pop("sensor", None)
    deck["carriage_sensor"] = {"dx": 30.0, "dy": 0.0}
    (tmp_path / "deck.toml").write_bytes(tomli_w.dumps(deck).encode())
    cfg.deck = str(tmp_path / "deck.toml")
    at_sim_speed(router)
    start_bench(procs, path, lab, services=ALL)
    out = tmp_path / "out"
    res = subprocess.run([sys.executable, "-m", "rainbot", "ceid", "campaign",
                          _campaign_file(tmp_path, prepare="wells", budget=2, batch=2, n_init=2), "-c", str(path),
                          "--out", str(out)], capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)
    assert res.returncode == 0, res.stdout + res.stderr
    log = [json.loads(x) for x in (out / "campaign.jsonl").read_text().splitlines()]
    wheres = [r["where"] for r in log if r["kind"] in ("references", "reference", "observation")]
    assert wheres == ["plate:A1", "plate:A2", "plate:A3", "plate:A4"]  # blank, target (the reference), two trials
    assert next(r for r in log if r["kind"] == "target")["where"] == "plate:A2"
    vols = lab.call("bench", "truth")["volumes"]
    assert sum(vols["plate:A1"].values()) == pytest.approx(1300, rel=VOL_REL) and set(vols["plate:A1"]) == {"water"}
    target = vols["plate:A2"]
    assert target["red"] == pytest.approx(400, rel=VOL_REL) and target["blue"] == pytest.approx(400, rel=VOL_REL)
    tracked = json.loads((tmp_path / "deck-state.json").read_text())["contents"]
    for well in ("plate:A1", "plate:A2"):  # the tracked deck is the world's truth
        for liquid, ul in vols[well].items():
            assert tracked[well][liquid] == pytest.approx(ul, rel=TRACK_REL), (well, liquid)
    obs = [r for r in log if r["kind"] == "observation"]
    assert all(0 < r["value"] < 1 for r in obs)
    blank_like = [v for v in next(r for r in log if r["kind"] == "target")["spectrum"]]
    assert max(blank_like) < 0.9  # the sensor read the dyed well, not the blank or thin air


@pytest.mark.slow
def test_a_campaign_stops_early_at_a_good_enough_distance_and_says_why(procs, router, lab, tmp_path):
    path = at_sim_speed(router)
    start_bench(procs, path, lab, services=ALL)
    out = tmp_path / "out"
    res = subprocess.run([sys.executable, "-m", "rainbot", "ceid", "campaign",
                          _campaign_file(tmp_path, budget=8, batch=2, n_init=2, stop_at=10.0), "-c", str(path),
                          "--out", str(out)], capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "stopped early after 2 experiments: the best distance" in res.stdout
    records = [json.loads(x) for x in (out / "campaign.jsonl").read_text().splitlines()]
    assert [r["trials"] for r in records if r["kind"] == "stopped_early"] == [2]
    assert sum(1 for r in records if r["kind"] == "observation") == 2


@pytest.mark.slow
def test_an_abort_while_a_batch_waits_for_approval_ends_the_campaign_resumably(procs, router, lab, tmp_path):
    path = at_sim_speed(router)
    start_bench(procs, path, lab, services=ALL)
    out = tmp_path / "out"
    run = procs.rainbot("ceid", "campaign", _campaign_file(tmp_path, mode="approve"), "-c", str(path),
                        "--out", str(out), name="campaign")
    wait_for(lambda: "ceid" in lab.alive() and _pending(lab), 120, "the first batch pending")
    ctl = subprocess.run([sys.executable, "-m", "rainbot", "run-ctl", "abort", "-c", str(path)], capture_output=True,
                         text=True, timeout=30, stdin=subprocess.DEVNULL)
    assert ctl.returncode == 0 and "abort_requested=True" in ctl.stdout, ctl.stdout + ctl.stderr
    assert run.wait(timeout=30) == 3, procs.log("campaign")  # aborted while it waited, not after an approval
    assert "--resume" in procs.log("campaign")
    records = [json.loads(x) for x in (out / "campaign.jsonl").read_text().splitlines()]
    assert records[-1]["kind"] == "summary" and records[-1]["state"] == "aborted"
    assert not any(r["kind"] in ("observation", "decision") for r in records)
