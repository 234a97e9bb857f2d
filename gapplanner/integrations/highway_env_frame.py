"""HighwayEnv's Cartesian frame <-> the planner's road frame, and perfect perception.

HighwayEnv (``highway-v0``) builds a straight road along +x: lane ``i`` (0-based) has its
centre line at ``y = i * lane_width`` (``StraightLane.DEFAULT_WIDTH`` = 4 m). Its lane 0 is the
*leftmost* lane: ``y`` grows to the right of the driving direction (the renderer draws +y
downwards, and the env's ``right_lane_reward`` grows with the lane index). A positive heading
turns toward +y, i.e. to the right.

The planner (:mod:`gapplanner.road`) numbers lanes from the right (0 = rightmost) and measures
``d`` from the right road edge, positive to the left. With ``n`` lanes of width ``w`` the right
road edge lies at ``y = (n - 1/2) w``, so::

    s = x,   d = (n - 1/2) w - y,   planner lane = n - 1 - highway lane,
    ds/dt = vx,   dd/dt = -vy,   planner heading = -highway heading.

Perception is perfect: the driver reads every vehicle's true state from
``env.unwrapped.road.vehicles`` (duck-typed here: ``position`` (2,), ``heading``, ``speed``,
``action["steering"]``, ``LENGTH``, ``WIDTH``), no sensor noise, no tracker.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

from gapplanner._checks import is_int, is_real
from gapplanner.errors import PlannerConfigError, PlannerInputError
from gapplanner.records import EgoState, ObjectState
from gapplanner.road import StraightRoad

HIGHWAY_LANE_WIDTH = 4.0
"""HighwayEnv's ``StraightLane.DEFAULT_WIDTH`` [m]."""


@dataclass(frozen=True, slots=True)
class HighwayFrame:
    """The straight road of ``highway-v0`` seen from both frames."""

    n_lanes: int = 4
    """Number of lanes (HighwayEnv's ``lanes_count``)."""
    lane_width: float = HIGHWAY_LANE_WIDTH
    """Lane width [m]."""

    def __post_init__(self) -> None:
        if not is_int(self.n_lanes) or self.n_lanes < 1:
            raise PlannerConfigError("frame.n_lanes", f"must be a positive int, got {self.n_lanes!r}")
        if not (is_real(self.lane_width) and math.isfinite(self.lane_width) and self.lane_width > 0.0):
            raise PlannerConfigError(
                "frame.lane_width", f"must be a finite number > 0, got {self.lane_width!r}"
            )

    @property
    def road(self) -> StraightRoad:
        """The planner's road of the same lanes."""
        return StraightRoad(n_lanes=int(self.n_lanes), lane_width=float(self.lane_width))

    @property
    def right_edge_y(self) -> float:
        """HighwayEnv ``y`` of the right road edge (the planner's ``d = 0``) [m]."""
        return (self.n_lanes - 0.5) * self.lane_width

    def d_of_y(self, y: float) -> float:
        """Planner offset ``d`` [m] of HighwayEnv's lateral position ``y`` [m]."""
        return self.right_edge_y - y

    def y_of_d(self, d: float) -> float:
        """HighwayEnv's lateral position ``y`` [m] of the planner offset ``d`` [m]."""
        return self.right_edge_y - d

    def planner_lane(self, highway_lane: int) -> int:
        """Planner lane index (0 = rightmost) of HighwayEnv lane ``highway_lane`` (0 = leftmost)."""
        if not (is_int(highway_lane) and 0 <= highway_lane < self.n_lanes):
            raise PlannerInputError(
                "highway_lane", f"must be a lane index in [0, {self.n_lanes}), got {highway_lane!r}"
            )
        return self.n_lanes - 1 - int(highway_lane)

    def highway_lane(self, planner_lane: int) -> int:
        """HighwayEnv lane index of planner lane ``planner_lane`` (the mapping is its own inverse)."""
        return self.planner_lane(planner_lane)

    def clip_d(self, d: float) -> float:
        """``d`` [m] clipped onto the road (a vehicle's centre can leave it by a few cm)."""
        return min(max(d, 0.0), self.n_lanes * self.lane_width)


@dataclass(frozen=True, slots=True)
class Motion:
    """One HighwayEnv vehicle's kinematic state in the planner's road frame."""

    s: float
    """Centre along the road [m]."""
    d: float
    """Centre offset from the right road edge [m] (not clipped)."""
    speed_s: float
    """Speed along the road [m/s]."""
    speed_d: float
    """Lateral speed, positive to the left [m/s]."""
    heading: float
    """Body heading in the planner frame, positive to the left [rad]."""
    extent_s: float
    """Length of the body's axis-aligned bounding box [m]."""
    extent_d: float
    """Width of the body's axis-aligned bounding box [m]."""


def slip_angle(steering: float) -> float:
    """Slip angle of HighwayEnv's kinematic bicycle at the centre, ``atan(tan(steering) / 2)`` [rad]."""
    return math.atan(0.5 * math.tan(steering))


def motion_of(vehicle: Any, frame: HighwayFrame) -> Motion:
    """The road-frame :class:`Motion` of a HighwayEnv vehicle.

    The centre moves along ``heading + slip_angle(steering)`` (``Vehicle.step``), so the lateral
    speed of a vehicle that steers is seen at once, before its heading turns.
    """
    x, y = float(vehicle.position[0]), float(vehicle.position[1])
    heading = float(vehicle.heading)
    steering = float(getattr(vehicle, "action", {}).get("steering", 0.0))
    course = heading + slip_angle(steering)
    speed = float(vehicle.speed)
    length, width = float(vehicle.LENGTH), float(vehicle.WIDTH)
    c, s = abs(math.cos(heading)), abs(math.sin(heading))
    return Motion(
        s=x,
        d=frame.d_of_y(y),
        speed_s=speed * math.cos(course),
        speed_d=-speed * math.sin(course),
        heading=-heading,
        extent_s=length * c + width * s,
        extent_d=length * s + width * c,
    )


