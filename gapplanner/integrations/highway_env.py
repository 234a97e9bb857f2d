"""Drive the ego of Farama's HighwayEnv (``highway-v0``) with the gap planner.

``pip install aql-map[highway-env]``. The driver reads the true states of the other vehicles
(perfect perception, :func:`~gapplanner.integrations.highway_env_frame.perceive`), plans with
:class:`gapplanner.Planner` every ``replan_period`` (0.2 s), chooses a gap every
``decision_period`` (1 s) with a selector (greedy by default: the fastest reachable gap) and
tracks the chosen Cartesian trajectory with the controllers of
:mod:`~gapplanner.integrations.highway_env_control` at every simulation step::

    from gapplanner.integrations.highway_env import PlannerDriver, make_env

    env = make_env(vehicles_count=50)               # highway-v0, ContinuousAction, 15 Hz
    driver = PlannerDriver()
    env.reset(seed=0)
    driver.reset(env)
    while True:
        _, _, terminated, truncated, info = env.step(driver.act(env))
        if terminated or truncated:
            break

Options as in ``sim/Highway-v0`` (docs/environment.md): the chosen gap is replanned with
``Planner.plan_gap`` every 0.2 s and checked each second with a full ``plan()``; it ends when
reached, unreachable or after ``option_timeout``. A replan that fails between two checks keeps
the last trajectory while ``Planner.conflicts`` finds it clear, else switches to the own gap's
plan (or the fallback). :func:`install_idm_ego` puts HighwayEnv's own IDM/MOBIL vehicle in the
ego's place (the baseline).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from gapplanner.config import PlannerConfig
from gapplanner.errors import PlannerConfigError
from gapplanner.integrations.highway_env_control import (
    FloatArray,
    TrackingConfig,
    lateral_command,
    longitudinal_command,
    normalised_action,
)
from gapplanner.integrations.highway_env_frame import HighwayFrame, motion_of, perceive
from gapplanner.planner import Planner
from gapplanner.records import EgoState, GapId, GapPlan, ObjectState, PlanResult, Trajectory

GapSelector = Callable[[PlanResult], GapId | None]
"""Chooses a gap from one full planning cycle (``None``: none; the driver then brakes)."""

GREEDY_TIE_TOLERANCE = 0.05
"""Mean speeds within this of the best are ties for :func:`greedy_gap` [m/s]."""

HIGHWAY_ACC_MAX = 6.0
"""Acceleration bound of HighwayEnv's IDM vehicles (``IDMVehicle.ACC_MAX``) [m/s^2]: the ego's
action range in :func:`highway_config`, so that both egos can brake as hard as the others."""

HIGHWAY_SPEED_LIMIT = 30.0
"""Speed limit of ``highway-v0``'s lanes (``straight_road_network``) [m/s]; IDM targets are clipped to it."""


def highway_planner_config() -> PlannerConfig:
    """The planner configuration for ``highway-v0``: desired speed = the lanes' speed limit
    (30 m/s, the IDM baseline's target), 150 m sensor range (a vehicle stopped after a crash is
    seen more than a 30 m/s -> 0 braking distance ahead), braking planned to 5.5 m/s^2 of the
    action's 6 m/s^2 (headroom for the tracking feedback); every other value the default."""
    return PlannerConfig(desired_speed=HIGHWAY_SPEED_LIMIT, max_speed=33.0, max_decel=5.5, sensor_range=150.0)


