"""The live twin: its bus log (lossless, SIGKILL-safe, damage found), replay, export, and the Rerun scene of a
simulated bench read back with Rerun's own reader and served to a real rerun client."""

from __future__ import annotations

import csv
import itertools
import json
import signal
import subprocess
import sys
import urllib.request
import warnings
from pathlib import Path

import msgpack
import pytest
import zenoh
from rainbot.services.twin.buslog import HEADER_LEN, BusLog, LogDamage, LogReader, Record, read_log
from rainbot.shared.ports import free_port

from .conftest import TRACK_REL, wait_for
from .test_pipette_bench import start_bench

RERUN = Path(sys.executable).with_name("rerun")


def _svc(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rainbot", *args], capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL)


def _state(i: int) -> bytes:
    return msgpack.packb({"v": 1, "ts": "2026-12-12T00:00:00Z", "service": "gantry", "seq": i, "actuator": True,
                          "estopped": False, "busy": False, "fault": None, "latched_why": None,
                          "data": {"position": [i * 0.1, 2.0, 3.0], "target": None, "homed_axes": "xyz",
                                   "moving": True}})


def _reading(i: int) -> bytes:
    return msgpack.packb({"v": 1, "ts": "2026-12-12T00:00:00Z", "sensor": "gy33", "seq": i,
                          "channels": ["r", "g", "b", "clear"], "counts": [i, 2 * i, 3 * i, 4 * i], "saturated": []})


def _vec(row: dict) -> list[float] | None:
    """A Transform3D row's translation, or None (a row of another component)."""
    t = row.get("Transform3D:translation")
    while isinstance(t, list) and t and isinstance(t[0], list):
        t = t[0]
    return t or None


def rrd_rows(path: Path) -> dict[str, list[dict]]:
    """Every row of an .rrd by entity, read with Rerun's own reader (times as ns integers)."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    out: dict[str, list[dict]] = {}
    with warnings.catch_warnings():  # a streamed download has no footer: the reader says so, and scans it
        warnings.simplefilter("ignore")
        chunks = list(RrdReader(str(path)).stream().to_chunks())
    for chunk in chunks:
        rb = chunk.to_record_batch()
        cols = {}
        for name in rb.schema.names:
            col = rb.column(name)
            cols[name] = col.cast(pa.int64()).to_pylist() if pa.types.is_timestamp(col.type) else col.to_pylist()
        rows = [dict(zip(cols, vals, strict=True)) for vals in zip(*cols.values(), strict=True)]
        out.setdefault(chunk.entity_path, []).extend(rows)
    for rows in out.values():
        rows.sort(key=lambda r: r.get("bench_time") or 0)
    return out


# ----------------------------------------------------------------- the log, offline
def test_a_cut_or_damaged_log_keeps_everything_before_it_and_says_where(tmp_path):
    log = BusLog(tmp_path, "bench")
    recs = [Record("rainbot/bench/gantry/state", None, 1_000 + i, "application/msgpack", _state(i)) for i in range(50)]
    for r in recs:
        log.append(r)
    log.close()
    assert list(read_log(log.path)) == recs
    whole = log.path.read_bytes()
    log.path.write_bytes(whole + Record("k", None, 1, "e", b"x" * 100).pack()[:37])  # a kill mid-write
    reader = LogReader(log.path)
    assert list(reader) == recs and reader.damage is None
    assert reader.partial == [(log.path, len(whole))] and "partial last record" in reader.report()
    # A flipped byte in record 20: the 20 before it are read, and the damage's offset is named.
    offset = HEADER_LEN + sum(len(r.pack()) for r in recs[:20])
    bad = bytearray(whole)
    bad[offset + 20] ^= 0xFF
    log.path.write_bytes(bytes(bad))
    reader = LogReader(log.path)
    assert list(reader) == recs[:20]
    assert isinstance(reader.damage, LogDamage) and reader.damage.offset == offset
    assert f"damaged at byte {offset}: checksum mismatch" in reader.report()
    res = _svc("export", str(log.path), "--to", str(tmp_path / "tables"))  # export stops there too, keeping the rest
    assert res.returncode == 1 and f"damaged at byte {offset}" in res.stderr, res.stderr
    with (tmp_path / "tables" / "gantry_positions.csv").open() as fh:
        assert len(list(csv.DictReader(fh))) == 20
    (tmp_path / "junk.rblog").write_bytes(b"not a log")
    with pytest.raises(LogDamage, match="not a rainbot bus log"):
        list(read_log(tmp_path / "junk.rblog"))


def test_export_tables_equal_the_samples_of_each_stream(tmp_path):
    log = BusLog(tmp_path / "log", "bench")
    states = [Record("rainbot/bench/gantry/state", None, 10**18 + i * 1000, "application/msgpack", _state(i))
              for i in range(30)]
    readings = [Record("rainbot/bench/sensor/reading", None, 10**18 + i * 1000 + 500, "application/msgpack",
                       _reading(i)) for i in range(30)]
    gcode = Record("rainbot/bench/gantry/gcode", None, 10**18 + 7, "application/json",
                   json.dumps({"v": 1, "ts": "x", "dir": "tx", "line": "G1 X10"}).encode())
    odd = Record("rainbot/bench/weird/thing", None, 10**18 + 9, "zenoh/bytes", b"\x00\x01binary")
    for r in [x for pair in zip(states, readings, strict=True) for x in pair] + [gcode, odd]:
        log.append(r)
    log.close()
    out = tmp_path / "csv"
    res = _svc("export", str(log.path), "--to", str(out))
    assert res.returncode == 0, res.stderr
    with (out / "gantry_positions.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [float(r["x"]) for r in rows] == pytest.approx([i * 0.1 for i in range(30)])
    assert rows[3]["utc"].startswith("2001-09-09T01:46:40.000003") and rows[3]["utc"].endswith("Z")
    with (out / "sensor_gy33.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [(int(r["seq"]), int(r["g"])) for r in rows] == [(i, 2 * i) for i in range(30)]
    with (out / "gcode.csv").open() as fh:
        assert [r["line"] for r in csv.DictReader(fh)] == ["G1 X10"]
    with (out / "unknown.csv").open() as fh:
        assert [bytes.fromhex(r["payload_hex"]) for r in csv.DictReader(fh)] == [b"\x00\x01binary"]
    res = _svc("export", str(log.path), "--to", str(tmp_path / "pq"), "--format", "parquet")
    assert res.returncode == 0, res.stderr
    import pyarrow.parquet as pq

    table = pq.read_table(tmp_path / "pq" / "sensor_gy33.parquet")
    assert table.column("clear").to_pylist() == [4 * i for i in range(30)]
    assert str(table.schema.field("utc").type) == "timestamp[ns, tz=UTC]"


# ----------------------------------------------------------------- the log and replay, on the bus
@pytest.mark.slow
def test_sigkilled_twin_keeps_every_sample_and_replay_republishes_them_in_order(procs, router, lab, tmp_path):
    path, _ = router
    twin = procs.rainbot("twin", "-c", str(path), "--out", str(tmp_path / "twin"), "--no-serve", name="twin")
    wait_for(lambda: "twin" in lab.alive(), 60, "the twin")
    sent = []
    # As fast as one publisher goes, a gantry state and a reading in turn; blocking rather than dropping when
    # its own queue is full (Zenoh's default drops there, before the twin could see them).
    block = zenoh.CongestionControl.BLOCK
    for i in range(3000):
        key, payload = ("rainbot/bench/gantry/state", _state(i)) if i % 2 else ("rainbot/bench/sensor/reading",
                                                                                _reading(i))
        lab.session.put(key, payload, congestion_control=block)
        sent.append((key, payload))
    lab.session.put("rainbot/bench/weird/thing", b"\xc1 not msgpack", congestion_control=block)  # unknown shape
    sent.append(("rainbot/bench/weird/thing", b"\xc1 not msgpack"))

    def logged() -> int:
        st = lab.state("twin")
        return -1 if st is None else st.data["log_records"]

    wait_for(lambda: logged() >= len(sent), 30, "the twin to log every sample")
    wait_for(lambda: lab.state("twin").data["unknown"] >= 1, 30, "the odd sample counted (and drawn as text)")
    twin.send_signal(signal.SIGKILL)
    twin.wait(timeout=10)
    reader = LogReader(tmp_path / "twin" / "buslog")
    recs = list(reader)
    assert reader.damage is None and len(reader.partial) <= 1
    ours = [(r.key, r.payload) for r in recs if r.key in {k for k, _ in sent}]
    assert ours == sent  # every sample published before the kill, in order, byte for byte
    assert all(r.zenoh_ts for r in recs)  # the router's timestamps, kept

    # Rendered offline: the odd sample is drawn as a text entry in the event log.
    past = tmp_path / "past.rrd"
    res = _svc("twin", "-c", str(path), "--from", str(tmp_path / "twin" / "buslog"), "--out", str(past))
    assert res.returncode == 0 and f"{len(recs)} samples rendered" in res.stdout, res.stdout + res.stderr
    drawn = rrd_rows(past)
    assert any("weird/thing" in t for r in drawn["/events/unknown"] for t in r["TextLog:text"])
    xs = [r["Scalars:scalars"][0] for r in drawn["/plots/gantry"] if r.get("Scalars:scalars")]  # x, y, z
    published = [i * 0.1 for i in range(1, 3000, 2)]
    assert xs[0] == pytest.approx(published[0]) and 1 <= len(xs) < len(published)  # drawn at <= 50 Hz, logged all
    it = iter(published)
    assert all(any(x == pytest.approx(p) for p in it) for x in xs)  # in order, each one a published position

    got: list[tuple[str, bytes]] = []
    sub = lab.session.declare_subscriber("rainbot/replay/**", lambda s: got.append((str(s.key_expr),
                                                                                   s.payload.to_bytes())))
    try:
        res = _svc("replay", str(tmp_path / "twin" / "buslog"), "-c", str(path), "--speed", "20")
        assert res.returncode == 0, res.stdout + res.stderr
        wanted = [(k.replace("rainbot/bench/", "rainbot/replay/", 1), p) for k, p in
                  ((r.key, r.payload) for r in recs) if "/alive/" not in k and "/cmd/" not in k]
        wait_for(lambda: len(got) >= len(wanted), 20, "the replayed samples")
        assert got == wanted
        assert f"replayed {len(wanted)} samples" in res.stdout
    finally:
        sub.undeclare()
    same = _svc("replay", str(tmp_path / "twin" / "buslog"), "-c", str(path), "--cell", "bench")
    assert same.returncode == 2 and "the cell this log was recorded on" in same.stderr


# ----------------------------------------------------------------- the scene, on a simulated bench
@pytest.mark.slow
def test_twin_draws_the_bench_and_serves_it_to_a_rerun_client(procs, router, lab, tmp_path):
    path, _ = router
    start_bench(procs, path, lab, services=("gantry", "pipette", "sensor", "run"))
    grpc, web = free_port(), free_port()
    out = tmp_path / "twin"
    twin = procs.rainbot("twin", "-c", str(path), "--out", str(out), "--grpc-port", str(grpc), "--web-port",
                         str(web), name="twin")
    wait_for(lambda: "twin" in lab.alive(), 60, "the twin")
    served = lab.state("twin").data
    assert (served["url"], served["phone_url"]) == (f"http://127.0.0.1:{web}/", f"http://127.0.0.1:{web}/?layout=phone")
    with urllib.request.urlopen(served["url"], timeout=30) as page:
        assert b'"grpc_port": %d' % grpc in page.read()  # the twin's own viewer page, naming its stream
    lab.gantry.home()
    lab.sensor.dark(n=3)
    lab.sensor.blank(n=3)
    truths = []
    for source, dest, ul in (("red", "plate:A1", 300), ("blue", "plate:A1", 200), ("yellow", "mix", 400)):
        lab.transfer(source, dest, ul)
        truths.append((dest, lab.call("bench", "truth")["volumes"][dest]))
    lab.sensor.measure(n=3)
    # A real rerun client on the served stream: what the server buffered, then live data while the carriage moves.
    client = procs.start([str(RERUN), "download", f"rerun+http://127.0.0.1:{grpc}/proxy", "-o", str(tmp_path / "dl")],
                         name="rerun-client")
    # connected once it has written what the server buffered (it writes as it receives)
    wait_for(lambda: any(f.stat().st_size > 0 for f in (tmp_path / "dl").glob("*.rrd")), 30, "the client's download")
    lab.gantry.move_to(100, 100, 300)
    client.send_signal(signal.SIGINT)  # it streams until stopped, writing as it goes
    client.wait(timeout=20)
    live = rrd_rows(next((tmp_path / "dl").glob("*.rrd")))
    assert len(live["/bench/carriage"]) > 10 and "/bench/deck/plate/liquid" in live
    assert _servers(grpc)  # Rerun's server, the twin's child
    twin.send_signal(signal.SIGTERM)
    assert twin.wait(timeout=30) == 0
    wait_for(lambda: not _servers(grpc), 10, "the twin's rerun server gone with it")
    rows = rrd_rows(out / "bench.rrd")
    for entity in ("/bench/deck/volume", "/bench/deck/bed", "/bench/deck/red", "/bench/deck/plate",
                   "/bench/deck/tips/tips", "/bench/deck/mix/liquid", "/bench/carriage", "/bench/carriage/pipette",
                   "/bench/carriage/tip", "/bench/deck/trail", "/bench/deck/commanded", "/bench/deck/sensor",
                   "/plots/gantry", "/plots/relays", "/events"):
        assert entity in rows, (entity, sorted(rows))
    # The Neptune 4's bed moves in Y: the carriage stays at the bed's mid-travel, the deck moves opposite the
    # gantry's Y, so the tip is drawn over the deck point it is over.
    carriage_y = {_vec(r)[1] for r in rows["/bench/carriage"] if _vec(r)}
    assert carriage_y == {215.0}, carriage_y
    bed_at = {r["bench_time"]: _vec(r)[1] for r in rows["/bench/deck"] if _vec(r)}
    gantry_y = {r["bench_time"]: r["Scalars:scalars"][1] for r in rows["/plots/gantry"] if r.get("Scalars:scalars")}
    both = sorted(set(bed_at) & set(gantry_y))
    assert len({round(gantry_y[t]) for t in both}) > 3, both[:5]  # it moved in Y while drawn
    assert all(bed_at[t] == pytest.approx(215.0 - gantry_y[t]) for t in both)
    named = [r["SeriesLines:names"] for r in rows["/plots/sensor/as7341"] if r.get("SeriesLines:names")]
    assert named and "f1" in named[0] and "nir" in named[0], named  # one entity, its lines named
    assert all(len(r["Scalars:scalars"]) == len(named[0]) for r in rows["/plots/sensor/as7341"]
               if r.get("Scalars:scalars"))
    relays = [r["SeriesLines:names"] for r in rows["/plots/relays"] if r.get("SeriesLines:names")][-1]
    plunger = relays.index("1")  # the plunger's timed pulses, on and off where each happened
    assert {r["Scalars:scalars"][plunger] for r in rows["/plots/relays"] if r.get("Scalars:scalars")} == {0.0, 1.0}
    events = " ".join(t for r in rows["/events"] for t in r["TextLog:text"])
    for word in ("move_started", "aspirate", "dispense", "eject", "measurement"):
        assert word in events, word
    # The liquid in each destination after each transfer, as drawn: height x area = the bench's truth.
    from rainbot.shared.config import load_config
    from rainbot.shared.deck import load_deck

    cfg = load_config(path)
    deck = load_deck(cfg.path(cfg.deck))
    for dest, truth in truths:
        lw, well = dest.split(":") if ":" in dest else (dest, "A1")
        index = list(deck.wells[lw]).index(well)
        area = deck.wells[lw][well].area_mm2
        drawn = [r["Cylinders3D:lengths"][index] * area for r in rows[f"/bench/deck/{lw}/liquid"]]
        assert any(v == pytest.approx(sum(truth.values()), rel=TRACK_REL, abs=2.0) for v in drawn), (dest, truth,
                                                                                                      drawn[-3:])


def _blueprint_rows(path: Path) -> dict[str, list[dict]]:
    """The blueprint store's rows of an .rrd, by entity (the layout and the time panel the viewer starts with)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    out: dict[str, list[dict]] = {}
    for chunk in reader.stream(store=reader.blueprints()[0]).to_chunks():
        rb = chunk.to_record_batch()
        cols = {n: rb.column(n).to_pylist() for n in rb.schema.names if ":" in n}
        out.setdefault(chunk.entity_path, []).extend(dict(zip(cols, v, strict=True)) for v in zip(*cols.values(),
                                                                                                 strict=True))
    return out


@pytest.mark.parametrize("live,camera", [(True, False), (False, True)])
def test_the_live_view_follows_the_newest_data_draws_one_plot_at_a_time_and_a_camera_where_one_is(
        tmp_path, live, camera):
    from rainbot.services.twin.scene import blueprint

    blueprint(live=live, camera=camera).save("rainbot", tmp_path / "layout.rbl")  # what the viewer is sent
    rows = _blueprint_rows(tmp_path / "layout.rbl")
    states = [r["TimePanelBlueprint:play_state"] for r in rows["/time_panel"] if r.get("TimePanelBlueprint:play_state")]
    assert states == [[3 if live else 1]], states  # Rerun's PlayState: 1 paused, 3 following
    kinds = [r["ViewBlueprint:class_identifier"][0] for k, rs in rows.items() if k.startswith("/view/")
             for r in rs if r.get("ViewBlueprint:class_identifier")]
    assert ("2D" in kinds) == camera and "3D" in kinds, kinds  # the views' class names
    # what a browser without a GPU draws each frame: live, the time panel folded to its row of controls
    # (Rerun's PanelState 2: collapsed; a replay's opens for scrubbing) ...
    folded = [r["TimePanelBlueprint:state"] for r in rows["/time_panel"] if r.get("TimePanelBlueprint:state")]
    assert folded == ([[2]] if live else []), folded
    # ... one plot at a time: every time series and bar chart is in one tabs container (ContainerKind 1)
    tabs = [r for k, rs in rows.items() if k.startswith("/container/") for r in rs
            if r.get("ContainerBlueprint:container_kind") == [1]]
    assert len(tabs) == 1, tabs
    inside = set(tabs[0]["ContainerBlueprint:contents"])
    inside |= {c for k, rs in rows.items() if k.lstrip("/") in inside for r in rs
               for c in r.get("ContainerBlueprint:contents") or []}  # a tab that is a container (the spectra)
    plots = {k.lstrip("/") for k, rs in rows.items() if k.startswith("/view/") for r in rs
             if r.get("ViewBlueprint:class_identifier", [""])[0] in ("TimeSeries", "BarChart")}
    assert len(plots) >= 6 and plots <= inside, (plots - inside)
    # ... and the 3D scene without its ground grid
    grid = [r["LineGrid3D:visible"] for k, rs in rows.items() if k.endswith("/LineGrid3D") for r in rs]
    assert grid == [[False]], grid


def test_the_phone_layout_is_the_scene_large_with_the_plots_a_tab_away(tmp_path):
    from rainbot.services.twin.scene import blueprint

    blueprint(live=True, camera=False, phone=True).save("rainbot", tmp_path / "phone.rbl")
    rows = _blueprint_rows(tmp_path / "phone.rbl")
    states = [r["TimePanelBlueprint:play_state"] for r in rows["/time_panel"] if r.get("TimePanelBlueprint:play_state")]
    assert states == [[3]], states  # following the live edge, as on a laptop
    kinds = {r["ViewBlueprint:display_name"][0]: r["ViewBlueprint:class_identifier"][0] for k, rs in rows.items()
             if k.startswith("/view/") for r in rs if r.get("ViewBlueprint:class_identifier")}
    assert kinds["bench"] == "3D" and "relays" not in kinds and "camera" not in kinds, kinds
    containers = {k.lstrip("/"): r for k, rs in rows.items() if k.startswith("/container/") for r in rs
                  if r.get("ContainerBlueprint:container_kind")}
    views = {k.lstrip("/"): r["ViewBlueprint:class_identifier"][0] for k, rs in rows.items()
             if k.startswith("/view/") for r in rs if r.get("ViewBlueprint:class_identifier")}
    tabs = [c for c in containers.values() if c["ContainerBlueprint:container_kind"] == [1]]  # ContainerKind 1: tabs
    assert len(tabs) == 1 and len(tabs[0]["ContainerBlueprint:contents"]) == 2, tabs  # the bench, the plots
    shown = containers[tabs[0]["ContainerBlueprint:active_tab"][0]]  # the tab it opens on
    assert shown["ContainerBlueprint:display_name"] == ["bench"]
    assert [views[v] for v in shown["ContainerBlueprint:contents"]] == ["3D", "TextLog"]


def test_plots_and_events_go_out_once_a_second_as_one_chunk_each_keeping_every_row_and_its_time(tmp_path):
    from rainbot.services.twin.scene import Scene
    from rainbot.services.twin.service import open_recording
    from rainbot.shared.config import Limits
    from rerun.chunk import RrdReader

    rec = open_recording("bench", tmp_path / "b.rrd", None)
    scene = Scene(rec, Limits(), None)
    t0, n = 10**18, 250  # 10 s of a 25 Hz gantry and a sensor at 10 draws a second
    for i in range(n):
        t = t0 + i * 40_000_000
        assert scene.draw("rainbot/bench/gantry/state", t, msgpack.unpackb(_state(i)))
        assert scene.draw("rainbot/bench/sensor/reading", t, msgpack.unpackb(_reading(i)))
        assert scene.draw("rainbot/bench/gantry/event", t, {"v": 1, "ts": "x", "service": "gantry", "kind": "note",
                                                           "op": None, "data": {"i": i}})
    scene.flush()
    rec.flush()
    del rec
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        chunks = [c.entity_path for c in RrdReader(str(tmp_path / "b.rrd")).stream().to_chunks()]
    for entity in ("/plots/gantry", "/plots/sensor/gy33", "/events"):
        assert 10 <= chunks.count(entity) <= 11, (entity, chunks.count(entity))  # a chunk a second of samples
    rows = rrd_rows(tmp_path / "b.rrd")
    gantry = [(r["bench_time"], r["Scalars:scalars"]) for r in rows["/plots/gantry"] if r.get("Scalars:scalars")]
    assert gantry == [(t0 + i * 40_000_000, [i * 0.1, 2.0, 3.0]) for i in range(n)]  # every one, at its time
    sensor = [r["bench_time"] for r in rows["/plots/sensor/gy33"] if r.get("Scalars:scalars")]
    assert sensor[0] == t0 and len(sensor) == 84  # at most 10 a second: each 0.12 s of 40 ms samples
    assert all(b - a == 120_000_000 for a, b in itertools.pairwise(sensor))
    said = [t for r in rows["/events"] for t in r["TextLog:text"]]
    assert said == [f'[gantry] note: {{"i": {i}}}' for i in range(n)]


def test_a_gantry_making_short_moves_draws_its_trail_and_target_once_a_second_and_the_last_of_each(tmp_path):
    """Four 250 ms moves a second, each ending at rest at its target: the trail and the commanded point go out
    at most once a second (each is a chunk the viewer takes in), and what the last move left is drawn by the
    flush the twin makes on a quiet bus."""
    from rainbot.services.twin.scene import Scene
    from rainbot.services.twin.service import open_recording
    from rainbot.shared.config import Limits

    rec = open_recording("bench", tmp_path / "b.rrd", None)
    scene = Scene(rec, Limits(), None, bed_axis="x")
    t0, ends = 10**18, []
    for move in range(40):  # 10 s
        target = [10.0 + move, 20.0, 30.0]
        for step in range(6):  # 25 Hz: moving, then at rest at the target
            t = t0 + (move * 250 + step * 40) * 1_000_000
            at = [10.0 + move - 0.1 * (5 - step), 20.0, 30.0]
            state = msgpack.unpackb(_state(0))
            state["data"].update(position=at, target=target, moving=step < 5)
            assert scene.draw("rainbot/bench/gantry/state", t, state)
        ends.append(target)
    scene.flush()
    rec.flush()
    del rec
    rows = rrd_rows(tmp_path / "b.rrd")
    trail = [r["bench_time"] for r in rows["/bench/deck/trail"] if r.get("LineStrips3D:strips")]
    commanded = [r for r in rows["/bench/deck/commanded"] if r.get("Points3D:positions")]
    assert 10 <= len(trail) <= 12 and 10 <= len(commanded) <= 12, (len(trail), len(commanded))  # not 40 each
    assert all(b - a >= 1_000_000_000 for a, b in itertools.pairwise(trail[:-1]))
    assert commanded[-1]["Points3D:positions"] == [ends[-1]]  # where the last move went
    last = [r for r in rows["/bench/deck/trail"] if r.get("LineStrips3D:strips")][-1]["LineStrips3D:strips"]
    assert last[0][-1] == ends[-1], last[0][-3:]  # the trail as far as the gantry went


def test_a_viewer_opened_late_finds_the_levels_racks_and_tip_drawn_again_within_a_keyframe(tmp_path):
    """The server keeps a late viewer only the last minute or so: what changes seldom is drawn again as it is."""
    from rainbot.services.bench.simconfig import example_deck
    from rainbot.services.twin.scene import KEYFRAME_S, Scene
    from rainbot.services.twin.service import open_recording
    from rainbot.shared.config import Limits
    from rainbot.shared.deck import load_deck

    deck = load_deck(example_deck())
    spec = deck.spec
    full = next(w for w in deck.all_wells() if w.contents)
    rack = deck.of_kind("tiprack")[0]
    taken = f"{rack.name}:A1"
    rec = open_recording("bench", tmp_path / "k.rrd", None)
    scene = Scene(rec, Limits(), spec)
    t0 = 10**18
    contents = {w.ref: dict(w.contents) for w in deck.all_wells() if w.contents}
    contents[full.ref] = {k: v / 2 for k, v in contents[full.ref].items()}  # half of it taken, once
    assert scene.draw("rainbot/bench/run/deck", t0, {"used": [taken], "contents": contents,
                                                   "spec": spec.model_dump(mode="json")})
    pipette = {"v": 1, "ts": "x", "service": "pipette", "estopped": False, "data": {
        "tip": True, "tip_volume_ul": 200.0, "tip_liquid": next(iter(spec.liquids)), "relays": {}}}
    period = int(KEYFRAME_S * 1e9)
    for i in range(int(3 * KEYFRAME_S * 2) + 1):  # the pipette's state twice a second for three keyframes
        assert scene.draw("rainbot/bench/pipette/state", t0 + i * 500_000_000, pipette)
    scene.flush()
    rec.flush()
    del rec
    rows = rrd_rows(tmp_path / "k.rrd")
    lw = full.labware
    for entity in (f"/bench/deck/{lw}/liquid", f"/bench/deck/{rack.name}/tips", "/bench/carriage/tip/liquid"):
        times = [r["bench_time"] for r in rows[entity] if r.get("bench_time")]
        assert all(b - a <= period for a, b in itertools.pairwise(times)) and times[-1] >= t0 + 3 * period - period, \
            (entity, times)  # never longer than a keyframe without it, through to the end
    last = rows[f"/bench/deck/{rack.name}/tips"][-1]["Cylinders3D:colors"]
    assert len(last) == len(deck.wells[rack.name]) and len(set(last)) == 2  # the one taken tip still shown dark
    assert [len(r["Cylinders3D:lengths"]) for r in rows[f"/bench/deck/{lw}/liquid"]][-1] == len(deck.wells[lw])


def test_a_runs_lease_shows_as_taken_and_released_not_as_unknown_samples(tmp_path):
    from rainbot.services.twin.scene import Scene
    from rainbot.services.twin.service import open_recording
    from rainbot.shared.config import Limits

    rec = open_recording("bench", tmp_path / "b.rrd", None)
    scene = Scene(rec, Limits(), None)
    lease = {"v": 1, "ts": "2026-12-22T05:16:55Z", "holder": "run", "run_id": "R1", "ttl_s": 2.0, "held": True}
    for i in range(10):  # renewed twice a second
        assert scene.draw("rainbot/bench/lease/run", 10**18 + i * 5 * 10**8, lease)
    assert scene.draw("rainbot/bench/lease/run", 10**18 + 10**10, dict(lease, held=False))
    scene.flush()
    rec.flush()
    del rec
    rows = rrd_rows(tmp_path / "b.rrd")
    said = [t for r in rows["/events"] for t in r["TextLog:text"]]
    assert said == ["[run] lease: held (run R1)", "[run] lease: released (run R1)"], said
    assert "/events/unknown" not in rows and scene.unknown == 0


def test_the_run_in_hand_shows_as_an_event_each_time_it_changes_not_at_every_state(tmp_path):
    from rainbot.services.twin.scene import Scene
    from rainbot.services.twin.service import open_recording
    from rainbot.shared.config import Limits

    rec = open_recording("bench", tmp_path / "b.rrd", None)
    scene = Scene(rec, Limits(), None)

    def state(seq: int, **data) -> dict:
        base = {"state": "idle", "item": None, "step": 0, "steps": 0, "plan": None, "kind": None, "progress": 0.0,
                "message": "", "queue": []}
        return {"v": 1, "ts": "2026-12-25T05:16:55Z", "service": "run", "seq": seq, "actuator": False,
                "estopped": False, "busy": False, "data": {**base, **data}}

    running = {"state": "running", "item": "a1", "step": 2, "steps": 4, "plan": "two wells", "kind": "transfer",
               "progress": 0.25, "queue": [{"item": "b2"}]}
    samples = [state(1), state(2), state(3, **running), state(4, **running),
               state(5, **{**running, "state": "paused", "message": "paused before step 3"}), state(6)]
    for i, sample in enumerate(samples):
        assert scene.draw("rainbot/bench/run/state", 10**18 + i * 10**9, sample)
    scene.flush()
    rec.flush()
    del rec
    said = [t for r in rrd_rows(tmp_path / "b.rrd")["/events"] for t in r["TextLog:text"]]
    assert said == ["[run] run: no run in hand", "[run] run: two wells: running, step 2/4 transfer; 1 queued",
                    "[run] run: two wells: paused, step 2/4 transfer (paused before step 3); 1 queued",
                    "[run] run: no run in hand"], said
    assert scene.unknown == 0


def test_log_files_are_named_by_run_and_rotate_by_size(tmp_path):
    log = BusLog(tmp_path, "bench", max_bytes=4000)
    first = [Record("rainbot/bench/gantry/state", None, i, "application/msgpack", _state(i)) for i in range(40)]
    for r in first:
        log.append(r)
    log.for_run("CEID-campaign-20261212T000000Z")
    second = [Record("rainbot/bench/gantry/state", None, 100 + i, "application/msgpack", _state(i)) for i in range(40)]
    for r in second:
        log.append(r)
    log.close()
    names = [f.name for f in sorted(tmp_path.glob("*.rblog"))]
    runs = [n for n in names if n.startswith("bench-CEID-campaign-20261212T000000Z-")]
    assert len(runs) >= 2 and len(names) - len(runs) >= 2  # each run's own files, a new part past 4000 bytes
    assert all(f.stat().st_size <= 4000 for f in tmp_path.glob("*.rblog"))
    assert list(LogReader(tmp_path)) == first + second  # the folder reads back in the order it was written
    again = BusLog(tmp_path, "bench")  # a restarted twin never appends to an earlier file
    again.for_run("CEID-campaign-20261212T000000Z")
    assert again.path.name not in names
    again.close()


def _servers(grpc_port: int) -> list[int]:
    """PIDs of rerun servers serving this stream's port (by their command lines)."""
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            args = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"--serve-web" in args and str(grpc_port).encode() in args:
            pids.append(int(proc.name))
    return pids



@pytest.mark.slow
def test_the_viewer_page_serves_rerun_s_own_viewer_gzipped_and_lets_the_page_reach_only_itself_and_the_stream(
        tmp_path):
    """The page, Rerun's viewer code (the rerun server's own bytes, gzipped, cached for good under a versioned
    path), the layouts, and nothing else; the page's policy names the stream's port as the only other place it
    may connect to (the viewer's reports to Rerun's servers are refused by the browser: test_twin_browser)."""
    import gzip
    import re
    import urllib.error

    from rainbot.services.twin.viewer import RerunServer, ServeOptions, ViewerPage

    opts = ServeOptions(grpc_port=free_port(), web_port=free_port(), viewer_memory="123MB")
    server = RerunServer(opts, tmp_path / "rerun.log")
    page = ViewerPage(opts, server.assets_url)
    try:
        phone = page.put("phone", b"layout bytes")
        assert phone == f"http://127.0.0.1:{opts.web_port}/?layout=phone"

        def get(path: str, gz: bool = True) -> tuple[int, dict, bytes]:
            req = urllib.request.Request(f"{page.base}{path}", headers={"Accept-Encoding": "gzip"} if gz else {})
            try:
                with urllib.request.urlopen(req, timeout=60) as r:
                    return r.status, dict(r.headers), r.read()
            except urllib.error.HTTPError as e:
                return e.code, dict(e.headers), e.read()

        status, headers, html = get("/?layout=phone")
        assert status == 200 and headers["Cache-Control"] == "no-store"
        csp = headers["Content-Security-Policy"]
        assert f"connect-src 'self' http://*:{opts.grpc_port} https://*:{opts.grpc_port};" in csp, csp
        twin = json.loads(re.search(rb'<script id="twin" type="application/json">(.*?)</script>', html)[1])
        assert twin["grpc_port"] == opts.grpc_port and twin["memory_limit"] == "123MB"
        assert twin["layouts"] == ["phone"]
        js = page.assets + "/re_viewer.js"
        assert f'src="{js}"'.encode() in html
        status, headers, body = get(js)
        with urllib.request.urlopen(f"{server.assets_url}/re_viewer.js", timeout=30) as r:
            original = r.read()
        assert status == 200 and headers["Content-Encoding"] == "gzip" and gzip.decompress(body) == original
        assert headers["Cache-Control"] == "public, max-age=31536000, immutable"
        assert get(js, gz=False)[2] == original  # a client that takes no gzip gets the plain bytes
        status, headers, body = get(page.assets + "/re_viewer_bg.wasm")
        assert headers["Content-Type"] == "application/wasm" and gzip.decompress(body)[:4] == b"\0asm"
        assert gzip.decompress(get("/phone.rbl")[2]) == b"layout bytes"
        for nothing in ("/index.html", "/../viewer.py", page.assets + "/other.js", "/desktop.rbl"):
            assert get(nothing)[0] == 404, nothing
    finally:
        page.close()
        server.close()
