"""The gap planner on a CommonRoad scenario (``pip install aql-map[commonroad]``).

:func:`build_route_road` turns the lanelet network along the ego's route into the planner's
road frame; :func:`perceive` gives the planner the obstacles as it would see them at one time
step; :func:`drive` replans in closed loop and returns the driven states, which
:mod:`gapplanner.integrations.commonroad_check` writes as a CommonRoad solution and judges with
the drivability checker::

    from commonroad.common.file_reader import CommonRoadFileReader
    from gapplanner.integrations.commonroad import drive

    scenario, problems = CommonRoadFileReader(path).open()
    run = drive(scenario, problems)          # greedy gap choice, replanning every 0.2 s

The road approximation is described in :mod:`gapplanner.integrations.commonroad_road`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gapplanner.config import MAX_SPEED, PlannerConfig
from gapplanner.errors import PlannerInputError
from gapplanner.integrations.commonroad_road import (
    CommonRoadInputError,
    ObstacleTable,
    RouteRoad,
    build_route_road,
    observe,
    only_problem,
    perceive,
)
from gapplanner.integrations.commonroad_vehicle import (
    PlannedPath,
    centre_of,
    rear_state,
    track_step,
    vehicle_parameters,
)
from gapplanner.planner import Planner
from gapplanner.records import EgoState, GapId, ObjectState, PlanResult, Trajectory

__all__ = [
    "BMW_320I",
    "CommonRoadInputError",
    "DriveConfig",
    "DrivenRun",
    "DrivenState",
    "GreedySelector",
    "ObstacleTable",
    "RouteRoad",
    "Selector",
    "build_route_road",
    "desired_speed",
    "drive",
    "perceive",
    "rear_threat",
]

FloatArray = NDArray[np.float64]

Selector = Callable[[PlanResult], GapId | None]
"""Picks the gap to drive to from one cycle's result; ``None`` drives the fallback."""

ARRIVAL_TIME = 3.0
"""The arrival timing acts in the last this many seconds before the goal [s]."""
ARRIVAL_SPEED_CHANGE = 2.0
"""Largest speed change the arrival timing makes to the plan's speed [m/s]."""
BMW_320I = 2
"""CommonRoad vehicle type id of the default ego: BMW 320i (``VehicleType.BMW_320i``)."""
REAR_TTC = 4.0
"""A vehicle behind in the ego's lane closing in faster than this time to collision is a rear
threat [s] (:func:`rear_threat`)."""
ESCAPE_SPEED = 5.0
"""While a rear threat lasts the planner's desired speed is this much above the goal's [m/s]."""


@dataclass(frozen=True, slots=True)
class DriveConfig:
    """Closed-loop settings of :func:`drive`."""

    replan_period: float = 0.2
    """Time between two plans [s]; rounded to whole scenario time steps."""
    horizon: float = 3.0
    """Planning horizon [s] (the reactive planner's benchmark horizon)."""
    planner_dt: float = 0.2
    """Planning time step [s]."""
    lane_change_durations: tuple[float, ...] = (2.0, 3.0)
    """Lane-change durations tried [s] (<= horizon)."""
    lane_change_delays: tuple[float, ...] = (0.0, 1.0)
    """Lane-change start delays tried [s]."""
    max_seconds: float = 30.0
    """Longest run [s]."""
    vehicle_type_id: int = BMW_320I
    """CommonRoad vehicle type of the ego (KS model parameters and body size)."""
    sensor_range: float = 150.0
    """Obstacles within this distance ahead and behind along the road are perceived [m]."""
    keep_plans: bool = False
    """Keep every cycle's :class:`PlanResult` in the run (for plots)."""


@dataclass(frozen=True, slots=True)
class DrivenState:
    """One driven state at a scenario time step (vehicle centre, KS fields)."""

    time_step: int
    x: float
    """Centre x [m]."""
    y: float
    """Centre y [m]."""
    orientation: float
    """Yaw [rad]."""
    velocity: float
    """Speed [m/s]."""
    steering_angle: float
    """Front wheel steering angle [rad]."""
    acceleration: float
    """Acceleration applied over the step that reached this state [m/s^2]."""


