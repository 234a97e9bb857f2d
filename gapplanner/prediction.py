"""Constant-velocity prediction of surrounding vehicles on the planning time grid."""

from __future__ import annotations

import numpy as np

from gapplanner.records import FloatArray


def planning_grid(horizon: float, dt: float) -> FloatArray:
    """Knot times 0, dt, ..., horizon, shape (N+1,) [s]."""
    n = round(horizon / dt)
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
