"""The fallback stays in (or returns to) a lane and brakes within the limits, without a solver."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gapplanner.config import PlannerConfig
from gapplanner.fallback import DEFAULT_RAMP_JERK, QUINTIC_PEAK_ACCEL, braking_trajectory
from gapplanner.records import EgoState, FloatArray
from gapplanner.road import StraightRoad

ROAD = StraightRoad()
CONFIG = PlannerConfig()


@settings(max_examples=80, deadline=None)
@given(
    d=st.floats(min_value=1.0, max_value=ROAD.width - 1.0),
    lat_speed=st.floats(min_value=-1.0, max_value=1.0),
    speed=st.floats(min_value=0.0, max_value=35.0),
    accel=st.floats(min_value=-3.0, max_value=2.0),
)
def test_fallback_ends_on_a_lane_centre_within_the_limits(
    d: float, lat_speed: float, speed: float, accel: float
) -> None:
    ego = EgoState(s=0.0, d=d, speed=speed, accel=accel, lat_speed=lat_speed)
    tr = braking_trajectory(ego, CONFIG, road=ROAD)
    assert tr.is_fallback
    tol = 1e-9
    assert np.all(np.abs(tr.lat_accel) <= CONFIG.max_lat_accel + tol)
    assert np.all(tr.accel >= -CONFIG.max_decel - tol)
    assert np.all(tr.speed >= 0.0)
    # A positive acceleration is ramped down at the ramp jerk first, then the speed only falls.
    ramp_gain = max(accel, 0.0) ** 2 / (2.0 * DEFAULT_RAMP_JERK)
    assert tr.speed.max() <= speed + ramp_gain + 1e-6
    np.testing.assert_allclose(np.diff(tr.s), 0.5 * (tr.speed[1:] + tr.speed[:-1]) * CONFIG.dt, atol=0.05)
    centres = [ROAD.lane_center(lane) for lane in range(ROAD.n_lanes)]
    if abs(lat_speed) < 0.5:  # the return fits in the 6 s horizon
        assert min(abs(tr.d[-1] - c) for c in centres) == pytest.approx(0.0, abs=1e-9)
        assert tr.lat_speed[-1] == pytest.approx(0.0, abs=1e-9)


def test_fallback_from_a_straddling_state_returns_to_the_nearer_lane() -> None:
    boundary = ROAD.lane_width
    tr = braking_trajectory(EgoState(s=0.0, d=boundary + 0.3, speed=20.0), CONFIG, road=ROAD)
    assert tr.d[-1] == pytest.approx(ROAD.lane_center(1))
    tr = braking_trajectory(EgoState(s=0.0, d=boundary - 0.3, speed=20.0), CONFIG, road=ROAD)
    assert tr.d[-1] == pytest.approx(ROAD.lane_center(0))


def test_fallback_without_a_road_only_stops_the_drift() -> None:
    tr = braking_trajectory(EgoState(s=0.0, d=3.5, speed=20.0), CONFIG)
    np.testing.assert_allclose(tr.d, 3.5)


# ---------------------------------------------------------------- the numpy formulation
# The fallback as it was written with numpy arrays (up to 0c0c0ce); the compiled kernels of
# gapplanner._front_kernels must give the same knots.


def _numpy_return_to_center(
    delta: float, t0: float, max_accel: float, t: FloatArray
) -> tuple[FloatArray, ...]:
    if delta == 0.0:
        zeros = np.zeros_like(t)
        return zeros, zeros, zeros
    T = float(np.sqrt(QUINTIC_PEAK_ACCEL * abs(delta) / max_accel))
    sig = np.clip((t - t0) / T, 0.0, 1.0)
    d = delta * (10.0 * sig**3 - 15.0 * sig**4 + 6.0 * sig**5)
    v = delta / T * (30.0 * sig**2 - 60.0 * sig**3 + 30.0 * sig**4)
    a = delta / T**2 * (60.0 * sig - 180.0 * sig**2 + 120.0 * sig**3)
    return d, v, a


def _numpy_brake_1d(
    x0: float, v0: float, a0: float, a_brake: float, jerk: float, t: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    a0 = float(np.clip(a0, -a_brake, np.inf))
    t1 = (a0 + a_brake) / jerk
    v1 = v0 + a0 * t1 - 0.5 * jerk * t1**2
    if v0 <= 0.0:
        t_stop = 0.0
    elif v1 > 0.0:
        t_stop = t1 + v1 / a_brake
    else:
        t_stop = (a0 + np.sqrt(a0**2 + 2.0 * jerk * v0)) / jerk
    tc = np.minimum(t, t_stop)
    tr = np.minimum(tc, t1)
    th = tc - tr
    a_ramp = a0 - jerk * tr
    v_ramp = v0 + a0 * tr - 0.5 * jerk * tr**2
    x_ramp = x0 + v0 * tr + 0.5 * a0 * tr**2 - jerk * tr**3 / 6.0
    v = v_ramp - a_brake * th
    x = x_ramp + v_ramp * th - 0.5 * a_brake * th**2
    a = np.where(th > 0.0, -a_brake, a_ramp)
    stopped = t >= t_stop
    v = np.where(stopped, 0.0, np.maximum(v, 0.0))
    a = np.where(stopped, 0.0, a)
    return x, v, a


def _numpy_braking_trajectory(
    ego: EgoState, config: PlannerConfig, jerk: float, road: StraightRoad | None
) -> dict[str, FloatArray]:
    n = config.n_steps
    t = np.arange(n + 1, dtype=np.float64) * config.dt
    s, v, a = _numpy_brake_1d(ego.s, ego.speed, ego.accel, config.max_decel, jerk, t)
    sign = 1.0 if ego.lat_speed >= 0.0 else -1.0
    if ego.lat_speed == 0.0 and ego.lat_accel == 0.0:
        zeros = np.zeros(n + 1)
        dd, dv, da = zeros, zeros, zeros
    else:
        dd, dv, da = _numpy_brake_1d(
            0.0, abs(ego.lat_speed), sign * ego.lat_accel, config.max_lat_accel, jerk, t
        )
    d, lat_v, lat_a = ego.d + sign * dd, sign * dv, sign * da
    if road is not None:
        at_rest = np.flatnonzero((dv == 0.0) & (da == 0.0))
        if at_rest.size:
            k = int(at_rest[0])
            lane = road.lane_of(float(d[k]))
            if lane >= 0:
                rd, rv, ra = _numpy_return_to_center(
                    road.lane_center(lane) - float(d[k]), float(t[k]), config.max_lat_accel, t
                )
                d, lat_v, lat_a = d + rd, lat_v + rv, lat_a + ra
    return {
        "t": t,
        "s": s,
        "d": d,
        "speed": v,
        "accel": a,
        "jerk": np.diff(a) / config.dt,
        "lat_speed": lat_v,
        "lat_accel": lat_a,
        "lat_jerk": np.diff(lat_a) / config.dt,
    }


@settings(max_examples=300, deadline=None)
@given(
    d=st.floats(min_value=-1.0, max_value=ROAD.width + 1.0),
    speed=st.one_of(st.just(0.0), st.floats(min_value=0.0, max_value=60.0)),
    accel=st.one_of(st.just(0.0), st.floats(min_value=-12.0, max_value=12.0)),
    lat_speed=st.one_of(st.just(0.0), st.floats(min_value=-3.0, max_value=3.0)),
    lat_accel=st.one_of(st.just(0.0), st.floats(min_value=-5.0, max_value=5.0)),
    jerk=st.floats(min_value=0.5, max_value=50.0),
    with_road=st.booleans(),
    dt=st.sampled_from([0.1, 0.2, 0.25]),
)
def test_compiled_fallback_equals_the_numpy_formulation(
    d: float,
    speed: float,
    accel: float,
    lat_speed: float,
    lat_accel: float,
    jerk: float,
    with_road: bool,
    dt: float,
) -> None:
    """Every array to 1e-12 relative (the kernels use the same operations; libm and numpy's
    power may round differently in the last bit), the grid and the stopped knots exactly."""
    config = PlannerConfig(dt=dt)
    ego = EgoState(s=12.5, d=d, speed=speed, accel=accel, lat_speed=lat_speed, lat_accel=lat_accel)
    road = ROAD if with_road else None
    got = braking_trajectory(ego, config, jerk, road)
    want = _numpy_braking_trajectory(ego, config, jerk, road)
    assert got.is_fallback
    np.testing.assert_array_equal(got.t, want["t"])
    for name, ref in want.items():
        arr = getattr(got, name)
        assert arr.shape == ref.shape, name
        np.testing.assert_allclose(arr, ref, rtol=1e-12, atol=1e-12, err_msg=name)
    np.testing.assert_array_equal(got.speed == 0.0, want["speed"] == 0.0)
