"""Our simulated printer against the real klippy and Moonraker: every exchange of the transcripts in
tests/data/klipper (recorded from real klippy and Moonraker; see its README) replayed and compared.

Stated tolerances: each `ok` arrives within 0.25 s of the real host's latency (the transcripts' MCU
moved in no time, so the simulator runs at x1e9 time for them: motion takes no wall time either); the
restart's deafness is 1.0 s here against the real 1.05 s; `// mcu:` step counts are not compared
(the file-output MCU never triggers an endstop, so its homing runs full length), nor Moonraker's
`motion_report.live_position`, which that MCU leaves at zero (ours must equal the position at rest).
"""

from __future__ import annotations

import pytest
from rainbot.services.bench.clock import Clock
from rainbot.services.bench.klipper_pty import KlipperPty
from rainbot.services.bench.klipper_sim import KlipperSim

from .support.transcripts import DATA, Replayer, normalise, parse

OK_TOLERANCE_S = 0.25  # the real host answered within ms; a loaded 2-core machine sometimes schedules 0.1 s late
# The e-stop session waits out the real host's restart deafness and timings: the slow tier.
CASES = [("klippy-pty-basics.txt", 0, "n4max_variant.cfg"), ("klippy-pty-basics.txt", 1, "n4max_variant.cfg"),
         pytest.param("klippy-pty-estop.txt", 0, "n4max_variant.cfg", marks=pytest.mark.slow),
         ("klippy-pty-order.txt", 0, "n4max_project.cfg"), ("klippy-pty-order.txt", 1, "n4max_homing_override.cfg")]


def _instant_sim(cfg: str) -> KlipperSim:
    return KlipperSim(DATA / cfg, clock=Clock(1e9), restart_s=1.0e9)


def _case_id(case) -> str:
    name, index, _cfg = case.values if hasattr(case, "values") else case
    return f"{name}[{index}]"


@pytest.mark.parametrize(("name", "index", "cfg"), CASES, ids=[_case_id(c) for c in CASES])
def test_simulator_answers_every_exchange_as_real_klippy(tmp_path, name, index, cfg):
    session = parse(name)[index]
    sim = _instant_sim(cfg)
    pty = KlipperPty(sim, tmp_path / "printer")
    client = Replayer(str(tmp_path / "printer"))
    pty.announce()
    try:
        client.play(session)
    finally:
        client.close()
        pty.close()
        sim.close()
    ours = [normalise(r.text) for r in client.got]
    theirs = [normalise(ln.text) for ln in session.lines]
    assert ours == theirs, "\n".join(f"{o!r:70} {t!r}" for o, t in zip(ours + [""] * 99, theirs + [""] * 99,
                                                                         strict=False) if o or t)
    for j, ln in enumerate(session.lines):  # each command's ok as fast as the real host's, within tolerance
        if ln.is_ok and ln.answers is not None and session.sends[ln.answers].ok_after is not None:
            latency = client.got[j].t - client.sent_at[ln.answers]
            assert latency <= session.sends[ln.answers].ok_after + OK_TOLERANCE_S, (session.sends[ln.answers], latency)
    for i, s in enumerate(session.sends):  # silence where the real host was silent (deaf while restarting)
        if s.no_ok_within is not None:
            first_ok = next(r for r in client.got[s.pos:] if r.text == "ok")
            assert first_ok.t - client.sent_at[i] >= s.no_ok_within - 0.02, s
    if session.order is not None:
        order = [ax.upper() for ax, _ in sim.homing_log]
        expected = [w for w in session.order.replace(",", " ").split() if w in ("X", "Y", "Z")]
        assert order == expected, (order, session.order)
        assert dict(sim.homing_log)["z"] is True  # Z towards + (dir=1), to the top


HOST_FIELDS = {"hostname", "klipper_path", "python_path", "process_id", "user_id", "group_id", "log_file",
               "config_file", "software_version", "cpu_info"}


