"""Delayed lane changes: hold the current lane centre (braking or accelerating in lane), then
change lanes (``PlannerConfig.lane_change_delays``)."""

from __future__ import annotations

import numpy as np
import pytest

from gapplanner import (
    EgoState,
    GapId,
    ObjectState,
    Planner,
    PlannerConfig,
    PlannerConfigError,
    StraightRoad,
)

ROAD = StraightRoad(n_lanes=3, lane_width=3.2)
DT = PlannerConfig().dt


def _same_speed_scene() -> tuple[EgoState, list[ObjectState]]:
    """The paper's critical scene in small: every vehicle at the ego's 25 m/s (< desired 30 m/s),
    a leader ahead in the ego lane, the left lane's gap g1 lies beside and behind the ego."""
    ego = EgoState(s=0.0, d=ROAD.lane_center(1), speed=25.0)
    return ego, [
        ObjectState("lead", s=30.0, speed=25.0, lane=1),
        ObjectState("beside", s=0.0, speed=25.0, lane=2),
        ObjectState("behind", s=-60.0, speed=25.0, lane=2),
    ]


G1 = GapId(lane=2, leader="beside", follower="behind")


def test_gap_beside_and_behind_is_unreachable_with_immediate_lane_changes_only() -> None:
    ego, objects = _same_speed_scene()
    plan = Planner(PlannerConfig(lane_change_delays=(0.0,)), ROAD).plan(ego, objects).plan_for(G1)
    assert plan is not None and plan.gap.center < ego.s
    assert not plan.reachable and plan.trajectory is None


@pytest.mark.parametrize("delays", [PlannerConfig().lane_change_delays, (0.0, 1.0, 3.0)])
def test_gap_beside_and_behind_is_reachable_by_braking_in_lane_then_changing(
    delays: tuple[float, ...],
) -> None:
    ego, objects = _same_speed_scene()
    assert any(d > 0.0 for d in delays)
    plan = Planner(PlannerConfig(lane_change_delays=delays), ROAD).plan(ego, objects).plan_for(G1)
    assert plan is not None and plan.reachable and plan.trajectory is not None
    assert plan.lane_change_delay is not None and plan.lane_change_delay > 0.0
    assert plan.lane_change_duration is not None
    traj = plan.trajectory
    k_delay = round(plan.lane_change_delay / DT)
    k_end = k_delay + round(plan.lane_change_duration / DT)
    # First it brakes in its own lane: the lateral offset holds the lane centre ...
    np.testing.assert_allclose(traj.d[: k_delay + 1], ROAD.lane_center(1), atol=1e-9)
    np.testing.assert_allclose(traj.lat_speed[: k_delay + 1], 0.0, atol=1e-9)
    assert traj.accel[1 : k_delay + 1].min() < -1.0
    assert traj.speed[k_delay] < ego.speed - 2.0
    # ... then it changes lanes and ends on the target lane centre.
    assert traj.lat_speed[k_delay + 1] > 0.0
    np.testing.assert_allclose(traj.d[k_end:], ROAD.lane_center(2), atol=1e-6)
    assert np.abs(traj.lat_accel).max() <= PlannerConfig().max_lat_accel + 1e-6
    # It ends behind "beside" and ahead of "behind" (both at 25 m/s).
    assert objects[2].s + 25.0 * 6.0 < traj.s[-1] < objects[1].s + 25.0 * 6.0


def test_immediate_three_second_config_gives_exactly_the_fixed_lane_change() -> None:
    """The high-level agent's config: one immediate 3 s lane change per neighbour-lane gap
    (with the environment's 2.5 m/s^2 lateral limit: 3.2 m in 3 s needs more than 1.5)."""
    cfg = PlannerConfig(lane_change_durations=(3.0,), lane_change_delays=(0.0,), max_lat_accel=2.5)
    planner = Planner(cfg, ROAD)
    ego = EgoState(s=0.0, d=ROAD.lane_center(1), speed=25.0)
    problems, profiles, _ = planner.longitudinal_problems(ego, [])
    assert [(p.duration, p.delay) for p in profiles] == [(None, None), (3.0, 0.0), (3.0, 0.0)]
    assert problems.s_target.shape == (3,)  # one candidate per gap
    result = planner.plan(ego, [])
    for lane in (0, 2):
        plan = result.plan_for(GapId(lane, None, None))
        assert plan is not None and plan.reachable and plan.trajectory is not None
        assert (plan.lane_change_duration, plan.lane_change_delay) == (3.0, 0.0)
        d = plan.trajectory.d
        target = ROAD.lane_center(lane)
        assert abs(d[1] - ego.d) > 0.0  # moves from the first step on
        assert abs(d[14] - target) > 1e-3  # not there before 3 s ...
        np.testing.assert_allclose(d[15:], target, atol=1e-9)  # ... and there from 3 s on
    # Identical to a planner configured without the delays field (delay 0 is the old manoeuvre).
    keep = result.plan_for(GapId(1, None, None))
    assert keep is not None and keep.lane_change_delay is None and keep.lane_change_duration is None