def ego_state(vehicle: Any, frame: HighwayFrame, accel: float = 0.0, lat_accel: float = 0.0) -> EgoState:
    """The planner's :class:`EgoState` of the HighwayEnv ego ``vehicle``.

    ``accel`` [m/s^2] and ``lat_accel`` [m/s^2] are not part of HighwayEnv's state: the caller
    passes its last commanded acceleration and the lateral acceleration of the plan it follows.
    The ego keeps its nominal body (``LENGTH`` x ``WIDTH``); ``d`` is clipped onto the road.
    """
    m = motion_of(vehicle, frame)
    return EgoState(
        s=m.s,
        d=frame.clip_d(m.d),
        speed=max(m.speed_s, 0.0),
        accel=accel,
        lat_speed=m.speed_d,
        lat_accel=lat_accel,
        length=float(vehicle.LENGTH),
        width=float(vehicle.WIDTH),
    )


def _overlap(a: ObjectState | EgoState, b: ObjectState) -> bool:
    """Whether the axis-aligned bodies of ``a`` and ``b`` overlap (the planner's input rule)."""
    if a.d is None or b.d is None:
        return False
    return abs(a.s - b.s) < 0.5 * (a.length + b.length) and abs(a.d - b.d) < 0.5 * (a.width + b.width)


def chord_speed(speed: float, accel: float, horizon: float) -> float:
    """Mean speed [m/s] over ``horizon`` [s] of a vehicle at ``speed`` [m/s] braking at ``accel``
    (< 0) [m/s^2] until it stops: ``s(T) / T`` with ``s(T) = v T + a T^2 / 2`` before the stop
    and ``v^2 / (2 |a|)`` after it. Its path ``s(t)`` is concave, so the chord ``t s(T) / T``
    lies behind it at every ``t`` in ``[0, T]``: a constant-speed prediction at this speed never
    puts a braking vehicle ahead of where it will be. ``accel >= 0`` gives ``speed``."""
    if accel >= 0.0 or speed <= 0.0:
        return max(speed, 0.0)
    stop_time = speed / -accel
    if stop_time <= horizon:
        return 0.5 * speed * stop_time / horizon
    return speed + 0.5 * accel * horizon


def perceive(
    vehicles: Sequence[Any],
    ego_vehicle: Any,
    frame: HighwayFrame,
    sensor_range: float,
    braking_threshold: float = math.inf,
    horizon: float = 6.0,
) -> tuple[EgoState, list[ObjectState]]:
    """Perfect perception: the ego state and every other vehicle within ``sensor_range`` [m].

    Objects carry their true centre, speed along the road, lateral speed and the axis-aligned
    bounding box of their (possibly turned) body; ids are ``"v<index in road.vehicles>"``.
    Two rules keep the scene a valid planner input (``validate_inputs`` rejects overlapping
    bodies): a vehicle whose box overlaps one nearer to the ego (a crashed pair, a box inflated
    by a turned body) is left out, and a vehicle overlapping the ego's box falls back to its
    nominal body and is left out only if that still overlaps (a contact the plan cannot undo).
    The ego's ``accel``/``lat_accel`` are 0; the driver replaces them.

    Braking vehicles ahead: the planner predicts objects at constant speed, which puts a
    hard-braking leader far ahead of where it will be (at 23 m/s braking at 6 m/s^2 it stops
    44 m on; at constant speed it would be 139 m on after 6 s). So every vehicle *ahead* of the
    ego (centre) that brakes harder than ``braking_threshold`` [m/s^2] (``action["acceleration"]``
    below ``-braking_threshold``) is given its :func:`chord_speed` over ``horizon`` [s]; vehicles
    behind keep their speed (constant speed is the cautious guess for them). The default
    ``braking_threshold`` = inf reports true speeds only.
    """
    if not (is_real(sensor_range) and sensor_range > 0.0):
        raise PlannerInputError("sensor_range", f"must be a number > 0 [m], got {sensor_range!r}")
    ego = ego_state(ego_vehicle, frame)
    candidates: list[tuple[float, ObjectState, ObjectState]] = []
    for index, vehicle in enumerate(vehicles):
        if vehicle is ego_vehicle:
            continue
        m = motion_of(vehicle, frame)
        if abs(m.s - ego.s) > sensor_range:
            continue
        speed = max(m.speed_s, 0.0)
        accel = float(getattr(vehicle, "action", {}).get("acceleration", 0.0))
        if m.s > ego.s and accel < -braking_threshold:
            speed = chord_speed(speed, accel, horizon)
        boxed = ObjectState(
            id=f"v{index}",
            s=m.s,
            speed=speed,
            d=frame.clip_d(m.d),
            length=m.extent_s,
            width=m.extent_d,
            lat_speed=m.speed_d,
        )
        nominal = replace(boxed, length=float(vehicle.LENGTH), width=float(vehicle.WIDTH))
        candidates.append((abs(m.s - ego.s), boxed, nominal))
    kept: list[ObjectState] = []
    for _, boxed, nominal in sorted(candidates, key=lambda item: item[0]):
        obj = boxed if not _overlap(ego, boxed) else nominal
        if _overlap(ego, obj) or any(_overlap(other, obj) for other in kept):
            continue
        kept.append(obj)
    return ego, kept
