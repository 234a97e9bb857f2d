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

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Protocol

import numpy as np
import scipy.sparse as sp

from gapplanner.errors import PlannerConfigError, SolverInputError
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

_F64 = np.dtype(np.float64)
_SYMMETRY_TOLERANCE = 1e-9
"""Largest accepted ``|H - H'|``, relative to ``max |H|`` (the planner's are ~1e-15)."""


def _matrix(name: str, value: object) -> FloatArray:
    """``value`` as a finite 2-D float64 array, else :class:`SolverInputError` naming ``name``."""
    arr = np.asarray(value)
    if arr.dtype.kind not in "iuf" or arr.ndim != 2:
        raise SolverInputError(
            name, f"must be a 2-D array of numbers, got shape {arr.shape}, dtype {arr.dtype}"
        )
    arr = np.asarray(arr, dtype=np.float64)
    if not np.isfinite(arr).all():
        raise SolverInputError(name, "must be finite")
    return arr


def check_problem(H: FloatArray, A: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``(H, A)`` as float64 arrays: ``H`` (n, n) symmetric, ``A`` (m, n), both finite.

    Raises:
        SolverInputError: naming ``H`` or ``A``.
    """
    H, A = _matrix("H", H), _matrix("A", A)
    n = H.shape[0]
    if n == 0 or H.shape != (n, n):
        raise SolverInputError("H", f"must be square (n, n) with n >= 1, got shape {H.shape}")
    if np.abs(H - H.T).max() > _SYMMETRY_TOLERANCE * max(1.0, float(np.abs(H).max())):
        raise SolverInputError("H", "must be symmetric")
    if A.shape[1] != n:
        raise SolverInputError("A", f"must have n = {n} columns like H, got shape {A.shape}")
    return H, A


def check_vectors(
    q: FloatArray, l: FloatArray, u: FloatArray, n: int, m: int
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``(q, l, u)`` as float64 arrays after checking them against a problem with ``n``
    variables and ``m`` rows: ``q`` (n,) finite, ``l``, ``u`` (m,) with ``l <= u`` (``-inf`` /
    ``+inf`` for a free side; NaN is never <=).

    Raises:
        SolverInputError: naming ``q``, ``l`` or ``u``.
    """
    if not (  # fast path (every solve of the planner): float64 arrays of the right shapes
        type(q) is np.ndarray
        and type(l) is np.ndarray
        and type(u) is np.ndarray
        and q.dtype is _F64
        and l.dtype is _F64
        and u.dtype is _F64
        and q.shape == (n,)
        and l.shape == (m,)
        and u.shape == (m,)
    ):
        out = []
        for name, value, size in (("q", q, n), ("l", l, m), ("u", u, m)):
            arr = np.asarray(value)
            if arr.dtype.kind not in "iuf" or arr.shape != (size,):
                raise SolverInputError(
                    name, f"must have shape ({size},) of numbers, got shape {arr.shape}, dtype {arr.dtype}"
                )
            out.append(arr.astype(np.float64, copy=False))
        q, l, u = out
    if not math.isfinite(q @ q) and not np.isfinite(q).all():  # q @ q overflows only beyond ~1e154
        raise SolverInputError("q", "must be finite")
    ordered = l <= u
    if not ordered.all():
        i = int(np.argmin(ordered))
        raise SolverInputError("l", f"l[{i}] = {l[i]!r} must be <= u[{i}] = {u[i]!r} (and not NaN)")
    return q, l, u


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

        H, A = check_problem(H, A)
        self._daqp = daqp
        self._n, self._m = H.shape[0], A.shape[0]
        try:
            R = np.linalg.cholesky(H).T  # H = R'R, R upper
        except np.linalg.LinAlgError:
            raise SolverInputError("H", "must be positive definite (DAQP factorises it)") from None
        self._R_inv = np.linalg.inv(R)
        self._R_inv_T = np.ascontiguousarray(self._R_inv.T)
        self._I = np.eye(H.shape[0])
        self._A = np.ascontiguousarray(A @ self._R_inv)

    def solve(self, q: FloatArray, l: FloatArray, u: FloatArray) -> QPSolution:
        """Solve; equality rows (``l == u``) are passed to DAQP as equalities.

        Raises:
            SolverInputError: bad vectors (:func:`check_vectors`).
        """
        q, l, u = check_vectors(q, l, u, self._n, self._m)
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

        H, A = check_problem(H, A)
        self._osqp = osqp
        self._H = sp.csc_matrix(np.triu(H))
        self._A = sp.csc_matrix(A)
        self._n, self._m = H.shape[0], A.shape[0]
        try:
            self._setup()
        except Exception as exc:  # e.g. a non-convex H
            raise SolverInputError("H", f"OSQP rejected the problem ({type(exc).__name__}: {exc})") from exc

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
        """Solve; after any failure the workspace is rebuilt for the next solve.

        Raises:
            SolverInputError: bad vectors (:func:`check_vectors`).
        """
        q, l, u = check_vectors(q, l, u, self._n, self._m)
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
        self._H, self._A = check_problem(H, A)

    def solve(self, q: FloatArray, l: FloatArray, u: FloatArray) -> QPSolution:
        """Solve via ``qpsolvers.solve_problem``; ``found`` is the only success signal.

        Raises:
            SolverInputError: bad vectors (:func:`check_vectors`).
        """
        q, l, u = check_vectors(q, l, u, self._H.shape[0], self._A.shape[0])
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


def _check_name(name: object) -> None:
    if not isinstance(name, str):
        raise PlannerConfigError("solver", f"must be a solver name (str), got {name!r}")


def make_solver(name: str, H: FloatArray, A: FloatArray) -> QPSolver:
    """Back-end by name: ``"daqp"``, ``"osqp"`` or ``"qpsolvers:<name>"`` / a qpsolvers name.

    Raises:
        PlannerConfigError: ``field="solver"`` for a name that is not a str or not available.
        SolverInputError: ``H`` / ``A`` are not a valid problem (:func:`check_problem`; DAQP
            also needs ``H`` positive definite).
    """
    _check_name(name)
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
    _check_name(name)
    if name not in ("daqp", "osqp"):
        import qpsolvers

        if name.removeprefix("qpsolvers:") not in qpsolvers.available_solvers:
            raise PlannerConfigError(
                "solver", f"unknown solver {name!r}; available: {', '.join(available_solvers())}"
            )

    def factory(H: FloatArray, A: FloatArray) -> QPSolver:
        return make_solver(name, H, A)

    return factory
