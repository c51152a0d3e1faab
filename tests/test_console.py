"""The browser console in the distribution's headless Chromium: E-STOP from the page, operator control and
approvals, bad input, the gateway's loss and recovery; its edge (Origin, CSRF) over plain HTTP."""

from __future__ import annotations

import json
import shutil
import signal
import time
import urllib.error
import urllib.request

import pytest
from rainbot.services.gate.passwords import hash_password
from rainbot.shared.errors import EStopped, Refused
from rainbot.shared.ports import free_port, port_open

from .conftest import at_sim_speed, start_long_move, wait_for
from .support.browser import chromium
from .test_campaign import _campaign_file
from .test_pipette_bench import start_bench

ALL = ("gantry", "pipette", "sensor", "run")
PASSWORD = "correct horse battery"


@pytest.fixture
def browser():
    drv = chromium(480, 1400)
    drv.set_page_load_timeout(30)
    yield drv
    drv.quit()


def start_console(procs, router, name="console", *extra: str):
    """The bench config given a [console] port and a [gate] operator; the operators' gate and the console
    started on it (the gate once: a restarted console finds it still there)."""
    from rainbot.services.console.config import ConsoleConfig
    from rainbot.services.gate.config import GateConfig
    from rainbot.shared.config import load_config

    path, _cfg = router
    cfg = load_config(path)
    console, gate = ConsoleConfig.of(cfg), GateConfig.of(cfg)
    if not gate.operators:
        gate.operators = {"alice": hash_password(PASSWORD)}
    if console.port == ConsoleConfig().port:
        console.port = free_port()
    cfg.save(path)
    if not any(p.args[3] == "gate" and p.poll() is None for p in procs.procs):
        procs.rainbot("gate", "-c", str(path), *extra, name="gate")
    procs.rainbot("console", "-c", str(path), *extra, name=name)
    wait_for(port_open(f"tcp/127.0.0.1:{console.port}"), 30, "the console")
    return f"http://127.0.0.1:{console.port}/"


def open_page(drv, url):
    drv.get(url)
    wait_for(lambda: text_of(drv, "banner") == "connected", 15, "the page connected")


def row(drv, service: str) -> str:
    """A service's row as shown (read in one script: the table is redrawn on every state)."""
    return drv.execute_script(f'const r = document.querySelector(\'tr[data-service="{service}"]\'); '
                              'return r ? r.innerText : "";')


def reset_button(drv, service: str) -> dict:
    return drv.execute_script(f'const b = document.querySelector(\'button[data-reset="{service}"]\'); '
                              'return b ? {enabled: !b.disabled} : null;')


def text_of(drv, element_id: str) -> str:
    """An element's text, read in one script (parts of the page are redrawn on every change, or reloaded)."""
    return drv.execute_script("const e = document.getElementById(arguments[0]); return e ? e.innerText : '';",
                              element_id) or ""


def message(drv) -> str:
    return text_of(drv, "msg")


def login(drv, url):
    form = drv.find_element("id", "login")
    form.find_element("name", "user").send_keys("alice")
    form.find_element("name", "password").send_keys(PASSWORD)
    form.find_element("css selector", "button").click()
    wait_for(lambda: "operator alice" in text_of(drv, "who"), 15, "logged in")


def ws_send(drv, msg: dict) -> None:
    drv.execute_script("send(arguments[0])", msg)


@pytest.mark.slow
def test_estop_from_the_page_latches_every_actuator_and_reset_then_needs_a_home(procs, router, lab, browser):
    path, _ = router
    start_bench(procs, path, lab, services=ALL)
    url = start_console(procs, router)
    open_page(browser, url)
    wait_for(lambda: "ready" in row(browser, "gantry") and "ready" in row(browser, "pipette"), 15, "services shown")
    events: list[dict] = []
    lab.subscribe("rainbot/bench/console/event", lambda _k, d: events.append(d))
    start_long_move(lab, 20, (400, 400, 450), timeout=10)
    from selenium.webdriver.common.action_chains import ActionChains

    ActionChains(browser).click(browser.find_element("id", "estop")).perform()
    wait_for(lambda: "every actuator latched" in text_of(browser, "stopped"), 5, "acks shown")
    acks = {p.get_attribute("data-ack"): p.text for p in browser.find_elements("css selector", "[data-ack]")}
    assert "latched" in acks["gantry"] and "latched" in acks["pipette"], acks
    assert "stopped" in browser.find_element("tag name", "body").get_attribute("class")  # red until reset
    wait_for(lambda: "LATCHED" in row(browser, "gantry") and "LATCHED" in row(browser, "pipette"), 5, "rows latched")
    assert lab.call("bench", "truth")["printer_state"] == "shutdown"
    with pytest.raises(EStopped):
        lab.gantry.move_to(100, 100, 400)
    # A viewer cannot reset: the button is disabled, and the gateway refuses a hand-made message too.
    assert reset_button(browser, "gantry") == {"enabled": False}
    ws_send(browser, {"type": "reset", "service": "gantry"})
    wait_for(lambda: "needs an operator login" in message(browser), 5, "the refusal shown")
    login(browser, url)
    for name in ("gantry", "pipette"):
        browser.execute_script(f'document.querySelector(\'button[data-reset="{name}"]\').click()')
        alert = browser.switch_to.alert
        assert "must home again" in alert.text or name != "gantry", alert.text
        alert.accept()
        wait_for(lambda n=name: "ready" in row(browser, n), 60, f"{name} reset")
    assert "stopped" not in browser.find_element("tag name", "body").get_attribute("class")
    with pytest.raises(Refused, match="not homed"):
        lab.gantry.move_to(100, 100, 400)
    wait_for(lambda: any(e["kind"] == "operator" and e["data"]["action"] == "reset" and
                         e["data"]["user"] == "alice" for e in events), 5, "who reset it, on the bus")
    assert any(e["kind"] == "operator" and e["data"]["action"] == "estop" and e["data"]["user"] == "viewer"
               for e in events)


