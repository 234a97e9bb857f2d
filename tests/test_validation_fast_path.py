"""The compiled fast path of input validation decides exactly as the precise path.

:func:`gapplanner.validation.validate_inputs` first tries ``_checked_plain_scene`` (plain
floats on a straight road, one compiled pass) and falls back to ``_checked_scene`` (object by
object, naming the error). For any input, valid or not, the fast path must return either
``None`` or the very scene the precise path returns, and ``None`` whenever the precise path
raises; for valid plain input it must not give up. The ego's fast check likewise agrees with
the field-by-field one.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from gapplanner.config import MAX_ACCEL, MAX_OBJECT_LENGTH, MAX_SPEED, MAX_VEHICLE_SIZE
from gapplanner.errors import PlannerInputError
from gapplanner.records import EgoState, ObjectState
from gapplanner.road import StraightRoad
from gapplanner.validation import (
    MAX_ABS_S,
    Scene,
    _checked_plain_scene,
    _checked_scene,
    _ego_lane,
    checked_ego,
    validate_inputs,
)

EDGES = (math.nan, math.inf, -math.inf, -0.0, 0.0, 5e-324, -5e-324, 1e-300)
"""Values at or beyond the edges of every check."""


def numbers(lo: float, hi: float, *edges: float) -> st.SearchStrategy[float]:
    """Floats in [lo, hi], the ends themselves, their neighbours, and the :data:`EDGES`."""
    near = (lo, hi, math.nextafter(lo, -math.inf), math.nextafter(hi, math.inf), *edges, *EDGES)
    return st.one_of(st.floats(lo, hi), st.sampled_from(near))


def roads() -> st.SearchStrategy[StraightRoad]:
    return st.builds(StraightRoad, st.integers(1, 4), st.sampled_from([3.2, 3.5, 4, 2.0]))


@st.composite
def objects(draw: st.DrawFn, road: StraightRoad, n: int, mostly_valid: bool) -> list[ObjectState]:
    out = []
    ids = draw(st.lists(st.sampled_from(["a", "b", "c", "d", "", "e", "f"]), min_size=n, max_size=n))
    for i in range(n):
        oid = f"v{i}" if mostly_valid else ids[i]
        if mostly_valid:
            out.append(
                ObjectState(
                    oid,
                    s=draw(st.sampled_from([-1.0, 1.0])) * (30.0 + 25.0 * i + draw(st.floats(0.0, 5.0))),
                    speed=draw(st.floats(0.0, 40.0)),
                    length=draw(st.floats(3.0, 15.0)),
                    width=draw(st.floats(1.0, 3.0)),
                    d=draw(st.floats(0.0, road.width)),
                    lat_speed=draw(st.sampled_from([0.0, 0.5, -1.2])),
                )
            )
            continue
        out.append(
            ObjectState(
                oid,
                s=draw(numbers(-MAX_ABS_S, MAX_ABS_S, -20.0, 20.0)),
                speed=draw(numbers(0.0, MAX_SPEED, -1.0, 20.0)),
                length=draw(numbers(0.0, MAX_OBJECT_LENGTH, 5.0, 30.0)),
                width=draw(numbers(0.0, MAX_VEHICLE_SIZE, 1.8, -1.0)),
                d=draw(st.one_of(numbers(0.0, road.width, 1.6, 4.8), st.none())),
                lane=draw(st.one_of(st.none(), st.none(), st.integers(-1, road.n_lanes))),
                lat_speed=draw(numbers(-MAX_SPEED, MAX_SPEED, 0.0)),
            )
        )
    return out


def assert_same_scene(got: Scene, want: Scene) -> None:
    assert got.ego == want.ego
    assert got.ego_lane == want.ego_lane
    assert got.objects == want.objects
    assert got.ids == want.ids
    for name in ("s", "d", "speed", "length", "width", "lat_speed", "lane", "in_lane"):
        a, b = getattr(got, name), getattr(want, name)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        np.testing.assert_array_equal(a, b, err_msg=name)


@settings(max_examples=150, deadline=None)
@given(data=st.data(), road=roads(), n=st.integers(0, 10), mostly_valid=st.booleans())
def test_fast_path_returns_the_precise_scene_or_gives_up(
    data: st.DataObject, road: StraightRoad, n: int, mostly_valid: bool
) -> None:
    ego = EgoState(s=0.0, d=data.draw(st.floats(0.0, road.width)), speed=20.0)
    ego_lane = _ego_lane(ego, road)
    objs = tuple(data.draw(objects(road, n, mostly_valid)))
    margin = data.draw(st.sampled_from([0.0, 0.1, 0.5]))
    fast = _checked_plain_scene(ego, ego_lane, objs, road, margin)
    try:
        precise = _checked_scene(ego, ego_lane, objs, road, margin)
    except PlannerInputError:
        assert fast is None
        return
    plain = all(type(o.d) is float and o.lane is None for o in objs)
    if plain:
        assert fast is not None  # valid plain input takes the fast path
    if fast is not None:
        event("fast path taken")
        assert_same_scene(fast, precise)


def test_fast_path_finds_the_overlaps_of_the_precise_path() -> None:
    """Bodies touching exactly do not overlap; a hair closer they do, the ego's included."""
    road = StraightRoad()
    ego = EgoState(s=0.0, d=road.lane_center(1), speed=20.0)
    lane = road.lane_center(1)
    for s, expect_overlap in ((5.0, False), (math.nextafter(5.0, 0.0), True), (-5.0, False)):
        objs = (ObjectState("a", s=s, speed=20.0, d=lane),)
        fast = _checked_plain_scene(ego, 1, objs, road, 0.1)
        assert (fast is None) is expect_overlap
    pair = (ObjectState("a", s=50.0, speed=20.0, d=lane), ObjectState("b", s=54.0, speed=20.0, d=lane + 1.7))
    assert _checked_plain_scene(ego, 1, pair, road, 0.1) is None
    with pytest.raises(PlannerInputError, match="'a' overlaps objects\\[1\\]"):
        validate_inputs(ego, pair, road)


