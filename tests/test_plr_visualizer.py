"""PyLabRobot's own visualiser, in a real headless browser, follows a PyLabRobot protocol on the simulated bench:
the page (PyLabRobot's index.html, lib.js and vis.js, served by its Visualizer) draws the deck built from the
rainbot deck, and its tip spots and wells change as the bench's transfers land.

The page loads Konva from a CDN. Nothing here leaves the machine: Chromium resolves every name to nothing but
that CDN's, which it is sent to a local TLS server holding Konva from the npm registry (.ci/run fetches it:
`npm pack konva@8.4.3 --pack-destination tests/.cache`)."""

from __future__ import annotations

import asyncio
import http.server
import os
import ssl
import subprocess
import tarfile
import threading
from pathlib import Path

import pytest

pytest.importorskip("pylabrobot", reason="the plr extra: pip install 'rainbot[plr]'")
pytest.importorskip("websockets", reason="PyLabRobot's visualiser needs websockets")

from pylabrobot.liquid_handling import LiquidHandler
from pylabrobot.visualizer import Visualizer
from rainbot.shared.ports import free_port

from rainbot.plr import RainbotBackend

from .conftest import REPO, wait_for
from .support.browser import chromium
from .test_pipette_bench import start_bench

KONVA = REPO / "tests" / ".cache" / "konva-8.4.3.tgz"
CDN = "unpkg.com"  # where PyLabRobot's page loads Konva from


def _konva() -> bytes:
    if not KONVA.exists():
        why = f"needs Konva for PyLabRobot's page: npm pack konva@8.4.3 --pack-destination {KONVA.parent}"
        if os.environ.get("CI"):
            pytest.fail(f"CI runs the visualiser's test (.ci/run fetches Konva): {why}")
        pytest.skip(why)
    with tarfile.open(KONVA) as tgz:
        member = tgz.extractfile("package/konva.min.js")
        assert member is not None
        return member.read()


class _Cdn(threading.Thread):
    """The CDN, on loopback over TLS: Konva at any path that names it, nothing else."""

    def __init__(self, konva: bytes, tmp: Path) -> None:
        super().__init__(daemon=True)
        subprocess.run(["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
                        "-keyout", str(tmp / "cdn.key"), "-out", str(tmp / "cdn.crt"), "-days", "1",
                        "-subj", f"/CN={CDN}"], check=True, capture_output=True, timeout=60)
        self.asked: list[str] = []

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(h) -> None:
                self.asked.append(h.path)
                found = h.path.endswith("/konva.min.js")
                h.send_response(200 if found else 404)
                h.send_header("Content-Type", "application/javascript")
                h.send_header("Content-Length", str(len(konva) if found else 0))
                h.end_headers()
                if found:
                    h.wfile.write(konva)

            def log_message(h, *_args: object) -> None:
                pass

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        ctx.load_cert_chain(tmp / "cdn.crt", tmp / "cdn.key")
        self.httpd.socket = ctx.wrap_socket(self.httpd.socket, server_side=True)
        self.port = self.httpd.server_address[1]

    def run(self) -> None:
        self.httpd.serve_forever(poll_interval=0.2)


@pytest.mark.slow  # a bench, a gantry, a pipette and a browser
def test_plr_visualiser_follows_the_protocol_on_the_simulated_bench(procs, router, lab, tmp_path):
    konva = _konva()
    path, _cfg = router
    start_bench(procs, path, lab)
    lh = LiquidHandler(backend=RainbotBackend(path), deck=RainbotBackend.deck_for(path))
    loop = asyncio.new_event_loop()
    loop.run_until_complete(lh.setup())
    vis = Visualizer(lh, ws_port=free_port(), fs_port=free_port(), open_browser=False, name="rainbot")
    cdn = _Cdn(konva, tmp_path)
    cdn.start()
    drv = None
    try:
        loop.run_until_complete(vis.setup())
        # every name resolves to nothing but the CDN's, sent to the loopback server; the page itself is on
        # 127.0.0.1, so nothing leaves the machine (bootstrap's styles, jszip and html2canvas go unloaded)
        drv = chromium(1200, 800, args=(f"--host-resolver-rules=MAP {CDN} 127.0.0.1:{cdn.port}, "
                                        "MAP * ~NOTFOUND, EXCLUDE 127.0.0.1", "--ignore-certificate-errors"))
        drv.get(f"http://127.0.0.1:{vis.fs_port}/")

        def page(js: str):
            return drv.execute_script(f"try {{ return {js}; }} catch (e) {{ return null; }}")

        wait_for(lambda: page("document.getElementById('status-label').innerText") == "Connected", 60,
                 "the page connected to the visualiser's websocket")
        tips, plate, red = lh.deck.get_resource("tips"), lh.deck.get_resource("plate"), lh.deck.get_resource("red")
        a1, b1, well = tips.get_item("A1").name, tips.get_item("B1").name, plate.get_item("A1").name
        wait_for(lambda: page(f"resources['{well}'] !== undefined"), 30, "the deck drawn on the page")
        assert any(p.endswith("/konva.min.js") for p in cdn.asked)  # the page drew with the Konva it was served
        for name in ("tips", "plate", "red", "trash"):  # the rainbot deck's labware, by its names
            assert page(f"resources['{name}'] !== undefined"), name
        assert page(f"resources['{a1}'].has_tip") is True and page(f"resources['{well}'].volume") == 0
        red0 = page("resources['red'].volume")
        assert red0 == pytest.approx(red.tracker.get_used_volume()) and red0 > 300

        async def protocol() -> None:
            await lh.pick_up_tips(tips["A1"])
            await lh.aspirate([red], vols=[300])
            await lh.dispense(plate["A1"], vols=[300])
            await lh.discard_tips()

        loop.run_until_complete(protocol())
        wait_for(lambda: page(f"resources['{a1}'].has_tip") is False, 30, "the used tip gone from the page's rack")
        wait_for(lambda: (page(f"resources['{well}'].volume") or 0) > 0, 30, "the dispensed volume on the page")
        landed = lab.call("bench", "truth")["volumes"]["plate:A1"]["red"]
        assert page(f"resources['{well}'].volume") == pytest.approx(landed, rel=0.03)  # what the world holds
        assert page("resources['red'].volume") == pytest.approx(red0 - 300, rel=0.03)
        assert page(f"resources['{b1}'].has_tip") is True  # only the tip used
    finally:
        try:
            if vis.setup_finished:  # before the browser goes: the page is told to stop
                loop.run_until_complete(vis.stop())
        finally:
            if drv is not None:
                drv.quit()
            cdn.httpd.shutdown()
            loop.run_until_complete(lh.stop())  # the run ends, and the bus session with it
            loop.close()
