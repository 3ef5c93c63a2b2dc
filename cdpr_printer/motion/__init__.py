"""Motion planning: the look-ahead planner, corner blends and setpoint sampling on the control period."""
