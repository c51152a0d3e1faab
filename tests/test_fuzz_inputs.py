"""Property-based tests over every decoder and parser that reads outside input: whatever arrives, the
answer is the value or a clear RainbotError (a BadInput naming the field, a DeviceError for a device
that talks nonsense), never another exception, and nothing is changed by the input that was refused."""

from __future__ import annotations

import json
import math
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rainbot.shared.errors import BadInput, CommandTimeout, DeviceError

FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
SLOW = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

MSGPACK_INTS = st.integers(-(2**63), 2**64 - 1)  # what msgpack can encode
json_values = st.recursive(st.none() | st.booleans() | MSGPACK_INTS | st.floats() | st.text(max_size=12),
                           lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                                     max_size=4), max_leaves=12)
toml_text = st.one_of(
    st.text(max_size=200),
    st.dictionaries(st.sampled_from(["name", "kind", "steps", "x", "volume_ul", "budget", "variables", "labware",
                                     "liquids", "cell", "gantry", "seed", "depth"]),
                    st.one_of(st.integers(-5, 5), st.text(max_size=6), st.floats(allow_nan=False),
                              st.lists(st.integers(0, 3), max_size=3)), max_size=5).map(
        lambda d: "\n".join(f"{k} = {json.dumps(v)}" for k, v in d.items())),
)


# ----------------------------------------------------------------- the bus
@FAST
@given(st.binary(max_size=64) | json_values.map(lambda v: msgpack.packb(v, use_bin_type=True)) |
       json_values.map(lambda v: json.dumps(v).encode()))
def test_every_bus_payload_decodes_or_is_refused_with_a_field(payload):
    from rainbot.shared import messages as m

    for model in (m.Command, m.State, m.Event, m.EStopAck, m.Reply, m.ErrorReply):
        for enc in (m.MSGPACK, m.JSON):
            try:
                m.decode(payload, model, enc)
            except BadInput as exc:
                assert exc.field


@FAST
@given(st.dictionaries(st.text(max_size=10), json_values, max_size=6))
def test_every_verbs_arguments_validate_or_name_the_field(args):
    from rainbot.services.gantry.service import GantryService
    from rainbot.services.pipette.service import PipetteService
    from rainbot.services.sensor.service import SensorService
    from rainbot.shared import messages as m

    for cls in (GantryService, PipetteService, SensorService):
        for attr in vars(cls).values():
            spec = getattr(attr, "__rainbot_command__", None)
            if spec is None:
                continue
            try:
                m.parse_args(spec.args, args)
            except BadInput as exc:
                assert exc.field and exc.field.startswith("args.")


# ----------------------------------------------------------------- files
@FAST
@given(toml_text)
def test_protocol_campaign_space_and_config_files_load_or_are_refused(tmp_path_factory, text):
    from rainbot.lab.plans.campaign.campaign import load_campaign
    from rainbot.lab.plans.protocol.protocol import load_protocol
    from rainbot.optimiser.space import Space
    from rainbot.shared.config import load_config
    from rainbot.shared.deck import load_deck

    path = tmp_path_factory.mktemp("f") / "f.toml"
    path.write_text(text)
    for load in (load_protocol, load_campaign, Space.load, load_config, load_deck):
        try:
            load(path)
        except BadInput:
            pass


@FAST
@given(st.lists(st.lists(st.text(alphabet="0123456789.-eE nanif,x", max_size=6), max_size=14), max_size=6))
def test_observation_and_target_files_read_or_are_refused(tmp_path_factory, rows):
    from rainbot.optimiser.observations import SPECTRUM_COLS, read_observations, read_target
    from rainbot.optimiser.space import Space

    space = Space.load()
    path = tmp_path_factory.mktemp("o") / "obs.csv"
    header = ",".join([*space.names, "value", *SPECTRUM_COLS])
    path.write_text(header + "\n" + "\n".join(",".join(r) for r in rows) + "\n")
    for read in (lambda p: read_observations(p, space), read_target):
        try:
            read(path)
        except BadInput:
            pass


@FAST
@given(st.text(max_size=300))
def test_a_klipper_printer_cfg_loads_or_is_refused(tmp_path_factory, text):
    from rainbot.services.bench.printer_cfg import PrinterConfigError, load_printer_config

    path = tmp_path_factory.mktemp("k") / "printer.cfg"
    path.write_text(text)
    try:
        load_printer_config(path)
    except PrinterConfigError:
        pass


