"""rainbot sensor service."""
