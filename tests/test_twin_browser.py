"""The served twin in the distribution's headless Chromium (software WebGL, as on a laptop without a GPU):
while the simulated gantry moves (four short moves a second), the viewer reaches the live edge and stays on it,
on a small laptop's screen with the desktop layout and on a phone's with the phone layout and a phone's user
agent; and nothing the page fetches leaves the host. The laptop is 1280x800: software WebGL rasterises two
or three frames a second there and the viewer takes data in once a frame, so what the layout draws each frame
decides whether it keeps up (benchmarks/twin.py measures the larger sizes).
What the viewer shows is read from the viewer itself (tests/support/viewer.py).
The goals' figures (p99 of a motion's appearance, time to live, the tab's memory over hours) are measured by
benchmarks/twin.py --browser, not here."""

from __future__ import annotations

import statistics
import threading
import time

import pytest
from rainbot.services.twin.scene import TIMELINE
from rainbot.shared.ports import free_port

from .conftest import wait_for
from .support.browser import chromium
from .support.viewer import look, open_viewer
from .test_pipette_bench import start_bench

LOOKS = 20  # once live: looks half a second apart


def _moving(lab, stop: threading.Event) -> threading.Thread:
    """The gantry going back and forth over the deck until `stop` (at most 10 minutes of it)."""
    def run() -> None:
        deadline = time.monotonic() + 600
        while not stop.is_set() and time.monotonic() < deadline:
            for x, y in ((60.0, 80.0), (220.0, 260.0)):
                lab.gantry.move_to(x, y, 250.0)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


@pytest.mark.slow
@pytest.mark.alone  # Chromium's software rasteriser takes both cores: with other tests beside it, it falls behind
def test_the_viewer_follows_the_moving_bench_live_on_a_laptop_and_on_a_phone(procs, router, lab):
    path, _ = router
    start_bench(procs, path, lab, services=("gantry",))
    procs.rainbot("twin", "-c", str(path), "--out", str(path.parent / "twin"), "--grpc-port", str(free_port()),
                  "--web-port", str(free_port()), name="twin")
    wait_for(lambda: "twin" in lab.alive(), 60, "the twin")
    urls = lab.state("twin").data
    lab.gantry.home()
    stop = threading.Event()
    mover = _moving(lab, stop)
    try:
        for size, url, layout in (((1280, 800), urls["url"], "desktop"), ((390, 844), urls["phone_url"], "phone")):
            drv = chromium(*size, webgl=True)
            try:
                open_viewer(drv, url, TIMELINE)
                # the live edge: generous here (the benchmark measures how soon), never reached if it falls behind
                wait_for(lambda d=drv: (look(d, TIMELINE).behind_s or 1e9) < 1.0, 90, f"the {layout} viewer live")
                looks = []
                for _ in range(LOOKS):
                    looks.append(look(drv, TIMELINE))
                    time.sleep(0.5)
                fetched, refused = drv.execute_script(
                    "return [performance.getEntriesByType('resource').map(e => e.name), window._refused]")
            finally:
                drv.quit()
            behind = [s.behind_s for s in looks]
            assert all(s.cursor_timeline == TIMELINE and s.cursor == s.newest for s in looks), looks  # following
            assert statistics.median(behind) < 1.0 and max(behind) < 5.0, (layout, behind)  # and staying live
            views = {name for _, name in looks[-1].views}
            assert {"bench", "events", "gantry X/Y/Z (mm)"} <= views, views
            assert ("relays" in views) == (layout == "desktop"), views  # the phone's layout, not the desktop's
            assert "camera" not in views  # this bench has no camera
            # nothing left this host (the viewer's reports home are refused by the page's policy)
            assert fetched and all(u.startswith("http://127.0.0.1:") for u in fetched), fetched
            assert not any(u.startswith("http://127.0.0.1:") for u in refused), refused  # and nothing of ours
    finally:
        stop.set()
        mover.join(60)


@pytest.mark.slow
def test_the_consoles_twin_on_a_phone_is_the_phone_layout_under_an_estop_that_stays_in_view(procs, router, lab):
    from .test_console import open_page, start_console

    path, _ = router
    procs.rainbot("twin", "-c", str(path), "--out", str(path.parent / "twin"), "--grpc-port", str(free_port()),
                  "--web-port", str(free_port()), name="twin")
    wait_for(lambda: "twin" in lab.alive(), 60, "the twin")
    urls = lab.state("twin").data
    page = start_console(procs, router)
    for (width, height), want in (((390, 844), urls["phone_url"]), ((1280, 900), urls["url"])):
        drv = chromium(width, height)
        try:
            open_page(drv, page)
            wait_for(lambda d=drv: d.execute_script('const f = document.querySelector("#twin iframe"); '
                                                    'return f ? f.src : null;') is not None, 15, "the twin embedded")
            shown = drv.execute_script(
                'const f = document.querySelector("#twin iframe"); f.scrollIntoView({block: "end"}); '
                'const e = document.getElementById("estop").getBoundingClientRect(), '
                'r = f.getBoundingClientRect(); '
                'return {src: f.src, estop: [e.top, e.bottom], frame: [r.top, r.bottom, r.width], '
                'view: [innerWidth, innerHeight], scrolled: scrollY};')
        finally:
            drv.quit()
        assert shown["src"] == want, (width, shown)  # the phone's own layout on a narrow screen, else the laptop's
        top, bottom = shown["estop"]
        assert top >= 0 and bottom <= shown["view"][1], shown  # the E-STOP still in view over the twin
        if width < 600:
            assert shown["scrolled"] > 0, shown  # the twin sits below the fold: the page did scroll to it
            assert shown["frame"][2] >= 0.9 * width - 40 and shown["frame"][1] - shown["frame"][0] >= 0.7 * height, \
                shown  # the scene large: the screen's width and most of its height