def test_immediate_profiles_do_not_depend_on_the_other_delays() -> None:
    ego = EgoState(s=0.0, d=ROAD.lane_center(1) + 0.2, speed=25.0, lat_speed=0.3, lat_accel=0.1)
    only = Planner(PlannerConfig(lane_change_delays=(0.0,)), ROAD)
    more = Planner(PlannerConfig(lane_change_delays=(0.0, 1.0, 2.0)), ROAD)
    _, p_only, _ = only.longitudinal_problems(ego, [])
    _, p_more, _ = more.longitudinal_problems(ego, [])
    immediate = [p for p in p_more if p.delay in (None, 0.0)]
    assert len(immediate) == len(p_only)
    for a, b in zip(p_only, immediate, strict=True):
        assert (a.target_lane, a.duration, a.ok) == (b.target_lane, b.duration, b.ok)
        np.testing.assert_allclose(a.d, b.d, atol=1e-12)
        assert a.cost_jerk + a.cost_lane == pytest.approx(b.cost_jerk + b.cost_lane, rel=1e-12)


def test_pairs_longer_than_the_horizon_are_not_tried() -> None:
    planner = Planner(PlannerConfig(lane_change_durations=(3.0, 5.0), lane_change_delays=(0.0, 2.0)), ROAD)
    _, profiles, _ = planner.longitudinal_problems(EgoState(s=0.0, d=ROAD.lane_center(0), speed=20.0), [])
    assert sorted((p.delay, p.duration) for p in profiles[1:]) == [(0.0, 3.0), (0.0, 5.0), (2.0, 3.0)]


def test_mid_manoeuvre_hold_is_feasible_or_not_ok() -> None:
    """With lateral speed the hold must stop on the lane centre within max_lat_accel."""
    planner = Planner(PlannerConfig(lane_change_delays=(0.0, 1.0, 3.0)), ROAD)
    centre = ROAD.lane_center(1)
    # Gentle drift: every delayed manoeuvre is feasible, at rest on the centre at the delay.
    ego = EgoState(s=0.0, d=centre + 0.1, speed=25.0, lat_speed=0.2)
    _, profiles, _ = planner.longitudinal_problems(ego, [])
    delayed = [p for p in profiles if p.delay]
    assert len(delayed) == 2 * 4  # 1 s: 3, 4, 5 s; 3 s: 3 s; to both neighbour lanes
    # (3.2 m in 3 s from rest needs more than 1.5 m/s^2: only the longer changes exist.)
    for p in (p for p in delayed if p.duration != 3.0):
        assert p.ok, (p.target_lane, p.delay, p.duration)
        assert p.delay is not None
        k = round(p.delay / DT)
        assert abs(p.d[k] - centre) < 1e-6 and abs(p.lat_speed[k]) < 1e-6
    for p in profiles:
        if p.ok:
            assert np.abs(p.lat_accel).max() <= planner.config.max_lat_accel + 1e-6
    # Fast drift: stopping within 1 s needs more than 1.5 m/s^2, so the 1 s holds are not ok
    # and no plan uses them.
    fast = EgoState(s=0.0, d=centre + 0.3, speed=25.0, lat_speed=2.0)
    _, profiles, _ = planner.longitudinal_problems(fast, [])
    assert not any(p.ok for p in profiles if p.delay == 1.0)
    for plan in planner.plan(fast, []).reachable:
        assert plan.lane_change_delay != 1.0


@pytest.mark.parametrize(
    "delays",
    [(), (-1.0,), (6.0,), (float("nan"),), (float("inf"),), (True,), ("1",), (5.0,)],
)
def test_bad_lane_change_delays_name_the_field(delays: tuple[object, ...]) -> None:
    with pytest.raises(PlannerConfigError) as err:
        PlannerConfig(lane_change_delays=delays)  # type: ignore[arg-type]
    assert err.value.field == "lane_change_delays"


def test_default_delays_fit_the_high_level_config() -> None:
    cfg = PlannerConfig(lane_change_durations=(3.0,))
    assert 0.0 in cfg.lane_change_delays
    assert PlannerConfig(lane_change_delays=[0.0, 2.0]).lane_change_delays == (0.0, 2.0)  # type: ignore[arg-type]