# ----------------------------------------------------------------- device frames and replies
@FAST
@given(st.lists(st.binary(max_size=40), max_size=8))
def test_gy33_frames_never_crash_the_parser(chunks):
    from rainbot.services.sensor import gy33_protocol as p

    parser = p.FrameParser()
    for chunk in chunks:
        for f in parser.feed(chunk):
            assert f.kind in p.LENGTHS and len(f.data) == p.LENGTHS[f.kind]
            f.values()
    assert parser.bad_frames >= 0


@FAST
@given(st.text(max_size=120) | st.lists(st.integers(-5, 70000), max_size=16).map(
    lambda xs: "AS7341," + ",".join(map(str, xs))))
def test_as7341_bridge_lines_parse_or_raise_frame_error(line):
    from rainbot.services.sensor.bridge_protocol import FrameError, checksum, parse_reading

    for text in (line, f"{line}*{checksum(line)}"):
        try:
            r = parse_reading(text)
        except FrameError:
            continue
        assert len(r.counts) == 10 and all(0 <= c <= 65535 for c in r.counts)


@FAST
@given(st.text(max_size=200))
def test_relay_status_replies_parse_to_known_channels_only(text):
    from rainbot.services.pipette.relay import parse_lcus_status

    out = parse_lcus_status(text, 8)
    assert set(out) <= set(range(1, 9)) and all(isinstance(v, bool) for v in out.values())


class FakeKlippy:
    """A printer terminal at the far end of the wire that answers every line with the given text."""

    def __init__(self, answer: bytes) -> None:
        self.answer, self.out, self.timeout = answer, b"", 0.01

    def write(self, data: bytes) -> int:
        self.out += data
        line = data.decode().strip()
        if line.startswith("RESPOND PREFIX=rainbot-sync"):  # the link check's echo, then the fuzzed answers
            self.pending = f"rainbot-sync {line.rsplit('=', 1)[1]}\nok\n".encode()
        else:
            self.pending = self.answer + b"\nok\n"
        return len(data)

    pending = b""

    @property
    def in_waiting(self) -> int:
        return len(self.pending)

    def read(self, n: int = 1) -> bytes:
        out, self.pending = self.pending[:n], self.pending[n:]
        return out

    def close(self) -> None:
        pass


def _answers_or_device_error(d) -> None:
    """Each of a printer driver's reads gives what its interface promises, or a DeviceError (a timeout: the
    printer did not answer) with a message: never another exception, never a wrong-shaped value."""
    from rainbot.services.gantry.driver import PrinterSetup

    checks = ((d.printer_state, lambda v: v in d.STATES),
              (d.position, lambda v: len(v) == 3 and all(isinstance(c, float) and math.isfinite(c) for c in v)),
              (d.setup, lambda v: v is None or isinstance(v, PrinterSetup)),
              (lambda: d.run(["G1 X1"], 0.3), lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v)))
    for call, good in checks:
        try:
            value = call()
        except (DeviceError, CommandTimeout) as e:
            assert str(e).strip(), call
        else:
            assert good(value), (call, value)


@pytest.mark.slow  # each example waits out the driver's sync and line timeouts
@FAST
@given(st.binary(max_size=120))
def test_whatever_klippy_answers_the_driver_returns_or_raises_a_device_error(answer):
    from rainbot.services.gantry.klipper import KlipperDriver

    d = KlipperDriver("unused", sync_timeout=0.2, restart_timeout=0.3)
    d._ser = FakeKlippy(answer.replace(b"\n", b" "))
    _answers_or_device_error(d)


@pytest.fixture(scope="module")
def http_answers():
    """A Moonraker-shaped HTTP endpoint whose every reply is the test's (code, body)."""
    box = {"code": 200, "body": b"{}"}

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *_a):
            pass

        def _answer(self):
            self.send_response(box["code"])
            self.send_header("Content-Length", str(len(box["body"])))
            self.end_headers()
            self.wfile.write(box["body"])

        do_GET = do_POST = _answer

    srv = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield box, f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()


@SLOW
@given(st.sampled_from([200, 400, 401, 404, 500, 503]),
       st.binary(max_size=60) | json_values.map(lambda v: json.dumps(v).encode()) |
       json_values.map(lambda v: json.dumps({"result": v}).encode()))
def test_whatever_moonraker_answers_the_driver_returns_or_raises_a_device_error(http_answers, code, body):
    from rainbot.services.gantry.moonraker import MoonrakerDriver

    box, url = http_answers
    box["code"], box["body"] = code, body
    d = MoonrakerDriver(url)
    try:
        _answers_or_device_error(d)
    finally:
        d.close()
