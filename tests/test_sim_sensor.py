"""Sensor and body separation on objects given only by their lane (no SUMO needed)."""

from __future__ import annotations

import pytest

from gapplanner import EgoState, ObjectState, StraightRoad
from sim.config import SensorConfig
from sim.sensor import Sensor, lateral_offset, separate

ROAD = StraightRoad()


def test_lateral_offset_of_a_lane_only_object_is_its_lane_centre() -> None:
    assert lateral_offset(ObjectState("a", s=0.0, speed=1.0, lane=2), ROAD) == ROAD.lane_center(2)
    assert lateral_offset(ObjectState("b", s=0.0, speed=1.0, d=1.0, lane=2), ROAD) == 1.0
    with pytest.raises(ValueError, match="neither d nor lane"):
        lateral_offset(ObjectState("c", s=0.0, speed=1.0), ROAD)


def test_separate_places_lane_only_objects_on_their_lane_centre() -> None:
    ego = EgoState(s=100.0, d=ROAD.lane_center(1), speed=20.0)
    inside = ObjectState("x", s=103.0, speed=20.0, lane=1)  # overlaps the ego on its lane
    beside = ObjectState("y", s=100.0, speed=20.0, lane=0)  # next lane: no overlap
    out = separate(ego, [inside, beside], ROAD)
    # (Taken at d = 0, "x" would not overlap the ego and would be left inside it.)
    assert out[0].s == pytest.approx(ego.s + 0.5 * (ego.length + inside.length) + 0.05)
    assert out[0].lane == 1 and out[0].d is None
    assert out[1] is beside


def test_noisy_sensor_tracks_lane_only_objects_on_their_lane() -> None:
    sensor = Sensor(SensorConfig(position_std=0.2, lateral_std=0.05, speed_std=0.1), 0.2, ROAD)
    ego = EgoState(s=100.0, d=ROAD.lane_center(1), speed=20.0)
    truth = [ObjectState("l", s=130.0, speed=20.0, lane=2), ObjectState("r", s=70.0, speed=20.0, lane=0)]
    tracks = {t.id: t for t in sensor.reset(3, ego, truth, 0.0)}
    assert set(tracks) == {"l", "r"}
    for sid, lane in (("l", 2), ("r", 0)):
        d = tracks[sid].d
        assert d is not None and abs(d - ROAD.lane_center(lane)) < 0.3
