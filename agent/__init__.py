"""One UAV: geometry, primitives, rewards, planner, alignment, MAVLink client, runtime."""
