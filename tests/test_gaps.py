"""Gap enumeration: coverage, identities, features."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gapplanner.config import PlannerConfig
from gapplanner.errors import PlannerInputError
from gapplanner.gaps import candidate_lanes, current_gap_id, enumerate_gaps, own_and_chosen_gap
from gapplanner.records import EgoState, Gap, GapFeatures, GapId, ObjectState
from gapplanner.road import StraightRoad
from gapplanner.validation import Scene, validate_inputs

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


# ---------------------------------------------------------------- the per-lane formulation
# Gap enumeration as written up to 0c0c0ce: per lane, the visible objects of that lane sorted
# by s with numpy. The one-sort enumeration of gapplanner.gaps must list the very same records.


def _per_lane_gaps(scene: Scene, config: PlannerConfig, previous_gap: GapId | None) -> tuple[Gap, ...]:
    ego = scene.ego
    sr = config.sensor_range
    lo, hi = ego.s - sr, ego.s + sr
    visible = np.abs(scene.s - ego.s) <= sr
    half = 0.5 * scene.length
    rear_all, front_all = (scene.s + half).tolist(), (scene.s - half).tolist()
    gaps = []
    for lane in candidate_lanes(scene.ego_lane, ROAD):
        idx = (visible & scene.in_lane[:, lane]).nonzero()[0]
        order = idx.take(scene.s.take(idx).argsort(kind="stable")).tolist()
        members: list[ObjectState | None] = [None, *(scene.objects[i] for i in order), None]
        rears = [lo, *(rear_all[i] for i in order)]
        fronts = [*(front_all[i] for i in order), hi]
        for k in range(len(order) + 1):
            follower, leader = members[k], members[k + 1]
            rear_s, front_s = rears[k], fronts[k]
            if front_s - rear_s <= 0.0:
                continue
            gap_id = GapId(
                lane, None if leader is None else leader.id, None if follower is None else follower.id
            )
            speed = config.desired_speed if leader is None else leader.speed
            features = GapFeatures(
                (0.5 * (rear_s + front_s) - ego.s) / sr,
                (speed - ego.speed) / config.desired_speed,
                lane - scene.ego_lane,
                (front_s - rear_s) / sr,
                0 if previous_gap is not None and gap_id == previous_gap else 1,
            )
            gaps.append(Gap(gap_id, lane, rear_s, front_s, speed, leader, follower, features))
    return tuple(gaps)


@settings(max_examples=100, deadline=None)
@given(
    ego_lane=st.integers(0, 2),
    placements=st.lists(
        st.tuples(
            st.floats(-120.0, 120.0),
            st.floats(-1.7, 1.7),
            st.integers(0, 2),
            st.sampled_from([4.0, 5.0, 12.0]),
            st.sampled_from([1.0, 1.8, 2.6]),
        ),
        max_size=40,
    ),
    chosen=st.integers(0, 1000),
    with_previous=st.booleans(),
)
def test_enumeration_equals_the_per_lane_formulation(
    ego_lane: int,
    placements: list[tuple[float, float, int, float, float]],
    chosen: int,
    with_previous: bool,
) -> None:
    """Equal records (objects, bounds, features) in the same order, vehicles straddling lanes
    and touching the sensor edge included; ``own_and_chosen_gap`` picks two of them."""
    ego = EgoState(s=3.0, d=ROAD.lane_center(ego_lane), speed=25.0)
    objs: list[ObjectState] = []
    for k, (ds, offset, lane, length, width) in enumerate(placements):
        candidate = ObjectState(f"v{k}", s=ego.s + ds, speed=20.0 + k % 7, length=length, width=width)
        candidate = dataclasses.replace(candidate, d=ROAD.lane_center(lane) + offset * (k % 3 == 0))
        try:
            validate_inputs(ego, [*objs, candidate], ROAD)
        except PlannerInputError:
            continue  # it would overlap a vehicle placed before
        objs.append(candidate)
    scene = validate_inputs(ego, objs, ROAD)
    reference = _per_lane_gaps(scene, CONFIG, None)
    assert enumerate_gaps(scene, ROAD, CONFIG) == reference
    gap_id = reference[chosen % len(reference)].id
    previous = gap_id if with_previous else None
    with_previous_ref = _per_lane_gaps(scene, CONFIG, previous)
    assert enumerate_gaps(scene, ROAD, CONFIG, previous) == with_previous_ref
    own, picked = own_and_chosen_gap(scene, ROAD, CONFIG, gap_id)
    by_id = {g.id: g for g in _per_lane_gaps(scene, CONFIG, gap_id)}
    assert picked == by_id[gap_id]
    own_id = current_gap_id(scene, reference)
    assert own == (None if own_id is None else by_id[own_id])
