"""Impure I/O at the edge: MAVLink to PX4, cameras. Nothing below this package imports it."""
