"""Third-order velocity sinking (``method.jerk`` "vs"): the jerk stage without an LP, in C (``_jerkvs.c``).

The paper sinks the velocity where the path acceleration of the profile leaves [A_min, A_max]; one order up,
this sinks it where the path jerk leaves [J_min(s, ṡ, s̈), J_max(s, ṡ, s̈)]. Same representation and rows as
the LP stage (``vsgate.planner.third_order.jerk``): x_i = ṡ², u_i = s̈ at the grid points, s̈ linear in s inside each
interior segment (x_{i+1} = x_i + Δ_i·(u_i + u_{i+1})), constant-path-jerk ramps from and to rest on the
first and the last segment (``jerk_trajectory``); every second-order row (velocity, acceleration, torque),
every joint's jerk row |√x·(q'·k + 3q''·s̈ + q'''·x)| ≤ J and x ≤ the second-order profile hold at five
points of every segment (its ends, quarters and midpoint, q''' one-sided inside it), exactly, not
linearized, each bound less ``jerk.ROW_MARGIN`` as in the LP.

**The second-order VS profile is the upper bound** (the LP stage's argument: a jerk-limited motion satisfies
every second-order row, and the VS profile is the greatest that does). Below it:

1. *The end's braking curve*: backward from the end ramp's fastest state, the smallest s̈ (largest ṡ) at every
   node, while it stays below the bound; it lowers the bound there (the jerk-limited stop, which the second-
   order profile, arriving at rest with s̈ = A_min, does not contain).
2. *Forward pass*: from the start ramp, the largest admissible s̈ at every node (every row of the segment
   holds: an interval of the one unknown, found with √x frozen and refined, then checked exactly).
3. *Sinking*: where no s̈ is admissible (the profile comes too fast into a part of the bound that falls faster
   than bounded jerk can follow: the rounding of every switch from accelerating to braking), the profile is
   sunk: the latest earlier node from which braking (the smallest admissible s̈ at every step) gets past the
   failure, by a doubling search backwards and bisection, and the braking arc replaces the profile up to
   where braking is no longer needed (s̈ at most the bound's slope, or no lower s̈ admissible). The forward pass
   goes on from there.

Every step is admissible by construction, so the result is feasible at all five points of every segment;
the planner's servo-sample check covers what lies between them, as for the LP. Cost: one pass plus a few
braking arcs per switch, each step a few hundred row evaluations: O(N) for a fixed path.

Without the compiled kernel (no C compiler at install) the stage falls back to the LP on a sub-grid
(``jerk.ThirdOrder`` method "reduced"), and the plan report's ``third_order.method`` says so.
"""
from __future__ import annotations

import ctypes

import numpy as np

from vsgate.errors import InfeasibleError
from vsgate.planner.constraint.constraints import PathPoints, Rows
from vsgate.planner.third_order.jerk import END_JERK_SHARE, ROW_MARGIN, JerkOptions, JerkProfile, ThirdOrder, _INSIDE
from vsgate.planner.third_order.jerk_scale import ScaledPath, scale_of, scaled_rows
from vsgate.planner.third_order.jerk_trajectory import JerkTimedProfile

try:
    from vsgate.planner.native import _jerkvs  # noqa: F401  (built by setup.py)

    _lib = ctypes.CDLL(_jerkvs.__file__)
    _d, _i = ctypes.c_void_p, ctypes.c_int
    _lib.jvs_solve.argtypes = [_i] * 4 + [_d] * 20 + [ctypes.c_double] * 2 + [_d] * 4 + [_i, ctypes.c_long, _d]
    _lib.jvs_solve.restype = _i
except (ImportError, OSError):  # pragma: no cover - depends on the install
    _lib = None