def test_fast_path_judges_no_field_by_its_value() -> None:
    """Only the types decide whether the fast path runs: an array in ``lane`` (whose ``== None``
    is an array) still gets the precise path's error naming the field."""
    road = StraightRoad()
    ego = EgoState(s=0.0, d=road.lane_center(1), speed=20.0)
    odd = ObjectState("a", s=40.0, speed=20.0, d=4.8, lane=np.array([1, 2]))  # type: ignore[arg-type]
    assert _checked_plain_scene(ego, 1, (odd,), road, 0.1) is None
    with pytest.raises(PlannerInputError) as err:
        validate_inputs(ego, (odd,), road)
    assert err.value.field == "objects[0].lane"


def test_fast_path_gives_up_on_exotic_input() -> None:
    """Ints, numpy scalars, lanes and curved roads are the precise path's, which keeps its types."""
    road = StraightRoad()
    ego = EgoState(s=0.0, d=road.lane_center(1), speed=20.0)
    for obj in (
        ObjectState("a", s=40, speed=20.0, d=4.8),
        ObjectState("a", s=np.float64(40.0), speed=20.0, d=4.8),
        ObjectState("a", s=40.0, speed=20.0, lane=1),
        ObjectState("a", s=40.0, speed=20.0, d=4.8, lane=1),
    ):
        assert _checked_plain_scene(ego, 1, (obj,), road, 0.1) is None
        scene = validate_inputs(ego, (obj,), road)
        assert scene.s.tolist() == [40.0]
        assert type(scene.objects[0].s) in (float, int)


@settings(max_examples=250, deadline=None)
@given(
    s=numbers(-MAX_ABS_S, MAX_ABS_S, 12.0),
    d=numbers(-5.0, 20.0, 4.8),
    speed=numbers(0.0, MAX_SPEED, 20.0),
    accel=numbers(-MAX_ACCEL, MAX_ACCEL, 0.0),
    lat_speed=numbers(-MAX_SPEED, MAX_SPEED, 0.0),
    lat_accel=numbers(-MAX_ACCEL, MAX_ACCEL, 0.0),
    length=numbers(0.0, MAX_VEHICLE_SIZE, 5.0),
    width=numbers(0.0, MAX_VEHICLE_SIZE, 1.8),
)
def test_fast_ego_check_agrees_with_the_field_by_field_check(
    s: float,
    d: float,
    speed: float,
    accel: float,
    lat_speed: float,
    lat_accel: float,
    length: float,
    width: float,
) -> None:
    """Plain floats (the fast check) and the same numbers as numpy scalars (the field-by-field
    check) give the same ego or an error on the same field."""
    values = (s, d, speed, accel, lat_speed, lat_accel, length, width)
    plain = EgoState(*values)
    exotic = EgoState(*map(np.float64, values))
    try:
        want = checked_ego(exotic)
    except PlannerInputError as exc:
        with pytest.raises(PlannerInputError) as got:
            checked_ego(plain)
        assert got.value.field == exc.field
        return
    assert checked_ego(plain) == want
