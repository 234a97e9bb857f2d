"""One seeded ``highway-v0`` episode with either ego driver, and what it measured.

Drivers: ``"planner"`` (:class:`~gapplanner.integrations.highway_env.PlannerDriver`) and
``"idm"`` (HighwayEnv's own ``IDMVehicle`` in the ego's place, IDM + MOBIL, target speed the
planner's desired speed: :func:`~gapplanner.integrations.highway_env.install_idm_ego`). Both run
in the same config and seed, so they start from the same traffic.

Metrics (:class:`EpisodeMetrics`): the crash (HighwayEnv's ``info["crashed"]``) and its partner:
the vehicle whose ``crashed`` flag turned on in the same step (HighwayEnv sets it on both),
nearest to the ego (else the nearest crashed one); the crash is ``"struck_from_behind"`` when
the partner's centre is behind the ego's and in the ego's lane (lane of the centre),
``"rear_end"`` when ahead in that lane, ``"side"`` otherwise. Mean speed: the ego's forward
speed ``speed cos(heading)`` (HighwayEnv's ``velocity[0]``, its reward's speed) averaged over
the steps driven. Lane changes: changes of the *settled* lane, the lane whose centre line the ego
centre is within 1 m of (a boundary crossing counts once, an aborted change not at all).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from gapplanner.errors import PlannerConfigError
from gapplanner.integrations.highway_env import (
    HighwayDriverConfig,
    PlannerDriver,
    install_idm_ego,
    make_env,
)
from gapplanner.integrations.highway_env_frame import HighwayFrame, motion_of

DRIVERS = ("planner", "idm")
"""The ego drivers :func:`run_episode` knows."""

SETTLED_LANE_TOLERANCE = 1.0
"""The ego is settled in a lane when its centre is this close to the lane's centre line [m]."""


@dataclass(frozen=True, slots=True)
class TrafficSetting:
    """One traffic setting of ``highway-v0``."""

    name: str
    vehicles_count: int = 50
    """Other vehicles spawned (HighwayEnv's ``vehicles_count``; default 50)."""
    vehicles_density: float = 1.0
    """HighwayEnv's ``vehicles_density`` (1 = default): spawn spacing divided by it."""
    duration: float = 40.0
    """Episode length [s] (HighwayEnv's default 40 s)."""
    lanes_count: int = 4
    """Lanes (HighwayEnv's default 4)."""


@dataclass(frozen=True, slots=True)
class EpisodeMetrics:
    """What one episode measured."""

    driver: str
    setting: str
    seed: int
    crashed: bool
    crash_kind: str
    """``"none"``, ``"struck_from_behind"``, ``"rear_end"`` or ``"side"`` (module docstring)."""
    crash_time: float
    """Simulated time of the crash [s]; NaN without one."""
    partner_rel_s: float
    """Partner centre minus ego centre along the road at the crash [m]; NaN without one."""
    ego_lat_speed: float
    """Ego lateral speed at the crash [m/s] (positive to the left); NaN without one."""
    partner_lat_speed: float
    """Partner lateral speed at the crash [m/s]; NaN without one."""
    mean_speed: float
    """Mean forward speed [m/s]."""
    lane_changes: int
    time: float
    """Simulated time driven [s]."""
    cpu_s: float
    """Process CPU time of the episode [s]."""
    planner_plans: int = 0
    planner_gap_plans: int = 0
    planner_fallback_steps: int = 0
    planner_overrides: int = 0
    planner_cpu_s: float = 0.0
    planner_jam_switches: int = 0
    planner_reverse_steps: int = 0
    planner_emergency_steps: int = 0
    ego_speed_at_crash: float = math.nan
    """Ego speed along the road at the crash [m/s]; NaN without one."""
    partner_speed_at_crash: float = math.nan
    """Partner speed along the road at the crash [m/s] (negative: reversing); NaN without one."""


@dataclass(frozen=True, slots=True)
class Crash:
    """The ego's crash and its partner, in the planner's road frame."""

    kind: str
    """``"struck_from_behind"``, ``"rear_end"`` or ``"side"`` (module docstring)."""
    partner_rel_s: float
    """Partner centre minus ego centre along the road [m]."""
    ego_lat_speed: float
    """[m/s], positive to the left."""
    partner_lat_speed: float
    """[m/s], positive to the left."""
    ego_speed: float
    """Along the road [m/s]."""
    partner_speed: float
    """Along the road [m/s]; negative when it reverses."""


NO_CRASH = Crash("none", math.nan, math.nan, math.nan, math.nan, math.nan)
"""The :class:`Crash` record of an episode without one."""


