"""The print host: G-code to setpoints with homing, heaters, pre-flight, job state and the run log."""