@dataclass(frozen=True, slots=True)
class HighwayDriverConfig:
    """Configuration of :class:`PlannerDriver`."""

    planner: PlannerConfig = field(default_factory=highway_planner_config)
    """Planner configuration (lanes and lane width come from the env)."""
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    """Tracking controller gains and the env's action ranges."""
    replan_period: float = 0.2
    """Time between two planner calls [s]."""
    decision_period: float = 1.0
    """Time between two option checks / gap choices [s]; a whole number of replan periods."""
    option_timeout: float = 20.0
    """An option (chosen gap) ends after this long [s]."""
    reach_tolerance: float = 0.4
    """A gap is reached when the ego centre is this close to its lane's centre line [m] (and its
    body lies between the gap's ends)."""
    jam_min_distance: float = 5.0
    """Standstill distance d0 planned in a jam [m]: HighwayEnv's IDM jam distance
    (``DISTANCE_WANTED - LENGTH``). Its IDM vehicles *reverse* when stopped closer than that to
    their leader (IDM's acceleration is negative at standstill there, and HighwayEnv allows
    negative speeds), so a leader can back into an ego stopped 2 m (the planner's d0) behind."""
    jam_enter_speed: float = 3.0
    """Below this ego speed the jam distance applies [m/s]."""
    jam_exit_speed: float = 6.0
    """Above this ego speed the planner's own ``min_distance`` applies again [m/s]."""
    reverse_guard_speed: float = 1.0
    """Reverse guard: below this ego speed [m/s] the ego backs off a leader in its lane that
    reverses toward it (HighwayEnv's IDM vehicles do, see ``jam_min_distance``; the planner
    plans no negative speeds), matching its speed, while their bumper gap is under
    ``jam_min_distance`` + ``reverse_guard_margin``."""
    reverse_guard_margin: float = 3.0
    """See ``reverse_guard_speed`` [m]."""
    braking_threshold: float = 1.0
    """A vehicle ahead of the ego braking harder than this [m/s^2] is predicted by its mean
    speed over the planning horizon until it stops (``highway_env_frame.chord_speed``) instead
    of its present speed; ``math.inf``: present speeds only. Without it, dense seed 77 ran the
    ego into a leader that braked at 6 m/s^2 from 23 m/s to a stop 47 m ahead of it."""

    def __post_init__(self) -> None:
        for name in (
            "replan_period",
            "decision_period",
            "option_timeout",
            "reach_tolerance",
            "jam_min_distance",
            "jam_enter_speed",
            "jam_exit_speed",
            "reverse_guard_speed",
            "reverse_guard_margin",
        ):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
                raise PlannerConfigError(name, f"must be a finite number > 0, got {value!r}")
        if not (isinstance(self.braking_threshold, int | float) and self.braking_threshold > 0.0):
            raise PlannerConfigError(
                "braking_threshold", f"must be a number > 0 (inf: off), got {self.braking_threshold!r}"
            )
        ratio = self.decision_period / self.replan_period
        if abs(ratio - round(ratio)) > 1e-9:
            raise PlannerConfigError("decision_period", "must be a whole number of replan periods")
        if self.jam_exit_speed < self.jam_enter_speed:
            raise PlannerConfigError("jam_exit_speed", "must be >= jam_enter_speed")


def greedy_gap(result: PlanResult) -> GapId | None:
    """The reachable gap whose best trajectory has the highest mean speed [m/s]; ties (within
    :data:`GREEDY_TIE_TOLERANCE`) go to the previous gap, then the own lane, then the first
    (the rule of ``rlselect.agents.GreedyAgent``). ``None`` when nothing is reachable."""
    scored = [(float(np.mean(p.trajectory.speed)), p) for p in result.reachable if p.trajectory is not None]
    if not scored:
        return None
    best = max(score for score, _ in scored)
    ties = [p for score, p in scored if score >= best - GREEDY_TIE_TOLERANCE]
    ties.sort(key=lambda p: (p.gap.features.association, abs(p.gap.features.rel_lane)))
    return ties[0].gap.id


@dataclass(slots=True)
class DriverStats:
    """Counters of one episode of :class:`PlannerDriver`."""

    plans: int = 0
    """Full ``plan()`` cycles."""
    gap_plans: int = 0
    """``plan_gap`` cycles."""
    fallback_steps: int = 0
    """Replans that ended on the fallback (nothing reachable)."""
    overrides: int = 0
    """Replans where the chosen gap failed and its old trajectory was not clear."""
    planner_cpu_s: float = 0.0
    """Process CPU time inside the planner [s]."""
    emergency_steps: int = 0
    """Steps of full braking on the fallback with a leader inside the safe distance."""
    reverse_steps: int = 0
    """Steps driven by the reverse guard (``HighwayDriverConfig.reverse_guard_speed``)."""
    jam_switches: int = 0
    """Switches into or out of the jam distance (``HighwayDriverConfig.jam_min_distance``)."""


