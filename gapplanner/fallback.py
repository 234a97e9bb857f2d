"""Closed-form stay-in-lane braking trajectory, used when no gap is reachable.

Longitudinally the acceleration ramps with constant jerk from its current value to
``-max_decel`` and stays there until standstill, where speed and acceleration become 0.
Laterally the same law brings the lateral speed to zero within ``max_lat_accel``; given the
road, a minimum-jerk quintic then brings the ego back to the centre of the lane it stopped
drifting in (so a lane change cut short does not leave it straddling two lanes), with its
duration chosen so that the peak lateral acceleration 5.7735 |delta d| / T^2 stays within
``max_lat_accel`` (Werling et al. (2010): ``d(sigma) = delta (10 sigma^3 - 15 sigma^4 +
6 sigma^5)``, ``sigma = (t - t0) / T``). No solver is involved; the knots are computed by
compiled kernels (:mod:`gapplanner._front_kernels`).
"""

from __future__ import annotations

import math

import numpy as np

from gapplanner._checks import is_real
from gapplanner._front_kernels import braking_knots, finish_braking
from gapplanner.config import PlannerConfig
from gapplanner.errors import PlannerInputError
from gapplanner.records import EgoState, Trajectory
from gapplanner.road import Road
from gapplanner.validation import checked_ego

DEFAULT_RAMP_JERK = 10.0
"""Jerk of the acceleration ramp toward full braking [m/s^3]."""

QUINTIC_PEAK_ACCEL = 10.0 / math.sqrt(3.0)
"""Peak |acceleration| of the rest-to-rest minimum-jerk quintic, in units of delta / T^2."""


def braking_trajectory(
    ego: EgoState, config: PlannerConfig, jerk: float = DEFAULT_RAMP_JERK, road: Road | None = None
) -> Trajectory:
    """The flagged fallback: stay in lane and brake to standstill within the limits.

    Args:
        ego: current ego state.
        config: gives the grid, ``max_decel`` and ``max_lat_accel``.
        jerk: rate of the acceleration ramps [m/s^3].
        road: when given, the ego returns to the centre of the lane it stops drifting in.

    Returns:
        A :class:`Trajectory` with ``is_fallback=True``; jerks are the finite differences of the
        knot accelerations.

    Raises:
        PlannerInputError: naming the bad argument: ``ego`` (its fields as in
            :func:`~gapplanner.validation.checked_ego`), ``config``, ``jerk`` (a finite number
            > 0) or ``road``.
    """
    ego = checked_ego(ego)
    if not isinstance(config, PlannerConfig):
        raise PlannerInputError("config", f"must be a PlannerConfig, got {type(config).__name__}")
    if not (is_real(jerk) and math.isfinite(jerk) and jerk > 0.0):
        raise PlannerInputError("jerk", f"must be a finite number > 0 [m/s^3], got {jerk!r}")
    if road is not None and not isinstance(road, Road):
        raise PlannerInputError("road", f"must implement the Road protocol or be None, got {road!r}")
    return unchecked_braking_trajectory(ego, config, float(jerk), road)


def unchecked_braking_trajectory(
    ego: EgoState, config: PlannerConfig, jerk: float = DEFAULT_RAMP_JERK, road: Road | None = None
) -> Trajectory:
    """:func:`braking_trajectory` without the argument checks (for an ego the planner validated).

    Two compiled kernels (:mod:`gapplanner._front_kernels`) make every knot; the road, when given,
    only names the lane centre the drift stopped nearest to.
    """
    n = int(config.n_steps)
    dt = float(config.dt)
    state = np.array([ego.s, ego.speed, ego.accel, ego.d, ego.lat_speed, ego.lat_accel], dtype=np.float64)
    max_lat_accel = float(config.max_lat_accel)
    out, k = braking_knots(n, dt, state, float(config.max_decel), max_lat_accel, float(jerk))
    delta = 0.0
    if road is not None and k >= 0:  # the drift has stopped within the horizon: back to a lane centre
        d_rest = float(out[4, k])
        lane = road.lane_of(d_rest)
        if lane >= 0:
            delta = road.lane_center(lane) - d_rest
    finish_braking(out, max(k, 0), delta, max_lat_accel, QUINTIC_PEAK_ACCEL, dt)
    return Trajectory(
        t=out[0],
        s=out[1],
        d=out[4],
        speed=out[2],
        accel=out[3],
        jerk=out[7, :n],
        lat_speed=out[5],
        lat_accel=out[6],
        lat_jerk=out[8, :n],
        is_fallback=True,
    )
