"""QP solver back-ends for problems with a constant Hessian and constraint matrix.

Every back-end solves ``min 0.5 x'Hx + q'x  s.t.  l <= A x <= u`` for a fixed ``H`` and ``A``
given at construction, with ``q``, ``l``, ``u`` changing per solve (``+-inf`` for a free side,
``l == u`` for an equality). A status other than optimal is reported as not solved and its
``x`` is never used. A failed solve leaves nothing behind that could spoil the next one.

* ``"daqp"`` (default): the dual active-set solver DAQP through ``daqp.solve``. It is exact to
  ~1e-14 and ~0.04 ms for the 30-variable jerk QPs. (``daqp.Model``, which keeps a workspace
  between solves, was measured here to return exit flag 1 for infeasible problems and wrong
  solutions after bound updates, so the stateless call is used.)
* ``"osqp"``: OSQP set up once with the constant ``H`` and ``A``; each solve only updates
  ``q, l, u`` and warm starts. Tolerances 1e-7 with solution polishing, because the defaults
  violate position constraints by 15-19 cm. The workspace is rebuilt after a failed solve.
* any name in ``qpsolvers.available_solvers``: a generic (slow, set-up-per-solve) back-end for
  cross-checks.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Protocol

import numpy as np
import scipy.sparse as sp

from gapplanner.errors import PlannerConfigError
from gapplanner.records import FloatArray

DAQP_INF = 1e30
"""DAQP treats bounds of this magnitude as absent."""


@dataclass(frozen=True, slots=True, eq=False)
class QPSolution:
    """Result of one solve. ``x`` is ``None`` unless ``solved``."""

    x: FloatArray | None
    """Minimiser, shape (n,), only when ``solved``."""
    status: str
    """Solver status text ("solved", "infeasible", ...)."""
    solved: bool
    """True only for a proven optimum."""


class QPSolver(Protocol):
    """A solver for QPs whose ``H`` and ``A`` were fixed at construction."""

    name: str

    def solve(self, q: FloatArray, l: FloatArray, u: FloatArray) -> QPSolution:
        """Solve with linear term ``q`` (n,) and row bounds ``l``, ``u`` (m,)."""
        ...


SolverFactory = Callable[[FloatArray, FloatArray], QPSolver]
"""Builds a solver from the constant ``(H, A)``."""

_DAQP_STATUS: Mapping[int, str] = MappingProxyType(
    {
        1: "solved",
        2: "soft_optimal",
        -1: "infeasible",
        -2: "cycling",
        -3: "unbounded",
        -4: "iteration_limit",
        -5: "nonconvex",
        -6: "initial_overdetermined",
    }
)


class DaqpSolver:
    """DAQP (dual active set) via the stateless ``daqp.solve``.

    The problem is handed to DAQP in the variables ``z = R x`` (``H = R'R``, computed once), so
    its Hessian is the identity: DAQP's per-call set-up then costs ~3 us instead of ~13 us, and
    ``x = R^-1 z`` is recovered exactly up to rounding.
    """

    name = "daqp"

    def __init__(self, H: FloatArray, A: FloatArray) -> None:
        import daqp

        self._daqp = daqp
        R = np.linalg.cholesky(np.asarray(H, dtype=np.float64)).T  # H = R'R, R upper
        self._R_inv = np.linalg.inv(R)
        self._R_inv_T = np.ascontiguousarray(self._R_inv.T)
        self._I = np.eye(H.shape[0])
        self._A = np.ascontiguousarray(np.asarray(A, dtype=np.float64) @ self._R_inv)

    def solve(self, q: FloatArray, l: FloatArray, u: FloatArray) -> QPSolution:
        """Solve; equality rows (``l == u``) are passed to DAQP as equalities."""
        lo = np.maximum(l, -DAQP_INF)
        up = np.minimum(u, DAQP_INF)
        eq = lo == up
        sense = np.where(eq, 5, 0).astype(np.int32) if eq.any() else None
        try:
            z, _, flag, _ = self._daqp.solve(self._I, self._R_inv_T @ q, self._A, up, lo, sense)
        except Exception as exc:  # a solver crash is a failed solve, never a traceback
            return QPSolution(None, f"error: {type(exc).__name__}", False)
        status = _DAQP_STATUS.get(int(flag), f"exitflag {int(flag)}")
        if flag != 1:
            return QPSolution(None, status, False)
        x: FloatArray = np.asarray(self._R_inv @ np.asarray(z), dtype=np.float64)
        if not np.isfinite(x).all():
            return QPSolution(None, "non-finite", False)
        return QPSolution(x, status, True)


class OsqpSolver:
    """OSQP, set up once; ``update(q, l, u)`` and warm start per solve."""

    name = "osqp"

    SETTINGS: Mapping[str, float | int | bool] = MappingProxyType(
        {
            "eps_abs": 1e-7,
            "eps_rel": 1e-7,
            "eps_prim_inf": 1e-6,
            "eps_dual_inf": 1e-6,
            "polishing": True,
            "warm_starting": True,
            "max_iter": 20000,
            "verbose": False,
        }
    )

    def __init__(self, H: FloatArray, A: FloatArray) -> None:
        import osqp

        self._osqp = osqp
        self._H = sp.csc_matrix(np.triu(H))
        self._A = sp.csc_matrix(A)
        self._n, self._m = H.shape[0], A.shape[0]
        self._setup()

    def _setup(self) -> None:
        self._solver = self._osqp.OSQP()
        self._solver.setup(
            self._H,
            np.zeros(self._n),
            self._A,
            np.full(self._m, -np.inf),
            np.full(self._m, np.inf),
            **self.SETTINGS,
        )

    def solve(self, q: FloatArray, l: FloatArray, u: FloatArray) -> QPSolution:
        """Solve; after any failure the workspace is rebuilt for the next solve."""
        try:
            self._solver.update(q=q, l=l, u=u)
            res = self._solver.solve(raise_error=False)
            ok = res.info.status_val == self._osqp.SolverStatus.OSQP_SOLVED
            status = str(res.info.status)
            x = np.array(res.x, dtype=np.float64) if ok else None
        except Exception as exc:
            ok, status, x = False, f"error: {type(exc).__name__}", None
        if not ok or x is None or not np.isfinite(x).all():
            self._setup()
            return QPSolution(None, status if not ok else "non-finite", False)
        return QPSolution(x, "solved", True)


class QpsolversSolver:
    """Any solver of the ``qpsolvers`` package (set up per solve; for cross-checks)."""

    def __init__(self, H: FloatArray, A: FloatArray, solver: str) -> None:
        import qpsolvers

        self._qps = qpsolvers
        self.name = solver
        self._H = np.asarray(H, dtype=np.float64)
        self._A = np.asarray(A, dtype=np.float64)

    def solve(self, q: FloatArray, l: FloatArray, u: FloatArray) -> QPSolution:
        """Solve via ``qpsolvers.solve_problem``; ``found`` is the only success signal."""
        eq = l == u
        up = ~eq & np.isfinite(u)
        lo = ~eq & np.isfinite(l)
        G = np.vstack([self._A[up], -self._A[lo]])
        h = np.concatenate([u[up], -l[lo]])
        problem = self._qps.Problem(
            self._H,
            q,
            G if G.shape[0] else None,
            h if G.shape[0] else None,
            self._A[eq] if eq.any() else None,
            u[eq] if eq.any() else None,
        )
        try:
            sol = self._qps.solve_problem(problem, solver=self.name)
        except Exception as exc:
            return QPSolution(None, f"error: {type(exc).__name__}", False)
        if not sol.found or sol.x is None or not np.isfinite(sol.x).all():
            return QPSolution(None, "not found", False)
        return QPSolution(np.asarray(sol.x, dtype=np.float64), "solved", True)


def available_solvers() -> tuple[str, ...]:
    """Names accepted by :func:`make_solver`."""
    import qpsolvers

    names = ["daqp", "osqp"]
    names += [f"qpsolvers:{s}" for s in qpsolvers.available_solvers]
    return tuple(names)


def make_solver(name: str, H: FloatArray, A: FloatArray) -> QPSolver:
    """Back-end by name: ``"daqp"``, ``"osqp"`` or ``"qpsolvers:<name>"`` / a qpsolvers name."""
    if name == "daqp":
        return DaqpSolver(H, A)
    if name == "osqp":
        return OsqpSolver(H, A)
    import qpsolvers

    generic = name.removeprefix("qpsolvers:")
    if generic in qpsolvers.available_solvers:
        return QpsolversSolver(H, A, generic)
    raise PlannerConfigError(
        "solver", f"unknown solver {name!r}; available: {', '.join(available_solvers())}"
    )


def solver_factory(name: str) -> SolverFactory:
    """A :data:`SolverFactory` for the back-end ``name`` (validated now, built later)."""
    if name not in ("daqp", "osqp"):
        import qpsolvers

        if name.removeprefix("qpsolvers:") not in qpsolvers.available_solvers:
            raise PlannerConfigError(
                "solver", f"unknown solver {name!r}; available: {', '.join(available_solvers())}"
            )

    def factory(H: FloatArray, A: FloatArray) -> QPSolver:
        return make_solver(name, H, A)

    return factory
