"""Reachability verdicts on hand-built scenes (paper, "Trajectory Planning")."""

from __future__ import annotations

import numpy as np
import pytest

from gapplanner import EgoState, GapId, ObjectState, Planner, PlannerConfig, StraightRoad

ROAD = StraightRoad(n_lanes=3, lane_width=3.2)
PLANNER = Planner(PlannerConfig(), ROAD)


def ego_in(lane: int, speed: float = 25.0, s: float = 0.0) -> EgoState:
    return EgoState(s=s, d=ROAD.lane_center(lane), speed=speed)


def test_wide_open_gap_on_empty_neighbour_lane_is_reachable() -> None:
    result = PLANNER.plan(ego_in(1), [])
    for lane in (0, 1, 2):
        plan = result.plan_for(GapId(lane=lane, leader=None, follower=None))
        assert plan is not None and plan.reachable, lane
        assert plan.cost is not None and plan.reason == ""
    keep = result.plan_for(GapId(1, None, None))
    assert keep is not None and keep.lane_change_duration is None
    change = result.plan_for(GapId(2, None, None))
    assert change is not None and change.lane_change_duration in PLANNER.config.lane_change_durations
    assert change.trajectory is not None
    assert change.trajectory.d[-1] == pytest.approx(ROAD.lane_center(2), abs=1e-6)


def test_wide_gap_between_two_vehicles_beside_the_ego_is_reachable() -> None:
    objects = [
        ObjectState("lead", s=45.0, speed=25.0, lane=2),
        ObjectState("fol", s=-45.0, speed=25.0, lane=2),
    ]
    plan = PLANNER.plan(ego_in(1), objects).plan_for(GapId(2, "lead", "fol"))
    assert plan is not None and plan.reachable
    assert plan.min_ttc >= PLANNER.config.min_ttc and plan.min_thw >= PLANNER.config.min_thw


def test_gap_shorter_than_ego_plus_margins_is_unreachable() -> None:
    cfg = PLANNER.config
    # Free length 8 m < ego length 5 m + 2 * min_distance 2 m (+ headways): never fits.
    objects = [
        ObjectState("lead", s=6.5, speed=25.0, lane=2),
        ObjectState("fol", s=-6.5, speed=25.0, lane=2),
    ]
    result = PLANNER.plan(ego_in(1), objects)
    plan = result.plan_for(GapId(2, "lead", "fol"))
    assert plan is not None
    assert plan.gap.length < 5.0 + 2 * cfg.min_distance
    assert not plan.reachable and plan.trajectory is None and plan.reason == "infeasible"


def test_gap_behind_a_much_slower_close_leader_is_unreachable() -> None:
    # Ego at 30 m/s, the target lane's leader 15 m ahead at 8 m/s: braking cannot keep
    # a safe distance and ttc, so the gap behind it cannot be entered.
    objects = [ObjectState("slow", s=15.0, speed=8.0, lane=2)]
    result = PLANNER.plan(ego_in(1, speed=30.0), objects)
    plan = result.plan_for(GapId(2, "slow", None))
    assert plan is not None and not plan.reachable
    # ... while the same leader far ahead leaves the gap reachable.
    far = [ObjectState("slow", s=75.0, speed=24.0, lane=2)]
    plan_far = PLANNER.plan(ego_in(1, speed=25.0), far).plan_for(GapId(2, "slow", None))
    assert plan_far is not None and plan_far.reachable


def test_keep_lane_behind_a_much_slower_close_leader_is_unreachable() -> None:
    objects = [ObjectState("slow", s=14.0, speed=5.0, lane=1)]
    result = PLANNER.plan(ego_in(1, speed=30.0), objects)
    plan = result.plan_for(GapId(1, "slow", None))
    assert plan is not None and not plan.reachable


def _brake_back_scene() -> tuple[EgoState, list[ObjectState]]:
    # Target-lane gap whose centre is 5 m behind the ego; its leader drives 7 m/s slower.
    return ego_in(1, speed=25.0), [
        ObjectState("A", s=20.0, speed=18.0, lane=0),
        ObjectState("B", s=-30.0, speed=18.0, lane=0),
    ]


def test_braking_back_into_a_gap_behind_is_reachable_when_max_decel_allows() -> None:
    ego, objects = _brake_back_scene()
    planner = Planner(PlannerConfig(max_decel=6.0), ROAD)
    plan = planner.plan(ego, objects).plan_for(GapId(0, "A", "B"))
    assert plan is not None and plan.gap.center < ego.s
    assert plan.reachable and plan.trajectory is not None
    assert plan.trajectory.accel.min() >= -6.0 - 1e-6
    assert plan.trajectory.accel.min() < -2.0  # it really needs the strong braking


def test_braking_back_into_a_gap_behind_is_unreachable_when_max_decel_forbids() -> None:
    ego, objects = _brake_back_scene()
    planner = Planner(PlannerConfig(max_decel=2.0), ROAD)
    plan = planner.plan(ego, objects).plan_for(GapId(0, "A", "B"))
    assert plan is not None and not plan.reachable and plan.trajectory is None