@dataclass(frozen=True, slots=True)
class DrivenRun:
    """What :func:`drive` drove."""

    states: tuple[DrivenState, ...]
    """States from the planning problem's initial time step on."""
    cycle_s: tuple[float, ...]
    """Wall time of every planning cycle [s]: perception, ``plan``, gap choice and the chosen
    trajectory as the Cartesian path the ego tracks (``PlannedPath``)."""
    status: str
    """"goal" (a state is in the goal region), "collision" (a perceived vehicle overlaps the
    ego: the run stops) or "max_seconds"."""
    route: RouteRoad
    vehicle_type_id: int
    plan_s: tuple[float, ...] = ()
    """Wall time of the ``Planner.plan`` call of every cycle [s]."""
    plans: tuple[tuple[int, PlanResult, GapId | None], ...] = field(default=())
    """(time step, result, chosen gap) of every cycle when ``keep_plans``."""

    def as_json(self) -> dict[str, Any]:
        """The run as the JSON record the benchmark and ``commonroad_check`` read."""
        return {
            "status": self.status,
            "cycle_s": list(self.cycle_s),
            "plan_s": list(self.plan_s),
            "vehicle_type_id": self.vehicle_type_id,
            "states": [
                {
                    "time_step": s.time_step,
                    "x": s.x,
                    "y": s.y,
                    "orientation": s.orientation,
                    "velocity": s.velocity,
                    "steering_angle": s.steering_angle,
                    "acceleration": s.acceleration,
                }
                for s in self.states
            ],
        }


# --------------------------------------------------------------------------- gap choice


def _mean_speed(trajectory: Trajectory | None) -> float:
    """Mean of the trajectory's speed samples [m/s]; -inf without one."""
    if trajectory is None:
        return -math.inf
    speed = trajectory.speed
    return float(speed.sum()) / speed.size


@dataclass
class GreedySelector:
    """The reachable gap whose best trajectory has the highest mean speed (the project's greedy
    choice, ``rlselect.agents.GreedyAgent``), among the goal lanes' gaps when any is reachable;
    ties (within ``tie_tolerance`` m/s) go to the previous choice, then the own lane."""

    goal_lanes: tuple[int, ...] = ()
    tie_tolerance: float = 0.05
    previous: GapId | None = None

    def __call__(self, result: PlanResult) -> GapId | None:
        reachable = list(result.reachable)
        if not reachable:
            self.previous = None
            return None
        in_goal = [g for g in reachable if g.gap.lane in self.goal_lanes]
        scored = [(_mean_speed(g.trajectory), g) for g in in_goal or reachable]
        best = max(score for score, _ in scored)
        ties = [g for score, g in scored if score >= best - self.tie_tolerance]
        ties.sort(key=lambda g: (g.gap.id != self.previous, g.gap.lane != result.ego_lane))
        self.previous = ties[0].gap.id
        return self.previous


# --------------------------------------------------------------------------- closed loop


def desired_speed(problem: Any) -> float:
    """Desired speed: the top of the goal's velocity interval, 1 m/s inside it (traffic flow
    on a motorway: the fastest speed the goal accepts); the initial speed without one [m/s]."""
    for state in problem.goal.state_list:
        interval = getattr(state, "velocity", None)
        if interval is not None:
            start, end = max(0.0, float(interval.start)), float(interval.end)
            return max(start, end - 1.0) if end - start > 2.0 else 0.5 * (start + end)
    return float(problem.initial_state.velocity)


def _arrival_speed(
    route: RouteRoad, problem: Any, x: FloatArray, params: Any, planned: float, dt: float
) -> float | None:
    """The speed that puts a state on the goal region's centre: the goal region may be shorter
    along the road than one step's travel, and a discrete run can step over it. In the last
    :data:`ARRIVAL_TIME` before it, the speed is moved (by at most
    :data:`ARRIVAL_SPEED_CHANGE`, not below the goal's speeds) to ``D / (n dt)``, ``D`` the
    distance to the goal centre and ``n`` the nearest whole number of steps; ``None`` (drive
    the plan's speed) elsewhere, and always while the ego follows the fallback (it brakes)."""
    if route.goal_s is None or planned <= 0.5:
        return None
    centre = centre_of(x, params.rear)
    s, _ = route.reference.project(centre[None, :])
    distance = route.goal_s - float(s[0])
    if not 0.0 < distance < ARRIVAL_TIME * planned:
        return None
    steps = max(1, round(distance / (planned * dt)))
    speed = distance / (steps * dt)
    speed = min(max(speed, planned - ARRIVAL_SPEED_CHANGE), planned + ARRIVAL_SPEED_CHANGE)
    return max(speed, _goal_speed_floor(problem))


