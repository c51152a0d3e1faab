"""The camera on the simulated bench: the bench's webcam (MJPEG over HTTP, synthetic frames through a
distorting pinhole) read by the camera service as any network camera; calibration, measurement, the
belt-slip fault that pauses a run, and a camera that is not there."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys

import numpy as np
import pytest
from rainbot.shared.ports import free_port, port_open

from .conftest import wait_for
from .test_pipette_bench import start_bench
from .test_runner import _toml

pytest.importorskip("cv2", reason="the camera needs the [camera] extra (opencv-python-headless)")


@contextlib.contextmanager
def camera_bench(procs, tmp_path, mount: str = "frame", lens: bool = True):
    """Router, bench (with its webcam on the printer's frame or on its bed), gantry, pipette, camera and the run
    service, x20;
    `lens`: [camera] lens is the webcam's true one (as if calibrated), else none."""
    from rainbot.lab import Lab
    from rainbot.services.bench.config import SimConfig
    from rainbot.services.bench.simconfig import sim_config
    from rainbot.services.camera.config import CameraConfig

    port = free_port()
    cfg = sim_config(tmp_path / "run", router_port=port, services=["gantry", "pipette", "camera", "run"],
                     camera=True, speed=20.0)  # the webcam's frames are wall time: x20, as its moves were measured
    SimConfig.of(cfg).camera_mount = CameraConfig.of(cfg).mount = mount
    if not lens:
        CameraConfig.of(cfg).lens = None
    path = tmp_path / "bench.toml"
    cfg.save(path)
    procs.rainbot("router", "--config", str(path), name="router")
    wait_for(port_open(f"tcp/127.0.0.1:{port}"), 10, "router")
    with Lab.connect(path) as lab:
        start_bench(procs, path, lab, services=("gantry", "pipette", "camera", "run"))
        wait_for(lambda: lab.state("camera").data["camera"] == "ok", 20, "frames from the bench's webcam")
        yield path, lab


@pytest.fixture(params=["frame"])
def bench(procs, tmp_path, request):
    with camera_bench(procs, tmp_path, request.param) as b:
        yield b


def _calibrate(path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rainbot", "camera", "calibrate", "-c", str(path), *extra],
                          capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)


def park_for_calibration(lab) -> None:
    """Homed, then the carriage up at X 0 (out of the markers' way) with the bed mid-travel: a camera on the
    frame sees all of the bed's markers only there (docs/devices.md)."""
    lab.gantry.home()
    lab.gantry.move_to(0.0, 215.0, 505.0)


def measured_at_rest(lab, x: float, y: float, z: float) -> dict:
    """The camera's state once it has measured the carriage at rest at (x, y, z)."""
    lab.gantry.move_to(x, y, z)

    def measured() -> bool:
        d = lab.state("camera").data
        return d["at_rest"] and d["measured"] is not None and d["commanded"][:2] == [x, y]

    wait_for(measured, 10, f"a measurement at rest at {x}, {y}")
    return lab.state("camera").data


def _true_homography(cfg) -> np.ndarray:
    """The simulated camera's own image -> deck-plane map (its pose and lens as the simulator has them)."""
    from rainbot.services.bench.camera_sim import look_down
    from rainbot.services.bench.config import SimConfig
    from rainbot.services.camera.geometry import deck_map

    sim = SimConfig.of(cfg)
    return deck_map(sim.camera_lens, *look_down(sim.camera_at, sim.camera_tilt_deg))[0]


@pytest.mark.slow
@pytest.mark.parametrize("bench", ["frame", "bed"], indirect=True)
def test_calibration_recovers_the_camera_and_a_move_is_measured_where_it_was_commanded(bench):
    from rainbot.services.camera.config import CameraConfig
    from rainbot.services.camera.geometry import to_deck
    from rainbot.shared.config import load_config

    path, lab = bench
    assert lab.state("camera").data["calibrated"] is False
    park_for_calibration(lab)
    res = _calibrate(path)
    assert res.returncode == 0, res.stdout + res.stderr
    cal = CameraConfig.of(load_config(path)).calibration  # saved into the bench config
    assert cal is not None and cal.markers == 9 and cal.residual_mm < 0.5, cal
    assert f"residual {cal.residual_mm:.3f} mm RMS" in res.stdout
    # The fitted deck-plane map against the simulator's true one, over the deck: within half a millimetre.
    grid = np.array([[u, v] for u in range(40, 640, 80) for v in range(40, 480, 80)], dtype=float)
    truth = to_deck(_true_homography(load_config(path)), grid)
    if cal.bed_y is not None:  # on the frame: the bed's markers lay shifted by where the bed was (the sim's frame)
        from rainbot.services.bench.config import SimConfig

        truth[:, 1] += cal.bed_y - SimConfig.of(load_config(path)).camera_at[1]
    inside = (truth[:, 0] > 0) & (truth[:, 0] < 430) & (truth[:, 1] > 0) & (truth[:, 1] < 430)
    assert np.abs(to_deck(np.asarray(cal.homography), grid) - truth)[inside].max() < 0.5
    assert lab.state("camera").data["calibrated"] is True  # the running service uses it at once

    errors = []
    points = [(100.0, 150.0, 250.0), (320.0, 300.0, 150.0), (60.0, 380.0, 50.0)]
    if cal.bed_y is not None:  # on the frame, the bed's whole Y travel: no false fault wherever the bed has moved
        points += [(200.0, 425.0, 300.0), (250.0, 5.0, 300.0)]
    for x, y, z in points:
        d = measured_at_rest(lab, x, y, z)
        true_xy = lab.call("bench", "truth")["position"][:2]
        errors.append(float(np.hypot(d["measured"][0] - true_xy[0], d["measured"][1] - true_xy[1])))
        assert d["residual_mm"] < 1.0, d  # measured against commanded
    assert max(errors) < 1.0, errors  # and against the simulator's truth
    assert lab.state("camera").fault is None
    lab.call("bench", "inject", camera_dark=True)  # the lens covered: frames, and no marker in them
    wait_for(lambda: not lab.state("camera").data["marker_seen"], 5, "the marker not seen")
    st = lab.state("camera")
    assert st.data["measured"] is None and st.data["camera"] == "ok" and st.fault is None  # said, not a fault
    lab.call("bench", "inject", camera_dark=False)
    wait_for(lambda: lab.state("camera").data["marker_seen"], 5, "the marker back")
    lab.call("bench", "inject", camera_garbage=True)  # frames that do not decode: said, and the stream reopened
    wait_for(lambda: lab.state("camera").data["camera"].startswith("unreadable frames from http://"), 20,
             "the unreadable frames said")
    assert "camera" in lab.alive() and lab.state("camera").fault is None
    lab.call("bench", "inject", camera_garbage=False)
    wait_for(lambda: lab.state("camera").data["camera"] == "ok", 30, "frames again")


@pytest.mark.slow
def test_a_belt_slip_raises_the_camera_fault_and_pauses_a_running_protocol(bench, procs, tmp_path):
    path, lab = bench
    park_for_calibration(lab)
    assert _calibrate(path, "--dry-run").returncode == 0
    faults: list[dict] = []
    lab.subscribe("rainbot/bench/camera/event", lambda k, d: faults.append(d) if d["kind"] == "fault" else None)
    proto = tmp_path / "p.toml"
    steps = []
    for k in range(1, 4):  # the carriage rests while the vessel stirs: the camera has time to look
        steps += [{"kind": "transfer", "source": "red", "destination": f"plate:A{k}", "volume_ul": 200},
                  {"kind": "mix", "seconds": 60}]
    proto.write_text(_toml(steps))
    log = tmp_path / "run.jsonl"
    procs.rainbot("run", str(proto), "-c", str(path), "--log", str(log), name="run")
    wait_for(lambda: (st := lab.state("run")) is not None and st.data["state"] == "running", 60, "the run")
    wait_for(lambda: log.exists() and any('"done"' in line for line in log.read_text().splitlines()), 120,
             "a first transfer done")
    assert faults == []  # a true carriage is no fault
    lab.call("bench", "inject", belt_slip_mm=[0.0, 3.0])  # the bed's belt: only the bed's markers show it
    wait_for(lambda: faults, 60, "the camera's fault")
    assert faults[0]["data"]["kind"] == "position_mismatch" and faults[0]["data"]["stops_run"] is True
    assert 2.0 < faults[0]["data"]["residual_mm"] < 4.5, faults[0]
    wait_for(lambda: lab.state("run").data["paused"], 120, "the run paused")
    run = lab.state("run").data
    assert "camera:" in run["message"] and "slipped belt" in run["message"], run
    assert lab.state("camera").fault is not None
    done = sum(1 for line in log.read_text().splitlines() if json.loads(line)["kind"] == "done")
    assert done < len(steps)  # it stopped before the end, waiting for the operator
    lab.call("run", "abort")


@pytest.mark.slow
def test_no_camera_and_a_required_camera(procs, tmp_path):
    """The service stays up and says what is wrong; only a required camera pauses runs (a stops_run fault)."""
    from rainbot.lab import Lab
    from rainbot.services.bench.simconfig import sim_config
    from rainbot.shared.errors import DeviceError

    port = free_port()
    cfg = sim_config(tmp_path / "run", router_port=port, services=["camera"], camera=True, speed=20.0)
    cfg.section("camera").source = f"http://127.0.0.1:{free_port()}/stream.mjpg"  # nobody serves it
    cfg.section("camera").required = True
    path = tmp_path / "bench.toml"
    cfg.save(path)
    procs.rainbot("router", "--config", str(path), name="router")
    wait_for(port_open(f"tcp/127.0.0.1:{port}"), 10, "router")
    with Lab.connect(path) as lab:
        faults: list[dict] = []
        lab.subscribe("rainbot/bench/camera/event", lambda k, d: faults.append(d) if d["kind"] == "fault" else None)
        procs.rainbot("camera", "--config", str(path), name="camera")
        wait_for(lambda: "camera" in lab.alive(), 20, "the camera service, without a camera")
        wait_for(lambda: lab.state("camera").data["camera"].startswith("no camera at http://127.0.0.1:"), 10,
                 "the state saying so")
        with pytest.raises(DeviceError, match="not delivering frames"):
            lab.call("camera", "calibrate", frames=2)
        wait_for(lambda: faults, 10, "the required camera's fault")
        assert faults[0]["data"]["kind"] == "camera_lost" and faults[0]["data"]["stops_run"] is True
        assert "camera" in lab.alive()  # still up, still trying


def test_the_twin_shows_the_frames_and_plots_commanded_against_measured(tmp_path):
    """A bus log with the camera's two streams, rendered by the twin: the frames as images, the positions
    as plots and a point in the scene; none of it of unknown shape."""
    import cv2
    from rainbot.services.twin.buslog import BusLog, Record
    from rainbot.shared import messages as m

    from .test_twin import rrd_rows

    ok, jpg = cv2.imencode(".jpg", np.full((48, 64, 3), 120, np.uint8))
    assert ok
    log = BusLog(tmp_path / "buslog", "bench")
    for i in range(3):
        t = 1_000_000_000 * (i + 1)
        log.append(Record("rainbot/bench/camera/frame", None, t, "image/jpeg", jpg.tobytes()))
        pos = m.CameraPosition(frame=i, marker_seen=True, measured=(100.0 + i, 150.0), commanded=(100.0, 150.0, 250.0),
                               residual_mm=float(i), at_rest=True)
        log.append(Record("rainbot/bench/camera/position", None, t + 1, m.MSGPACK, m.encode(pos)))
    log.close()
    (tmp_path / "bench.toml").write_text('cell = "bench"\nservices = []\n')
    out = subprocess.run([sys.executable, "-m", "rainbot", "twin", "-c", str(tmp_path / "bench.toml"),
                          "--from", str(log.path), "--out", str(tmp_path / "past.rrd")],
                         capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert out.returncode == 0, out.stderr
    assert "6 samples rendered" in out.stdout and "(0 of unknown shape" in out.stdout, out.stdout
    rows = rrd_rows(tmp_path / "past.rrd")
    assert len(rows["/camera/image"]) == 3
    assert len(rows["/plots/camera/x_measured"]) == 3 and len(rows["/plots/camera/x_commanded"]) == 3
    assert "/bench/deck/camera_measured" in rows


def test_a_wrong_lens_is_refused_at_calibration_not_measured_with():
    """The deck markers as the simulator's true lens (554 px, barrel distortion) sees them, solved with the
    lens a config might assume (800 px, none): the fit is millimetres off, and refused."""
    import cv2
    from rainbot.services.bench.camera_sim import look_down
    from rainbot.services.bench.config import SIM_LENS
    from rainbot.services.bench.simconfig import SIM_MARKERS
    from rainbot.services.camera.config import DeckMarker, Lens
    from rainbot.services.camera.geometry import camera_matrix, marker_corners, solve
    from rainbot.shared.errors import DeviceError

    rvec, tvec = look_down((215.0, 215.0, 900.0), 2.0)
    markers = [DeckMarker(id=i, x=x, y=y, z=z) for i, (x, y, z) in enumerate(SIM_MARKERS)]

    def seen_through(lens: Lens, believed: Lens) -> dict[int, np.ndarray]:
        out = {}
        for mk in markers:
            px, _ = cv2.projectPoints(marker_corners(mk.x, mk.y, mk.z, 50.0), rvec, tvec, camera_matrix(lens),
                                      np.array([lens.k1, lens.k2, 0, 0, 0]))
            und = cv2.undistortPoints(px, camera_matrix(believed), np.array([believed.k1, believed.k2, 0, 0, 0]),
                                      P=camera_matrix(believed))
            out[mk.id] = und.reshape(4, 2)
        return out

    good = solve(seen_through(SIM_LENS, SIM_LENS), markers, 50.0, SIM_LENS, max_residual_mm=1.0)
    assert good.residual_mm < 0.05  # the right lens: exact
    wrong = Lens(fx=800.0, fy=800.0, cx=320.0, cy=240.0)
    with pytest.raises(DeviceError, match=r"fit to .* mm RMS, more than 1 mm .*lens") as ei:
        solve(seen_through(SIM_LENS, wrong), markers, 50.0, wrong, max_residual_mm=1.0)
    assert ei.value.code == "residual"


@pytest.mark.slow
def test_the_lens_is_measured_from_a_charuco_board_before_anything_is_measured(procs, tmp_path):
    """No [camera] lens: nothing is measured and the deck calibration is refused, saying how to get one;
    `camera calibrate-lens` (the real CLI) on views of a board the simulator renders through its own lens
    measures that lens and saves it; the deck calibration then fits, and a move is measured where it was."""
    import threading

    from rainbot.services.bench.config import SimConfig
    from rainbot.services.camera.config import CameraConfig
    from rainbot.shared.config import load_config

    with camera_bench(procs, tmp_path, lens=False) as (path, lab):
        assert "run `rainbot-svc camera calibrate-lens`" in lab.state("camera").data["lens"]
        res = _calibrate(path)
        assert res.returncode != 0 and "no lens calibration" in res.stderr, res.stderr
        park_for_calibration(lab)
        rng = np.random.default_rng(3)
        poses = [[215 + rng.uniform(-220, 220), 215 + rng.uniform(-160, 160), rng.uniform(150, 450),
                  rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(-40, 40)] for _ in range(40)]
        out: dict = {}
        cli = threading.Thread(target=lambda: out.update(r=subprocess.run(
            [sys.executable, "-m", "rainbot", "camera", "calibrate-lens", "--views", "12", "-c", str(path)],
            capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)))
        cli.start()
        wait_for(lambda: lab.state("camera").data["lens_views"] is not None, 30, "the lens calibration listening")
        for pose in poses:  # a person moving the board between views
            if not cli.is_alive():
                break
            views = lab.state("camera").data["lens_views"]
            if views is None:  # no longer collecting: it has its views (its exit says whether it fitted)
                break
            lab.call("bench", "inject", camera_board=pose)
            with contextlib.suppress(TimeoutError, AssertionError):  # a view it did not keep: the next pose
                wait_for(lambda n=views: (lab.state("camera").data["lens_views"] or 0) > n or not cli.is_alive(), 3,
                         "the view kept")
        cli.join(60)
        lab.call("bench", "inject", camera_board=[])
        r = out["r"]
        assert r.returncode == 0, r.stdout + r.stderr
        lens = CameraConfig.of(load_config(path)).lens
        true = SimConfig.of(load_config(path)).camera_lens
        assert lens is not None and lens.width == 640 and lens.rms_px < 0.5, lens
        assert lens.fx == pytest.approx(true.fx, rel=0.03) and lens.fy == pytest.approx(true.fy, rel=0.03)
        assert abs(lens.cx - true.cx) < 8 and abs(lens.cy - true.cy) < 8
        assert lab.state("camera").data["lens"] == "calibrated"
        res = _calibrate(path)
        assert res.returncode == 0, res.stdout + res.stderr
        cal = CameraConfig.of(load_config(path)).calibration
        assert cal.residual_mm < 0.5, cal
        d = measured_at_rest(lab, 150.0, 250.0, 200.0)
        true_xy = lab.call("bench", "truth")["position"][:2]
        assert np.hypot(d["measured"][0] - true_xy[0], d["measured"][1] - true_xy[1]) < 1.0, d
