"""Deployment files: example bench and deck configs, Zenoh configs, systemd units."""
