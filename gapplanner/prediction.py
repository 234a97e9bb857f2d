"""Constant-velocity prediction of surrounding vehicles on the planning time grid."""

from __future__ import annotations

import math

import numpy as np

from gapplanner._checks import is_real
from gapplanner.errors import PlannerInputError
from gapplanner.records import FloatArray


def planning_grid(horizon: float, dt: float) -> FloatArray:
    """Knot times 0, dt, ..., horizon, shape (N+1,) [s].

    Raises:
        PlannerInputError: naming ``horizon`` or ``dt`` unless both are finite numbers > 0 and
            the horizon is a whole number N >= 1 of steps (to 1e-9 steps, as in
            :class:`~gapplanner.PlannerConfig`).
    """
    for name, value in (("horizon", horizon), ("dt", dt)):
        if not (is_real(value) and math.isfinite(value) and value > 0.0):
            raise PlannerInputError(name, f"must be a finite number > 0 [s], got {value!r}")
    steps = horizon / dt
    n = round(steps)
    if abs(steps - n) > 1e-9 or n < 1:
        raise PlannerInputError(
            "dt", f"horizon {horizon!r} s is not a whole number (>= 1) of steps of {dt!r} s"
        )
    return np.arange(n + 1, dtype=np.float64) * dt


def predict_constant_velocity(s0: FloatArray, speed: FloatArray, t: FloatArray) -> FloatArray:
    """Positions s_i(t_k) = s0_i + v_i t_k of every object at every knot.

    Args:
        s0: current positions, shape (n,) [m].
        speed: current speeds, shape (n,) [m/s].
        t: knot times, shape (N+1,) [s].

    Returns:
        Predicted positions, shape (n, N+1) [m].
    """
    return s0[:, None] + speed[:, None] * t[None, :]
