"""rainbot runner service."""
