"""Emulated device firmware: real protocol peers for the real drivers (tests and simulated scans)."""
