"""Canonical axis names of the 6-DOF stage, in the order used by every file and API."""

AXES: tuple[str, ...] = ("x", "y", "theta_z", "z", "theta_x", "theta_y")