@pytest.mark.slow
def test_the_queue_is_shown_and_an_operator_starts_and_removes_queued_runs_from_the_page(procs, router, lab, browser):
    """The run service's queue on the page: a viewer sees it and cannot change it; an operator removes a queued
    run and starts another next."""
    path = at_sim_speed(router)
    start_bench(procs, path, lab, services=("gantry", "pipette", "run"))
    url = start_console(procs, router)
    lab.call("run", "hold")
    proto = {"name": "queued", "steps": [{"kind": "transfer", "source": "red", "destination": "plate:A1",
                                          "volume_ul": 200}]}
    first, second = (lab.run.submit({**proto, "name": name}, "d", source=f"{name}.toml")["item"]
                     for name in ("first", "second"))
    open_page(browser, url)

    def shown() -> list[str]:
        return browser.execute_script('return [...document.querySelectorAll("#queue li[data-item]")]'
                                      '.map((li) => li.dataset.item);')

    wait_for(lambda: shown() == [first, second], 15, "the queue shown")
    assert "no run in hand" in text_of(browser, "run-line")
    assert not browser.execute_script('return [...document.querySelectorAll("#queue button")]'
                                      '.some((b) => !b.disabled);')  # a viewer's: shown, not enabled
    ws_send(browser, {"type": "queue", "verb": "remove", "item": second})
    wait_for(lambda: "needs an operator login" in message(browser), 5, "a viewer refused")
    login(browser, url)
    wait_for(lambda: shown() == [first, second], 15, "the queue shown again")
    ws_send(browser, {"type": "queue", "verb": "remove", "item": "not-an-item"})
    wait_for(lambda: "item" in message(browser) and "pattern" in message(browser), 5, "a bad item refused")
    browser.execute_script(f'document.querySelector(\'#queue li[data-item="{second}"] button[data-queue="remove"]\')'
                           '.click()')
    wait_for(lambda: shown() == [first], 15, "the second run removed")
    assert lab.run.item(second)["state"] == "removed"
    browser.execute_script(f'document.querySelector(\'#queue li[data-item="{first}"] button[data-queue="start"]\')'
                           '.click()')
    wait_for(lambda: lab.run.item(first)["state"] == "done", 90, "the first run started from the page, and done")
    wait_for(lambda: shown() == [] and "no run in hand" in text_of(browser, "run-line"), 15, "the queue empty")


@pytest.mark.slow
def test_bad_input_gets_a_clear_error_and_the_connection_stays(procs, router, lab, browser):
    url = start_console(procs, router)
    open_page(browser, url)
    assert "lost" in row(browser, "gantry")  # declared, not running: shown, not left out
    events: list[dict] = []
    lab.subscribe("rainbot/bench/console/event", lambda _k, d: events.append(d))
    for raw, expect in ((json.dumps({"type": "dance"}), "unknown message type 'dance'"),
                        ("{not json", "message: not JSON"),
                        (json.dumps({"type": "pause", "x": "y" * 20000}), "more than the console takes"),
                        (json.dumps({"type": "reset", "service": ""}), "needs an operator login")):
        browser.execute_script("ws.send(arguments[0])", raw)
        wait_for(lambda e=expect: e in message(browser), 5, expect)
    login(browser, url)
    browser.execute_script("window._first = ws")
    ws_send(browser, {"type": "reset", "service": "", "extra": 1})
    wait_for(lambda: "service" in message(browser) and "extra" in message(browser), 5, "fields named")
    ws_send(browser, {"type": "approve", "version": 3})
    wait_for(lambda: "ceid is not running" in message(browser), 5, "no campaign")
    # the connection stayed up throughout: the one the page opened, still open, never replaced by a reconnect
    assert browser.execute_script("return ws === window._first && ws.readyState === WebSocket.OPEN")
    assert text_of(browser, "banner") == "connected"
    # the approve (valid, refused by the bus) is on the bus; the console's events arrive in order, so a refused
    # message's event would have come before it
    wait_for(lambda: any(e["kind"] == "operator" and e["data"]["action"] == "approve" for e in events), 10,
             "the approve on the bus")
    refused = [e for e in events if e["kind"] == "operator" and e["data"]["action"] in ("dance", "reset")]
    assert not refused  # nothing refused reached the bus
    # The edge, without a browser: a WebSocket from another origin and a POST without the CSRF token are refused.
    req = urllib.request.Request(url + "ws", headers={"Origin": "http://evil.example", "Connection": "Upgrade",
                                                      "Upgrade": "websocket", "Sec-WebSocket-Version": "13",
                                                      "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ=="})
    with pytest.raises(urllib.error.HTTPError, match="403"):
        urllib.request.urlopen(req, timeout=5)
    with pytest.raises(urllib.error.HTTPError, match="403"):
        urllib.request.urlopen(urllib.request.Request(url + "api/estop", data=b"", method="POST"), timeout=5)


