"""The e-stop, last: every service answers it and latches, the relay board's all-off is read back where the board
has a read-back, and a reset clears every latch (the printer then needs homing again, as after any e-stop)."""

from __future__ import annotations

import time

from ..services.pipette.config import PipetteConfig
from .core import Bench, Failed, Outcome, Result, step

ALL_OFF_WAIT_S = 10.0  # wall seconds for the board's spaced all-off frames and read-back to land in the state


@step("estop", "The e-stop: every service latches, the relays read back off, a reset clears it",
      needs=("relays.board",), moves="nothing: every actuator halts where it is (the printer restarts on reset)")
def estop(bench: Bench) -> Result:
    lab = bench.lab
    res = lab.estop()
    if not res.ok:
        raise Failed(f"the e-stop was not confirmed by every actuator (unconfirmed: "
                     f"{', '.join(sorted(res.unconfirmed)) or '-'}; down: {', '.join(sorted(res.down)) or '-'}): "
                     "start every declared service, then repeat")
    deadline = time.monotonic() + ALL_OFF_WAIT_S
    all_off = None
    while all_off is None and time.monotonic() < deadline:
        all_off = bench.state_of("pipette").get("all_off")
        time.sleep(0.2)
    reset = {name: lab.reset(name).get("did", "") for name in lab.latched()}
    if lab.latched():
        raise Failed(f"still latched after a reset: {', '.join(lab.latched())}: see `rainbot-svc status`")
    pc = PipetteConfig.of(bench.config)
    said = f"{len(res.acks)} services answered within {max(res.latency_ms.values()):.0f} ms, every actuator latched; "
    if all_off is None:
        raise Failed(f"{said}the relay board's all-off did not report within {ALL_OFF_WAIT_S:g} s: check the "
                     "pipette service's log")
    if all_off.get("error"):
        raise Failed(f"{said}the relay board's all-off failed: {all_off['error']}")
    learned = {"latency_ms": res.latency_ms, "all_off": all_off, "reset": reset}
    if not all_off.get("confirmed"):
        return Result(Outcome.UNVERIFIED, said + f"all-off commanded ({pc.driver}: no read-back to confirm it); "
                      "reset: " + ", ".join(reset), learned)
    return Result(Outcome.PASSED, said + f"all-off confirmed by the board's read-back in {all_off['ms']:.0f} ms; "
                  "reset: " + ", ".join(reset) + " (home again before moving)", learned)
