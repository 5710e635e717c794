"""Test support shipped with the service: an engine double with the engine's contract."""
