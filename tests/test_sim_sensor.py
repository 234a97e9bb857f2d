"""The sensor: lane-only objects, body separation, the raw (tracker-off) path; one SUMO test of
snapshots with the raw sensor."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gapplanner import EgoState, ObjectState, StraightRoad
from sim.config import HighwayConfig, SensorConfig
from sim.errors import HighwayConfigError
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


# ----------------------------------------------------------------------------- raw detections

NOISE = SensorConfig(position_std=0.5, lateral_std=0.1, speed_std=0.3, dropout_prob=0.2)
RAW = SensorConfig(position_std=0.5, lateral_std=0.1, speed_std=0.3, dropout_prob=0.2, tracker=False)


SPEED = 20.0
"""Speed of the ego and of every vehicle of :func:`_traffic` [m/s]."""


def _traffic(t: float) -> tuple[EgoState, list[ObjectState]]:
    """The ego and 24 vehicles on 3 lanes, 20 m apart within 80 m of it, all at
    :data:`SPEED`, at time ``t`` [s] (never close enough to overlap under the noise of
    :data:`NOISE`, so ``separate`` moves none)."""
    shift = SPEED * t
    ego = EgoState(s=500.0 + shift, d=ROAD.lane_center(1), speed=SPEED)
    vehicles = [
        ObjectState(
            f"v{lane}_{k}",
            s=430.0 + 20.0 * k + 3.0 * lane + shift,
            speed=SPEED,
            d=ROAD.lane_center(lane),
        )
        for lane in range(3)
        for k in range(8)
    ]
    return ego, vehicles


def _frames(
    config: SensorConfig, seed: int, n_frames: int
) -> list[tuple[tuple[ObjectState, ...], dict[str, ObjectState]]]:
    """(what the planner gets, the truth by id) in ``n_frames`` frames of 0.2 s of :func:`_traffic`."""
    sensor = Sensor(config, 0.2, ROAD)
    out = []
    for k in range(n_frames):
        ego, truth = _traffic(0.2 * k)
        seen = sensor.reset(seed, ego, truth, 0.0) if k == 0 else sensor.perceive(ego, truth, 0.2 * k)
        out.append((seen, {o.id: o for o in truth}))
    return out


def test_tracker_off_gives_no_tracker_and_raw_detections() -> None:
    raw = Sensor(RAW, 0.2, ROAD)
    assert raw.tracker is None and raw.raw
    tracked = Sensor(NOISE, 0.2, ROAD)
    assert tracked.tracker is not None and not tracked.raw
    # Without noise the flag changes nothing: ground truth either way.
    ego, truth = _traffic(0.0)
    for flag in (True, False):
        clean = Sensor(SensorConfig(tracker=flag), 0.2, ROAD)
        assert clean.tracker is None and not clean.raw
        assert clean.reset(1, ego, truth, 0.0) == tuple(truth)
        assert clean.perceive(ego, truth, 0.2) == tuple(truth)


def test_raw_noise_stream_is_deterministic_per_seed() -> None:
    assert _frames(RAW, 7, 5) == _frames(RAW, 7, 5)
    assert _frames(RAW, 7, 5) != _frames(RAW, 8, 5)


def test_raw_detections_differ_from_truth_by_the_configured_noise() -> None:
    errors: list[tuple[float, float, float]] = []
    for frame, truth in _frames(RAW, 3, 200):
        for o in frame:
            t = truth[o.id]
            assert o.d is not None and o.lat_speed == 0.0 and (o.length, o.width) == (t.length, t.width)
            errors.append((o.s - t.s, o.d - float(t.d or 0.0), o.speed - t.speed))
    e = np.array(errors)
    n = e.shape[0]
    assert n > 3000
    std = np.array([RAW.position_std, RAW.lateral_std, RAW.speed_std])
    # Sample std within 5 % (its standard error is ~1.3 % at n > 3000), means within 4 SE.
    np.testing.assert_allclose(e.std(axis=0), std, rtol=0.05)
    assert np.all(np.abs(e.mean(axis=0)) < 4.0 * std / np.sqrt(n))


def test_raw_detections_drop_objects_at_the_configured_rate() -> None:
    frames = [f for f, _ in _frames(RAW, 11, 200)]
    shown = sum(len(f) for f in frames)
    total = 24 * len(frames)
    missed = 1.0 - shown / total
    se = np.sqrt(RAW.dropout_prob * (1.0 - RAW.dropout_prob) / total)
    assert abs(missed - RAW.dropout_prob) < 4.0 * se
    # A dropped object is simply missing from that frame: the frames differ in their ids.
    assert len({tuple(sorted(o.id for o in f)) for f in frames}) > 1


def test_the_tracker_smooths_what_the_raw_path_passes_on() -> None:
    """Tracks settle closer to the truth than raw detections, and the tracker keeps a dropped
    object (coasting) where the raw path loses it."""

    def settled(config: SensorConfig) -> tuple[float, float]:
        frames = _frames(config, 5, 60)[20:]
        rms = np.sqrt(np.mean([(o.s - truth[o.id].s) ** 2 for f, truth in frames for o in f]))
        return float(rms), float(np.mean([len(f) for f, _ in frames]))

    (rms_tracked, n_tracked), (rms_raw, n_raw) = settled(NOISE), settled(RAW)
    assert rms_tracked < 0.7 * rms_raw
    assert n_tracked > n_raw


def test_sensor_tracker_must_be_a_bool() -> None:
    with pytest.raises(HighwayConfigError, match=r"sensor\.tracker"):
        SensorConfig(tracker=1)  # type: ignore[arg-type]
    with pytest.raises(HighwayConfigError, match=r"sensor\.tracker"):
        HighwayConfig.from_dict({"sensor": {"tracker": "off"}})
    assert HighwayConfig.from_dict({"sensor": {"tracker": False}}).sensor.tracker is False


@pytest.mark.sumo
def test_snapshots_restore_the_raw_sensor() -> None:
    """An env snapshot with the tracker off: the same noise stream after each restore."""
    import libsumo

    from sim.env import HighwayEnv
    from sim.scenarios import random

    if libsumo.simulation.isLoaded():
        libsumo.close()
    env = HighwayEnv(HighwayConfig(episode_duration=8.0, sensor=RAW))
    try:
        obs, _ = env.reset(options={"scenario": random(40, 4)})
        assert env.sensor.tracker is None
        obs, *_ = env.step(int(np.flatnonzero(obs["action_mask"])[0]))
        snap = env.snapshot()
        action = int(np.flatnonzero(obs["action_mask"])[0])
        outcomes = []
        for _ in range(2):
            restored = env.restore(snap)
            assert all(np.array_equal(restored[k], obs[k]) for k in obs)
            _, reward, *_ = env.step(action)
            outcomes.append((env._objects, reward, env.metrics.summary()))
        assert outcomes[0] == outcomes[1]
    finally:
        env.close()


def test_measured_bodies_stay_on_the_road_under_any_noise() -> None:
    """Lateral noise far beyond a lane never puts a detection or a track off the road (the
    planner would reject it): every perceived centre keeps the body within the road's edges."""
    road = StraightRoad()
    width = road.n_lanes * road.lane_width
    ego = EgoState(s=0.0, d=road.lane_center(1), speed=25.0)
    truth = [
        ObjectState(id=f"v{i}", s=15.0 * (i - 3), speed=25.0, d=road.lane_center(i % road.n_lanes))
        for i in range(8)
        if i != 3
    ]
    for tracker in (True, False):
        sensor = Sensor(SensorConfig(position_std=0.5, lateral_std=3.0, tracker=tracker), 0.2, road)
        sensor.reset(4, ego, truth, 0.0)
        for k in range(1, 30):
            t = 0.2 * k
            moved = [dataclasses.replace(o, s=o.s + 25.0 * t) for o in truth]
            ego_t = dataclasses.replace(ego, s=25.0 * t)
            for obj in sensor.perceive(ego_t, moved, t):
                assert obj.d is not None and 0.5 * obj.width <= obj.d <= width - 0.5 * obj.width
