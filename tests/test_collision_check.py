"""The planner's collision check against every reachable vehicle (not only the relevant ones)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gapplanner import EgoState, GapId, ObjectState, Planner, PlannerConfig, PlannerInputError, StraightRoad
from gapplanner.safety import body_conflicts

ROAD = StraightRoad(n_lanes=3, lane_width=3.2)
CONFIG = PlannerConfig()
PLANNER = Planner(CONFIG, ROAD)


def _box_hit(ds: float, dd: float) -> bool:
    one = np.array([0.0])
    return bool(
        body_conflicts(
            np.array([[0.0]]),
            np.array([[0.0]]),
            5.0,
            1.8,
            np.array([[ds]]),
            np.array([[dd]]),
            one + 4.0,
            one + 2.0,
            1.0,
            0.2,
        )[0, 0]
    )


def test_body_conflicts_uses_half_bodies_plus_clearance() -> None:
    # Longitudinal reach (5 + 4) / 2 + 1 = 5.5 m, lateral (1.8 + 2) / 2 + 0.2 = 2.1 m.
    assert _box_hit(5.4, 0.0) and _box_hit(-5.4, 2.0)
    assert not _box_hit(5.6, 0.0) and not _box_hit(0.0, 2.2) and not _box_hit(-5.6, 0.0)


def test_body_conflicts_with_no_object_is_all_false() -> None:
    out = body_conflicts(
        np.zeros((3, 4)), np.zeros((3, 4)), 5.0, 1.8, np.zeros((0, 4)), *([np.zeros(0)] * 3), 1.0, 0.2
    )
    assert out.shape == (3, 0) and not out.any()


def test_lane_change_across_a_vehicle_straddling_beside_the_ego_is_rejected() -> None:
    """The planner input of a collision of the evaluation (eval_n20_7, options model 0, 11.0 s;
    positions relative to the ego): the ego on the left part of lane 1 (braking), v5 beside
    it straddling lanes 1/2 and slower. Without the collision check the lane-2 gap behind v5
    was reachable by a trajectory that swerves into v5 (none of its leader/follower rows
    covers a car beside the ego); with it, that gap is rejected as a collision."""
    ego = EgoState(s=0.0, d=3.7601, speed=18.8671, accel=-5.0, lat_speed=0.2728, lat_accel=-1.9198)
    objects = [
        ObjectState("v12", s=-42.259, speed=20.5331, length=4.8, d=1.6),
        ObjectState("v15", s=52.483, speed=26.9929, length=4.8, d=1.6),
        ObjectState("v2", s=27.154, speed=15.7691, length=4.6, d=8.0),
        ObjectState("v3", s=23.864, speed=24.1112, length=4.8, d=1.6),
        ObjectState("v5", s=0.870, speed=15.8143, length=4.8, d=6.3026),
    ]
    result = PLANNER.plan(ego, objects, GapId(0, "v3", "v12"))
    behind_v5 = result.plan_for(GapId(2, "v5", None))
    assert behind_v5 is not None and not behind_v5.reachable and behind_v5.reason == "collision"
    assert [p.gap.id for p in result.reachable] == [GapId(0, "v3", "v12")]
    for plan in result.reachable:
        assert plan.trajectory is not None and not PLANNER.conflicts(ego, objects, plan.trajectory)


_SPEC = st.tuples(
    st.floats(-60.0, 60.0),
    st.floats(0.9, 8.7),
    st.floats(5.0, 35.0),
    st.floats(3.5, 6.0),
    st.floats(1.6, 2.2),
)


@settings(max_examples=60, deadline=None)
@given(st.lists(_SPEC, min_size=1, max_size=6), st.floats(0.0, 1.0), st.floats(10.0, 33.0))
def test_no_reachable_trajectory_enters_a_clearance_box(
    specs: list[tuple[float, float, float, float, float]], lane_pos: float, speed: float
) -> None:
    """Independent check, object by object and knot by knot, of every reachable trajectory."""
    ego = EgoState(s=0.0, d=0.9 + lane_pos * 7.8, speed=speed)
    objects: list[ObjectState] = []
    for i, (s, d, v, length, width) in enumerate(specs):
        o = ObjectState(f"o{i}", s=s, speed=v, length=length, width=width, d=d)
        bodies = [(ego.s, ego.d, ego.length, ego.width), *((p.s, p.d, p.length, p.width) for p in objects)]
        if all(
            abs(s - bs) > 0.5 * (length + bl) + 1.5 or abs(d - bd) > 0.5 * (width + bw)
            for bs, bd, bl, bw in bodies
        ):
            objects.append(o)
    result = PLANNER.plan(ego, objects)
    for plan in result.reachable:
        traj = plan.trajectory
        assert traj is not None
        for o in objects:
            assert o.d is not None
            reach_s = 0.5 * (o.length + ego.length) + CONFIG.clearance_lon
            reach_d = 0.5 * (o.width + ego.width) + CONFIG.clearance_lat
            follower = o.s < ego.s and abs(o.d - ego.d) < 0.5 * (o.width + ego.width)
            inside_now = abs(o.s - ego.s) < reach_s and abs(o.d - ego.d) < reach_d
            if follower or inside_now:
                continue
            for k in range(1, traj.t.shape[0]):
                s_o = o.s + o.speed * float(traj.t[k])
                hit = abs(s_o - float(traj.s[k])) < reach_s and abs(o.d - float(traj.d[k])) < reach_d
                assert not hit, (plan.gap.id, o.id, k)


def _accelerating_keep_lane() -> tuple[EgoState, object]:
    ego = EgoState(s=0.0, d=ROAD.lane_center(1), speed=18.0)
    plan = PLANNER.plan(ego, []).plan_for(GapId(1, None, None))
    assert plan is not None and plan.trajectory is not None
    assert plan.trajectory.accel[1:6].min() > 0.5  # it speeds up toward the desired speed
    return ego, plan.trajectory


def test_conflicts_names_a_slower_car_cutting_into_the_path() -> None:
    ego, traj = _accelerating_keep_lane()
    cut_in = ObjectState("cut", s=14.0, speed=15.0, length=4.5, d=3.5)  # straddling into lane 1
    beside = ObjectState("beside", s=5.0, speed=18.0, d=ROAD.lane_center(2))
    behind = ObjectState("behind", s=-7.0, speed=25.0, d=ROAD.lane_center(1))
    assert PLANNER.conflicts(ego, [beside, cut_in, behind], traj) == ("cut",)
    assert PLANNER.conflicts(ego, [beside, behind], traj) == ()


def test_conflicts_checks_only_the_knots_still_ahead() -> None:
    ego, traj = _accelerating_keep_lane()
    assert PLANNER.conflicts(ego, [], traj, elapsed=0.4) == ()
    with pytest.raises(PlannerInputError, match="elapsed"):
        PLANNER.conflicts(ego, [], traj, elapsed=-0.1)
    with pytest.raises(PlannerInputError, match="trajectory"):
        PLANNER.conflicts(ego, [], "not a trajectory")  # type: ignore[arg-type]


def test_conflicts_extrapolate_a_car_drifting_toward_the_ego() -> None:
    """eval_n40_4 (options models 0 and 2): a slower car in the next lane cut in with about
    -1 m/s of lateral speed; held at its current offset it looked clear until it was too late."""
    ego, traj = _accelerating_keep_lane()
    left = ROAD.lane_center(2)
    drifting = ObjectState("v36", s=14.0, speed=17.0, d=left - 0.3, lat_speed=-1.0)
    steady = ObjectState("v36", s=14.0, speed=17.0, d=left - 0.3)
    assert PLANNER.conflicts(ego, [drifting], traj) == ("v36",)
    assert PLANNER.conflicts(ego, [steady], traj) == ()
    short = Planner(PlannerConfig(lateral_prediction_horizon=0.0), ROAD)
    assert short.conflicts(ego, [drifting], traj) == ()
    with pytest.raises(PlannerInputError, match=r"objects\[0\]\.lat_speed"):
        PLANNER.conflicts(ego, [ObjectState("x", s=30.0, speed=20.0, d=1.6, lat_speed=float("nan"))], traj)


def test_lateral_speed_is_validated_with_the_other_object_fields() -> None:
    """plan() rejects a bad lat_speed up front, naming the object, like any other field."""
    ego, _ = _accelerating_keep_lane()
    good = ObjectState("a", s=40.0, speed=20.0, d=1.6)
    with pytest.raises(PlannerInputError, match=r"objects\[1\]\.lat_speed.*finite"):
        PLANNER.plan(ego, [good, ObjectState("b", s=-40.0, speed=20.0, d=1.6, lat_speed=float("inf"))])
    with pytest.raises(PlannerInputError, match=r"objects\[0\]\.lat_speed.*number"):
        PLANNER.plan(ego, [ObjectState("b", s=-40.0, speed=20.0, d=1.6, lat_speed="fast")])  # type: ignore[arg-type]
