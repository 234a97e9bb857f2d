"""The ego of a CommonRoad run: a kinematic single-track (KS) vehicle that tracks the planner's
trajectory between two replans.

The planner's trajectory lives in the road frame (``s``, ``d`` of the vehicle centre); the KS
model (CommonRoad vehicle models, ``vehiclemodels.vehicle_dynamics_ks``) lives at the rear
axle: state ``x = (x_r, y_r, delta, v, psi)`` (position of the rear axle [m], steering angle
[rad], speed [m/s], yaw [rad]), inputs ``u = (steering rate [rad/s], acceleration [m/s^2])``.
Every scenario time step the controller picks constant inputs, within the vehicle's bounds,
and the model is integrated over the step (``scipy.integrate.odeint``, as the drivability
checker's forward simulation does), so the driven states are a KS trajectory by construction:

* acceleration: the plan's over the step plus the speed error over :data:`SPEED_TIME_CONSTANT`;
* steering: pure pursuit of the planned rear-axle path (the centre path moved back by the
  centre-to-rear-axle distance ``b`` along its heading), look-ahead ``max(6 m, 0.6 s * v)``,
  the steering rate clipped to the vehicle's bounds.

Positions handed to CommonRoad are the vehicle centre ``rear + b (cos psi, sin psi)``, as
CommonRoad's KS solutions give them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray
from scipy.integrate import odeint

from gapplanner.errors import PlannerInputError
from gapplanner.integrations.commonroad_projection import RouteProjection
from gapplanner.records import Trajectory
from gapplanner.reference_path import ReferencePath

FloatArray = NDArray[np.float64]

LOOKAHEAD_MIN = 6.0
"""Shortest pure-pursuit look-ahead distance [m]."""
LOOKAHEAD_TIME = 0.6
"""Pure-pursuit look-ahead time: the look-ahead distance is ``max(LOOKAHEAD_MIN, v * this)`` [s]."""
SPEED_TIME_CONSTANT = 0.5
"""Time constant of the speed-error correction of the tracking [s]."""
PATH_SAMPLE_DT = 0.02
"""Time step at which a planned trajectory is sampled into a dense path [s]."""


@dataclass(frozen=True, slots=True)
class VehicleParameters:
    """The few KS parameters of a CommonRoad vehicle type the tracking needs."""

    front: float
    """Centre of gravity to front axle, ``a`` [m]."""
    rear: float
    """Centre of gravity to rear axle, ``b`` [m]."""
    length: float
    """Body length [m]."""
    width: float
    """Body width [m]."""
    steering_rate_max: float
    """Largest steering rate magnitude [rad/s]."""
    steering_max: float
    """Largest steering angle magnitude [rad]."""
    accel_max: float
    """Largest acceleration magnitude [m/s^2] (the model lowers it above its switching speed)."""

    @property
    def wheelbase(self) -> float:
        """Front to rear axle [m]."""
        return self.front + self.rear


def vehicle_parameters(vehicle_type_id: int) -> tuple[VehicleParameters, object]:
    """The tracking parameters and the ``vehiclemodels`` parameter object of CommonRoad vehicle
    type ``vehicle_type_id`` (1 Ford Escort, 2 BMW 320i, 3 VW Vanagon).

    Raises:
        PlannerInputError: ``field="vehicle_type_id"`` for any other id.
    """
    from vehiclemodels.parameters_vehicle1 import parameters_vehicle1  # type: ignore[import-untyped]
    from vehiclemodels.parameters_vehicle2 import parameters_vehicle2  # type: ignore[import-untyped]
    from vehiclemodels.parameters_vehicle3 import parameters_vehicle3  # type: ignore[import-untyped]

    makers = {1: parameters_vehicle1, 2: parameters_vehicle2, 3: parameters_vehicle3}
    if vehicle_type_id not in makers:
        raise PlannerInputError("vehicle_type_id", f"must be 1, 2 or 3, got {vehicle_type_id!r}")
    p = makers[vehicle_type_id]()
    params = VehicleParameters(
        front=float(p.a),
        rear=float(p.b),
        length=float(p.l),
        width=float(p.w),
        steering_rate_max=float(min(-p.steering.v_min, p.steering.v_max)),
        steering_max=float(min(-p.steering.min, p.steering.max)),
        accel_max=float(p.longitudinal.a_max),
    )
    return params, p


@dataclass(frozen=True, slots=True)
class PlannedPath:
    """A planned trajectory as a dense Cartesian path of the rear axle, with its speed profile."""

    t: FloatArray
    """Absolute times of the samples, shape (m,) [s]."""
    rear_xy: FloatArray
    """Rear-axle positions, shape (m, 2) [m]."""
    speed: FloatArray
    """Cartesian speed, shape (m,) [m/s]."""
    arc: FloatArray
    """Cumulative arc length of ``rear_xy``, shape (m,) [m]."""

    @classmethod
    def from_trajectory(
        cls,
        trajectory: Trajectory,
        reference: ReferencePath,
        start_time: float,
        rear: float,
        projection: RouteProjection | None = None,
    ) -> PlannedPath:
        """Sample ``trajectory`` (road frame, started at ``start_time`` [s]) every
        :data:`PATH_SAMPLE_DT` (cubic Hermite in ``s`` and ``d`` with their speeds), map it
        onto ``reference`` (through ``projection``, its table, when given: within 1e-5 m, a
        tenth of the time) and move it back by ``rear`` [m] along its heading."""
        t_rel = np.arange(0.0, float(trajectory.t[-1]) + 1e-9, PATH_SAMPLE_DT)
        tr = trajectory
        s, d, s_dot, d_dot = _sample(tr.t, tr.s, tr.speed, tr.d, tr.lat_speed, t_rel)
        if projection is not None:
            centre, road_heading, kappa = projection.to_cartesian(s, d)
        else:
            centre, road_heading, kappa = reference.to_cartesian(s, d), None, reference.curvature(s)
        speed = np.hypot(s_dot * (1.0 - kappa * d), d_dot)
        heading = np.zeros(0)
        if float(np.abs(s_dot).max()) < 1e-3:  # standing still: keep the road's heading
            road_heading = reference.heading(s) if road_heading is None else road_heading
            heading = road_heading + np.arctan2(d_dot, np.maximum(s_dot, 1e-3))
        rear_xy, arc = _rear_path(np.ascontiguousarray(centre, dtype=np.float64), heading, float(rear))
        return cls(t=t_rel + start_time, rear_xy=rear_xy, speed=speed, arc=arc)

    def speed_at(self, time: float) -> float:
        """Planned speed at absolute ``time`` [s] (clamped to the plan) [m/s]."""
        return float(np.interp(time, self.t, self.speed))

    def lookahead_point(self, rear_xy: FloatArray, distance: float) -> FloatArray:
        """The path point ``distance`` [m] of arc length past the path point nearest ``rear_xy``
        (2,); beyond the end, along the last heading."""
        nearest = int(np.argmin(np.sum((self.rear_xy - rear_xy) ** 2, axis=1)))
        target = float(self.arc[nearest]) + distance
        if target <= float(self.arc[-1]):
            return np.array(
                [
                    np.interp(target, self.arc, self.rear_xy[:, 0]),
                    np.interp(target, self.arc, self.rear_xy[:, 1]),
                ]
            )
        tail = self.rear_xy[-1] - self.rear_xy[-2] if self.rear_xy.shape[0] > 1 else np.array([1.0, 0.0])
        norm = float(np.hypot(*tail)) or 1.0
        return np.asarray(self.rear_xy[-1] + (target - float(self.arc[-1])) * tail / norm)


@numba.njit(cache=True)
def _sample(
    t: FloatArray, s: FloatArray, s_dot: FloatArray, d: FloatArray, d_dot: FloatArray, query: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """A road-frame trajectory (knots ``t`` (m,) [s]) at the times ``query`` (n,) [s]: ``s``
    and ``d`` by their cubic Hermite interpolants with the derivatives ``s_dot``, ``d_dot``
    (``scipy.interpolate.CubicHermiteSpline``, without building its piecewise polynomial), the
    speeds linearly (``np.interp``). Per interval ``[t_i, t_i+1]`` of width ``h``, with
    ``u = (x - t_i) / h``: ``y_i h00 + h m_i h10 + y_i+1 h01 + h m_i+1 h11``,
    ``h00 = 2u^3 - 3u^2 + 1``, ``h10 = u^3 - 2u^2 + u``, ``h01 = 3u^2 - 2u^3``,
    ``h11 = u^3 - u^2``. Each output (n,); ``query`` ascending within ``[t_0, t_m-1]``."""
    n, last = query.shape[0], t.shape[0] - 1
    out_s, out_d, out_v, out_w = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    i = 0
    for q in range(n):
        x = query[q]
        while i < last - 1 and t[i + 1] <= x:
            i += 1
        h = t[i + 1] - t[i]
        u = (x - t[i]) / h
        u2 = u * u
        u3 = u2 * u
        h00, h10, h01, h11 = 2.0 * u3 - 3.0 * u2 + 1.0, u3 - 2.0 * u2 + u, 3.0 * u2 - 2.0 * u3, u3 - u2
        out_s[q] = s[i] * h00 + h * s_dot[i] * h10 + s[i + 1] * h01 + h * s_dot[i + 1] * h11
        out_d[q] = d[i] * h00 + h * d_dot[i] * h10 + d[i + 1] * h01 + h * d_dot[i + 1] * h11
        w = min(max(u, 0.0), 1.0)
        out_v[q] = (1.0 - w) * s_dot[i] + w * s_dot[i + 1]
        out_w[q] = (1.0 - w) * d_dot[i] + w * d_dot[i + 1]
    return out_s, out_d, out_v, out_w


@numba.njit(cache=True)
def _rear_path(centre: FloatArray, heading: FloatArray, rear: float) -> tuple[FloatArray, FloatArray]:
    """The rear-axle path (n, 2) and its cumulative arc length (n,) [m] of the centre path
    ``centre`` (n, 2) [m], ``rear`` [m] back along the heading: ``heading`` (n,) [rad] when
    given (size n), else the direction of the path (``np.gradient``: central differences
    inside, one-sided at the ends)."""
    n = centre.shape[0]
    rear_xy, arc = np.empty((n, 2)), np.zeros(n)
    for i in range(n):
        if heading.shape[0] == n:
            h = heading[i]
        else:
            lo, hi = max(i - 1, 0), min(i + 1, n - 1)
            h = math.atan2(centre[hi, 1] - centre[lo, 1], centre[hi, 0] - centre[lo, 0])
        rear_xy[i, 0] = centre[i, 0] - rear * math.cos(h)
        rear_xy[i, 1] = centre[i, 1] - rear * math.sin(h)
        if i > 0:
            dx, dy = rear_xy[i, 0] - rear_xy[i - 1, 0], rear_xy[i, 1] - rear_xy[i - 1, 1]
            arc[i] = arc[i - 1] + math.hypot(dx, dy)
    return rear_xy, arc


def _ks_rhs(x: FloatArray, _t: float, u: FloatArray, p: object) -> list[float]:
    from vehiclemodels.vehicle_dynamics_ks import vehicle_dynamics_ks  # type: ignore[import-untyped]

    return list(vehicle_dynamics_ks(x, u, p))


def track_step(
    x: FloatArray,
    path: PlannedPath,
    time: float,
    dt: float,
    params: VehicleParameters,
    model: object,
    target_speed: float | None = None,
) -> tuple[FloatArray, float]:
    """One step of ``dt`` [s] from KS state ``x`` (5,) at absolute ``time`` [s] tracking
    ``path`` (its speed at ``time + dt``, or ``target_speed`` [m/s] when given): the next KS
    state (5,) and the acceleration applied [m/s^2]."""
    v = float(x[3])
    planned_now, planned_next = path.speed_at(time), path.speed_at(time + dt)
    if target_speed is not None:
        planned_now, planned_next = target_speed, target_speed
    # the plan's acceleration over the step, plus a first-order correction of the speed error
    accel = (planned_next - planned_now) / dt + (planned_now - v) / SPEED_TIME_CONSTANT
    accel = float(np.clip(accel, -params.accel_max, params.accel_max))
    lookahead = max(LOOKAHEAD_MIN, LOOKAHEAD_TIME * v)
    target = path.lookahead_point(np.asarray(x[:2]), lookahead)
    alpha = math.atan2(float(target[1] - x[1]), float(target[0] - x[0])) - float(x[4])
    alpha = math.atan2(math.sin(alpha), math.cos(alpha))
    delta_cmd = math.atan(2.0 * params.wheelbase * math.sin(alpha) / lookahead)
    delta_cmd = float(np.clip(delta_cmd, -params.steering_max, params.steering_max))
    rate = float(np.clip((delta_cmd - float(x[2])) / dt, -params.steering_rate_max, params.steering_rate_max))
    u = np.array([rate, accel])
    _, x_next = odeint(_ks_rhs, np.asarray(x, dtype=np.float64), [0.0, dt], args=(u, model))
    if x_next[3] < 0.0:  # the model does not drive backwards: stop
        x_next[3] = 0.0
    return np.asarray(x_next, dtype=np.float64), accel


def rear_state(
    centre_xy: FloatArray, orientation: float, velocity: float, rear: float, steering: float = 0.0
) -> FloatArray:
    """KS state (5,) of a vehicle whose centre is at ``centre_xy`` (2,) [m]."""
    return np.array(
        [
            float(centre_xy[0]) - rear * math.cos(orientation),
            float(centre_xy[1]) - rear * math.sin(orientation),
            steering,
            velocity,
            orientation,
        ]
    )


def centre_of(x: FloatArray, rear: float) -> FloatArray:
    """Position (2,) of the vehicle centre of KS state ``x`` (5,) [m]."""
    return np.array([float(x[0]) + rear * math.cos(float(x[4])), float(x[1]) + rear * math.sin(float(x[4]))])
