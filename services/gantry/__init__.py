"""rainbot gantry service."""
