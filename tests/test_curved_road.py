"""CurvedRoad: the Road protocol on a reference path, lane extents and their virtual obstacles."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from geometry_cases import circle_arc
from hypothesis import given, settings
from hypothesis import strategies as st

from gapplanner import (
    CurvedRoad,
    EgoState,
    ObjectState,
    Planner,
    PlannerConfig,
    PlannerConfigError,
    PlannerInputError,
    ReferencePath,
    Road,
    StraightRoad,
)
from gapplanner.config import MAX_ACCEL, MAX_OBJECT_LENGTH
from gapplanner.curved_road import OBSTACLE_GAP
from gapplanner.road import RoadGeometry

W = 3.2


CURVE = CurvedRoad.from_polyline(circle_arc(1000.0, 0.6, step_deg=1.0), lane_width=W, n_lanes=3)
FLAT = CurvedRoad(ReferencePath.straight(), W)  # the kappa = 0 case
STRAIGHT = StraightRoad(3, W)
RAMP = CurvedRoad(CURVE.reference, W, ((100.0, 300.0), (-math.inf, math.inf), (-math.inf, math.inf)))
"""An on-ramp lane 0 from s = 100 m to 300 m beside two through lanes."""


def test_it_is_a_road_with_the_straight_roads_lane_arithmetic() -> None:
    for road in (CURVE, FLAT, RAMP, STRAIGHT):
        assert isinstance(road, Road) and isinstance(road, RoadGeometry)
        assert road.n_lanes == 3 and road.lane_width == W and road.width == 3 * W
        assert [road.lane_center(i) for i in range(3)] == [STRAIGHT.lane_center(i) for i in range(3)]


@settings(max_examples=100, deadline=None)
@given(st.floats(-2.0, 12.0), st.floats(0.1, 4.0), st.floats(0.0, 0.5))
def test_lane_questions_match_the_straight_road(d: float, width: float, margin: float) -> None:
    assert CURVE.lane_of(d) == STRAIGHT.lane_of(d)
    assert CURVE.lanes_overlapped(d, width, margin) == STRAIGHT.lanes_overlapped(d, width, margin)
    ds, ws = np.array([d, d + 1.0]), np.array([width, width])
    np.testing.assert_array_equal(CURVE.lane_of_many(ds), STRAIGHT.lane_of_many(ds))
    np.testing.assert_array_equal(
        CURVE.overlap_matrix(ds, ws, margin), STRAIGHT.overlap_matrix(ds, ws, margin)
    )


def test_curvature_and_straightness() -> None:
    assert not CURVE.is_straight and FLAT.is_straight and STRAIGHT.is_straight
    s = np.linspace(50.0, 550.0, 6)
    np.testing.assert_allclose(CURVE.curvature(s), 1e-3, rtol=1e-3)
    assert (FLAT.curvature(s) == 0.0).all() and (STRAIGHT.curvature(s) == 0.0).all()
    assert STRAIGHT.curvature(s.reshape(2, 3)).shape == (2, 3)
    collinear = CurvedRoad.from_polyline(np.c_[np.linspace(0, 500, 11), np.linspace(0, 100, 11)])
    assert collinear.is_straight


def test_the_straight_roads_reference_is_x_s_y_d() -> None:
    xy = STRAIGHT.reference.to_cartesian([-20.0, 0.0, 1e6], [0.0, 4.8, 9.6])
    np.testing.assert_array_equal(xy, [[-20.0, 0.0], [0.0, 4.8], [1e6, 9.6]])
    assert STRAIGHT.lane_exists(2, -1e9) and not STRAIGHT.lane_exists(3, 0.0)
    assert STRAIGHT.lane_boundary_obstacles(0.0, 100.0) == []


def test_lane_extents_say_where_a_lane_exists() -> None:
    assert [RAMP.lane_exists(0, s) for s in (99.9, 100.0, 200.0, 300.0, 300.1)] == [
        False,
        True,
        True,
        True,
        False,
    ]
    assert RAMP.lane_exists(1, -1e9) and RAMP.lane_exists(2, 1e9)
    assert not RAMP.lane_exists(3, 200.0) and not RAMP.lane_exists(-1, 200.0)


def test_boundary_obstacles_close_the_ramp_lane_before_and_after() -> None:
    before, after = RAMP.lane_boundary_obstacles(0.0, 400.0)
    assert before.id == "road:lane0:before" and after.id == "road:lane0:after"
    assert (before.s - before.length / 2, before.s + before.length / 2) == pytest.approx((0.0, 100.0))
    assert (after.s - after.length / 2, after.s + after.length / 2) == pytest.approx((300.0, 400.0))
    for obstacle in (before, after):
        assert obstacle.speed == 0.0 and obstacle.lane == 0 and obstacle.d == W / 2 and obstacle.width == W
    assert RAMP.lane_boundary_obstacles(150.0, 250.0) == []
    far = RAMP.lane_boundary_obstacles(-5000.0, 5000.0)
    assert [o.length for o in far] == [MAX_OBJECT_LENGTH, MAX_OBJECT_LENGTH]  # next to the lane's ends
    assert far[0].s + far[0].length / 2 == pytest.approx(100.0) and far[1].s - far[
        1
    ].length / 2 == pytest.approx(300.0)


def test_boundary_obstacles_are_trimmed_back_from_bodies_in_the_lane() -> None:
    merging = ObjectState("m", s=99.0, speed=15.0, length=5.0, d=W / 2)  # rear at 96.5, across the start
    beside = ObjectState("b", s=50.0, speed=15.0, length=5.0, d=1.5 * W)  # lane 1: no trim
    ego = EgoState(s=302.0, d=W, speed=10.0)  # straddles lanes 0 and 1 past the ramp's end
    before, after = RAMP.lane_boundary_obstacles(0.0, 400.0, around=[merging, beside, ego])
    assert before.s + before.length / 2 == pytest.approx(96.5 - OBSTACLE_GAP)
    assert after.s - after.length / 2 == pytest.approx(304.5 + OBSTACLE_GAP)


def test_the_planner_never_plans_into_the_ramp_lane_where_it_does_not_exist() -> None:
    config = PlannerConfig()
    planner = Planner(config, RAMP)
    for ego in (EgoState(s=40.0, d=1.5 * W, speed=22.0), EgoState(s=250.0, d=W / 2, speed=15.0)):
        window = (ego.s - config.sensor_range, ego.s + config.sensor_range)
        obstacles = RAMP.lane_boundary_obstacles(*window, around=[ego])
        result = planner.plan(ego, obstacles)
        assert any(g.reachable for g in result.gaps)
        for plan in result.gaps:
            if plan.trajectory is None:
                continue
            tr = plan.trajectory
            in_lane0 = tr.d - ego.width / 2 < W - config.lane_occupancy_margin
            rear, front = tr.s - ego.length / 2, tr.s + ego.length / 2
            assert (rear[in_lane0] >= 100.0).all() and (front[in_lane0] <= 300.0).all(), plan.gap.id


@pytest.mark.parametrize(
    ("ego", "objects"),
    [
        (EgoState(s=0.0, d=4.8, speed=25.0), [ObjectState("a", s=40.0, speed=20.0, lane=1)]),
        (
            EgoState(s=100.0, d=1.6, speed=30.0, lat_speed=0.3),
            [ObjectState("a", s=130.0, speed=22.0, lane=0), ObjectState("b", s=95.0, speed=28.0, lane=1)],
        ),
    ],
)
def test_a_straight_curved_road_plans_exactly_as_the_straight_road(
    ego: EgoState, objects: list[ObjectState]
) -> None:
    a, b = Planner(road=STRAIGHT).plan(ego, objects), Planner(road=FLAT).plan(ego, objects)
    assert [(g.gap.id, g.reachable, g.reason) for g in a.gaps] == [
        (g.gap.id, g.reachable, g.reason) for g in b.gaps
    ]
    for ga, gb in zip(a.gaps, b.gaps, strict=True):
        if ga.trajectory is not None:
            assert gb.trajectory is not None
            np.testing.assert_array_equal(ga.trajectory.s, gb.trajectory.s)
            np.testing.assert_array_equal(ga.trajectory.d, gb.trajectory.d)


def test_plans_on_a_curve_convert_to_finite_cartesian_trajectories() -> None:
    ego = EgoState(s=100.0, d=4.8, speed=25.0)
    result = dataclasses.replace(
        Planner(road=CURVE).plan(ego, [ObjectState("a", s=140.0, speed=20.0, lane=1)]), road=CURVE
    )
    for plan in result.gaps:
        c = result.cartesian_to(plan.gap.id)
        assert np.isfinite(c.as_array()).all()
        np.testing.assert_allclose(np.hypot(c.x[0], c.y[0] - 1000.0), 1000.0 - 4.8, atol=1e-3)
    keep = result.cartesian(result.fallback)
    assert keep.heading[0] == pytest.approx(100.0 / 1000.0, abs=1e-5)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"lane_extents": ()}, "road.lane_extents"),
        ({"lane_extents": ((10.0, 10.0),)}, "road.lane_extents[0]"),
        ({"lane_extents": ((0.0, 1.0), (math.nan, 5.0))}, "road.lane_extents[1]"),
        ({"lane_extents": ((0.0, 1.0, 2.0),)}, "road.lane_extents[0]"),
        ({"lane_extents": (("0", 5.0),)}, "road.lane_extents[0]"),
        ({"lane_width": 0.0}, "road.lane_width"),
        ({"lane_width": math.nan}, "road.lane_width"),
        ({"lane_width": 25.0}, "road.lane_width"),
        ({"reference": np.zeros((3, 2))}, "road.reference"),
    ],
)
def test_bad_roads_get_a_typed_error(kwargs: dict[str, object], field: str) -> None:
    args: dict[str, object] = {"reference": CURVE.reference, "lane_width": W, **kwargs}
    with pytest.raises(PlannerConfigError) as err:
        CurvedRoad(**args)  # type: ignore[arg-type]
    assert err.value.field == field


def test_a_left_bend_tighter_than_the_road_is_wide_is_refused() -> None:
    tight = circle_arc(10.0, 1.0, step_deg=2.0)
    with pytest.raises(PlannerConfigError) as err:
        CurvedRoad.from_polyline(tight, lane_width=W, n_lanes=3)  # 9.6 m wide, radius 10 m
    assert err.value.field == "road.reference"
    assert CurvedRoad.from_polyline(tight * [1.0, -1.0], lane_width=W, n_lanes=3).n_lanes == 3  # right bend
    with pytest.raises(PlannerConfigError) as err:
        CurvedRoad.from_polyline(tight, n_lanes=0)
    assert err.value.field == "road.n_lanes"


@pytest.mark.parametrize(
    ("args", "field"),
    [
        ((math.nan, 10.0), "s_min"),
        ((0.0, math.inf), "s_max"),
        ((10.0, 10.0), "s_max"),
        ((0.0, 10.0, [object()]), "around[0]"),
        ((0.0, 10.0, ObjectState("a", s=1.0, speed=1.0, lane=0)), "around"),
        ((0.0, 10.0, [ObjectState("a", s=math.nan, speed=1.0, lane=0)]), "around[0].s"),
        ((0.0, 10.0, [ObjectState("a", s=1.0, speed=1.0)]), "around[0].d"),
    ],
)
def test_bad_obstacle_windows_get_a_typed_error(args: tuple[object, ...], field: str) -> None:
    with pytest.raises(PlannerInputError) as err:
        RAMP.lane_boundary_obstacles(*args)  # type: ignore[arg-type]
    assert err.value.field == field


CURVE_PLANNER = Planner(road=CURVE)


@settings(max_examples=25, deadline=None)
@given(
    st.floats(0.0, 560.0),
    st.floats(0.5, 9.1),
    st.floats(0.0, 40.0),
    st.floats(-MAX_ACCEL, MAX_ACCEL),
    st.lists(st.tuples(st.floats(-80.0, 80.0), st.floats(0.0, 40.0), st.integers(0, 2)), max_size=4),
)
def test_every_plan_on_a_curve_has_a_finite_cartesian_form(
    s: float, d: float, speed: float, accel: float, others: list[tuple[float, float, int]]
) -> None:
    ego = EgoState(s=s, d=d, speed=speed, accel=accel)
    objects = [ObjectState(f"o{i}", s=s + ds, speed=v, lane=lane) for i, (ds, v, lane) in enumerate(others)]
    try:
        result = dataclasses.replace(CURVE_PLANNER.plan(ego, objects), road=CURVE)
    except PlannerInputError as err:  # overlapping bodies
        assert "overlaps" in err.message
        return
    trajectories = [result.fallback, *(g.trajectory for g in result.gaps if g.trajectory is not None)]
    for trajectory in trajectories:
        assert np.isfinite(result.cartesian(trajectory).as_array()).all()
