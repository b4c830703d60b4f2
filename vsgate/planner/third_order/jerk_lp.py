"""The jerk stage's LP solver: one HiGHS model kept across cutting-plane rounds (``vsgate.planner.third_order.jerk``).

min c·z subject to A_eq·z = b_eq, A·z ≤ b and column bounds, where rows of A are added round by round
(cutting planes). ``scipy.optimize.linprog`` builds and solves a new model every call; here the model
stays loaded and each added batch of rows is re-solved by HiGHS's dual simplex from the last optimal
basis (the added rows' slacks start basic: still dual feasible, a few pivots away from optimal), so a
cutting round costs a fraction of the first solve. A basis from an earlier model with the same rows and
columns in the same order (the next re-linearization) can be handed in as a start too.

The model is HiGHS through scipy's own bindings (``scipy.optimize._highspy._core``, the module
``linprog(method="highs")`` itself uses; no separate ``highspy`` package is installed). Those are not
public API: if they are missing or differ, ``LinprogLp`` solves the same problem by ``linprog`` every
round, with the same tolerances. Units are whatever the caller's rows carry (the jerk LP: s̈ and ṡ²).
"""
from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.optimize import linprog

from vsgate.errors import InfeasibleError

try:  # scipy's private HiGHS bindings (see the module docstring)
    from scipy.optimize._highspy import _core as _hc
    _HAVE_HIGHS = all(hasattr(_hc._Highs, m) for m in ("passModel", "addRows", "run", "getSolution", "getBasis",
                                                        "setBasis", "setOptionValue", "getModelStatus"))
except Exception:  # pragma: no cover - depends on the scipy build
    _hc, _HAVE_HIGHS = None, False

#: primal and dual feasibility tolerances of every solve (as the jerk LP always used)
TOLERANCE = 1e-10
#: HiGHS options of every model: no presolve (it would drop the basis that warm-starts the next solve), dual
#: simplex on one thread, Devex pricing (dual steepest edge recomputes its weights for every added batch of rows)
OPTIONS = {"output_flag": False, "presolve": "off", "solver": "simplex", "threads": 1,
           "primal_feasibility_tolerance": TOLERANCE, "dual_feasibility_tolerance": TOLERANCE,
           "simplex_dual_edge_weight_strategy": 1}


class HighsLp:
    """One HiGHS LP, rows added by ``add`` and re-solved warm (see the module docstring)."""

    def __init__(self, cost: np.ndarray, lb: np.ndarray, ub: np.ndarray, A_eq: sparse.spmatrix, b_eq: np.ndarray,
                 A: sparse.spmatrix | list, b: np.ndarray, basis=None):
        """min cost·z, A_eq·z = b_eq, A·z ≤ b (A: a matrix or a list of them, stacked), lb ≤ z ≤ ub."""
        self.n, self.n_eq = len(cost), len(b_eq)
        h = self.highs = _hc._Highs()
        for key, val in OPTIONS.items():
            h.setOptionValue(key, val)
        start, index, value = _csr_rows([A_eq, *(A if isinstance(A, (list, tuple)) else [A])])
        m = len(start)
        # the overload taking arrays (a HighsLp's fields would be filled element by element)
        status = h.passModel(self.n, m, len(index), int(_hc.MatrixFormat.kRowwise), int(_hc.ObjSense.kMinimize), 0.0,
                             np.asarray(cost, float), _finite(lb), _finite(ub),
                             np.concatenate([b_eq, np.full(len(b), -_hc.kHighsInf)]).astype(float),
                             np.concatenate([b_eq, b]).astype(float), start, index, value, np.zeros(self.n, np.int32))
        if status == _hc.HighsStatus.kError:
            raise InfeasibleError("jerk-limited profile: HiGHS refused the LP")
        if isinstance(basis, str) and basis == "chain":
            basis = _chain_basis(self.n, len(b_eq), m)
        if basis is not None and len(basis.col_status) == self.n and len(basis.row_status) == m:
            h.setBasis(basis)

    def add(self, A: sparse.spmatrix, b: np.ndarray) -> None:
        """Rows A·z ≤ b (a CSR matrix over the model's columns)."""
        start, index, value = _csr_rows([A])
        self.highs.addRows(len(start), np.full(len(start), -_hc.kHighsInf), np.asarray(b, float), len(index),
                           start, index, value)

    def delete(self, idx: np.ndarray) -> None:
        """Drop inequality rows idx (positions among the A rows, in the order they were given and added); a basis
        stays one if they are basic, and the next solve starts from it."""
        idx = np.asarray(idx, dtype=np.int32) + self.n_eq
        self.highs.deleteRows(len(idx), idx)

    def solve(self) -> np.ndarray:
        """The optimal z; InfeasibleError unless HiGHS reports an optimum."""
        self.highs.run()
        status = self.highs.getModelStatus()
        if status != _hc.HighsModelStatus.kOptimal:  # only kInfeasible shows there is no profile; else HiGHS gave up
            from vsgate.errors import SolverError
            error = InfeasibleError if status == _hc.HighsModelStatus.kInfeasible else SolverError
            raise error(f"jerk-limited profile: the LP solver HiGHS ended with status "
                        f"{self.highs.modelStatusToString(status)}" + ("" if error is InfeasibleError else
                        " (not a proof that no profile exists; another grid size may solve)"))
        return np.array(self.highs.getSolution().col_value)

    def basis(self):
        """The last optimal basis (a start for a model with the same columns and rows in the same order)."""
        return self.highs.getBasis()


