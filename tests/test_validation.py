"""Bad input is answered with one typed error naming the field."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gapplanner.config import CostWeights, PlannerConfig
from gapplanner.errors import PlannerConfigError, PlannerInputError
from gapplanner.prediction import planning_grid, predict_constant_velocity
from gapplanner.records import EgoState, ObjectState
from gapplanner.road import StraightRoad
from gapplanner.validation import objects_from_arrays, validate_inputs

ROAD = StraightRoad()
EGO = EgoState(s=100.0, d=ROAD.lane_center(1), speed=25.0)


@pytest.mark.parametrize(
    ("ego", "field"),
    [
        (EgoState(s=math.nan, d=4.8, speed=20.0), "ego.s"),
        (EgoState(s=0.0, d=4.8, speed=math.inf), "ego.speed"),
        (EgoState(s=0.0, d=4.8, speed=-1.0), "ego.speed"),
        (EgoState(s=0.0, d=-5.0, speed=1.0), "ego.d"),
        (EgoState(s=0.0, d=4.8, speed=1.0, length=0.0), "ego.length"),
    ],
)
def test_bad_ego_names_the_field(ego: EgoState, field: str) -> None:
    with pytest.raises(PlannerInputError) as err:
        validate_inputs(ego, [], ROAD)
    assert err.value.field == field


@pytest.mark.parametrize(
    ("obj", "field"),
    [
        (ObjectState("a", math.nan, 20.0, lane=1), "objects[0].s"),
        (ObjectState("a", 150.0, -3.0, lane=1), "objects[0].speed"),
        (ObjectState("a", 150.0, 20.0, lane=7), "objects[0].lane"),
        (ObjectState("a", 150.0, 20.0), "objects[0]"),
        (ObjectState("a", 150.0, 20.0, d=99.0), "objects[0].d"),
        (ObjectState("a", 150.0, 20.0, width=0.0, lane=1), "objects[0].width"),
        (ObjectState("", 150.0, 20.0, lane=1), "objects[0].id"),
    ],
)
def test_bad_object_names_the_field(obj: ObjectState, field: str) -> None:
    with pytest.raises(PlannerInputError) as err:
        validate_inputs(EGO, [obj], ROAD)
    assert err.value.field == field


def test_overlapping_vehicles_are_rejected() -> None:
    objs = [ObjectState("a", 150.0, 20.0, lane=2), ObjectState("b", 152.0, 20.0, lane=2)]
    with pytest.raises(PlannerInputError, match="overlaps") as err:
        validate_inputs(EGO, objs, ROAD)
    assert err.value.field == "objects[0]"


def test_object_overlapping_the_ego_is_rejected() -> None:
    with pytest.raises(PlannerInputError, match="the ego"):
        validate_inputs(EGO, [ObjectState("a", 102.0, 20.0, lane=1)], ROAD)


def test_duplicate_ids_are_rejected() -> None:
    objs = [ObjectState("a", 150.0, 20.0, lane=2), ObjectState("a", 50.0, 20.0, lane=2)]
    with pytest.raises(PlannerInputError, match="duplicate") as err:
        validate_inputs(EGO, objs, ROAD)
    assert err.value.field == "objects[1].id"


def test_non_sequence_objects_are_rejected() -> None:
    with pytest.raises(PlannerInputError) as err:
        validate_inputs(EGO, ObjectState("a", 1.0, 1.0, lane=0), ROAD)  # type: ignore[arg-type]
    assert err.value.field == "objects"


def test_wrong_array_shapes_are_rejected() -> None:
    with pytest.raises(PlannerInputError) as err:
        objects_from_arrays(["a", "b"], np.zeros(2), np.zeros(3), np.zeros(2))
    assert err.value.field == "d"
    objs = objects_from_arrays(["a", "b"], np.array([10.0, 30.0]), np.array([1.6, 1.6]), np.ones(2))
    assert [o.id for o in objs] == ["a", "b"] and objs[1].s == 30.0


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"horizon": -1.0}, "horizon"),
        ({"dt": 0.7}, "dt"),
        ({"lane_change_durations": (9.0,)}, "lane_change_durations"),
        ({"max_decel": math.nan}, "max_decel"),
        ({"desired_speed": 50.0}, "desired_speed"),
    ],
)
def test_bad_config_names_the_field(kwargs: dict[str, object], field: str) -> None:
    with pytest.raises(PlannerConfigError) as err:
        PlannerConfig(**kwargs)  # type: ignore[arg-type]
    assert err.value.field == field


def test_bad_cost_weight_names_the_field() -> None:
    """CostWeights checks itself (it used to be checked only inside PlannerConfig)."""
    with pytest.raises(PlannerConfigError) as err:
        PlannerConfig(weights=CostWeights(speed=-1.0))
    assert err.value.field == "weights.speed"


def test_road_lane_geometry_round_trips() -> None:
    for lane in range(ROAD.n_lanes):
        assert ROAD.lane_of(ROAD.lane_center(lane)) == lane
    assert ROAD.lane_of(-0.1) == -1
    assert ROAD.lanes_overlapped(ROAD.lane_width, 1.8) == (0, 1)
    with pytest.raises(PlannerConfigError):
        StraightRoad(n_lanes=0)


def test_constant_velocity_prediction_is_linear_in_time() -> None:
    t = planning_grid(6.0, 0.2)
    assert t.shape == (31,) and t[-1] == pytest.approx(6.0)
    pred = predict_constant_velocity(np.array([10.0, 50.0]), np.array([20.0, 0.0]), t)
    assert pred.shape == (2, 31)
    np.testing.assert_allclose(pred[0], 10.0 + 20.0 * t)
    np.testing.assert_allclose(pred[1], 50.0)


def test_validation_names_the_first_bad_size_field_in_one_pass() -> None:
    """speed, length and width are checked together; the error still names the first bad field."""
    objs = [
        ObjectState("a", s=10.0, d=ROAD.lane_center(0), speed=20.0, width=0.0),
        ObjectState("b", s=40.0, d=ROAD.lane_center(0), speed=-1.0),
    ]
    with pytest.raises(PlannerInputError) as err:
        validate_inputs(EGO, objs, ROAD)
    assert err.value.field == "objects[1].speed"
    objs[1] = ObjectState("b", s=40.0, d=ROAD.lane_center(0), speed=1.0, length=5e-324)
    with pytest.raises(PlannerInputError) as err:
        validate_inputs(EGO, objs, ROAD)
    assert err.value.field == "objects[0].width"
