"""Paths and geometry: joint splines, Cartesian paths by IK, tool curves, orientation, corner blends, the shortest paths they build (SI units: rad, m)."""
