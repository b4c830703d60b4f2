"""The planner's input after parsing: a path with its limits on a grid (SI units, scaled limits).

``Problem`` is one path with one set of limits; ``vsgate.planner.programs.program_problem.ProgramProblem`` is a
robot program (per-move limits, exact stops as interior rest points) with the same interface, which
``vsgate.planner.planning.solve_problem`` runs unchanged.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vsgate.planner.constraint.constraints import JointTorqueConstraint, Rows
from vsgate.planner.vs.grid_rows import grid_rows
from vsgate.planner.third_order.jerk import JerkOptions, ThirdOrder
from vsgate.planner.geometry.paths import Path
from vsgate.planner.vs.sinking import VelocitySinking
from vsgate.planner.vs.spacing import DEFAULT_SPACING, resolve
from vsgate.profile import Profile


@dataclass
class Problem:
    """A path with its limits: the planner's input after parsing (SI units, scaled limits)."""

    profile: Profile
    path: Path
    constraints: list
    grid: int
    jerk: np.ndarray | None = None  # (dof,) rad/s³ (inf: no limit on that joint); None: second order
    jerk_method: str = "vs"  # the jerk stage's method: "vs" (jerk_vs, third-order sinking) | "reduced" | "lp" (the LP)

    def third_order(self, s: np.ndarray, rows: Rows, mid: Rows) -> ThirdOrder | None:
        """The jerk stage on the same rows, or None without jerk limits."""
        if self.jerk is None:
            return None
        kinematic = [c for c in self.constraints if not isinstance(c, JointTorqueConstraint)]
        if self.jerk_method == "vs":
            from vsgate.planner.third_order.jerk_vs import JerkSinking

            return JerkSinking(self.path, s, rows, mid, self.jerk, kinematic=kinematic)
        return ThirdOrder(self.path, s, rows, mid, self.jerk, JerkOptions(method=self.jerk_method), kinematic=kinematic)

    @property
    def torque(self) -> JointTorqueConstraint:
        return next(c for c in self.constraints if isinstance(c, JointTorqueConstraint))

    def grid_rows(self, spacing: str = DEFAULT_SPACING) -> tuple[np.ndarray, Rows, Rows]:
        """(s, rows at the N+1 grid points, rows at the N segment midpoints); see ``vsgate.planner.vs.grid_rows``.
        ``spacing``: the request's ``method.spacing`` (``vsgate.planner.vs.spacing``); a single path rests at both ends."""
        return grid_rows(self.path, self.constraints, self.grid, resolve(spacing, self.jerk is not None))

    def sinking(self, rows: Rows, s: np.ndarray, method, mid: Rows) -> VelocitySinking:
        """The VS algorithm object on given rows (a program's solves between its exact stops apart)."""
        return VelocitySinking(rows, s, method, mid_rows=mid, rest_points=self.rest_points)

    def algorithm(self, method) -> VelocitySinking:
        """The VS algorithm object on this problem's rows (grid points + segment midpoints)."""
        s, rows, mid = self.grid_rows(method.spacing)
        return VelocitySinking(rows, s, method, mid_rows=mid, rest_points=self.rest_points)

    @property
    def rest_points(self) -> np.ndarray:
        """Grid indices inside the path where the plan must be at rest (none on a single path)."""
        return np.zeros(0, dtype=int)

    def bound_factor(self, limit: str, s: np.ndarray) -> np.ndarray | float:
        """Factor on the constraints' bounds at path coordinates s, per limit kind (1: they are the bounds)."""
        return 1.0

    def describe(self, timed, samples) -> dict:
        """What the plan report adds for this problem (nothing on a single path)."""
        return {}
