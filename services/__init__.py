"""One package per process: each holds its service (bus side) and its drivers (hardware side)."""