def settled_lane(d: float, frame: HighwayFrame, previous: int) -> int:
    """The planner lane whose centre line is within :data:`SETTLED_LANE_TOLERANCE` of ``d`` [m],
    else ``previous`` (between lanes the ego stays settled where it was)."""
    lane = min(max(int(d // frame.lane_width), 0), frame.n_lanes - 1)
    centre = (lane + 0.5) * frame.lane_width
    return lane if abs(d - centre) <= SETTLED_LANE_TOLERANCE else previous


def classify_crash(ego: Any, partner: Any, frame: HighwayFrame) -> Crash:
    """The :class:`Crash` between HighwayEnv vehicles ``ego`` and ``partner`` (module docstring)."""
    e, p = motion_of(ego, frame), motion_of(partner, frame)
    same_lane = int(e.d // frame.lane_width) == int(p.d // frame.lane_width)
    rel_s = p.s - e.s
    kind = ("struck_from_behind" if rel_s < 0.0 else "rear_end") if same_lane else "side"
    return Crash(kind, rel_s, e.speed_d, p.speed_d, e.speed_s, p.speed_s)


def crash_partner(ego: Any, vehicles: list[Any], crashed_before: set[int]) -> Any | None:
    """The ego's crash partner: nearest vehicle whose ``crashed`` flag is new this step, else
    the nearest crashed one; ``None`` when no other vehicle is crashed."""
    crashed = [v for v in vehicles if v is not ego and v.crashed]
    fresh = [v for v in crashed if id(v) not in crashed_before] or crashed
    if not fresh:
        return None
    return min(fresh, key=lambda v: float(np.linalg.norm(np.asarray(v.position) - np.asarray(ego.position))))


def run_episode(
    driver: str, setting: TrafficSetting, seed: int, config: HighwayDriverConfig | None = None
) -> EpisodeMetrics:
    """Run one seeded episode of ``setting`` with ``driver`` (``"planner"`` or ``"idm"``).

    Raises:
        PlannerConfigError: ``driver`` is not one of :data:`DRIVERS`.
    """
    if driver not in DRIVERS:
        raise PlannerConfigError("driver", f"must be one of {DRIVERS}, got {driver!r}")
    start = time.process_time()
    env = make_env(
        vehicles_count=setting.vehicles_count,
        vehicles_density=setting.vehicles_density,
        duration=setting.duration,
        lanes_count=setting.lanes_count,
    )
    env.reset(seed=seed)
    u = env.unwrapped
    frame = HighwayFrame(n_lanes=setting.lanes_count)
    planner_driver = PlannerDriver(config) if driver == "planner" else None
    if planner_driver is not None:
        planner_driver.reset(env)
    else:
        install_idm_ego(env, (config or HighwayDriverConfig()).planner.desired_speed)
    ego = u.vehicle
    lane = settled_lane(motion_of(ego, frame).d, frame, -1)
    speeds: list[float] = []
    lane_changes = 0
    idle = np.zeros(2)
    crash = NO_CRASH
    crashed = False
    while True:
        crashed_before = {id(v) for v in u.road.vehicles if v.crashed}
        action = planner_driver.act(env) if planner_driver is not None else idle
        _, _, terminated, truncated, info = env.step(action)
        speeds.append(float(ego.velocity[0]))
        new_lane = settled_lane(motion_of(ego, frame).d, frame, lane)
        lane_changes += int(new_lane != lane)
        lane = new_lane
        if info["crashed"]:
            crashed = True
            partner = crash_partner(ego, u.road.vehicles, crashed_before)
            if partner is not None:
                crash = classify_crash(ego, partner, frame)
            else:
                m = motion_of(ego, frame)
                crash = Crash("side", math.nan, m.speed_d, math.nan, m.speed_s, math.nan)
        if terminated or truncated:
            break
    env.close()
    stats = planner_driver.stats if planner_driver is not None else None
    return EpisodeMetrics(
        driver=driver,
        setting=setting.name,
        seed=seed,
        crashed=crashed,
        crash_kind=crash.kind,
        crash_time=float(u.time) if crashed else math.nan,
        partner_rel_s=crash.partner_rel_s,
        ego_lat_speed=crash.ego_lat_speed,
        partner_lat_speed=crash.partner_lat_speed,
        mean_speed=float(np.mean(speeds)),
        lane_changes=lane_changes,
        time=float(u.time),
        cpu_s=time.process_time() - start,
        planner_plans=stats.plans if stats else 0,
        planner_gap_plans=stats.gap_plans if stats else 0,
        planner_fallback_steps=stats.fallback_steps if stats else 0,
        planner_overrides=stats.overrides if stats else 0,
        planner_cpu_s=stats.planner_cpu_s if stats else 0.0,
        planner_jam_switches=stats.jam_switches if stats else 0,
        planner_reverse_steps=stats.reverse_steps if stats else 0,
        planner_emergency_steps=stats.emergency_steps if stats else 0,
        ego_speed_at_crash=crash.ego_speed,
        partner_speed_at_crash=crash.partner_speed,
    )
