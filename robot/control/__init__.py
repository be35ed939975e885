"""Control: trajectories tracked by inverse dynamics under torque limits."""
