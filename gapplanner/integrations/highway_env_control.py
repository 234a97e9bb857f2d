"""Tracking controllers that turn a planned trajectory into HighwayEnv's continuous action.

HighwayEnv's ego (``ContinuousAction`` + ``Vehicle``) is a kinematic bicycle integrated at the
simulation frequency (``Vehicle.step``)::

    beta = atan(tan(delta) / 2),   x' = v cos(h + beta),   y' = v sin(h + beta),
    h' = v sin(beta) / (L / 2),    v' = a,

with the action ``(a, delta)`` normalised from ``[-6, 6] m/s^2 x [-pi/4, pi/4] rad`` to
``[-1, 1]^2`` (``highway_config`` sets the acceleration range to the +-6 m/s^2 that
HighwayEnv's IDM vehicles may use, ``IDMVehicle.ACC_MAX``, instead of the default +-5).
The controllers (planner frame: ``d`` and headings positive to the left):

* **Longitudinal**: feed-forward of the planned acceleration plus proportional feedback on the
  speed and position errors, ``a = a_ref + k_v (v_ref - v) + k_s (s_ref - s)``, clipped to the
  acceleration range.
* **Lateral**: lateral-speed tracking by inversion of the bicycle's slip angle. The wanted
  lateral speed is the planned one plus proportional feedback on the offset error,
  ``d'_cmd = d'_ref + k_d (d_ref - d)``; the wanted course ``chi = asin(d'_cmd / v)``; the slip
  angle that gives that course at the current heading ``beta = chi - psi``; the steering angle
  ``delta = atan(2 tan(beta))``, clipped to the steering range. The centre then moves with
  exactly ``d'_cmd`` during the next integration step, and the heading follows the course:
  ``psi_{k+1} = psi_k + (2 v dt / L) sin(chi - psi_k)``, stable for ``2 v dt / L < 2`` (at
  the 15 Hz simulation frequency and L = 5 m up to 75 m/s). Hence the driver acts at every
  simulation step (``policy_frequency`` = ``simulation_frequency``): holding a slip angle for
  several steps (e.g. at 5 Hz, ``2 v dt / L`` = 2.4 at 30 m/s) makes that heading loop unstable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

from gapplanner._checks import is_real
from gapplanner.errors import PlannerConfigError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class TrackingConfig:
    """Gains and limits of the tracking controllers."""

    speed_gain: float = 1.5
    """k_v: feedback on the speed error [1/s]."""
    position_gain: float = 0.5
    """k_s: feedback on the longitudinal position error [1/s^2]."""
    lateral_gain: float = 2.0
    """k_d: feedback on the lateral offset error [1/s]."""
    max_course: float = 0.35
    """Largest course angle (motion direction against the road) commanded [rad]."""
    max_accel: float = 6.0
    """Upper end of the env's acceleration range (``highway_config``: ``IDMVehicle.ACC_MAX``) [m/s^2]."""
    max_decel: float = 6.0
    """Lower end of the acceleration range, as a positive number [m/s^2]."""
    max_steering: float = math.pi / 4
    """Half-width of HighwayEnv's steering range (``ContinuousAction.STEERING_RANGE``) [rad]."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (is_real(value) and math.isfinite(value) and value > 0.0):
                raise PlannerConfigError(f"tracking.{f.name}", f"must be a finite number > 0, got {value!r}")
        if self.max_steering >= math.pi / 2:
            raise PlannerConfigError("tracking.max_steering", "must be below pi/2 [rad]")


def longitudinal_command(
    s_ref: float, speed_ref: float, accel_ref: float, s: float, speed: float, config: TrackingConfig
) -> float:
    """Acceleration command [m/s^2]: ``a_ref + k_v (v_ref - v) + k_s (s_ref - s)``, clipped to
    ``[-max_decel, max_accel]``. Positions [m], speeds [m/s] along the road."""
    accel = accel_ref + config.speed_gain * (speed_ref - speed) + config.position_gain * (s_ref - s)
    return min(max(accel, -config.max_decel), config.max_accel)


def lateral_command(
    d_ref: float, lat_speed_ref: float, d: float, heading: float, speed: float, config: TrackingConfig
) -> float:
    """Steering angle [rad] in the planner frame (positive turns left) that moves the centre with
    the lateral speed ``lat_speed_ref + k_d (d_ref - d)`` [m/s] (module docstring).

    ``d_ref``, ``d`` [m]; ``heading`` of the body against the road, positive to the left [rad];
    ``speed`` of the centre [m/s] (below 1 m/s the course is computed as at 1 m/s).
    """
    wanted = lat_speed_ref + config.lateral_gain * (d_ref - d)
    sine = max(-math.sin(config.max_course), min(math.sin(config.max_course), wanted / max(speed, 1.0)))
    slip = math.asin(sine) - heading
    max_slip = math.atan(0.5 * math.tan(config.max_steering))
    slip = min(max(slip, -max_slip), max_slip)
    steering = math.atan(2.0 * math.tan(slip))
    return min(max(steering, -config.max_steering), config.max_steering)


def normalised_action(accel: float, planner_steering: float, config: TrackingConfig) -> FloatArray:
    """HighwayEnv's ``ContinuousAction`` ``[acceleration, steering]`` in ``[-1, 1]``, shape (2,).

    ``accel`` [m/s^2]; ``planner_steering`` [rad], positive to the left, becomes HighwayEnv's
    steering ``-planner_steering`` (its positive steering turns toward +y, to the right). The
    inverse of ``utils.lmap(action, [-1, 1], range)`` for the ranges of ``config``.
    """
    lo, hi = -config.max_decel, config.max_accel
    a = 2.0 * (accel - lo) / (hi - lo) - 1.0
    delta = -planner_steering / config.max_steering
    return np.clip(np.array([a, delta], dtype=np.float64), -1.0, 1.0)
