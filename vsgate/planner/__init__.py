"""The planner: paths, constraints, velocity sinking, resampling (SI units: rad, s, N·m)."""
