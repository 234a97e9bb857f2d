"""Gap enumeration: coverage, identities, features."""

from __future__ import annotations

import itertools

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gapplanner.config import PlannerConfig
from gapplanner.gaps import candidate_lanes, current_gap_id, enumerate_gaps
from gapplanner.records import EgoState, GapId, ObjectState
from gapplanner.road import StraightRoad
from gapplanner.validation import validate_inputs

ROAD = StraightRoad(n_lanes=3, lane_width=3.2)
CONFIG = PlannerConfig()


def _ego(lane: int = 1, s: float = 100.0, speed: float = 25.0) -> EgoState:
    return EgoState(s=s, d=ROAD.lane_center(lane), speed=speed)


def test_empty_road_gives_one_open_gap_per_candidate_lane() -> None:
    scene = validate_inputs(_ego(lane=1), [], ROAD)
    gaps = enumerate_gaps(scene, ROAD, CONFIG)
    assert [g.id for g in gaps] == [GapId(lane, None, None) for lane in (0, 1, 2)]
    assert all(g.length == pytest.approx(2 * CONFIG.sensor_range) for g in gaps)


def test_edge_lane_has_only_one_neighbour() -> None:
    assert candidate_lanes(0, ROAD) == (0, 1)
    assert candidate_lanes(2, ROAD) == (1, 2)


def test_gaps_between_consecutive_vehicles_with_open_ends() -> None:
    objs = [ObjectState("a", 130.0, 20.0, lane=1), ObjectState("b", 70.0, 25.0, lane=1)]
    scene = validate_inputs(_ego(), objs, ROAD)
    lane1 = [g for g in enumerate_gaps(scene, ROAD, CONFIG) if g.lane == 1]
    assert [g.id for g in lane1] == [GapId(1, "b", None), GapId(1, "a", "b"), GapId(1, None, "a")]
    middle = lane1[1]
    assert middle.rear_s == pytest.approx(72.5) and middle.front_s == pytest.approx(127.5)
    assert middle.speed == 20.0  # moves with its leader
    assert current_gap_id(scene, enumerate_gaps(scene, ROAD, CONFIG)) == GapId(1, "a", "b")


def test_features_follow_the_paper_definitions() -> None:
    objs = [ObjectState("a", 150.0, 20.0, lane=2), ObjectState("b", 110.0, 25.0, lane=2)]
    scene = validate_inputs(_ego(speed=25.0), objs, ROAD)
    gap = next(g for g in enumerate_gaps(scene, ROAD, CONFIG) if g.id == GapId(2, "a", "b"))
    f = gap.features
    assert f.rel_distance == pytest.approx((130.0 - 100.0) / 80.0)
    assert f.rel_velocity == pytest.approx((20.0 - 25.0) / 30.0)
    assert f.rel_lane == 1
    assert f.length == pytest.approx(35.0 / 80.0)
    assert f.association == 1
    again = enumerate_gaps(scene, ROAD, CONFIG, previous_gap=GapId(2, "a", "b"))
    assert next(g for g in again if g.id == GapId(2, "a", "b")).features.association == 0


def test_vehicles_outside_sensor_range_are_ignored() -> None:
    objs = [ObjectState("far", 100.0 + CONFIG.sensor_range + 5.0, 20.0, lane=1)]
    scene = validate_inputs(_ego(), objs, ROAD)
    assert [g.id for g in enumerate_gaps(scene, ROAD, CONFIG) if g.lane == 1] == [GapId(1, None, None)]


def test_vehicle_straddling_two_lanes_bounds_gaps_in_both() -> None:
    boundary = ROAD.lane_width * 2.0  # between lanes 1 and 2
    objs = [ObjectState("x", 140.0, 25.0, d=boundary - 0.2)]
    scene = validate_inputs(_ego(), objs, ROAD)
    ids = {g.id for g in enumerate_gaps(scene, ROAD, CONFIG)}
    assert GapId(1, "x", None) in ids and GapId(2, "x", None) in ids


@settings(max_examples=60, deadline=None)
@given(
    positions=st.lists(st.floats(min_value=0.0, max_value=400.0), min_size=0, max_size=30, unique=True),
    lanes=st.lists(st.integers(min_value=0, max_value=2), min_size=30, max_size=30),
)
def test_gaps_tile_each_lane_without_overlap(positions: list[float], lanes: list[int]) -> None:
    """Per lane, gaps are disjoint, ordered, positive, and their ids are unique."""
    objs = []
    occupied: dict[int, list[float]] = {0: [], 1: [], 2: []}
    for k, s in enumerate(positions):
        lane = lanes[k]
        if any(abs(s - o) < 5.5 for o in occupied[lane]) or (lane == 1 and abs(s - 200.0) < 5.5):
            continue
        occupied[lane].append(s)
        objs.append(ObjectState(f"v{k}", s, 20.0, lane=lane))
    scene = validate_inputs(_ego(s=200.0), objs, ROAD)
    gaps = enumerate_gaps(scene, ROAD, CONFIG)
    assert len({g.id for g in gaps}) == len(gaps)
    for lane in (0, 1, 2):
        in_lane = [g for g in gaps if g.lane == lane]
        assert all(g.length > 0 for g in in_lane)
        for a, b in itertools.pairwise(in_lane):
            assert a.front_s <= b.rear_s
            assert a.id.leader == b.id.follower
