"""rainbot pipette service."""
