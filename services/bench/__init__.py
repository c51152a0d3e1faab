"""rainbot bench service."""
