"""The planner's curvature check on curved roads (:func:`gapplanner.curvature.curvature_feasible`
in the candidate checks): a candidate too fast for the curve is unreachable with reason
"curvature"; straight roads never run the check."""

from __future__ import annotations

import math
from dataclasses import fields

import numpy as np
import pytest
from numpy.typing import NDArray

from gapplanner import EgoState, ObjectState, Planner, PlannerConfig, StraightRoad
from gapplanner.curved_road import CurvedRoad
from gapplanner.records import GapPlan

W = 3.2


def circle_arc(radius: float, angle: float, step_deg: float = 0.5) -> NDArray[np.float64]:
    """Points (n, 2) [m] of a left-turning circular arc of ``radius`` [m] over ``angle`` [rad]."""
    th = np.radians(np.arange(0.0, math.degrees(angle) + 1e-9, step_deg))
    return np.c_[radius * np.sin(th), radius * (1.0 - np.cos(th))]


# A 300 m radius: at 30 m/s the centripetal acceleration is 3 m/s^2 > max_lat_accel = 1.5.
TIGHT = CurvedRoad.from_polyline(circle_arc(300.0, 1.5), lane_width=W, n_lanes=3)
OBJECTS = [ObjectState("lead", s=260.0, speed=12.0, lane=1), ObjectState("side", s=150.0, speed=12.0, lane=0)]


def _ego(speed: float) -> EgoState:
    return EgoState(s=150.0 - 40.0, d=1.5 * W, speed=speed)


def test_too_fast_for_the_curve_is_unreachable_with_reason_curvature() -> None:
    result = Planner(PlannerConfig(), TIGHT).plan(_ego(30.0), OBJECTS)
    assert result.gaps
    assert not result.reachable
    assert {g.reason for g in result.gaps} >= {"curvature"}
    assert result.road is TIGHT


def test_slow_enough_for_the_curve_keeps_the_straight_road_plan() -> None:
    """Desired speed 12 m/s (0.5 m/s^2 centripetal): the own gap's keep-lane plan passes the
    curvature check and is the plan of a straight road of the same lanes (the Frenet plan does
    not depend on the curve)."""
    ego, cfg = _ego(12.0), PlannerConfig(desired_speed=12.0)
    curved = Planner(cfg, TIGHT).plan(ego, OBJECTS)
    straight = Planner(cfg, StraightRoad(3, W)).plan(ego, OBJECTS)
    own = [g for g in curved.gaps if g.gap.lane == 1 and g.gap.rear_s <= ego.s <= g.gap.front_s]
    assert len(own) == 1 and own[0].reachable, own
    ref = straight.plan_for(own[0].gap.id)
    assert ref is not None
    _assert_same(own[0], ref)


@pytest.mark.parametrize("speed", [12.0, 30.0])
def test_plan_gap_equals_plan_on_a_curved_road(speed: float) -> None:
    planner = Planner(PlannerConfig(), TIGHT)
    ego = _ego(speed)
    for ref in planner.plan(ego, OBJECTS).gaps:
        one = planner.plan_gap(ego, OBJECTS, ref.gap.id)
        assert one is not None
        _assert_same(one, planner.plan(ego, OBJECTS, ref.gap.id).plan_for(ref.gap.id))


def _assert_same(one: GapPlan, ref: GapPlan | None) -> None:
    assert ref is not None
    for f in fields(GapPlan):
        if f.name not in ("gap", "trajectory", "cost"):
            assert getattr(one, f.name) == getattr(ref, f.name), f.name
    assert one.cost == ref.cost
    assert (one.trajectory is None) == (ref.trajectory is None)
    if one.trajectory is not None and ref.trajectory is not None:
        np.testing.assert_array_equal(one.trajectory.s, ref.trajectory.s)
        np.testing.assert_array_equal(one.trajectory.d, ref.trajectory.d)


def test_straight_roads_never_call_the_curvature_check(monkeypatch: pytest.MonkeyPatch) -> None:
    import gapplanner.curvature

    def fail(*args: object, **kwargs: object) -> None:
        raise AssertionError("curvature_feasible called on a straight road")

    monkeypatch.setattr(gapplanner.curvature, "curvature_feasible", fail)
    planner = Planner(PlannerConfig(), StraightRoad(3, W))
    result = planner.plan(_ego(30.0), OBJECTS)
    assert result.reachable
    assert planner.plan_gap(_ego(30.0), OBJECTS, result.reachable[0].gap.id) is not None