@pytest.mark.slow
def test_an_approve_mode_campaign_is_decided_from_the_page(procs, router, lab, browser, tmp_path):
    path = at_sim_speed(router)
    start_bench(procs, path, lab, services=ALL)
    url = start_console(procs, router)
    camp = _campaign_file(tmp_path, budget=8, batch=4, n_init=4, mode="approve")
    procs.rainbot("ceid", "campaign", camp, "-c", str(path), "--out", str(tmp_path / "out"), name="campaign")
    open_page(browser, url)
    wait_for(lambda: "candidates (version" in text_of(browser, "proposal-line"), 240, "the proposal")
    assert len(browser.find_elements("css selector", "#candidates li")) == 4
    assert not browser.find_element("id", "approve").is_enabled()  # a viewer sees it, and cannot decide
    version = lab.state("ceid").data["version"]
    ws_send(browser, {"type": "approve", "version": version})
    wait_for(lambda: "needs an operator login" in message(browser), 5, "the viewer refused")
    assert lab.state("ceid").data["pending"] is not None
    login(browser, url)
    wait_for(lambda: browser.find_element("id", "approve").is_enabled(), 10, "approve enabled")
    browser.find_element("id", "edit-candidate").send_keys("9,9,9,9")
    browser.find_element("id", "edit").click()
    wait_for(lambda: "args.candidate" in message(browser), 10, "the infeasible edit refused")
    browser.find_element("id", "edit-candidate").clear()
    browser.find_element("id", "edit-candidate").send_keys("4,x")
    browser.find_element("id", "edit").click()
    wait_for(lambda: "is not comma-separated integers" in message(browser), 5, "the CLI's parse error")
    ws_send(browser, {"type": "approve", "version": version - 1})  # decided on a proposal that has changed
    wait_for(lambda: "the proposal changed" in message(browser), 5, "a stale version refused")
    browser.find_element("id", "approve").click()
    wait_for(lambda: len(browser.find_elements("css selector", "#plot polyline")) == 2, 240, "the campaign going on")
    wait_for(lambda: (lab.state("ceid").data or {}).get("observations", 0) >= 1, 60, "an observation")


@pytest.mark.slow
def test_the_page_shows_a_lost_gateway_within_3_s_and_recovers_the_full_state(procs, router, lab, browser):
    path, _ = router
    start_bench(procs, path, lab, services=("gantry", "pipette"))
    url = start_console(procs, router)
    open_page(browser, url)
    wait_for(lambda: "ready" in row(browser, "gantry"), 15, "the gantry shown")
    gw = next(p for p in procs.procs if "console" in p.args)
    gw.send_signal(signal.SIGKILL)
    t0 = time.monotonic()
    wait_for(lambda: "connection lost" in text_of(browser, "banner"), 5, "the loss shown")
    assert time.monotonic() - t0 <= 3.5
    browser.execute_script("estop()")  # with nobody to take it, the page says so (and where to stop instead)
    wait_for(lambda: "use the printer's own stop" in message(browser), 5, "the failed stop shown")
    gw.wait(timeout=10)
    start_console(procs, router, name="console-again")
    wait_for(lambda: text_of(browser, "banner") == "connected", 20, "reconnected")
    wait_for(lambda: "ready" in row(browser, "gantry") and "ready" in row(browser, "pipette"), 10, "the full state")
    # With its WebSocket down, the page's E-STOP goes as a plain POST, and every actuator still latches.
    browser.execute_script("ws.onclose = null; ws.close(); estop();")
    wait_for(lambda: "every actuator latched" in text_of(browser, "stopped"), 10, "the POSTed stop's acks")
    assert set(lab.latched()) == {"gantry", "pipette"}


