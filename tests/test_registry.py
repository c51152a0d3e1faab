"""A new device is one folder: a test-only package (tests/support/devices/thermo) put on the services'
path is found by the CLI, the registry, the bench config (its own [thermo] section) and the lab client,
and runs on the bus, with no list edited."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from .conftest import wait_for

DEVICES = Path(__file__).parent / "support" / "devices"


@pytest.fixture
def thermo_on_the_path(monkeypatch):
    import rainbot.services

    monkeypatch.setattr(rainbot.services, "__path__", [*rainbot.services.__path__, str(DEVICES)])
    yield
    for name in [m for m in sys.modules if m.startswith("rainbot.services.thermo")]:
        del sys.modules[name]


def test_a_new_device_package_is_found_and_runs_on_the_bus_with_no_list_edited(thermo_on_the_path, router, lab):
    from rainbot.shared.registry import service_info

    from rainbot.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert "thermo" in sub.choices and "gantry" in sub.choices  # its cli.py, found beside the shipped ones
    assert service_info("thermo").client == "rainbot.services.thermo.client:ThermoClient"
    with pytest.raises(AttributeError, match="no service package declares a client by that name"):
        _ = lab.nosuch

    from rainbot.services.thermo.service import ThermoService
    from rainbot.shared.config import load_config
    from rainbot.shared.errors import BadInput

    path, cfg = router
    cfg.save(path)
    with path.open("a") as fh:
        fh.write("\n[thermo]\noffset_c = 1.0\n")  # its own section, validated by the model it declares
    cfg = load_config(path)
    assert cfg.section("thermo").offset_c == 1.0
    cfg.save(path)
    assert load_config(path).section("thermo").offset_c == 1.0  # saved back as a [thermo] table
    svc = ThermoService(cfg)
    svc.start()
    try:
        wait_for(lambda: "thermo" in lab.alive(), 5, "its liveliness token at the router")
        assert lab.thermo.read() == 22.5  # its frontend, made from what its package declares
        assert lab.thermo is lab.thermo
    finally:
        svc.stop()
    text = path.read_text()
    path.write_text(text.replace("offset_c = 1.0", "offset_c = 50.0"))
    with pytest.raises(BadInput, match=r"thermo\.offset_c: Input should be less than or equal to 5"):
        load_config(path)
    path.write_text(text + "\n[thermos]\nx = 1\n")
    with pytest.raises(BadInput, match="thermos: unknown key: not a bench setting, and no service package"):
        load_config(path)


def test_a_new_device_package_is_a_role_of_a_secured_bench_with_no_list_edited(thermo_on_the_path):
    """The router's rules come from what each package declares: the thermometer connects as itself, serves
    its own keys of this cell alone, hears the dead-man's leases and may send no command; the console, the
    gate and the twin keep what theirs say they send."""
    from rainbot.shared import roles

    from rainbot.secure import access_control

    roles.services.cache_clear()  # the packages on the path now, the test's among them
    try:
        acl = access_control("bench")
        assert "thermo" in roles.devices() and "thermo" in [s["id"] for s in acl["subjects"]]
        policy = next(p for p in acl["policies"] if p["subjects"] == ["thermo"])
        assert sorted(policy["rules"]) == ["leases-in", "leases-out", "own-thermo-in", "own-thermo-out"]
        own = next(r for r in acl["rules"] if r["id"] == "own-thermo-in")
        assert own["key_exprs"] == ["rainbot/bench/thermo/**", "rainbot/bench/estop/thermo",
                                    "rainbot/bench/alive/thermo"]
        assert roles.commands()["thermo"] == () and not roles.may_call("thermo", "gantry", "home")
        assert roles.may_call("console", "gate", "login") and not roles.may_call("console", "gantry", "home")
        assert roles.may_call("gate", "gantry", "home") and roles.may_call("twin", "run", "pause")
        camera = next(p for p in acl["policies"] if p["subjects"] == ["camera"])
        watch = next(r for r in acl["rules"] if r["id"] == "watch-camera-in")
        assert "watch-camera-in" in camera["rules"] and watch["key_exprs"] == ["rainbot/bench/gantry/state"]
    finally:
        roles.services.cache_clear()


def test_a_new_device_package_is_drawn_by_the_twin_with_its_own_drawer(thermo_on_the_path, tmp_path):
    """The twin draws a package's stream with the drawer the package declares (its twin.py); a kind that no
    drawer knows is shown as unknown text, not dropped."""
    from rainbot.services.twin.scene import Scene
    from rainbot.services.twin.service import open_recording
    from rainbot.shared.config import Limits

    from .test_twin import rrd_rows

    rec = open_recording("bench", tmp_path / "t.rrd", None)
    scene = Scene(rec, Limits(), None)
    t0 = 10**18
    for i in range(3):
        assert scene.draw("rainbot/bench/thermo/temperature", t0 + i * 10**9, {"v": 1, "celsius": 20.0 + i})
    assert not scene.draw("rainbot/bench/thermo/humidity", t0 + 4 * 10**9, {"v": 1, "percent": 40.0})
    scene.flush()
    rec.flush()
    del rec
    rows = rrd_rows(tmp_path / "t.rrd")
    assert [r["Scalars:scalars"] for r in rows["/plots/thermo"] if r.get("Scalars:scalars")] == [[20.0], [21.0], [22.0]]
    assert any("thermo/humidity" in t for r in rows["/events/unknown"] for t in r["TextLog:text"])

