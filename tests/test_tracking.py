"""Tests of the Kalman tracker (gapplanner.tracking)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gapplanner.errors import PlannerConfigError, PlannerInputError
from gapplanner.records import ObjectState
from gapplanner.tracking import Detection, KalmanTracker, Track, TrackerConfig

DT = 0.2
LANE = 3.2


@dataclass
class _Errors:
    filt_s: float
    filt_v: float
    filt_d: float
    raw_s: float
    raw_v: float
    raw_d: float


def _rms(x: list[float]) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def simulate_noisy_vehicle(seed: int = 0, n_steps: int = 300) -> _Errors:
    """One vehicle: 25 m/s, accelerating gently (0.3 m/s^2) during steps 100..199, then constant.

    Noise std 0.5 m on s and d and 0.5 m/s on speed, dt 0.2 s. Errors over every step at
    which the track is confirmed.
    """
    rng = np.random.default_rng(seed)
    tracker = KalmanTracker(TrackerConfig())
    s, v, d = 0.0, 25.0, 1.5 * LANE
    fs, fv, fd, rs, rv, rd = [], [], [], [], [], []
    for k in range(n_steps):
        a = 0.3 if 100 <= k < 200 else 0.0
        if k > 0:
            s += v * DT + 0.5 * a * DT * DT
            v += a * DT
        zs, zv, zd = s + rng.normal(0, 0.5), v + rng.normal(0, 0.5), d + rng.normal(0, 0.5)
        out = tracker.update([Detection(zs, zd, speed=zv)], t=k * DT)
        if out:
            (obj,) = out
            fs.append(obj.s - s)
            fv.append(obj.speed - v)
            assert obj.d is not None
            fd.append(obj.d - d)
            rs.append(zs - s)
            rv.append(zv - v)
            rd.append(zd - d)
    assert len(fs) >= n_steps - 3
    return _Errors(_rms(fs), _rms(fv), _rms(fd), _rms(rs), _rms(rv), _rms(rd))


def test_filtered_errors_are_well_below_raw_measurement_errors() -> None:
    # Measured (docs/tracking.md): position 0.35x, speed 0.41x, lateral 0.47x of the raw RMS.
    e = simulate_noisy_vehicle(seed=0)
    assert e.filt_s < 0.6 * e.raw_s
    assert e.filt_v < 0.6 * e.raw_v
    assert e.filt_d < 0.7 * e.raw_d


def test_a_known_sensor_id_updates_its_track_even_when_another_track_is_nearer() -> None:
    tracker = KalmanTracker(TrackerConfig(confirmation_hits=1))
    out = tracker.update(
        [Detection(50.0, 1.6, 25.0, sensor_id="a"), Detection(50.0, 4.8, 25.0, sensor_id="b")],
        t=0.0,
    )
    assert [o.id for o in out] == ["a", "b"]
    before_b = {tr.id: tr for tr in tracker.tracks}["b"].mean.copy()
    # "a" is reported right where "b" is; "b" is not reported at all.
    out = tracker.update([Detection(55.0, 4.7, 25.0, sensor_id="a")], t=DT)
    tracks = {tr.id: tr for tr in tracker.tracks}
    assert tracks["a"].hits == 2 and tracks["a"].misses == 0
    assert tracks["b"].hits == 1 and tracks["b"].misses == 1
    assert tracks["a"].mean[2] > 3.0  # pulled toward the reported d
    # "b" only coasted: constant-velocity prediction of its previous state.
    np.testing.assert_allclose(tracks["b"].mean[0], before_b[0] + DT * before_b[1])
    np.testing.assert_allclose(tracks["b"].mean[2], before_b[2] + DT * before_b[3])
    assert {o.id for o in out} == {"a", "b"}


def test_an_unknown_sensor_id_gives_a_new_track_named_by_that_id() -> None:
    tracker = KalmanTracker(TrackerConfig(confirmation_hits=2))
    tracker.update([Detection(10.0, 1.6, 20.0, sensor_id="veh7")], t=0.0)
    out = tracker.update([Detection(14.0, 1.6, 20.0, sensor_id="veh7")], t=DT)
    assert [o.id for o in out] == ["veh7"]


def _two_vehicle_scene(overtake: bool, seed: int) -> None:
    """Two vehicles without ids in adjacent lanes; detections shuffled every step."""
    rng = np.random.default_rng(seed)
    tracker = KalmanTracker(TrackerConfig())
    # vehicle A: right lane; vehicle B: middle lane, starts 15 m behind and overtakes if asked.
    sa, va, da = 100.0, 25.0, 0.5 * LANE
    sb, vb, db = 85.0 if overtake else 100.0, 30.0 if overtake else 25.0, 1.5 * LANE
    owner: dict[str, str] = {}
    for k in range(150):  # 30 s: B passes A around t = 3 s
        if k > 0:
            sa += va * DT
            sb += vb * DT
        dets = [
            ("A", Detection(sa + rng.normal(0, 0.5), da + rng.normal(0, 0.3))),
            ("B", Detection(sb + rng.normal(0, 0.5), db + rng.normal(0, 0.3))),
        ]
        order = rng.permutation(2)
        out = tracker.update([dets[i][1] for i in order], t=k * DT)
        if k < 5:
            continue
        assert len(out) == 2
        for obj in out:
            assert obj.d is not None
            truth = "A" if abs(obj.d - da) < abs(obj.d - db) else "B"
            assert owner.setdefault(obj.id, truth) == truth  # a track never switches vehicle
            true_s, true_v = (sa, va) if truth == "A" else (sb, vb)
            assert abs(obj.s - true_s) < 2.0
            if k > 20:
                assert abs(obj.speed - true_v) < 1.5
    assert sorted(owner.values()) == ["A", "B"]
    assert tracker.rejected == 0


def test_nearest_neighbour_keeps_identities_of_a_vehicle_overtaking_another() -> None:
    _two_vehicle_scene(overtake=True, seed=1)


def test_nearest_neighbour_keeps_identities_of_two_parallel_vehicles() -> None:
    _two_vehicle_scene(overtake=False, seed=2)


def test_track_is_born_tentative_confirmed_after_m_hits_and_deleted_after_k_misses() -> None:
    m, k = 3, 4
    tracker = KalmanTracker(TrackerConfig(confirmation_hits=m, deletion_misses=k))
    t = 0.0
    for hit in range(1, m):
        assert tracker.update([Detection(20.0 + 25.0 * t, 1.6, 25.0)], t=t) == ()
        assert len(tracker.tracks) == 1 and not tracker.tracks[0].confirmed
        assert tracker.tracks[0].hits == hit
        t += DT
    out = tracker.update([Detection(20.0 + 25.0 * t, 1.6, 25.0)], t=t)
    assert len(out) == 1 and tracker.tracks[0].confirmed
    track_id = out[0].id
    for miss in range(1, k):
        t += DT
        out = tracker.update([], t=t)
        assert [o.id for o in out] == [track_id]  # coasting
        assert tracker.tracks[0].misses == miss
    t += DT
    assert tracker.update([], t=t) == ()
    assert tracker.tracks == ()


def test_tentative_track_dies_at_its_first_miss() -> None:
    tracker = KalmanTracker(TrackerConfig(confirmation_hits=3))
    tracker.update([Detection(20.0, 1.6, 25.0)], t=0.0)
    tracker.update([], t=DT)
    assert tracker.tracks == ()


def test_confirmed_track_is_deleted_after_max_coast_time() -> None:
    tracker = KalmanTracker(TrackerConfig(confirmation_hits=1, deletion_misses=100, max_coast_time=1.0))
    tracker.update([Detection(20.0, 1.6, 25.0)], t=0.0)
    assert len(tracker.update([], t=0.9)) == 1
    assert tracker.update([], t=1.1) == ()


def test_a_detection_outside_the_gate_births_a_new_track_and_the_old_one_coasts() -> None:
    tracker = KalmanTracker(TrackerConfig(confirmation_hits=1))
    tracker.update([Detection(20.0, 1.6, 25.0)], t=0.0)
    tracker.update([Detection(80.0, 1.6, 25.0)], t=DT)  # 55 m off the prediction
    old, new = tracker.tracks
    assert old.misses == 1 and old.mean[0] == pytest.approx(25.0)
    assert new.hits == 1 and new.mean[0] == pytest.approx(80.0)
    assert old.id != new.id


def _state(tracker: KalmanTracker) -> list[tuple[str, np.ndarray, np.ndarray]]:
    return [(tr.id, tr.mean.copy(), tr.covariance.copy()) for tr in tracker.tracks]


@pytest.mark.parametrize(
    "bad",
    [
        Detection(math.nan, 1.6, 25.0),
        Detection(30.0, math.inf, 25.0),
        Detection(30.0, 1.6, math.nan),
        Detection(30.0, 1.6, 25.0, length=math.nan),
        Detection(30.0, 1.6, 25.0, width=-1.0),
        Detection(30.0, 1.6, 25.0, sensor_id="x", length=math.inf),
    ],
)
def test_nan_detection_is_rejected_counted_and_leaves_the_state_unchanged(bad: Detection) -> None:
    def fresh() -> KalmanTracker:
        tr = KalmanTracker(TrackerConfig(confirmation_hits=1))
        tr.update([Detection(20.0, 1.6, 25.0, sensor_id="x"), Detection(40.0, 4.8, 25.0)], t=0.0)
        return tr

    # Same time: nothing but the rejected detection -> mean and covariance bit-identical.
    tracker = fresh()
    before = _state(tracker)
    tracker.update([bad], t=0.0)
    assert tracker.rejected == 1
    after = _state(tracker)
    assert [a[0] for a in after] == [b[0] for b in before]
    for (_, m0, p0), (_, m1, p1) in zip(before, after, strict=True):
        assert np.array_equal(m0, m1) and np.array_equal(p0, p1)

    # Later time, with good detections beside it: the same result as without it.
    good = [Detection(25.1, 1.7, 25.2, sensor_id="x"), Detection(45.2, 4.7, 24.9)]
    with_bad, without = fresh(), fresh()
    out1 = with_bad.update([good[0], bad, good[1]], t=DT)
    out2 = without.update(good, t=DT)
    assert out1 == out2
    assert with_bad.rejected == 1 and without.rejected == 0
    for (i1, m1, p1), (i2, m2, p2) in zip(_state(with_bad), _state(without), strict=True):
        assert i1 == i2 and np.array_equal(m1, m2) and np.array_equal(p1, p2)


def test_a_sensor_id_repeated_in_one_call_is_rejected() -> None:
    tracker = KalmanTracker(TrackerConfig(confirmation_hits=1))
    out = tracker.update([Detection(20.0, 1.6, sensor_id="a"), Detection(60.0, 1.6, sensor_id="a")], t=0.0)
    assert [o.id for o in out] == ["a"] and out[0].s == 20.0
    assert tracker.rejected == 1


def test_time_going_backwards_raises_input_error_naming_t() -> None:
    tracker = KalmanTracker()
    tracker.update([Detection(20.0, 1.6)], t=1.0)
    tracker.update([Detection(20.0, 1.6)], t=1.0)  # same time is fine
    with pytest.raises(PlannerInputError) as err:
        tracker.update([Detection(20.0, 1.6)], t=0.8)
    assert err.value.field == "t"
    with pytest.raises(PlannerInputError) as err:
        tracker.update([], t=math.nan)
    assert err.value.field == "t"
    assert tracker.time == 1.0


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("accel_std", 0.0),
        ("lat_accel_std", -1.0),
        ("position_std", math.nan),
        ("lateral_std", 0.0),
        ("speed_std", math.inf),
        ("initial_speed_std", 0.0),
        ("initial_lat_speed_std", -0.1),
        ("gate_probability", 1.0),
        ("gate_probability", 0.0),
        ("confirmation_hits", 0),
        ("confirmation_hits", 2.5),
        ("deletion_misses", 0),
        ("deletion_misses", True),
        ("max_coast_time", 0.0),
    ],
)
def test_bad_config_raises_config_error_naming_the_field(field: str, value: object) -> None:
    with pytest.raises(PlannerConfigError) as err:
        TrackerConfig(**{field: value})  # type: ignore[arg-type]
    assert err.value.field == field


def test_gate_threshold_is_the_chi2_quantile() -> None:
    cfg = TrackerConfig(gate_probability=0.99)
    assert cfg.gate_threshold(2) == pytest.approx(9.2103, abs=1e-3)
    assert cfg.gate_threshold(3) == pytest.approx(11.3449, abs=1e-3)


def test_output_is_object_state_with_speed_clipped_at_zero_and_size_from_detection() -> None:
    tracker = KalmanTracker(TrackerConfig(confirmation_hits=1))
    (obj,) = tracker.update([Detection(5.0, 1.6, speed=-0.4, length=4.2, width=1.7)], t=0.0)
    assert isinstance(obj, ObjectState)
    assert obj.speed == 0.0 and obj.length == 4.2 and obj.width == 1.7 and obj.d == 1.6
    (track,) = tracker.tracks
    assert isinstance(track, Track)
    assert track.mean.shape == (4,) and track.covariance.shape == (4, 4)
    assert track.mean[1] == pytest.approx(-0.4)
    assert track.to_object_state() == obj
    with pytest.raises(ValueError):
        track.mean[0] = 1.0  # snapshots are read-only


def test_same_inputs_give_identical_tracks() -> None:
    a, b = simulate_noisy_vehicle(seed=5, n_steps=60), simulate_noisy_vehicle(seed=5, n_steps=60)
    assert a == b


_finite = st.floats(-200.0, 200.0, allow_nan=False)
_detection = st.builds(
    Detection,
    s=st.one_of(_finite, st.just(math.nan), st.just(math.inf)),
    d=st.floats(-2.0, 12.0, allow_nan=False),
    speed=st.one_of(st.none(), st.floats(-5.0, 50.0, allow_nan=False)),
    sensor_id=st.one_of(st.none(), st.sampled_from(["a", "b", "c"])),
    length=st.floats(0.5, 20.0),
    width=st.floats(0.5, 3.0),
)
_frame = st.tuples(st.sampled_from([0.0, 0.01, 0.2, 0.5, 3.0]), st.lists(_detection, max_size=6))


@settings(max_examples=60, deadline=None)
@given(frames=st.lists(_frame, min_size=1, max_size=25), hits=st.integers(1, 3))
def test_covariance_stays_symmetric_positive_semidefinite(
    frames: list[tuple[float, list[Detection]]], hits: int
) -> None:
    tracker = KalmanTracker(TrackerConfig(confirmation_hits=hits, deletion_misses=3))
    t = 0.0
    for dt, dets in frames:
        t += dt
        out = tracker.update(dets, t=t)
        for tr in tracker.tracks:
            P = tr.covariance
            assert np.all(np.isfinite(tr.mean)) and np.all(np.isfinite(P))
            assert np.array_equal(P, P.T)
            assert np.linalg.eigvalsh(P).min() >= -1e-9 * max(1.0, float(np.abs(P).max()))
        assert all(o.speed >= 0.0 for o in out)
        assert len(out) == sum(tr.confirmed for tr in tracker.tracks)


def _lateral_run(lat_speed: float, significance: float, seed: int = 0) -> list[float]:
    """Lateral speeds the planner gets of one car driving at ``lat_speed`` [m/s] under noise."""
    rng = np.random.default_rng(seed)
    config = TrackerConfig(
        position_std=1.0, lateral_std=0.2, speed_std=0.6, lat_speed_significance=significance
    )
    tracker = KalmanTracker(config)
    out: list[float] = []
    for k in range(100):
        t = 0.1 * k
        det = Detection(
            s=20.0 + 25.0 * t + rng.normal(0.0, 1.0),
            d=5.25 + lat_speed * t + rng.normal(0.0, 0.2),
            speed=25.0 + rng.normal(0.0, 0.6),
            sensor_id="car",
        )
        objs = tracker.update([det], t=t)
        if objs and k >= 30:
            out.append(objs[0].lat_speed)
    return out


def test_a_lane_keepers_lateral_speed_noise_is_not_passed_on() -> None:
    """The estimate's noise is gated to 0 (no phantom cut-in); without the gate it is not 0."""
    gated = _lateral_run(0.0, significance=TrackerConfig().lat_speed_significance)
    raw = _lateral_run(0.0, significance=0.0)
    assert len(gated) == len(raw) == 70
    assert sum(v == 0.0 for v in gated) >= 0.9 * len(gated)
    assert all(v != 0.0 for v in raw)


def test_a_lane_change_still_reaches_the_planner() -> None:
    """A real lateral motion (1 m/s, a 3.5-s lane change) is far beyond the gate."""
    speeds = _lateral_run(1.0, significance=TrackerConfig().lat_speed_significance)
    assert all(v > 0.5 for v in speeds[10:])
    assert abs(float(np.mean(speeds[10:])) - 1.0) < 0.2


def test_lat_speed_significance_is_validated() -> None:
    with pytest.raises(PlannerConfigError, match="lat_speed_significance"):
        TrackerConfig(lat_speed_significance=-1.0)
