"""Simulated worlds, cameras, VIO, vehicles and the PX4-like MAVLink endpoint."""
