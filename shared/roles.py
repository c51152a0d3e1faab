"""The bus's users on a secured bench (`rainbot-svc secure init`): each connects as its role, and the router's
access control enforces what each may do (rainbot/secure.py writes the rules)."""

DEVICES = ("gantry", "pipette", "sensor", "bench")  # each device service as itself (bench: the simulator)
ROLES = (*DEVICES, "operator", "viewer", "console", "twin")
VIEW_ONLY = ("viewer", "twin")  # they read and may e-stop; the router drops their commands
