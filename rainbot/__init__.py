"""rainbot: a self-driving liquid-handling lab on a consumer 3D printer."""

__version__ = "0.1.0"