class PlannerDriver:
    """The gap planner as HighwayEnv's ego driver (module docstring). Call :meth:`reset` after
    every ``env.reset``, then :meth:`act` before every ``env.step``."""

    def __init__(
        self, config: HighwayDriverConfig | None = None, selector: GapSelector | None = None
    ) -> None:
        self.config = config or HighwayDriverConfig()
        self.selector: GapSelector = selector or greedy_gap
        self.stats = DriverStats()
        self._planners: dict[tuple[int, bool], Planner] = {}
        self._jam = False
        self._emergency = False
        self._frame = HighwayFrame()
        self._planner: Planner | None = None
        self._dt = 1.0 / 15.0
        self._time = 0.0
        self._next_replan = 0.0
        self._next_decision = 0.0
        self._trajectory: Trajectory | None = None
        self._trajectory_start = 0.0
        self._chosen: GapId | None = None
        self._option_start = 0.0
        self._accel_cmd = 0.0

    @property
    def chosen_gap(self) -> GapId | None:
        """The gap being followed (``None`` while braking on the fallback)."""
        return self._chosen

    @property
    def trajectory(self) -> Trajectory | None:
        """The trajectory being tracked."""
        return self._trajectory

    def reset(self, env: Any) -> None:
        """Start an episode on ``env`` (a ``highway-v0`` with ``ContinuousAction``, after its reset).

        Raises:
            PlannerConfigError: the env does not act at every simulation step
                (``policy_frequency`` != ``simulation_frequency``, see the controllers).
        """
        cfg = env.unwrapped.config
        if cfg["policy_frequency"] != cfg["simulation_frequency"]:
            raise PlannerConfigError(
                "policy_frequency",
                f"must equal simulation_frequency ({cfg['simulation_frequency']} Hz) for the lateral "
                f"controller, got {cfg['policy_frequency']} Hz",
            )
        if cfg["action"].get("type") != "ContinuousAction":
            raise PlannerConfigError("action", f"must be ContinuousAction, got {cfg['action'].get('type')!r}")
        tracking = self.config.tracking
        ranges = (
            tuple(env.unwrapped.action_type.acceleration_range),
            tuple(env.unwrapped.action_type.steering_range),
        )
        wanted = ((-tracking.max_decel, tracking.max_accel), (-tracking.max_steering, tracking.max_steering))
        if not np.allclose(np.array(ranges, dtype=float), np.array(wanted)):
            raise PlannerConfigError(
                "action",
                f"acceleration and steering ranges {ranges} differ from the tracking config's {wanted}",
            )
        n_lanes = int(cfg["lanes_count"])
        self._frame = HighwayFrame(n_lanes=n_lanes)
        for jam in (False, True):
            if (n_lanes, jam) not in self._planners:
                planner_config = self.config.planner
                if jam:
                    d0 = max(planner_config.min_distance, self.config.jam_min_distance)
                    planner_config = replace(planner_config, min_distance=d0)
                self._planners[n_lanes, jam] = Planner(planner_config, self._frame.road)
        self._jam = False
        self._emergency = False
        self._planner = self._planners[n_lanes, False]
        self._dt = 1.0 / float(cfg["policy_frequency"])
        self.stats = DriverStats()
        self._time = self._next_replan = self._next_decision = 0.0
        self._trajectory, self._chosen = None, None
        self._trajectory_start = self._option_start = 0.0
        self._accel_cmd = float(env.unwrapped.vehicle.action.get("acceleration", 0.0))

    def act(self, env: Any) -> FloatArray:
        """The normalised action ``[acceleration, steering]`` for the next step, shape (2,)."""
        u = env.unwrapped
        eps = 1e-9
        if self._trajectory is None or self._time >= self._next_replan - eps:
            self._replan(u)
            self._next_replan = self._time + self.config.replan_period
        assert self._trajectory is not None
        action = self._track(u.vehicle, self._trajectory, self._time - self._trajectory_start)
        if self._emergency:
            self.stats.emergency_steps += 1
            self._accel_cmd = -self.config.tracking.max_decel
            action[0] = -1.0
        backing = self._backing_leader_speed(u)
        if backing is not None:
            self.stats.reverse_steps += 1
            tracking = self.config.tracking
            accel = tracking.speed_gain * (backing - float(u.vehicle.speed))
            self._accel_cmd = min(max(accel, -tracking.max_decel), tracking.max_accel)
            action[0] = normalised_action(self._accel_cmd, 0.0, tracking)[0]
        self._time += self._dt
        return action

    # -- planning ---------------------------------------------------------------------------

    def _replan(self, u: Any) -> None:
        planner_config = self.config.planner
        ego, objects = perceive(
            u.road.vehicles,
            u.vehicle,
            self._frame,
            planner_config.sensor_range,
            braking_threshold=self.config.braking_threshold,
            horizon=planner_config.horizon,
        )
        ego = replace(ego, accel=self._clipped_accel(), lat_accel=self._planned_lat_accel())
        jam = ego.speed < self.config.jam_enter_speed or (
            self._jam and ego.speed <= self.config.jam_exit_speed
        )
        if jam != self._jam:
            self._jam = jam
            self._planner = self._planners[self._frame.n_lanes, jam]
            self.stats.jam_switches += 1
        start = time.process_time()
        if self._chosen is None or self._time >= self._next_decision - 1e-9:
            self._decide(ego, objects)
            self._next_decision = self._time + self.config.decision_period
        else:
            self._follow(ego, objects, self._chosen)
        self.stats.planner_cpu_s += time.process_time() - start
        self._emergency = bool(self._trajectory is not None and self._trajectory.is_fallback) and (
            _leader_gap(ego, objects)
            < self.config.planner.min_distance + self.config.planner.time_headway * ego.speed
        )

    def _decide(self, ego: EgoState, objects: list[ObjectState]) -> None:
        planner = self._require_planner()
        result = planner.plan(ego, objects, previous_gap=self._chosen)
        self.stats.plans += 1
        current = result.plan_for(self._chosen) if self._chosen is not None else None
        if current is not None and current.reachable and not self._option_over(current, ego):
            self._use(current.trajectory)
            return
        choice = self.selector(result)
        plan = result.plan_for(choice) if choice is not None else None
        if plan is None or not plan.reachable or plan.trajectory is None:
            self._brake(result)
            return
        self._chosen, self._option_start = choice, self._time
        self._use(plan.trajectory)

    def _follow(self, ego: EgoState, objects: list[ObjectState], chosen: GapId) -> None:
        planner = self._require_planner()
        plan = planner.plan_gap(ego, objects, chosen)
        self.stats.gap_plans += 1
        if plan is not None and plan.reachable and plan.trajectory is not None:
            self._use(plan.trajectory)
            return
        old = self._trajectory
        elapsed = self._time - self._trajectory_start
        if (
            old is not None
            and elapsed <= float(old.t[-1])
            and not planner.conflicts(ego, objects, old, elapsed)
        ):
            return  # keep following the last valid trajectory: it stays clear
        self.stats.overrides += 1
        result = planner.plan(ego, objects, previous_gap=chosen)
        self.stats.plans += 1
        own = _own_gap(result, ego)
        if own is None or own.trajectory is None:
            self._brake(result)
            return
        self._chosen, self._option_start = own.gap.id, self._time
        self._use(own.trajectory)

    def _option_over(self, plan: GapPlan, ego: EgoState) -> bool:
        """Whether the option toward ``plan``'s gap ends now: reached or timed out."""
        if self._time - self._option_start >= self.config.option_timeout - 1e-9:
            return True
        gap = plan.gap
        centre = self._frame.road.lane_center(gap.lane)
        return (
            abs(ego.d - centre) <= self.config.reach_tolerance
            and gap.rear_s <= ego.s - 0.5 * ego.length
            and ego.s + 0.5 * ego.length <= gap.front_s
        )

    def _brake(self, result: PlanResult) -> None:
        self.stats.fallback_steps += 1
        self._chosen = None
        self._use(result.fallback)

    def _use(self, trajectory: Trajectory | None) -> None:
        assert trajectory is not None
        self._trajectory, self._trajectory_start = trajectory, self._time

    def _require_planner(self) -> Planner:
        if self._planner is None:
            raise PlannerConfigError("driver", "call reset(env) before act(env)")
        return self._planner

    def _clipped_accel(self) -> float:
        p = self.config.planner
        return min(max(self._accel_cmd, -p.max_decel), p.max_accel)

    def _planned_lat_accel(self) -> float:
        if self._trajectory is None:
            return 0.0
        elapsed = self._time - self._trajectory_start
        return float(np.interp(elapsed, self._trajectory.t, self._trajectory.lat_accel))

    # -- tracking ---------------------------------------------------------------------------

    def _backing_leader_speed(self, u: Any) -> float | None:
        """Speed [m/s] (< 0) of the nearest vehicle ahead that overlaps the ego laterally and
        reverses toward the slow ego within the guard's gap (``reverse_guard_speed``), else ``None``."""
        cfg = self.config
        ego_vehicle = u.vehicle
        if float(ego_vehicle.speed) >= cfg.reverse_guard_speed:
            return None
        ego = motion_of(ego_vehicle, self._frame)
        reach = cfg.jam_min_distance + cfg.reverse_guard_margin
        nearest: tuple[float, float] | None = None
        for vehicle in u.road.vehicles:
            if vehicle is ego_vehicle:
                continue
            m = motion_of(vehicle, self._frame)
            gap = m.s - ego.s - 0.5 * (m.extent_s + ego.extent_s)
            beside = abs(m.d - ego.d) < 0.5 * (m.extent_d + ego.extent_d)
            if m.s > ego.s and beside and gap < reach and (nearest is None or gap < nearest[0]):
                nearest = (gap, m.speed_s)
        if nearest is None or nearest[1] >= -0.05:
            return None
        return nearest[1]

    def _track(self, vehicle: Any, trajectory: Trajectory, elapsed: float) -> FloatArray:
        """Controller outputs toward ``trajectory`` at ``elapsed`` [s] since its start."""
        tracking = self.config.tracking
        m = motion_of(vehicle, self._frame)
        half = elapsed + 0.5 * self._dt
        s_ref, d_ref, v_ref, _ = trajectory.state_at(elapsed)
        a_ref = float(np.interp(half, trajectory.t, trajectory.accel))
        lat_speed_ref = float(np.interp(half, trajectory.t, trajectory.lat_speed))
        accel = longitudinal_command(s_ref, v_ref, a_ref, m.s, m.speed_s, tracking)
        steering = lateral_command(d_ref, lat_speed_ref, m.d, m.heading, float(vehicle.speed), tracking)
        self._accel_cmd = accel
        return normalised_action(accel, steering, tracking)


