"""Plans: what the procedure engine (lab/engine.py) runs. A protocol (`protocol/`: a file of steps) and a
campaign (`campaign/`: the optimiser's proposals, prepared and measured on one bench or a fleet). Neither is a
service of its own: each runs in the process that started it, as the engine's plan, on the bus as `run`."""
