"""The planner: goal poses to joint targets (paper Sec. 2.3)."""
