"""Small array helpers shared by the planner's stages (no planning logic here)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from gapplanner.records import FloatArray
from gapplanner.solvers import QPSolution, QPSolver

IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

SHORTCUT_TOLERANCE = 1e-9
"""An unconstrained minimiser counts as the constrained optimum if no row is violated by more."""


def rowwise(X: FloatArray, M: FloatArray) -> FloatArray:
    """``X @ M`` for ``X`` (P, K) and ``M`` (K, Q): (P, Q), one BLAS call per row.

    A batched BLAS product rounds a row differently depending on the other rows of the batch;
    row by row, a candidate's numbers do not depend on which other candidates share its cycle,
    so ``Planner.plan_gap`` (one gap) reproduces ``Planner.plan`` bit for bit.
    """
    X = np.ascontiguousarray(X)
    return np.matmul(X[:, None, :], M)[:, 0]


def filled(n: int, value: float) -> FloatArray:
    """``np.full(n, value)`` (n,) at less call overhead."""
    out = np.empty(n)
    out.fill(value)
    return out


def filled_int(n: int, value: int) -> IntArray:
    """``np.full(n, value, dtype=np.int64)`` (n,) at less call overhead."""
    out = np.empty(n, dtype=np.int64)
    out.fill(value)
    return out


def is_zero(x: float) -> bool:
    """``x`` is +0.0 (not -0.0, whose products could carry a different sign of zero)."""
    return x == 0.0 and math.copysign(1.0, x) > 0.0


def safe_solve(solver: QPSolver, q: FloatArray, l: FloatArray, u: FloatArray) -> QPSolution:
    """A solve whose crash counts as a failed solve (a user-supplied solver may raise)."""
    try:
        return solver.solve(q, l, u)
    except Exception as exc:
        return QPSolution(None, f"error: {type(exc).__name__}", False)
