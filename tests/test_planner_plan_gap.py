"""``Planner.plan_gap`` (one gap's work only) gives exactly what the full cycle gives."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from gapplanner import EgoState, GapId, GapPlan, ObjectState, Planner, PlannerConfig, StraightRoad

ROAD = StraightRoad(n_lanes=3, lane_width=3.2)
PLANNERS = {
    delays: Planner(PlannerConfig(lane_change_delays=delays), ROAD)
    for delays in ((0.0,), PlannerConfig().lane_change_delays, (0.0, 1.0, 3.0), (1.0,), (2.0,))
}
TRAJECTORY_FIELDS = ("t", "s", "d", "speed", "accel", "jerk", "lat_speed", "lat_accel", "lat_jerk")


def random_traffic(seed: int, n_vehicles: int, same_speed: bool) -> tuple[EgoState, list[ObjectState]]:
    """Random 3-lane traffic within +-100 m; some vehicles straddle two lanes."""
    rng = np.random.default_rng(seed)
    lane = int(rng.integers(3))
    ego = EgoState(
        s=0.0,
        # Half of the egos at rest on the lane centre (lateral state zero), half off it.
        d=ROAD.lane_center(lane) + float(rng.choice([0.0, rng.uniform(-0.4, 0.4)])),
        speed=float(rng.uniform(0.0, 34.0)),
        accel=float(rng.uniform(-2.0, 1.5)),
        lat_speed=float(rng.choice([0.0, rng.uniform(-0.4, 0.4)])),
        lat_accel=float(rng.choice([0.0, 0.0, rng.uniform(-0.5, 0.5)])),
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


def choose_gap(plans: tuple[GapPlan, ...], ego: EgoState, ego_lane: int, kind: str, pick: int) -> GapId:
    """A gap of the kind drawn: the own gap ("own", keep lane), a neighbour-lane gap
    ("lane_change"; a reachable one when there is, preferring delayed manoeuvres), or any."""
    own = [p for p in plans if p.gap.lane == ego_lane and p.gap.rear_s <= ego.s <= p.gap.front_s]
    if kind == "own" and own:
        return own[0].gap.id
    side = [p for p in plans if p.gap.lane != ego_lane]
    if kind == "lane_change" and side:
        delayed = [p for p in side if p.reachable and p.lane_change_delay]
        pool = delayed or [p for p in side if p.reachable] or side
        return pool[pick % len(pool)].gap.id
    return plans[pick % len(plans)].gap.id


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    n_vehicles=st.integers(0, 30),
    same_speed=st.booleans(),
    delays=st.sampled_from(sorted(PLANNERS)),
    kind=st.sampled_from(("own", "lane_change", "any")),
    pick=st.integers(0, 10**6),
)
def test_plan_gap_is_identical_to_the_full_cycle(
    seed: int, n_vehicles: int, same_speed: bool, delays: tuple[float, ...], kind: str, pick: int
) -> None:
    planner = PLANNERS[delays]
    ego, objects = random_traffic(seed, n_vehicles, same_speed)
    result = planner.plan(ego, objects)
    assert result.gaps  # the ego's own lane always has a gap
    gap_id = choose_gap(result.gaps, ego, result.ego_lane, kind, pick)
    ref = planner.plan(ego, objects, gap_id).plan_for(gap_id)  # same association flag
    one = planner.plan_gap(ego, objects, gap_id)
    assert ref is not None and one is not None
    event("keep lane" if gap_id.lane == result.ego_lane else "lane change")
    event(f"reachable: {ref.reachable}, delayed: {bool(ref.lane_change_delay)}")
    event(f"ego at rest on the centre: {ego.d == ROAD.lane_center(result.ego_lane) and ego.lat_speed == 0.0}")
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


@pytest.mark.parametrize("lane", [0, 1, 2])
@pytest.mark.parametrize("width", [1.8, 2.1])
def test_keep_lane_at_rest_on_the_centre_matches_the_full_cycle(lane: int, width: float) -> None:
    """The ego at rest on its lane centre (the keep-lane profile then needs no lateral work)."""
    planner = PLANNERS[PlannerConfig().lane_change_delays]
    for speed in (0.0, 12.0, 30.0):
        ego = EgoState(s=0.0, d=ROAD.lane_center(lane), speed=speed, width=width)
        objects = [
            ObjectState("lead", s=25.0, speed=speed * 0.8, lane=lane),
            ObjectState("side", s=-12.0, speed=speed, lane=1 if lane != 1 else 2),
        ]
        result = planner.plan(ego, objects)
        for gap_id in [p.gap.id for p in result.gaps]:
            one = planner.plan_gap(ego, objects, gap_id)
            ref = planner.plan(ego, objects, gap_id).plan_for(gap_id)
            assert one is not None and ref is not None
            assert_identical(one, ref)