class LinprogLp:
    """The same interface by ``scipy.optimize.linprog`` (HiGHS dual simplex), a cold solve every round."""

    def __init__(self, cost, lb, ub, A_eq, b_eq, A, b, basis=None):
        self.cost, self.A_eq, self.b_eq = cost, A_eq, b_eq
        self.bounds = [(None if not np.isfinite(lo) else float(lo), None if not np.isfinite(hi) else float(hi))
                       for lo, hi in zip(lb, ub)]
        self.A, self.b = list(A) if isinstance(A, (list, tuple)) else [A], [np.asarray(b, float)]

    def add(self, A, b) -> None:
        self.A.append(A)
        self.b.append(np.asarray(b, float))

    def delete(self, idx: np.ndarray) -> None:
        keep = np.ones(sum(M.shape[0] for M in self.A), bool)
        keep[idx] = False
        self.A, self.b = [sparse.vstack(self.A, format="csr")[keep]], [np.concatenate(self.b)[keep]]

    def solve(self) -> np.ndarray:
        res = linprog(self.cost, A_ub=sparse.vstack(self.A), b_ub=np.concatenate(self.b), A_eq=self.A_eq,
                      b_eq=self.b_eq, bounds=self.bounds, method="highs-ds",
                      options={"primal_feasibility_tolerance": TOLERANCE, "dual_feasibility_tolerance": TOLERANCE})
        if res.status != 0:
            raise InfeasibleError(f"jerk-limited profile: the LP failed ({res.message})")
        return res.x

    def basis(self):
        return None


def drop_rows(basis, n_first: int, keep: np.ndarray):
    """``basis`` without the rows after the first n_first where keep (one flag per such row) is False; those
    rows must be basic (not at a bound), so what remains is a basis of the model without them. None stays None."""
    if basis is None or keep.all():
        return basis
    rows = basis.row_status
    out = _hc.HighsBasis()
    out.col_status = basis.col_status
    out.row_status = rows[:n_first] + [r for r, k in zip(rows[n_first:], keep.tolist()) if k]
    out.valid = True
    return out


def _chain_basis(n_col: int, n_eq: int, n_row: int):
    """A start for the jerk LP's first solve (columns u_1…u_{N−1} then x_1…x_{N−1}, the n_eq = N − 2 continuity
    rows first): u_1…u_{N−2} basic on the continuity rows (an upper bidiagonal block: nonsingular), u_{N−1} and
    every x at their upper bounds (0 and x_upper: the second-order profile), every inequality's slack basic.
    The costs are on x only, so this basis is dual feasible like the all-slack one, but the free s̈ columns,
    which dual simplex would otherwise pivot in one by one, start basic: about half the pivots. Its inverse
    is dense along the chain, so each pivot costs more as N grows (see ``CHAIN_START_MAX``)."""
    n_u = n_col // 2
    out = _hc.HighsBasis()
    out.col_status = [_hc.HighsBasisStatus.kBasic] * (n_u - 1) + [_hc.HighsBasisStatus.kUpper] * (n_col - n_u + 1)
    out.row_status = [_hc.HighsBasisStatus.kLower] * n_eq + [_hc.HighsBasisStatus.kBasic] * (n_row - n_eq)
    out.valid = True
    return out


def _csr_rows(mats: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """HiGHS's row-wise (start, index, value) of the matrices stacked (no scipy vstack: the rows just follow)."""
    mats = [sparse.csr_matrix(M) for M in mats]
    offsets = np.cumsum([0] + [M.nnz for M in mats[:-1]])
    start = np.concatenate([M.indptr[:-1] + o for M, o in zip(mats, offsets)]).astype(np.int32)
    index = np.concatenate([M.indices for M in mats]).astype(np.int32)
    return start, index, np.concatenate([M.data for M in mats]).astype(float)


def _finite(v: np.ndarray) -> np.ndarray:
    """Bounds with ±inf as HiGHS's infinity."""
    v = np.asarray(v, float)
    return np.clip(v, -_hc.kHighsInf, _hc.kHighsInf)


def make_lp(*args, **kwargs) -> HighsLp | LinprogLp:
    """A ``HighsLp`` where scipy's HiGHS bindings are usable, else a ``LinprogLp`` (same arguments)."""
    global _HAVE_HIGHS
    if _HAVE_HIGHS:
        try:
            return HighsLp(*args, **kwargs)
        except (TypeError, AttributeError):  # bindings of another signature (private API): linprog from now on
            _HAVE_HIGHS = False
    return LinprogLp(*args, **kwargs)