def test_other_gaps_on_the_ego_lane_are_blocked() -> None:
    objects = [
        ObjectState("a", s=40.0, speed=25.0, lane=1),
        ObjectState("b", s=-40.0, speed=25.0, lane=1),
    ]
    result = PLANNER.plan(ego_in(1), objects)
    own = result.plan_for(GapId(1, "a", "b"))
    assert own is not None and own.reachable
    for gap_id in (GapId(1, None, "a"), GapId(1, "b", None)):
        plan = result.plan_for(gap_id)
        assert plan is not None and not plan.reachable and plan.reason == "blocked"


def test_best_trajectory_is_the_cheapest_reported_candidate_and_cost_terms_add_up() -> None:
    result = PLANNER.plan(ego_in(1), [ObjectState("x", s=50.0, speed=28.0, lane=2)])
    for plan in result.reachable:
        assert plan.cost is not None
        terms = (
            plan.cost.lon_jerk,
            plan.cost.lat_jerk,
            plan.cost.speed,
            plan.cost.lane_center,
            plan.cost.gap_fit,
        )
        assert all(t >= 0.0 for t in terms)
        assert plan.cost.total == pytest.approx(sum(terms))
    # Every lane-change duration is tried; the reported one is the cheapest feasible one.
    costs = {}
    for T in PLANNER.config.lane_change_durations:
        single = Planner(PlannerConfig(lane_change_durations=(T,)), ROAD)
        plan = single.plan(ego_in(1), [ObjectState("x", s=50.0, speed=28.0, lane=2)]).plan_for(
            GapId(2, "x", None)
        )
        if plan is not None and plan.cost is not None:
            costs[T] = plan.cost.total
    best = result.plan_for(GapId(2, "x", None))
    assert best is not None and best.cost is not None and costs
    assert best.cost.total == pytest.approx(min(costs.values()), rel=1e-9)
    assert best.lane_change_duration == min(costs, key=costs.__getitem__)


def test_plan_gap_replans_only_that_gap_and_matches_plan() -> None:
    objects = [
        ObjectState("own_leader", s=28.0, speed=20.0, lane=1),
        ObjectState("x", s=30.0, speed=26.0, lane=2),
        ObjectState("y", s=-35.0, speed=24.0, lane=2),
    ]
    ego = ego_in(1)
    full = PLANNER.plan(ego, objects)
    gap_id = GapId(2, "x", "y")
    one = PLANNER.plan_gap(ego, objects, gap_id)
    ref = full.plan_for(gap_id)
    assert one is not None and ref is not None
    assert one.reachable == ref.reachable
    assert one.trajectory is not None and ref.trajectory is not None
    np.testing.assert_allclose(one.trajectory.s, ref.trajectory.s, atol=1e-9)
    assert PLANNER.plan_gap(ego, objects, GapId(2, "nobody", None)) is None


def test_nothing_reachable_returns_the_flagged_fallback() -> None:
    road = StraightRoad(n_lanes=1, lane_width=3.5)
    planner = Planner(PlannerConfig(), road)
    ego = EgoState(s=0.0, d=1.75, speed=30.0)
    result = planner.plan(ego, [ObjectState("wall", s=12.0, speed=0.0, lane=0)])
    assert result.is_fallback and not result.reachable
    assert result.fallback.is_fallback
    assert result.trajectory_to(GapId(0, "wall", None)) is result.fallback
    assert result.trajectory_to(GapId(0, "ghost", None)) is result.fallback


def test_reachable_trajectories_are_not_flagged_as_fallback() -> None:
    result = PLANNER.plan(ego_in(1), [])
    assert not result.is_fallback
    for plan in result.reachable:
        assert plan.trajectory is not None and not plan.trajectory.is_fallback
        assert result.trajectory_to(plan.gap.id) is plan.trajectory


def test_a_tailgating_follower_leaves_keep_lane_reachable_without_braking() -> None:
    """The own lane's follower 3 m behind at the ego's speed is not the ego's to cure: keep
    lane stays reachable and does not brake (lane changes still respect the target follower)."""
    ego = ego_in(1, speed=25.0)
    tailgater = ObjectState("tail", s=-8.0, speed=25.0, lane=1)  # 8 - (5 + 5) / 2 = 3 m gap
    result = PLANNER.plan(ego, [tailgater])
    keep = result.plan_for(GapId(1, None, "tail"))
    assert keep is not None and keep.reachable and keep.lane_change_duration is None
    assert keep.trajectory is not None and not result.is_fallback
    assert keep.trajectory.accel.min() >= -1e-9
    assert np.all(np.diff(keep.trajectory.speed) >= -1e-9)
    one = PLANNER.plan_gap(ego, [tailgater], GapId(1, None, "tail"))
    assert one is not None and one.reachable


def test_a_lane_change_right_ahead_of_the_target_lane_follower_is_unreachable() -> None:
    """The same vehicle 3 m behind on the target lane is a hard constraint for a lane change."""
    ego = ego_in(1, speed=25.0)
    plan = PLANNER.plan(ego, [ObjectState("tail", s=-8.0, speed=25.0, lane=2)]).plan_for(
        GapId(2, None, "tail")
    )
    assert plan is not None and not plan.reachable
