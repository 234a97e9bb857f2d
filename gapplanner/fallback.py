"""Closed-form stay-in-lane braking trajectory, used when no gap is reachable.

Longitudinally the acceleration ramps with constant jerk from its current value to
``-max_decel`` and stays there until standstill, where speed and acceleration become 0.
Laterally the same law brings the lateral speed to zero within ``max_lat_accel``; given the
road, a minimum-jerk quintic then brings the ego back to the centre of the lane it stopped
drifting in (so a lane change cut short does not leave it straddling two lanes), with its
duration chosen so that the peak lateral acceleration 5.7735 |delta d| / T^2 stays within
``max_lat_accel``. No solver is involved.
"""

from __future__ import annotations

import math

import numpy as np

from gapplanner._checks import is_real
from gapplanner.config import PlannerConfig
from gapplanner.errors import PlannerInputError
from gapplanner.records import EgoState, FloatArray, Trajectory
from gapplanner.road import Road
from gapplanner.validation import checked_ego

DEFAULT_RAMP_JERK = 10.0
"""Jerk of the acceleration ramp toward full braking [m/s^3]."""

QUINTIC_PEAK_ACCEL = 10.0 / np.sqrt(3.0)
"""Peak |acceleration| of the rest-to-rest minimum-jerk quintic, in units of delta / T^2."""


def _return_to_center(
    delta: float, t0: float, max_accel: float, t: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Offset, speed, acceleration at ``t`` of a rest-to-rest quintic by ``delta`` [m] from ``t0``.

    Werling et al. (2010): d(sigma) = delta (10 sigma^3 - 15 sigma^4 + 6 sigma^5), sigma = (t - t0) / T,
    with the shortest T whose peak acceleration stays within ``max_accel``.
    """
    if delta == 0.0:
        zeros = np.zeros_like(t)
        return zeros, zeros, zeros
    T = float(np.sqrt(QUINTIC_PEAK_ACCEL * abs(delta) / max_accel))
    sig = np.clip((t - t0) / T, 0.0, 1.0)
    d = delta * (10.0 * sig**3 - 15.0 * sig**4 + 6.0 * sig**5)
    v = delta / T * (30.0 * sig**2 - 60.0 * sig**3 + 30.0 * sig**4)
    a = delta / T**2 * (60.0 * sig - 180.0 * sig**2 + 120.0 * sig**3)
    return d, v, a


def _brake_1d(
    x0: float, v0: float, a0: float, a_brake: float, jerk: float, t: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Position, speed, acceleration at ``t`` of a speed ``v0 >= 0`` braked to standstill.

    Acceleration: from ``a0`` linearly (rate ``jerk``) to ``-a_brake``, held until the speed
    reaches 0 (or 0 from the start when ``v0 == 0``), then 0 for ever.
    """
    a0 = float(np.clip(a0, -a_brake, np.inf))
    t1 = (a0 + a_brake) / jerk  # end of the ramp [s]
    # Speed and position at the end of the ramp (ramp: a(t) = a0 - jerk t).
    v1 = v0 + a0 * t1 - 0.5 * jerk * t1**2
    if v0 <= 0.0:
        t_stop = 0.0
    elif v1 > 0.0:
        t_stop = t1 + v1 / a_brake
    else:
        # The speed hits 0 during the ramp: v0 + a0 t - jerk t^2 / 2 = 0, smallest t > 0.
        t_stop = (a0 + np.sqrt(a0**2 + 2.0 * jerk * v0)) / jerk
    tc = np.minimum(t, t_stop)
    tr = np.minimum(tc, t1)
    th = tc - tr
    a_ramp = a0 - jerk * tr
    v_ramp = v0 + a0 * tr - 0.5 * jerk * tr**2
    x_ramp = x0 + v0 * tr + 0.5 * a0 * tr**2 - jerk * tr**3 / 6.0
    v = v_ramp - a_brake * th
    x = x_ramp + v_ramp * th - 0.5 * a_brake * th**2
    a = np.where(th > 0.0, -a_brake, a_ramp)
    stopped = t >= t_stop
    v = np.where(stopped, 0.0, np.maximum(v, 0.0))
    a = np.where(stopped, 0.0, a)
    return x, v, a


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
    """:func:`braking_trajectory` without the argument checks (for an ego the planner validated)."""
    n = config.n_steps
    t = np.arange(n + 1, dtype=np.float64) * config.dt
    s, v, a = _brake_1d(ego.s, ego.speed, ego.accel, config.max_decel, jerk, t)
    # Lateral: brake |lateral speed| to 0 in its own direction (nothing to do when at rest).
    sign = 1.0 if ego.lat_speed >= 0.0 else -1.0
    if ego.lat_speed == 0.0 and ego.lat_accel == 0.0:
        zeros = np.zeros(n + 1)
        dd, dv, da = zeros, zeros, zeros
    else:
        dd, dv, da = _brake_1d(0.0, abs(ego.lat_speed), sign * ego.lat_accel, config.max_lat_accel, jerk, t)
    d, lat_v, lat_a = ego.d + sign * dd, sign * dv, sign * da
    if road is not None:
        at_rest = np.flatnonzero((dv == 0.0) & (da == 0.0))
        if at_rest.size:  # the drift has stopped within the horizon: go back to a lane centre
            k = int(at_rest[0])
            lane = road.lane_of(float(d[k]))
            if lane >= 0:
                rd, rv, ra = _return_to_center(
                    road.lane_center(lane) - float(d[k]), float(t[k]), config.max_lat_accel, t
                )
                d, lat_v, lat_a = d + rd, lat_v + rv, lat_a + ra
    return Trajectory(
        t=t,
        s=s,
        d=d,
        speed=v,
        accel=a,
        jerk=np.diff(a) / config.dt,
        lat_speed=lat_v,
        lat_accel=lat_a,
        lat_jerk=np.diff(lat_a) / config.dt,
        is_fallback=True,
    )