def _leader_gap(ego: EgoState, objects: list[ObjectState]) -> float:
    """Bumper gap to the nearest object ahead that overlaps the ego laterally [m]; inf if none."""
    gaps = [
        o.s - ego.s - 0.5 * (o.length + ego.length)
        for o in objects
        if o.s > ego.s and o.d is not None and abs(o.d - ego.d) < 0.5 * (o.width + ego.width)
    ]
    return min(gaps, default=math.inf)


def _own_gap(result: PlanResult, ego: EgoState) -> GapPlan | None:
    """The reachable gap of the ego lane that contains the ego centre, if any."""
    for plan in result.gaps:
        if (
            plan.reachable
            and plan.gap.lane == result.ego_lane
            and plan.gap.rear_s <= ego.s <= plan.gap.front_s
        ):
            return plan
    return None


def highway_config(
    vehicles_count: int = 50,
    vehicles_density: float = 1.0,
    duration: float = 40.0,
    lanes_count: int = 4,
    frequency: int = 15,
) -> dict[str, Any]:
    """A ``highway-v0`` config for the driver: ``ContinuousAction`` (acceleration range +-6
    m/s^2, :data:`HIGHWAY_ACC_MAX`; steering +-pi/4), policy and simulation at
    ``frequency`` [Hz], a trivial observation (``AttributesObservation`` of the env time: the
    driver reads the road itself and HighwayEnv's ``Kinematics`` observation costs ~25 % of a
    step). Traffic: ``vehicles_count`` others spawned at ``vehicles_density``; duration [s]."""
    return {
        "action": {"type": "ContinuousAction", "acceleration_range": [-HIGHWAY_ACC_MAX, HIGHWAY_ACC_MAX]},
        "observation": {"type": "AttributesObservation", "attributes": ["time"]},
        "simulation_frequency": frequency,
        "policy_frequency": frequency,
        "vehicles_count": vehicles_count,
        "vehicles_density": vehicles_density,
        "duration": duration,
        "lanes_count": lanes_count,
    }


def make_env(**config: Any) -> Any:
    """``gymnasium.make("highway-v0", config=highway_config(**config))``."""
    import gymnasium
    import highway_env  # noqa: F401  (registers highway-v0)

    return gymnasium.make("highway-v0", config=highway_config(**config), disable_env_checker=True)


def install_idm_ego(env: Any, target_speed: float = HIGHWAY_SPEED_LIMIT) -> Any:
    """Replace the ego of ``env`` (after its reset) by HighwayEnv's own ``IDMVehicle`` (IDM car
    following, MOBIL lane changes) at the same position, heading and speed, aiming at
    ``target_speed`` [m/s] (clipped by HighwayEnv to the lane's speed limit). The env's action
    is then ignored: ``IDMVehicle.act`` decides on its own at every simulation step. Returns the
    new ego."""
    from highway_env.vehicle.behavior import IDMVehicle

    u = env.unwrapped
    old = u.vehicle
    ego = IDMVehicle(u.road, np.array(old.position, dtype=float), heading=old.heading, speed=old.speed,
                     target_speed=target_speed)  # fmt: skip
    u.road.vehicles[u.road.vehicles.index(old)] = ego
    u.controlled_vehicles = [ego]
    return ego