def _same_body(ours: dict, theirs: dict) -> None:
    if "error" in theirs:
        assert set(ours["error"]) == set(theirs["error"]) and ours["error"]["code"] == theirs["error"]["code"]
        assert ours["error"]["message"] == theirs["error"]["message"]
        return
    res, exp = ours["result"], theirs["result"]
    if isinstance(exp, dict) and "status" in exp:  # objects/query: the status exactly, eventtime a number
        ours_status, their_status = dict(res["status"]), dict(exp["status"])
        if "motion_report" in their_status:  # the file-output MCU's live position stays zero (README): ours is live
            assert ours_status.pop("motion_report")["live_position"][:3] == ours_status["toolhead"]["position"][:3]
            their_status.pop("motion_report")
        assert isinstance(res["eventtime"], float) and ours_status == their_status
    elif isinstance(exp, dict) and "klippy_connected" in exp:  # server/info: the parts a client reads
        for k in ("klippy_connected", "klippy_state", "api_version", "api_version_string"):
            assert res[k] == exp[k], k
    elif isinstance(exp, dict):  # printer/info: the state exactly; host details are the simulator's own
        assert set(res) == set(exp)
        assert {k: v for k, v in res.items() if k not in HOST_FIELDS} == \
            {k: v for k, v in exp.items() if k not in HOST_FIELDS}
    else:
        assert res == exp


@pytest.mark.slow  # an HTTP server and every exchange (the klippy transcripts stay in the fast tier)
def test_moonraker_simulator_answers_every_exchange_as_real_moonraker(tmp_path):
    import json
    import time
    import urllib.error
    import urllib.request

    from rainbot.services.bench.moonraker_sim import MoonrakerSim

    from .support.transcripts import http_appendix, parse_http

    exchanges, ready_at = parse_http()
    sim = KlipperSim(DATA / "n4max_variant.cfg", clock=Clock(1e9), restart_s=1.27e9)
    srv = MoonrakerSim(sim, api_key="k3y")
    pty = KlipperPty(sim, tmp_path / "printer")  # klippy echoes the API's commands' output on its terminal
    terminal = Replayer(str(tmp_path / "printer"))
    pty.announce()

    def request(method: str, path: str, key: bool) -> tuple[int, dict]:
        req = urllib.request.Request(srv.url + path, data=b"" if method == "POST" else None, method=method)
        if key:
            req.add_header("X-Api-Key", "k3y")
        try:
            with urllib.request.urlopen(req, timeout=10) as resp:
                return resp.status, json.loads(resp.read())
        except urllib.error.HTTPError as exc:
            return exc.code, json.loads(exc.read())

    try:
        t0 = time.monotonic() - exchanges[0].t
        polled = False
        restarted = restarted_t = 0.0
        for ex in exchanges:
            if ex.t > ready_at and not polled:  # the restart: poll as the recorder did until klippy is back
                codes = []
                while True:
                    code, body = request("GET", "/printer/info", True)
                    codes.append((code, body.get("error", {}).get("message")))
                    if code == 200:
                        break
                    assert time.monotonic() - t0 < ready_at + 1.0, codes
                elapsed = time.monotonic() - t0 - restarted
                assert set(codes[:-1]) == {(503, "Klippy Host not connected")}, codes
                assert body["result"]["state"] == "ready" and abs(elapsed - (ready_at - restarted_t)) < 0.3, elapsed
                polled = True
            delay = ex.t - (time.monotonic() - t0)
            if delay > 0:
                time.sleep(delay)
            code, body = request(ex.method, ex.path, ex.key)
            assert code == ex.code, (ex, body)
            _same_body(body, ex.body)
            if ex.path == "/printer/firmware_restart" and code == 200:
                restarted, restarted_t = time.monotonic() - t0, ex.t
        time.sleep(0.2)
    finally:
        terminal.close()
        pty.close()
        srv.close()
        sim.close()
    assert [r.text for r in terminal.got] == http_appendix()