#: whether the C kernel was built (else method "vs" is the LP on a sub-grid)
AVAILABLE = _lib is not None
#: fractions of a segment where the rows hold (the kernel's F[])
POINTS = (0.0, 0.25, 0.5, 0.75, 1.0)
#: sinkings allowed per grid segment before the kernel gives up (a solver failure, not infeasibility)
SINKS_PER_SEGMENT = 2
#: steps (one admissible-interval search each) allowed per grid node before the kernel gives up (about what
#: SINKS_PER_SEGMENT allows, ~900 steps a sinking, measured; a safety net): braking arcs
#: that never join (a move too short to reach the bound, whose forward pass zig-zags along the end's braking curve)
#: cost O(N) steps per sinking, and the LP on a sub-grid answers faster
STEPS_PER_NODE = 2000
#: and at most this many in all (~7 s at ~7 µs a step on six joints): the sinkings a switch needs grow with N (each
#: gains about a node there), so the kernel's work grows as ~N^2.5 (a ur10 spline: 1.1 s at N = 3000, 22.5 s at
#: 10000, measured), while the LP on a sub-grid stays near O(N); past this the LP answers
MAX_STEPS = 1_000_000


def _c(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def _margined(rows: Rows) -> list[np.ndarray]:
    """(a, b, e, lo, hi) with each finite bound moved inwards by ROW_MARGIN of its size (as the LP's rows)."""
    with np.errstate(invalid="ignore"):  # inf - inf where a row has no bound on that side
        lo = np.where(np.isfinite(rows.lo), rows.lo + ROW_MARGIN * np.abs(rows.lo), -np.inf)
        hi = np.where(np.isfinite(rows.hi), rows.hi - ROW_MARGIN * np.abs(rows.hi), np.inf)
    return [_c(rows.a), _c(rows.b), _c(rows.e), _c(lo), _c(hi)]


def below_the_bound(s: np.ndarray, dq: np.ndarray, jerk: np.ndarray, x_upper: np.ndarray,
                    share: float = 0.75) -> bool:
    """Whether the pure-jerk rest-to-rest S-curve in s (path jerk ±j in four equal phases, j = END_JERK_SHARE of
    the least J/|q'| on the path) stays below ``share`` × x_upper at every interior node: a move too short to reach
    the second-order bound, where jerk alone shapes the profile (share: on ur10's base joint at J = 10 × A, a move
    whose S-curve peaks at 71 % of the bound defeated the kernel, 81 % did not, measured at grid 1000). The kernel's forward pass and the end's braking
    curve then never join with equal s̈ (each sinking gains about one node, O(N²) work), so the LP answers.
    s (N+1,); dq (n, dof) q' at points along the path; jerk (dof,); x_upper (N+1,)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(np.abs(dq) > 0, jerk / np.abs(dq), np.inf)
    j = END_JERK_SHARE * float(np.min(ratio))
    length = float(s[-1] - s[0])
    if not (np.isfinite(j) and j > 0 and length > 0):
        return False
    t = (length / (2.0 * j)) ** (1.0 / 3.0)  # each phase: the half-move covers j·t³
    tau = np.linspace(0.0, t, 400)
    s1, v1 = j * tau ** 3 / 6.0, 0.5 * j * tau ** 2  # jerk +j
    s2 = j * t ** 3 / 6.0 + 0.5 * j * t * t * tau + 0.5 * j * t * tau ** 2 - j * tau ** 3 / 6.0  # jerk −j
    v2 = 0.5 * j * t * t + j * t * tau - 0.5 * j * tau ** 2
    half_s, half_v = np.concatenate([s1, s2[1:]]), np.concatenate([v1, v2[1:]])
    sigma = s[1:-1] - s[0]
    v = np.interp(np.minimum(sigma, length - sigma), half_s, half_v)
    return bool(np.all(v * v <= share * x_upper[1:-1]))


class JerkSinking:
    """Third-order VS of one problem (the interface of ``jerk.ThirdOrder``: ``solve(x_upper) -> JerkProfile``).

    path: the path (derivatives 1–3); s (N+1,) grid; rows, mid_rows: the planner's rows at the grid points and
    segment midpoints; jerk (dof,) rad/s³ (inf: no limit); kinematic: the velocity/acceleration constraint
    objects (their rows are imposed at the quarter points too)."""

    method = "vs"

    def __init__(self, path, s: np.ndarray, rows: Rows, mid_rows: Rows, jerk: np.ndarray, kinematic: tuple = ()):
        # solved in σ = (s − s_0)/c, c the path's length (``jerk_scale``: a 1e-7 rad move is then the same numbers
        # as a 1 rad one); profiles map back in ``_back``
        self.s_given = np.asarray(s, float)
        self.c = scale_of(self.s_given)
        self.path = ScaledPath(path, self.s_given[0], self.c)
        self.s = (self.s_given - self.s_given[0]) / self.c
        self.rows, self.mid_rows = scaled_rows(rows, self.c), scaled_rows(mid_rows, self.c)
        self.jerk = np.asarray(jerk, dtype=float)
        self.kinematic = tuple(kinematic)
        self.N = len(self.s) - 1
        if not AVAILABLE:
            self.method = "reduced (the _jerkvs kernel is not built)"
            return
        self.h = np.diff(self.s)
        self.derivs = [self._derivatives(f) for f in POINTS]
        self._arrays = self._build()
        self._x_rows = self._velocity_bound()
        self.stats = (0, 0, 0)

    def _derivatives(self, f: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """q', q'', q''' at fraction f of every segment, from inside it (one-sided at knots; as the LP)."""
        g = min(max(f, _INSIDE), 1.0 - _INSIDE)
        ss = self.s[:-1] + g * self.h
        shared = getattr(self.path, "derivatives", None)
        return tuple(shared(ss, (1, 2, 3))) if shared is not None else tuple(self.path(ss, k) for k in (1, 2, 3))

    def _quarter_rows(self) -> list[np.ndarray] | None:
        """The kinematic rows at the quarter points, (2·N, mq) each of a, b, e, lo, hi (None without any)."""
        if not self.kinematic:
            return None
        parts = []
        for k in (1, 3):
            dq, ddq, _ = self.derivs[k]
            pts = PathPoints(self.s[:-1] + POINTS[k] * self.h, dq, dq, ddq)
            parts.append(Rows.stack([c.rows(pts) for c in self.kinematic]))
        both = Rows(*(np.vstack([getattr(p, a) for p in parts]) for a in ("a", "b", "e", "lo", "hi")),
                    parts[0].limit, parts[0].joint)
        return _margined(both)

    def _build(self) -> dict:
        quarter = self._quarter_rows()
        dq = np.stack([d[0] for d in self.derivs])
        ends = np.abs(self.path(self.s[[0, -1]], 1))
        with np.errstate(divide="ignore"):
            jend = END_JERK_SHARE * np.min(np.where(ends > 0, self.jerk / ends, np.inf), axis=1)
        if not np.all(np.isfinite(jend)):
            raise InfeasibleError("jerk-limited profile: no joint with a jerk limit moves at an end of the path")
        return {"node": _margined(self.rows), "mid": _margined(self.mid_rows),
                "quarter": quarter if quarter is not None else [np.zeros(1)] * 5,
                "mq": 0 if quarter is None else quarter[0].shape[1],
                "dq": _c(dq), "ddq": _c(np.stack([d[1] for d in self.derivs])),
                "dddq": _c(np.stack([d[2] for d in self.derivs])),
                "J": _c(np.where(np.isfinite(self.jerk), self.jerk * (1.0 - ROW_MARGIN), np.inf)),
                "jend": (float(jend[0]), float(jend[1])), "h": _c(self.h)}

    def _velocity_bound(self) -> np.ndarray:
        """(N+1,) the largest x the x-only rows (joint velocity) admit at each node, with the rows' margin: the bound
        the profile actually runs along, whose slope tells braking where to stop (inf where none)."""
        a, b, e, _, hi = self._arrays["node"]
        only = (np.abs(a) == 0) & (np.abs(e) == 0) & (b > 0) & np.isfinite(hi)
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = np.where(only, hi / np.where(only, b, 1.0), np.inf)
        return bound.min(axis=1) if bound.shape[1] else np.full(self.N + 1, np.inf)

    def _back(self, prof: JerkProfile) -> JerkProfile:
        """A profile in σ as one in s (x = c²·x_σ, u = c·u_σ; the same times)."""
        x, u = prof.x * (self.c * self.c), prof.u * self.c
        return JerkProfile(self.s_given, x, u, JerkTimedProfile(self.s_given, x, u), prof.rounds)

    def solve(self, x_upper: np.ndarray) -> JerkProfile:
        """The jerk-limited profile below x_upper (N+1,), the second-order profile (see the module docstring)."""
        return self._back(self._solve(np.asarray(x_upper, float) / (self.c * self.c)))

    def _lp(self, x_upper: np.ndarray) -> JerkProfile:
        """The LP on a sub-grid (``jerk.ThirdOrder`` "reduced"), in σ; its errors name s, not σ."""
        try:
            return ThirdOrder(self.path, self.s, self.rows, self.mid_rows, self.jerk, JerkOptions(method="reduced"),
                              kinematic=self.kinematic).solve(x_upper)
        except InfeasibleError as exc:
            raise InfeasibleError(f"{exc} (s here: (s - {self.s_given[0]:g}) / {self.c:g}, the jerk stage's "
                                  "rescaled path parameter)") from None

    def _solve(self, x_upper: np.ndarray) -> JerkProfile:
        """solve in σ."""
        if not AVAILABLE:
            return self._lp(x_upper)
        if self.N < 3:
            raise InfeasibleError("jerk limits need a grid of at least 3 segments")
        a = self._arrays
        xup = _c(np.minimum(np.maximum(x_upper, 0.0), self._x_rows))
        if below_the_bound(self.s, self.derivs[0][0], self.jerk, xup):
            self.method = "reduced (vs: a move too short to reach the second-order bound)"
            return self._lp(x_upper)
        cap, x, u = (np.zeros(self.N + 1) for _ in range(3))
        stats = np.zeros(4, dtype=np.int32)
        ptr = [v.ctypes.data for v in (a["h"], *a["node"], *a["mid"], *a["quarter"], a["dq"], a["ddq"], a["dddq"],
                                         a["J"])]
        rc = _lib.jvs_solve(self.N, len(self.jerk), a["node"][0].shape[1], a["mq"], *ptr, *a["jend"],
                            xup.ctypes.data, cap.ctypes.data, x.ctypes.data, u.ctypes.data,
                            SINKS_PER_SEGMENT * self.N + 100, min(STEPS_PER_NODE * (self.N + 1), MAX_STEPS),
                            stats.ctypes.data)
        self.stats = tuple(int(v) for v in stats)
        if rc == 1:
            raise MemoryError("third-order velocity sinking: out of memory")
        if rc == 0 and np.any((x[1:-1] <= 1e-9 * xup[1:-1]) & (xup[1:-1] > 0.0)):
            rc = 2  # a profile at rest inside the path where the bound leaves speed: no answer (the LP's below)
        if rc == 0:
            try:
                return JerkProfile(self.s, x, u, JerkTimedProfile(self.s, x, u), 1)
            except ValueError:
                rc = 2
        # the sinking found no braking it can show admissible (rc 2) or gave up (rc 3): neither shows that no
        # profile exists, so the LP on a sub-grid answers (its own errors are the planner's), and the report says so
        at = self.s_given[min(max(self.stats[2], 0), self.N)]
        self.method = f"reduced (vs: {'no admissible braking' if rc == 2 else 'sinking limit'} at s = {at:.6g})"
        return self._lp(x_upper)
