"""``Planner.plan_gap`` (one gap's work only) gives exactly what the full cycle gives."""

from __future__ import annotations

import dataclasses

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gapplanner import EgoState, GapId, GapPlan, ObjectState, Planner, PlannerConfig, StraightRoad

ROAD = StraightRoad(n_lanes=3, lane_width=3.2)
PLANNERS = {
    delays: Planner(PlannerConfig(lane_change_delays=delays), ROAD)
    for delays in ((0.0,), PlannerConfig().lane_change_delays, (0.0, 1.0, 3.0))
}
TRAJECTORY_FIELDS = ("t", "s", "d", "speed", "accel", "jerk", "lat_speed", "lat_accel", "lat_jerk")


def random_traffic(seed: int, n_vehicles: int, same_speed: bool) -> tuple[EgoState, list[ObjectState]]:
    """Random 3-lane traffic within +-100 m; some vehicles straddle two lanes."""
    rng = np.random.default_rng(seed)
    lane = int(rng.integers(3))
    ego = EgoState(
        s=0.0,
        d=ROAD.lane_center(lane) + float(rng.uniform(-0.4, 0.4)),
        speed=float(rng.uniform(0.0, 34.0)),
        accel=float(rng.uniform(-2.0, 1.5)),
        lat_speed=float(rng.choice([0.0, rng.uniform(-0.4, 0.4)])),
    )
    bodies = [(0.0, ego.d)]
    objects: list[ObjectState] = []
    for _ in range(40 * max(n_vehicles, 1)):
        if len(objects) >= n_vehicles:
            break
        s = float(rng.uniform(-100.0, 100.0))
        d = ROAD.lane_center(int(rng.integers(3))) + float(rng.choice([0.0, rng.uniform(-1.2, 1.2)]))
        if all(abs(s - s2) > 5.5 or abs(d - d2) > 1.9 for s2, d2 in bodies):
            bodies.append((s, d))
            speed = ego.speed if same_speed else float(rng.uniform(0.0, 34.0))
            objects.append(ObjectState(id=f"o{len(objects)}", s=s, d=d, speed=speed))
    return ego, objects


def assert_identical(one: GapPlan, ref: GapPlan) -> None:
    """Every field equal, trajectories array by array, bit for bit."""
    for f in dataclasses.fields(GapPlan):
        if f.name != "trajectory":
            assert getattr(one, f.name) == getattr(ref, f.name), f.name
    assert (one.trajectory is None) == (ref.trajectory is None)
    if one.trajectory is not None and ref.trajectory is not None:
        assert one.trajectory.is_fallback == ref.trajectory.is_fallback
        for name in TRAJECTORY_FIELDS:
            assert np.array_equal(getattr(one.trajectory, name), getattr(ref.trajectory, name)), name


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    n_vehicles=st.integers(0, 30),
    same_speed=st.booleans(),
    delays=st.sampled_from(sorted(PLANNERS)),
    pick=st.integers(0, 10**6),
)
def test_plan_gap_is_identical_to_the_full_cycle(
    seed: int, n_vehicles: int, same_speed: bool, delays: tuple[float, ...], pick: int
) -> None:
    planner = PLANNERS[delays]
    ego, objects = random_traffic(seed, n_vehicles, same_speed)
    gaps = planner.plan(ego, objects).gaps
    assert gaps  # the ego's own lane always has a gap
    gap_id = gaps[pick % len(gaps)].gap.id
    ref = planner.plan(ego, objects, gap_id).plan_for(gap_id)  # same association flag
    one = planner.plan_gap(ego, objects, gap_id)
    assert ref is not None and one is not None
    assert_identical(one, ref)


def test_plan_gap_of_a_vanished_or_out_of_reach_gap_is_none() -> None:
    planner = PLANNERS[(0.0,)]
    ego = EgoState(s=0.0, d=ROAD.lane_center(0), speed=20.0)
    objects = [ObjectState("a", s=30.0, speed=20.0, lane=1)]
    assert planner.plan_gap(ego, objects, GapId(1, "gone", None)) is None
    assert planner.plan_gap(ego, objects, GapId(2, None, None)) is None  # two lanes away
    assert planner.plan_gap(ego, objects, GapId(1, "a", None)) is not None


def test_plan_gap_of_a_blocked_gap_matches_the_full_cycle() -> None:
    planner = PLANNERS[(0.0,)]
    ego = EgoState(s=0.0, d=ROAD.lane_center(1), speed=20.0)
    objects = [ObjectState("a", s=30.0, speed=20.0, lane=1)]
    gap_id = GapId(1, None, "a")
    one = planner.plan_gap(ego, objects, gap_id)
    ref = planner.plan(ego, objects, gap_id).plan_for(gap_id)
    assert one is not None and ref is not None and one.reason == "blocked"
    assert_identical(one, ref)
