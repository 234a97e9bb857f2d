"""Bad input raises PlannerInputError naming the field; nothing else escapes."""

from __future__ import annotations

import math

import pytest

from gapplanner import (
    EgoState,
    ObjectState,
    Planner,
    PlannerConfig,
    PlannerConfigError,
    PlannerInputError,
    StraightRoad,
)

PLANNER = Planner(PlannerConfig(), StraightRoad())
EGO = EgoState(s=0.0, d=4.8, speed=25.0)


@pytest.mark.parametrize(
    ("ego", "objects", "field"),
    [
        (EgoState(s=0.0, d=4.8, speed=math.nan), [], "ego.speed"),
        (EgoState(s=math.inf, d=4.8, speed=20.0), [], "ego.s"),
        (EgoState(s=0.0, d=4.8, speed=-1.0), [], "ego.speed"),
        (EgoState(s=0.0, d=99.0, speed=20.0), [], "ego.d"),
        (EGO, [ObjectState("a", s=math.nan, speed=20.0, lane=1)], "objects[0].s"),
        (EGO, [ObjectState("a", s=30.0, speed=-3.0, lane=1)], "objects[0].speed"),
        (EGO, [ObjectState("a", s=30.0, speed=20.0, lane=7)], "objects[0].lane"),
        (
            EGO,
            [ObjectState("a", s=30.0, speed=20.0, lane=1), ObjectState("b", s=32.0, speed=20.0, lane=1)],
            "objects[0]",
        ),
        (EGO, [ObjectState("a", s=1.0, speed=20.0, lane=1)], "objects[0]"),
    ],
)
def test_bad_input_raises_planner_input_error_naming_the_field(
    ego: EgoState, objects: list[ObjectState], field: str
) -> None:
    with pytest.raises(PlannerInputError) as info:
        PLANNER.plan(ego, objects)
    assert info.value.field == field


def test_wrong_types_raise_planner_input_error() -> None:
    with pytest.raises(PlannerInputError) as info:
        PLANNER.plan(EGO, [ObjectState("a", s=30.0, speed=20.0, lane=1)], previous_gap="gap")  # type: ignore[arg-type]
    assert info.value.field == "previous_gap"
    with pytest.raises(PlannerInputError) as info:
        PLANNER.plan_gap(EGO, [], ("lane", 1))  # type: ignore[arg-type]
    assert info.value.field == "gap_id"
    with pytest.raises(PlannerInputError) as info:
        PLANNER.plan("ego", [])  # type: ignore[arg-type]
    assert info.value.field == "ego"
    with pytest.raises(PlannerInputError):
        PLANNER.plan(EGO, ObjectState("a", s=30.0, speed=20.0, lane=1))  # type: ignore[arg-type]


def test_unknown_solver_name_raises_config_error() -> None:
    with pytest.raises(PlannerConfigError) as info:
        Planner(PlannerConfig(solver="no-such-solver"))
    assert info.value.field == "solver"


def test_unexpected_internal_failure_is_wrapped_as_planner_input_error() -> None:
    class Broken(StraightRoad):
        def lane_center(self, lane: int) -> float:
            raise ZeroDivisionError("boom")

    planner = Planner(PlannerConfig(), StraightRoad())
    planner.road = Broken()
    with pytest.raises(PlannerInputError):
        planner.plan(EGO, [])


def test_tracker_names_are_exported_from_the_package() -> None:
    import gapplanner
    from gapplanner import Detection, KalmanTracker, Track, TrackerConfig, tracking

    assert (Detection, KalmanTracker, Track, TrackerConfig) == (
        tracking.Detection,
        tracking.KalmanTracker,
        tracking.Track,
        tracking.TrackerConfig,
    )
    assert {"Detection", "KalmanTracker", "Track", "TrackerConfig"} <= set(gapplanner.__all__)