@pytest.mark.slow
def test_the_console_serves_https_when_a_certificate_and_key_are_configured(procs, router, tmp_path):
    import http.client
    import ssl
    import subprocess

    from rainbot.services.console.config import ConsoleConfig
    from rainbot.shared.config import load_config

    if shutil.which("openssl") is None:
        pytest.skip("needs openssl to make a certificate")
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=localhost",
                    "-keyout", str(tmp_path / "console.key"), "-out", str(tmp_path / "console.crt")],
                   check=True, capture_output=True, timeout=60)
    path, _ = router
    cfg = load_config(path)
    console = ConsoleConfig.of(cfg)
    console.port, console.tls_cert, console.tls_key = free_port(), "console.crt", "console.key"
    cfg.save(path)
    procs.rainbot("console", "-c", str(path), name="console")
    wait_for(port_open(f"tcp/127.0.0.1:{console.port}"), 30, "the console")
    ctx = ssl.create_default_context(cafile=str(tmp_path / "console.crt"))
    ctx.check_hostname = False
    with urllib.request.urlopen(f"https://127.0.0.1:{console.port}/", context=ctx, timeout=10) as page:
        assert b"E-STOP" in page.read()
        cookie = page.headers["Set-Cookie"]
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie and "Secure" in cookie
    with pytest.raises((OSError, http.client.HTTPException)):  # plain HTTP on the TLS port gets nowhere
        urllib.request.urlopen(f"http://127.0.0.1:{console.port}/", timeout=5).read()



@pytest.mark.slow
def test_view_login_shows_only_the_stop_and_the_login_until_an_operator_logs_in(procs, router, browser):
    from rainbot.services.console.config import ConsoleConfig
    from rainbot.shared.config import load_config

    path, _ = router
    cfg = load_config(path)
    console = ConsoleConfig.of(cfg)
    console.port, console.view_login = free_port(), True
    cfg.save(path)
    url = start_console(procs, router)
    with pytest.raises(urllib.error.HTTPError, match="401"):
        urllib.request.urlopen(url + "api/state", timeout=5)
    browser.get(url)
    assert browser.find_element("tag name", "body").get_attribute("data-mode") == "login"
    assert browser.find_element("id", "estop").is_displayed() and browser.find_element("id", "login").is_displayed()
    assert not browser.find_element("id", "services").is_displayed()
    browser.execute_script("estop()")  # no socket on the login view: the stop goes as a POST, and is taken
    wait_for(lambda: "E-STOP:" in text_of(browser, "stopped"), 10, "the stop's outcome shown")
    login(browser, url)
    assert browser.find_element("tag name", "body").get_attribute("data-mode") == "console"
    assert browser.find_element("id", "services").is_displayed()


@pytest.mark.slow
def test_a_fleet_console_has_a_panel_per_cell_and_its_estop_latches_every_cell(procs, bare_router, lab, two_cells,
                                                                               browser):
    _path_a, _path_b, b = two_cells  # act1 in the console's cell, act2 in cell b
    url = start_console(procs, bare_router, "console", "--all-cells")
    open_page(browser, url)

    def panel(cell: str) -> str:
        return browser.execute_script(f'const p = document.querySelector(\'.cell-panel[data-cell="{cell}"]\'); '
                                      'return p ? p.innerText : "";')

    wait_for(lambda: "act1: ready" in panel(lab.config.cell) and "act2: ready" in panel("b"), 15, "a panel per cell")
    assert "act2" not in panel(lab.config.cell)  # each cell's own services
    from selenium.webdriver.common.action_chains import ActionChains

    ActionChains(browser).click(browser.find_element("id", "estop")).perform()
    wait_for(lambda: "every actuator latched" in text_of(browser, "stopped"), 5, "acks shown")
    acks = {p.get_attribute("data-ack") for p in browser.find_elements("css selector", "[data-ack]")}
    assert {f"{lab.config.cell}/act1", "b/act2"} <= acks, acks
    assert lab.state("act1").estopped and b.state("act2").estopped
    wait_for(lambda: "act1: LATCHED" in panel(lab.config.cell) and "act2: LATCHED" in panel("b"), 5, "panels latched")
    table = text_of(browser, "fleet-table")
    assert "act2" in table and "act1" in table, table
    # A viewer's reset from a cell's panel is refused by the gateway too (the button is disabled).
    ws_send(browser, {"type": "reset", "cell": "b", "service": "act2"})
    wait_for(lambda: "needs an operator login" in message(browser), 5, "the refusal shown")
    ws_send(browser, {"type": "pause", "cell": "B/x"})
    wait_for(lambda: "cell" in message(browser) and "pattern" in message(browser), 5, "a bad cell named")
    assert b.state("act2").estopped