def _goal_speed_floor(problem: Any) -> float:
    """Lowest speed the goal accepts, 0.5 m/s inside its velocity interval (0 without one) [m/s]."""
    for state in problem.goal.state_list:
        interval = getattr(state, "velocity", None)
        if interval is not None:
            return max(0.0, float(interval.start) + 0.5)
    return 0.0


def rear_threat(ego: EgoState, objects: list[ObjectState], lane: int) -> bool:
    """Whether a perceived vehicle behind the ego in its ``lane`` closes in with a time to
    collision below :data:`REAR_TTC` (bumper gap over closing speed). Recorded traffic does not
    react to the ego: a follower much faster than the ego (the goal's speed window below the
    flow) drives into it, and the planner's gap checks hold the own lane's follower responsible
    for its own gap."""
    for obj in objects:
        if obj.speed <= ego.speed or obj.s >= ego.s or obj.d is None:
            continue
        half = 0.5 * (ego.width + obj.width)
        if abs(obj.d - ego.d) >= half or (obj.lane is not None and obj.lane != lane):
            continue
        gap = (ego.s - 0.5 * ego.length) - (obj.s + 0.5 * obj.length)
        if gap < REAR_TTC * (obj.speed - ego.speed):
            return True
    return False


def _goal_reached(problem: Any, state: DrivenState) -> bool:
    from commonroad.scenario.state import KSState

    cr_state = KSState(
        time_step=state.time_step,
        position=np.array([state.x, state.y]),
        orientation=state.orientation,
        velocity=state.velocity,
        steering_angle=state.steering_angle,
    )
    return bool(problem.goal.is_reached(cr_state))


def _plan(
    planner: Planner, ego: EgoState, objects: list[ObjectState], previous: GapId | None
) -> PlanResult | None:
    """``planner.plan``; ``None`` when a perceived vehicle overlaps the ego (a collision the
    recorded, non-reactive traffic caused or the ego did). Of two recorded vehicles that
    overlap each other (a recording artefact) the second is dropped."""
    objects = list(objects)
    while True:
        try:
            return planner.plan(ego, objects, previous_gap=previous)
        except PlannerInputError as error:
            if "overlaps the ego" in error.message:
                return None
            if "overlaps" not in error.message or not error.field.startswith("objects["):
                raise
            del objects[int(error.field[len("objects[") : error.field.index("]")])]


