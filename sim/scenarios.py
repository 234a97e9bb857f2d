"""Scenarios: seeded random traffic, the paper's evaluation suite and its two critical scenes.

A :class:`Scenario` is a name, a seed and either a number of random vehicles (placed from the
seed when the episode starts) or an explicit initial state. ``docs/environment.md`` lists the
exact initial states of the critical scenarios.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.config import STEADY_TYPE, HighwayConfig
from sim.errors import ScenarioError
from sim.traffic import EgoPlacement, VehiclePlacement, random_ego, random_traffic

EVAL_COUNTS: tuple[int, ...] = (10, 20, 30, 40, 50, 60, 70, 80)
"""Numbers of surrounding vehicles of the evaluation suite (paper, "Evaluation setup")."""
EVAL_PER_COUNT = 10
"""Scenarios per vehicle count."""
CRITICAL_EGO_S = 300.0
"""Centre position of the ego at the start of the critical scenarios [m]."""


@dataclass(frozen=True, slots=True)
class Scenario:
    """What one episode starts from."""

    name: str
    """Human-readable name (appears in errors and metrics)."""
    seed: int
    """Seeds the random placement, the ego's start, the sensor noise and SUMO (--seed)."""
    n_vehicles: int = 0
    """Number of random surrounding vehicles (ignored when ``vehicles`` is given)."""
    ego: EgoPlacement | None = None
    """Explicit ego start; ``None`` draws lane and speed from the seed."""
    vehicles: tuple[VehiclePlacement, ...] | None = None
    """Explicit surrounding vehicles; ``None`` places ``n_vehicles`` at random."""
    goal_distance: float | None = None
    """The episode is truncated once the ego has driven this far [m] (``None``: no goal)."""
    episode_duration: float | None = None
    """Overrides the config's time limit [s]."""

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ScenarioError(str(self.name), -1, f"seed must be an int >= 0, got {self.seed!r}")
        if not isinstance(self.n_vehicles, int) or self.n_vehicles < 0:
            raise ScenarioError(
                self.name, self.seed, f"n_vehicles must be an int >= 0, got {self.n_vehicles!r}"
            )
        for name in ("goal_distance", "episode_duration"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ScenarioError(self.name, self.seed, f"{name} must be > 0, got {value!r}")

    @property
    def vehicle_count(self) -> int:
        """Number of surrounding vehicles at the start."""
        return len(self.vehicles) if self.vehicles is not None else self.n_vehicles


def random(n_vehicles: int, seed: int) -> Scenario:
    """``n_vehicles`` vehicles placed at random around the ego, everything drawn from ``seed``."""
    return Scenario(name=f"random_n{n_vehicles}_s{seed}", seed=seed, n_vehicles=n_vehicles)


def evaluation_suite(
    counts: tuple[int, ...] = EVAL_COUNTS, per_count: int = EVAL_PER_COUNT
) -> tuple[Scenario, ...]:
    """The paper's evaluation suite: ``per_count`` seeded scenarios for each vehicle count.

    Seeds are ``100000 + 100 * n + i`` (disjoint from small training seeds).
    """
    return tuple(
        Scenario(name=f"eval_n{n}_{i}", seed=100_000 + 100 * n + i, n_vehicles=n)
        for n in counts
        for i in range(per_count)
    )


def _steady(vid: str, lane: int, ds: float, speed: float) -> VehiclePlacement:
    return VehiclePlacement(
        id=vid,
        lane=lane,
        s=CRITICAL_EGO_S + ds,
        speed=speed,
        desired_speed=speed,
        type_id=STEADY_TYPE.id,
        length=STEADY_TYPE.length,
    )


def critical_boxed_in() -> Scenario:
    """Paper figure "7 cars": the ego (left lane) boxed in by slow vehicles.

    Everybody drives 20 m/s, the surrounding vehicles at their desired speed and without
    lane changes ("steady" type). Staying (g0, behind A) or changing into the middle-lane gap
    g1 (between C and D; tuned so that a planner needing bumper gaps needs a 4-5 s change,
    see docs/environment.md) are the proposals; once in the middle lane,
    the empty stretch of the right lane ahead of F (g2) opens up, where the ego can reach its
    desired 30 m/s.
    """
    v = 20.0
    vehicles = (
        _steady("A", 2, +22.0, v),  # left lane, leader of the ego
        _steady("B", 2, -25.0, v),  # left lane, follower
        _steady("C", 1, +11.5, v),  # middle lane, leader of g1
        _steady("D", 1, -35.0, v),  # middle lane, follower of g1
        _steady("E", 1, +60.0, v),  # middle lane, further ahead
        _steady("F", 0, -40.0, v),  # right lane, behind: g2 is the open stretch ahead of F
        _steady("G", 0, -90.0, v),  # right lane, further behind
    )
    return Scenario(
        name="critical_boxed_in",
        seed=7,
        ego=EgoPlacement(lane=2, s=CRITICAL_EGO_S, speed=v),
        vehicles=vehicles,
        goal_distance=1000.0,
        episode_duration=90.0,
    )


def critical_brake_to_merge() -> Scenario:
    """Paper figure "3 cars": entering a dense highway below the desired speed.

    The ego (right lane) and three vehicles drive 22 m/s, the vehicles at their desired
    speed. P blocks the ego's lane; Q (middle lane, just ahead of the ego) and S (middle lane,
    further ahead) leave no room to accelerate into the middle lane. Only braking to drop back
    behind Q reaches the middle-lane gap g1 (the open gap behind Q), from where the empty left
    lane allows 30 m/s.
    """
    v = 22.0
    vehicles = (
        _steady("P", 0, +25.0, v),  # right lane, leader of the ego
        _steady("Q", 1, +10.0, v),  # middle lane, just ahead of the ego: leader of g1
        _steady("S", 1, +40.0, v),  # middle lane, ahead
    )
    return Scenario(
        name="critical_brake_to_merge",
        seed=3,
        ego=EgoPlacement(lane=0, s=CRITICAL_EGO_S, speed=v),
        vehicles=vehicles,
        goal_distance=1000.0,
        episode_duration=90.0,
    )


STEADY_SPEED_RANGE: tuple[float, float] = (15.0, 25.0)
"""Common speed of a steady-traffic scene, uniform in this range [m/s]."""
STEADY_LEADER_RANGE: tuple[float, float] = (15.0, 40.0)
"""Centre distance of the ego's leader in a steady-traffic scene, uniform [m]."""
STEADY_SPAN: tuple[float, float] = (-120.0, 90.0)
"""Centre offsets of the other steady vehicles relative to the ego, uniform [m]."""
STEADY_OTHERS: tuple[int, int] = (1, 7)
"""Number of steady vehicles besides the ego's leader, uniform in this closed range."""
STEADY_SPACING = 13.0
"""Least centre distance between two vehicles of one lane (5 m cars, 8 m clearance) [m]."""
BOX_BLOCKER_RANGE: tuple[float, float] = (-10.0, 35.0)
"""Boxed layout: centre offset of the blocker in the lane next to the ego, uniform [m]."""


def steady_traffic(
    seed: int, n_lanes: int = 3, boxed: bool = False, episode_duration: float | None = None
) -> Scenario:
    """A random scene of the critical scenarios' kind: few slow vehicles that never change lanes.

    A training family (an extension, ``docs/learner.md``): the ego and 2-8 (boxed: 3-9) "steady" vehicles
    drive one common speed from :data:`STEADY_SPEED_RANGE` (below the ego's desired 30 m/s),
    the vehicles at their desired speed; the ego's lane is always blocked by a leader
    :data:`STEADY_LEADER_RANGE` ahead, the others sit anywhere in :data:`STEADY_SPAN` in any
    lane. Whether a drop-back, a change or staying pays differs from scene to scene. Everything
    is drawn from ``seed``; the two critical scenarios are single points of this family and are
    not produced by it on purpose (their layouts are hand-tuned, ``docs/environment.md``).

    ``boxed`` (the "boxed" layout, its own random stream): the ego starts in an outer lane and
    the lane next to it first gets a blocker :data:`BOX_BLOCKER_RANGE` from the ego, as in both
    critical scenarios: the one way to a lane further away, which may be free, starts by dropping
    back or by changing into a slow gap. ``episode_duration`` is the scene's own time limit [s]
    (``None``: the config's).
    """
    name = f"{'boxed' if boxed else 'steady'}_s{seed}"
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ScenarioError(name, -1, f"seed must be an int >= 0, got {seed!r}")
    if n_lanes < 2:
        raise ScenarioError(name, seed, f"n_lanes must be >= 2, got {n_lanes!r}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xB0C5 if boxed else 0x5EAD]))
    v = float(rng.uniform(*STEADY_SPEED_RANGE))
    ego_lane = int(rng.choice([0, n_lanes - 1])) if boxed else int(rng.integers(n_lanes))
    leader_ds = float(rng.uniform(*STEADY_LEADER_RANGE))
    occupied: list[tuple[int, float]] = [(ego_lane, 0.0), (ego_lane, leader_ds)]
    if boxed:
        occupied.append((1 if ego_lane == 0 else n_lanes - 2, float(rng.uniform(*BOX_BLOCKER_RANGE))))
    for _ in range(int(rng.integers(STEADY_OTHERS[0], STEADY_OTHERS[1] + 1))):
        for _attempt in range(50):
            lane, ds = int(rng.integers(n_lanes)), float(rng.uniform(*STEADY_SPAN))
            if all(lane != o_lane or abs(ds - o_ds) >= STEADY_SPACING for o_lane, o_ds in occupied):
                occupied.append((lane, ds))
                break
    vehicles = tuple(_steady(f"V{i}", lane, ds, v) for i, (lane, ds) in enumerate(occupied[1:]))
    return Scenario(
        name=name,
        seed=seed,
        ego=EgoPlacement(lane=ego_lane, s=CRITICAL_EGO_S, speed=v),
        vehicles=vehicles,
        episode_duration=episode_duration,
    )


def critical_scenarios() -> tuple[Scenario, ...]:
    """Both critical scenarios of the paper."""
    return (critical_boxed_in(), critical_brake_to_merge())


def materialize(
    scenario: Scenario, config: HighwayConfig
) -> tuple[EgoPlacement, tuple[VehiclePlacement, ...]]:
    """The concrete initial state of ``scenario`` under ``config`` (deterministic in the seed)."""
    ss = np.random.SeedSequence(scenario.seed)
    ego_rng, traffic_rng = (np.random.default_rng(s) for s in ss.spawn(2))
    ego = scenario.ego if scenario.ego is not None else random_ego(ego_rng, config)
    if not 0 <= ego.lane < config.n_lanes:
        raise ScenarioError(scenario.name, scenario.seed, f"ego lane {ego.lane} not on the road")
    if scenario.vehicles is not None:
        vehicles = scenario.vehicles
    else:
        ego, vehicles = random_traffic(
            traffic_rng, scenario.n_vehicles, ego, config, scenario=scenario.name, seed=scenario.seed
        )
    ids = [p.id for p in vehicles]
    if len(set(ids)) != len(ids) or "ego" in ids:
        raise ScenarioError(scenario.name, scenario.seed, "vehicle ids must be unique and not 'ego'")
    for p in vehicles:
        if not 0 <= p.lane < config.n_lanes or not 0.0 < p.s < config.road_length:
            raise ScenarioError(scenario.name, scenario.seed, f"vehicle {p.id} is off the road")
    return ego, vehicles
