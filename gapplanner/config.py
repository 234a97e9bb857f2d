"""Planner configuration: every number the planner uses, with its unit."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from gapplanner._checks import is_real, plain
from gapplanner.errors import PlannerConfigError

MAX_SPEED = 100.0
"""Plausibility limit of every speed (ego, objects, longitudinal and lateral, the configured
speeds) [m/s]: 360 km/h, beyond any motorway vehicle; larger values get a typed error."""
MAX_ACCEL = 30.0
"""Plausibility limit of every acceleration magnitude (ego, configured limits) [m/s^2]: ~3 g."""
MAX_VEHICLE_SIZE = 30.0
"""Plausibility limit of the ego's length and width and of an object's width [m] (a road train
is ~25 m long)."""
MAX_OBJECT_LENGTH = 1000.0
"""Plausibility limit of an object's length [m]: long static obstacles (a closed lane stretch,
road works) are objects too."""
MAX_HORIZON = 60.0
"""Plausibility limit of the planning horizon [s]."""
MAX_SENSOR_RANGE = 10_000.0
"""Plausibility limit of the sensor range [m]."""
MAX_WEIGHT = 1.0e6
"""Plausibility limit of a cost weight [-]: beyond it the QPs are needlessly ill-conditioned."""


@dataclass(frozen=True, slots=True)
class CostWeights:
    """Weights of the per-gap QP cost (paper, "Trajectory Planning")."""

    lon_jerk: float = 1.0
    """Longitudinal jerk squared, summed over intervals [1/(m^2 s^-6)]."""
    lat_jerk: float = 1.0
    """Lateral jerk squared, summed over intervals."""
    speed: float = 0.05
    """(speed - desired speed)^2, summed over knots."""
    lane_center: float = 0.5
    """(d - target lane centre)^2, summed over knots."""
    gap_fit: float = 0.02
    """(end position - gap target point)^2."""

    def __post_init__(self) -> None:
        for f in fields(self):
            w = getattr(self, f.name)
            if not (is_real(w) and math.isfinite(w) and 0.0 <= w <= MAX_WEIGHT):
                raise PlannerConfigError(
                    f"weights.{f.name}", f"must be a finite number in [0, {MAX_WEIGHT:g}], got {w!r}"
                )
            object.__setattr__(self, f.name, plain(w))


STEERING_LIMIT = 1.066
"""Maximum front-wheel steering angle of CommonRoad's vehicle type 2 (BMW 320i), ``steering.max``
in ``vehiclemodels/parameters/parameters_vehicle2.yaml`` [rad]."""
WHEELBASE = 1.1561957064 + 1.4227170936
"""Wheelbase ``a + b`` (centre of gravity to front and rear axle) of the same vehicle [m]."""
DEFAULT_MAX_CURVATURE = math.tan(STEERING_LIMIT) / WHEELBASE
"""Steering limit of the kinematic single-track model, ``tan(delta_max) / l_wb`` ~ 0.702 [1/m]
(a turning radius of 1.42 m at the rear axle)."""

_NOT_NUMBERS = frozenset({"lane_change_durations", "lane_change_delays", "solver", "weights"})
"""The fields of :class:`PlannerConfig` that are not plain numbers."""


@dataclass(frozen=True, slots=True)
class PlannerConfig:
    """Configuration of :class:`gapplanner.Planner`. All fields have defaults."""

    horizon: float = 6.0
    """Planning horizon [s]."""
    dt: float = 0.2
    """Planning time step [s]; the horizon must be a whole number of steps."""
    lane_change_durations: tuple[float, ...] = (3.0, 4.0, 5.0)
    """Lateral manoeuvre durations tried for every lane-change gap [s]."""
    lane_change_delays: tuple[float, ...] = (0.0, 2.0)
    """Start delays of the lane changes [s]: the ego first holds its current lane centre, then
    changes lanes. Every (delay, duration) pair with delay + duration <= horizon is tried (both
    rounded to whole steps). 0.0 alone gives only immediate lane changes; the default adds one
    2 s delay (chosen by measurement, see docs/planner.md)."""
    desired_speed: float = 30.0
    """Ego desired speed [m/s]."""
    max_speed: float = 36.0
    """Maximum allowed speed [m/s]."""
    max_accel: float = 2.0
    """Maximum longitudinal acceleration [m/s^2]."""
    max_decel: float = 5.0
    """Maximum longitudinal deceleration (positive number) [m/s^2]."""
    max_lat_accel: float = 1.5
    """Maximum absolute lateral acceleration [m/s^2]; on a curved road it bounds the acceleration
    normal to the road, ``kappa speed^2 (1 - kappa d) + lat_accel`` (see docs/geometry.md)."""
    max_curvature: float = DEFAULT_MAX_CURVATURE
    """Steering limit: maximum absolute curvature of the driven path [1/m]
    (:data:`DEFAULT_MAX_CURVATURE`, a BMW 320i)."""
    min_distance: float = 2.0
    """Standstill part d0 of the safe distance d0 + time_headway * speed [m]."""
    time_headway: float = 0.6
    """Time-headway part of the safe distance [s]."""
    min_ttc: float = 3.0
    """Safety check: minimum time-to-collision against relevant vehicles [s]."""
    min_thw: float = 0.5
    """Safety check: minimum time headway against relevant vehicles [s]."""
    clearance_lon: float = 1.0
    """Collision check: longitudinal margin added to the bodies of the ego and every other
    vehicle it could reach (not only the relevant ones) [m]."""
    clearance_lat: float = 0.2
    """Collision check: lateral margin added to the bodies [m]."""
    lateral_prediction_horizon: float = 1.5
    """Collision check: objects' lateral offsets move with their ``lat_speed`` for this long,
    then stay (a lane change ends; the longitudinal prediction stays constant velocity) [s]."""
    sensor_range: float = 80.0
    """Objects and gaps are considered within this distance ahead and behind [m]."""
    lane_occupancy_margin: float = 0.1
    """The ego occupies a lane when its body overlaps it by more than this [m]."""
    feasibility_tolerance: float = 0.01
    """Tolerance of the solver-independent constraint check [m, m/s, m/s^2]."""
    solver: str = "daqp"
    """QP solver: "daqp" (default, measured fastest and exact), "osqp", or any qpsolvers name."""
    weights: CostWeights = CostWeights()
    """Cost weights."""

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name in _NOT_NUMBERS:
                continue
            value = getattr(self, f.name)
            if not is_real(value):
                raise PlannerConfigError(f.name, f"must be a number, got {value!r}")
            if not math.isfinite(value):
                raise PlannerConfigError(f.name, f"must be finite, got {value!r}")
            object.__setattr__(self, f.name, plain(value))
        if not isinstance(self.solver, str):
            raise PlannerConfigError("solver", f"must be a solver name (str), got {self.solver!r}")
        if not isinstance(self.weights, CostWeights):
            raise PlannerConfigError("weights", f"must be a CostWeights, got {self.weights!r}")
        for name in ("lane_change_durations", "lane_change_delays"):
            values = getattr(self, name)
            if not isinstance(values, tuple | list) or not values:
                raise PlannerConfigError(name, f"must be a non-empty tuple of times [s], got {values!r}")
            for T in values:
                if not (is_real(T) and math.isfinite(T)):
                    raise PlannerConfigError(name, f"must hold finite numbers [s], got {T!r}")
            object.__setattr__(self, name, tuple(plain(T) for T in values))
        positive = (
            "horizon",
            "dt",
            "desired_speed",
            "max_speed",
            "max_accel",
            "max_decel",
            "max_lat_accel",
            "max_curvature",
            "sensor_range",
        )
        for name in positive:
            if getattr(self, name) <= 0.0:
                raise PlannerConfigError(name, f"must be > 0, got {getattr(self, name)!r}")
        for name in (
            "min_distance",
            "time_headway",
            "min_ttc",
            "min_thw",
            "clearance_lon",
            "clearance_lat",
            "lateral_prediction_horizon",
            "lane_occupancy_margin",
            "feasibility_tolerance",
        ):
            if getattr(self, name) < 0.0:
                raise PlannerConfigError(name, f"must be >= 0, got {getattr(self, name)!r}")
        for names, limit, unit in (
            (("desired_speed", "max_speed"), MAX_SPEED, "m/s"),
            (("max_accel", "max_decel", "max_lat_accel"), MAX_ACCEL, "m/s^2"),
            (("horizon",), MAX_HORIZON, "s"),
            (("sensor_range",), MAX_SENSOR_RANGE, "m"),
        ):
            for name in names:
                if getattr(self, name) > limit:
                    raise PlannerConfigError(
                        name, f"{getattr(self, name)!r} {unit} is beyond the plausible {limit:g} {unit}"
                    )
        steps = self.horizon / self.dt
        if abs(steps - round(steps)) > 1e-9 or round(steps) < 2:
            raise PlannerConfigError(
                "dt",
                f"horizon {self.horizon} s must be a whole number (>= 2) of steps of {self.dt} s",
            )
        for T in self.lane_change_durations:
            if not (self.dt <= T <= self.horizon):
                raise PlannerConfigError(
                    "lane_change_durations",
                    f"{T} s is outside [dt, horizon] = [{self.dt}, {self.horizon}]",
                )
        for T in self.lane_change_delays:
            if not 0.0 <= T < self.horizon:
                raise PlannerConfigError(
                    "lane_change_delays", f"{T!r} s is outside [0, horizon) = [0, {self.horizon})"
                )
        steps_n = round(steps)
        if not any(
            round(D / self.dt) + round(T / self.dt) <= steps_n
            for D in self.lane_change_delays
            for T in self.lane_change_durations
        ):
            raise PlannerConfigError("lane_change_delays", "no (delay, duration) pair fits into the horizon")
        if self.desired_speed > self.max_speed:
            raise PlannerConfigError("desired_speed", "must not exceed max_speed")

    @property
    def n_steps(self) -> int:
        """Number of planning intervals N."""
        return round(self.horizon / self.dt)
