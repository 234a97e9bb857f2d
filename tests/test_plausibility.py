"""Robust numbers in, finite numbers out: inputs within the documented plausibility limits plan
to finite trajectories; magnitudes beyond them get a typed error naming the field."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gapplanner import (
    CostWeights,
    EgoState,
    ObjectState,
    Planner,
    PlannerConfig,
    PlannerConfigError,
    PlannerInputError,
    StraightRoad,
    Trajectory,
)
from gapplanner.config import (
    MAX_ACCEL,
    MAX_HORIZON,
    MAX_OBJECT_LENGTH,
    MAX_SENSOR_RANGE,
    MAX_SPEED,
    MAX_VEHICLE_SIZE,
    MAX_WEIGHT,
)
from gapplanner.road import MAX_LANE_WIDTH
from gapplanner.validation import MAX_ABS_S

PLANNER = Planner()
ROAD = StraightRoad()
EGO = EgoState(s=0.0, d=ROAD.lane_center(1), speed=25.0)
CAR = ObjectState("a", s=40.0, speed=20.0, lane=1)


def finite(x: float) -> st.SearchStrategy[float]:
    """Floats in [-x, x] (both ends included)."""
    return st.floats(-x, x, allow_nan=False, allow_infinity=False)


def size(x: float) -> st.SearchStrategy[float]:
    """Positive floats up to x."""
    return st.floats(1e-3, x, allow_nan=False, allow_infinity=False)


def trajectories_of(result: object) -> list[Trajectory]:
    plans = [g.trajectory for g in result.gaps if g.trajectory is not None]  # type: ignore[attr-defined]
    return [result.fallback, *plans]  # type: ignore[attr-defined]


@st.composite
def scenes(draw: st.DrawFn) -> tuple[EgoState, list[ObjectState]]:
    ego = EgoState(
        s=draw(finite(MAX_ABS_S - 1e4)),
        d=draw(st.floats(0.0, ROAD.width)),
        speed=draw(st.floats(0.0, MAX_SPEED)),
        accel=draw(finite(MAX_ACCEL)),
        lat_speed=draw(finite(MAX_SPEED)),
        lat_accel=draw(finite(MAX_ACCEL)),
        length=draw(size(MAX_VEHICLE_SIZE)),
        width=draw(st.one_of(size(3.0), size(MAX_VEHICLE_SIZE))),
    )
    objects = []
    for i in range(draw(st.integers(0, 4))):
        length = draw(st.one_of(size(MAX_VEHICLE_SIZE), st.just(MAX_OBJECT_LENGTH)))
        objects.append(
            ObjectState(
                f"o{i}",
                s=ego.s + draw(st.floats(-1.2 * MAX_OBJECT_LENGTH, 1.2 * MAX_OBJECT_LENGTH)),
                speed=draw(st.floats(0.0, MAX_SPEED)),
                length=length,
                width=draw(st.one_of(size(3.0), size(MAX_VEHICLE_SIZE))),
                d=draw(st.floats(0.0, ROAD.width)),
                lat_speed=draw(finite(MAX_SPEED)),
            )
        )
    return ego, objects


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenes())
def test_inputs_within_the_limits_plan_finite_trajectories(scene: tuple[EgoState, list[ObjectState]]) -> None:
    ego, objects = scene
    try:
        result = PLANNER.plan(ego, objects)
    except PlannerInputError as err:  # the only refusal left: bodies that overlap
        assert err.field.startswith("objects[") and "overlaps" in err.message, err
        return
    for trajectory in trajectories_of(result):
        for name in ("t", "s", "d", "speed", "accel", "jerk", "lat_speed", "lat_accel", "lat_jerk"):
            assert np.isfinite(getattr(trajectory, name)).all(), name
    for plan in result.gaps:
        assert not math.isnan(plan.min_ttc) and not math.isnan(plan.min_thw)


EGO_BEYOND = [
    ("speed", MAX_SPEED),
    ("accel", MAX_ACCEL),
    ("lat_speed", MAX_SPEED),
    ("lat_accel", MAX_ACCEL),
    ("length", MAX_VEHICLE_SIZE),
    ("width", MAX_VEHICLE_SIZE),
    ("s", MAX_ABS_S),
]
OBJECT_BEYOND = [
    ("speed", MAX_SPEED),
    ("lat_speed", MAX_SPEED),
    ("length", MAX_OBJECT_LENGTH),
    ("width", MAX_VEHICLE_SIZE),
    ("s", MAX_ABS_S),
]


def beyond(limit: float) -> st.SearchStrategy[float]:
    """Magnitudes just past ``limit`` up to the largest float, and inf."""
    return st.one_of(
        st.floats(limit * (1.0 + 1e-12), 1e308, allow_nan=False, allow_infinity=False),
        st.just(math.inf),
    )


def draw_beyond(data: st.DataObject, name: str, limit: float, signed: tuple[str, ...]) -> float:
    """A value of field ``name`` past ``limit`` in magnitude; negative at random if ``name`` is in
    ``signed`` (the fields whose limit bounds both signs)."""
    magnitude = data.draw(beyond(limit))
    return -magnitude if name in signed and data.draw(st.booleans()) else magnitude


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(EGO_BEYOND), st.data())
def test_an_ego_magnitude_beyond_its_limit_is_refused_by_name(
    field_limit: tuple[str, float], data: st.DataObject
) -> None:
    name, limit = field_limit
    value = draw_beyond(data, name, limit, ("accel", "lat_speed", "lat_accel", "s"))
    ego = dataclasses.replace(EGO, **{name: value})
    with pytest.raises(PlannerInputError) as err:
        PLANNER.plan(ego, [CAR])
    assert err.value.field == f"ego.{name}"


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(OBJECT_BEYOND), st.data())
def test_an_object_magnitude_beyond_its_limit_is_refused_by_name(
    field_limit: tuple[str, float], data: st.DataObject
) -> None:
    name, limit = field_limit
    changes: dict[str, Any] = {name: draw_beyond(data, name, limit, ("lat_speed", "s"))}
    car = dataclasses.replace(CAR, **changes)
    with pytest.raises(PlannerInputError) as err:
        PLANNER.plan(EGO, [ObjectState("b", s=-40.0, speed=20.0, lane=1), car])
    assert err.value.field == f"objects[1].{name}"


def test_the_limits_themselves_are_accepted() -> None:
    ego = EgoState(
        s=0.0, d=EGO.d, speed=MAX_SPEED, accel=-MAX_ACCEL, lat_speed=0.0, lat_accel=MAX_ACCEL,
        length=MAX_VEHICLE_SIZE, width=1.8,
    )  # fmt: skip
    wall = ObjectState(
        "wall", s=2000.0, speed=MAX_SPEED, length=MAX_OBJECT_LENGTH, width=MAX_VEHICLE_SIZE, d=4.8
    )
    result = PLANNER.plan(ego, [wall])
    assert all(np.isfinite(t.s).all() and np.isfinite(t.speed).all() for t in trajectories_of(result))


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"desired_speed": MAX_SPEED + 1.0, "max_speed": MAX_SPEED + 1.0}, "desired_speed"),
        ({"max_speed": 1e300}, "max_speed"),
        ({"max_accel": MAX_ACCEL * 1.01}, "max_accel"),
        ({"max_decel": 1e20}, "max_decel"),
        ({"max_lat_accel": 31.0}, "max_lat_accel"),
        ({"horizon": MAX_HORIZON + 1.0}, "horizon"),
        ({"sensor_range": MAX_SENSOR_RANGE * 10}, "sensor_range"),
    ],
)
def test_config_magnitudes_beyond_their_limits_are_refused_by_name(
    kwargs: dict[str, Any], field: str
) -> None:
    with pytest.raises(PlannerConfigError) as err:
        PlannerConfig(**kwargs)
    assert err.value.field == field


def test_weights_and_lane_widths_beyond_their_limits_are_refused_by_name() -> None:
    with pytest.raises(PlannerConfigError) as err:
        CostWeights(lat_jerk=MAX_WEIGHT * 2)
    assert err.value.field == "weights.lat_jerk"
    assert CostWeights(lat_jerk=MAX_WEIGHT).lat_jerk == MAX_WEIGHT
    with pytest.raises(PlannerConfigError) as err:
        StraightRoad(lane_width=MAX_LANE_WIDTH + 0.1)
    assert err.value.field == "road.lane_width"
    with pytest.raises(PlannerConfigError):
        StraightRoad(lane_width=math.inf)
    assert StraightRoad(lane_width=MAX_LANE_WIDTH).width == 3 * MAX_LANE_WIDTH
