"""The sensor service over the bus against the simulated bench's GY-33 and AS7341 bridge (real ptys)."""

from __future__ import annotations

import json

import pytest
from rainbot.services.sensor.config import SensorConfig
from rainbot.shared.errors import BadInput, CommandTimeout, Refused

from .conftest import wait_for
from .test_pipette_bench import start_bench


@pytest.mark.slow
def test_measure_blank_dark_saturation_silence_and_bad_frames(procs, router, lab):
    path, cfg = router
    start_bench(procs, path, lab, services=("sensor",))
    st = lab.state("sensor")
    assert st.data["sensors"] == ["as7341", "gy33"] and st.data["default"] == "as7341"
    with pytest.raises(Refused, match="no blank reference"):
        lab.sensor.measure(n=3)
    dark = lab.sensor.dark(n=5)
    blank = lab.sensor.blank(n=5)
    assert max(dark["counts"][:8]) < 200 < min(blank["counts"][:8])
    refs = json.loads((cfg.path(SensorConfig.of(cfg).references)).read_text())
    assert refs["as7341"]["blank"] == pytest.approx(blank["counts"]) and refs["as7341"]["dark"] == dark["counts"]

    m = lab.sensor.measure(n=8)
    assert m["n"] == 8 and len(m["counts_sd"]) == 10 and m["wavelengths"][0] == 415
    assert all(0.95 < v <= 1.0 for v in m["normalised"])  # the vessel holds clear water: like the blank
    assert all(0 <= sd < 0.02 for sd in m["normalised_sd"]) and max(m["normalised_sd"]) > 0  # noisy, not fake

    lab.sensor.blank(n=3, sensor="gy33")
    g = lab.sensor.measure(n=3, sensor="gy33")
    assert g["channels"] == ["r", "g", "b", "clear"] and len(g["normalised"]) == 3
    with pytest.raises(BadInput, match="'tcs34725' is not configured"):
        lab.sensor.measure(sensor="tcs34725")
    with pytest.raises(BadInput, match=r"args\.n"):
        lab.call("sensor", "measure", n=0)

    lab.call("bench", "inject", as7341_gain_index=10)  # 512x: a blank saturates
    with pytest.raises(Refused, match=r"saturated reading .* lower the gain or the integration time"):
        lab.sensor.measure(n=3)
    lab.call("bench", "inject", as7341_gain_index=8)

    lab.call("bench", "inject", corrupt_lines=3)
    wait_for(lambda: lab.state("sensor").data["bad_frames"]["as7341"] >= 3, 10, "bad lines counted")
    assert "checksum" in lab.state("sensor").data["last_error"]["as7341"]
    assert lab.sensor.measure(n=3)["n"] == 3  # and readings go on

    lab.call("bench", "inject", sensors_silent=True)
    with pytest.raises(CommandTimeout, match="as7341 gave 0 of 3 readings"):
        lab.sensor.measure(n=3)
    lab.call("bench", "inject", sensors_silent=False)
    assert lab.sensor.measure(n=3)["n"] == 3
    assert "sensor" in lab.alive()
