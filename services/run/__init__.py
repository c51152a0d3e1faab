"""rainbot run service: the cell's runs (a queue, the procedure engine, the dead-man lease, the run logs) and
its deck (the one writer of the tracked deck). Clients submit, watch and control; they never write."""

from ...shared.registry import ServiceInfo

# What it commands to run the bench's work: the devices' working verbs (never a `reset`: clearing a latch is an
# operator's), and on a simulated bench its truth, which the tracked deck is checked against before a run.
SENDS = (*(("gantry", v) for v in ("home", "move_to", "to_well", "position")),
         *(("pipette", v) for v in ("pick_tip", "press", "release", "dispense", "eject", "switch")),
         *(("sensor", v) for v in ("measure", "blank", "dark", "reference_dye")),
         ("balance", "weigh"), ("balance", "zero"), ("bench", "truth"))

SERVICE = ServiceInfo("run", "rainbot.services.run.service:RunService",
                      "run the cell's run service: its queue of runs, the procedure engine and the deck's one writer",
                      command="run-service", client="rainbot.services.run.client:RunClient",
                      config="rainbot.services.run.config:RunConfig", twin="rainbot.services.run.twin:draw",
                      device=False, sends=SENDS, holds_lease=True)