def drive(
    scenario: Any,
    planning_problem: Any,
    selector: Selector | None = None,
    config: DriveConfig | None = None,
    planner_config: PlannerConfig | None = None,
) -> DrivenRun:
    """Drive the planning problem in closed loop: every ``replan_period`` the planner plans from
    the ego's state with the obstacles :func:`perceive` gives, ``selector`` picks a gap
    (default :class:`GreedySelector` on the goal lanes), and the KS ego tracks that trajectory
    (:mod:`gapplanner.integrations.commonroad_vehicle`) until the next plan; a state every
    scenario time step, until the goal region is reached or ``max_seconds`` have passed.

    ``planner_config`` overrides the planner settings derived from ``config`` and the goal
    (horizon, time step, lane changes, desired and maximum speed, sensor range). In the last
    seconds before the goal the tracked speed is timed so that a state lands in the goal region
    (:func:`_arrival_speed`). While a vehicle behind closes in on the ego (:func:`rear_threat`)
    a second planner, :data:`ESCAPE_SPEED` faster, plans instead (recorded traffic does not
    brake for the ego).

    Raises:
        CommonRoadInputError: see :func:`build_route_road` and :func:`perceive`.
    """
    config = config or DriveConfig()
    problem = only_problem(planning_problem)
    route = build_route_road(scenario, problem)
    table = ObstacleTable.from_scenario(scenario)
    params, model = vehicle_parameters(config.vehicle_type_id)
    init = problem.initial_state
    v0 = float(init.velocity)
    target = max(0.5, desired_speed(problem))
    if planner_config is None:
        planner_config = PlannerConfig(
            horizon=config.horizon,
            dt=config.planner_dt,
            lane_change_durations=config.lane_change_durations,
            lane_change_delays=config.lane_change_delays,
            desired_speed=target,
            max_speed=max(target, v0) + 2.0,
            sensor_range=config.sensor_range,
        )
    planner = Planner(planner_config, route.road)
    escape_speed = min(planner_config.desired_speed + ESCAPE_SPEED, MAX_SPEED)
    escape = Planner(
        replace(
            planner_config,
            desired_speed=escape_speed,
            max_speed=min(max(planner_config.max_speed, escape_speed + 2.0), MAX_SPEED),
        ),
        route.road,
    )
    chooser: Selector = selector if selector is not None else GreedySelector(goal_lanes=route.goal_lanes)
    dt = float(scenario.dt)
    replan_steps = max(1, round(config.replan_period / dt))
    max_steps = round(config.max_seconds / dt)
    k0 = int(init.time_step)
    x = rear_state(np.asarray(init.position), float(init.orientation), v0, params.rear)
    accel = float(getattr(init, "acceleration", 0.0) or 0.0)
    states = [
        DrivenState(
            k0, float(init.position[0]), float(init.position[1]), float(init.orientation), v0, 0.0, accel
        )
    ]
    cycles: list[float] = []
    plans_s: list[float] = []
    plans: list[tuple[int, PlanResult, GapId | None]] = []
    path: PlannedPath | None = None
    trajectory: Trajectory | None = None
    plan_start = 0.0
    previous: GapId | None = None
    status = "max_seconds"
    for step in range(max_steps):
        if _goal_reached(problem, states[-1]):
            status = "goal"
            break
        k = k0 + step
        if step % replan_steps == 0:
            start = time.perf_counter()
            centre = centre_of(x, params.rear)
            lat_accel = 0.0
            if trajectory is not None:  # the lateral acceleration the ego executes now
                lat_accel = float(np.interp(k * dt - plan_start, trajectory.t, trajectory.lat_accel))
            now = (centre, float(x[4]), float(x[3]), accel, lat_accel)
            ego, objects = observe(table, route, k, now, params, config.sensor_range)
            threatened = rear_threat(ego, objects, route.road.lane_of(ego.d))
            call_start = time.perf_counter()
            result = _plan(escape if threatened else planner, ego, objects, previous)
            plans_s.append(time.perf_counter() - call_start)
            if result is None:  # a recorded vehicle drove into the ego
                cycles.append(time.perf_counter() - start)
                status = "collision"
                break
            choice = chooser(result)
            trajectory = result.fallback if choice is None else result.trajectory_to(choice)
            plan_start = k * dt
            path = PlannedPath.from_trajectory(
                trajectory, route.reference, plan_start, params.rear, route.projection
            )
            cycles.append(time.perf_counter() - start)
            previous = choice
            if config.keep_plans:
                plans.append((k, result, choice))
        assert path is not None
        speed = None
        if trajectory is not None and not trajectory.is_fallback:
            speed = _arrival_speed(route, problem, x, params, path.speed_at((k + 1) * dt), dt)
        x, accel = track_step(x, path, k * dt, dt, params, model, target_speed=speed)
        centre = centre_of(x, params.rear)
        states.append(
            DrivenState(
                k + 1, float(centre[0]), float(centre[1]), float(x[4]), float(x[3]), float(x[2]), accel
            )
        )
    else:
        if _goal_reached(problem, states[-1]):
            status = "goal"
    return DrivenRun(
        states=tuple(states),
        cycle_s=tuple(cycles),
        plan_s=tuple(plans_s),
        status=status,
        route=route,
        vehicle_type_id=config.vehicle_type_id,
        plans=tuple(plans),
    )
