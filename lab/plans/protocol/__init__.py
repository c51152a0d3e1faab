"""A protocol run: a file of steps (`protocol.py`, `steps.py`), its dry run (`plan.py`), and the engine's plan
that runs it and resumes it from its log (`runner.py`)."""
