"""rainbot ceid service."""
