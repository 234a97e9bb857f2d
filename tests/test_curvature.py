"""curvature_feasible: lateral acceleration on curves and the steering limit."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from gapplanner import (
    CurvedRoad,
    PlannerConfig,
    PlannerConfigError,
    ReferencePath,
    StraightRoad,
    curvature_feasible,
)
from gapplanner.config import DEFAULT_MAX_CURVATURE
from gapplanner.curvature import curvature_profile

R = 200.0
N = 30


def circle_arc(radius: float, angle: float, step_deg: float = 1.0) -> NDArray[np.float64]:
    th = np.radians(np.arange(0.0, math.degrees(angle) + 1e-9, step_deg))
    return np.c_[radius * np.sin(th), radius * (1.0 - np.cos(th))]


CURVE = CurvedRoad.from_polyline(circle_arc(R, math.pi), lane_width=3.2, n_lanes=3)
STRAIGHT = StraightRoad()


Profiles = tuple[
    NDArray[np.float64],
    NDArray[np.float64],
    NDArray[np.float64],
    NDArray[np.float64],
    NDArray[np.float64],
    NDArray[np.float64],
]


def constant_speed(v: float | NDArray[np.float64], d: float = 1.6) -> Profiles:
    """(C, N+1) profiles of constant speeds ``v`` (C,) at offset ``d`` from s = 10 m."""
    v = np.atleast_1d(np.asarray(v, dtype=np.float64))[:, None]
    t = np.linspace(0.0, 6.0, N + 1)[None, :]
    zeros = np.zeros((v.shape[0], N + 1))
    return 10.0 + v * t, v + zeros, zeros, d + zeros, zeros, zeros


def test_a_too_fast_curve_is_rejected() -> None:
    speeds = np.array([10.0, 15.0, 17.0, 18.0, 25.0])
    ok = curvature_feasible(CURVE, *constant_speed(speeds, d=0.0), max_lat_accel=1.5, max_curvature=0.7)
    # v^2 / R <= 1.5 m/s^2 for v <= sqrt(300) = 17.3 m/s.
    assert ok.tolist() == [True, True, True, False, False]
    assert ok.shape == (5,)


def test_the_lateral_acceleration_is_v2_kappa_plus_the_frenet_term() -> None:
    s, s_dot, s_ddot, d, d_dot, d_ddot = constant_speed(20.0, d=3.2)
    d_ddot = d_ddot + 0.4
    profile = curvature_profile(CURVE, s, s_dot, s_ddot, d, d_dot, d_ddot)
    expected = 20.0**2 / R * (1.0 - 3.2 / R) + 0.4
    np.testing.assert_allclose(profile.lateral_accel, expected, rtol=1e-3)
    np.testing.assert_allclose(profile.clearance, 1.0 - 3.2 / R, rtol=1e-6)


@settings(max_examples=100, deadline=None)
@given(
    st.lists(st.floats(-3.0, 3.0), min_size=N + 1, max_size=N + 1), st.floats(0.5, 40.0), st.floats(0.5, 3.0)
)
def test_on_a_straight_road_the_check_is_the_planners_lat_accel_bound(
    lat_accel: list[float], speed: float, bound: float
) -> None:
    s, s_dot, s_ddot, d, d_dot, _ = constant_speed(speed)
    d_ddot = np.array([lat_accel])
    profile = curvature_profile(STRAIGHT, s, s_dot, s_ddot, d, d_dot, d_ddot)
    np.testing.assert_array_equal(profile.lateral_accel, d_ddot)  # exactly the Frenet term
    ok = curvature_feasible(STRAIGHT, s, s_dot, s_ddot, d, d_dot, d_ddot, bound, max_curvature=math.inf)
    assert bool(ok[0]) == bool((np.abs(d_ddot[0, 1:]) <= bound).all())  # knot 0 is not checked


def test_the_steering_limit_rejects_sideways_motion_at_a_crawl() -> None:
    s, s_dot, s_ddot, d, d_dot, d_ddot = constant_speed(np.array([0.5, 20.0]))
    d_dot, d_ddot = d_dot + 0.0, d_ddot + 0.5
    ok = curvature_feasible(STRAIGHT, s, s_dot, s_ddot, d, d_dot, d_ddot, 1.5, DEFAULT_MAX_CURVATURE)
    # curvature ~ d_ddot / v^2: 2 1/m at 0.5 m/s, 1.25e-3 1/m at 20 m/s.
    assert ok.tolist() == [False, True]


def test_a_bend_tighter_than_the_steering_limit_is_rejected() -> None:
    tight = ReferencePath.from_polyline(circle_arc(1.0, math.pi, step_deg=5.0), resample_step=0.05)
    s, s_dot, s_ddot, d, d_dot, d_ddot = constant_speed(0.1, d=0.0)
    s = s - 9.5  # from 0.5 m to 1.1 m, on the 3.1 m long arc of radius 1 m
    ok = curvature_feasible(
        tight, s, s_dot, s_ddot, d, d_dot, d_ddot, max_lat_accel=10.0, max_curvature=DEFAULT_MAX_CURVATURE
    )
    loose = curvature_feasible(
        tight, s, s_dot, s_ddot, d, d_dot, d_ddot, max_lat_accel=10.0, max_curvature=1.1
    )
    assert ok.tolist() == [False] and loose.tolist() == [True]


def test_points_beyond_the_centre_of_curvature_fail_and_non_finite_entries_fail() -> None:
    s, s_dot, s_ddot, d, d_dot, d_ddot = constant_speed(np.array([5.0, 5.0]), d=0.0)
    d = d.copy()
    d[0, 5] = 1.5 * R
    s_dot = s_dot.copy()
    s_dot[1, 7] = math.nan
    ok = curvature_feasible(CURVE.reference, s, s_dot, s_ddot, d, d_dot, d_ddot, 100.0, 100.0)
    assert ok.tolist() == [False, False]


def test_the_default_steering_limit_is_a_bmw_320i() -> None:
    wheelbase = 1.1561957064 + 1.4227170936  # CommonRoad vehicle type 2: a + b [m]
    assert pytest.approx(math.tan(1.066) / wheelbase) == DEFAULT_MAX_CURVATURE
    assert PlannerConfig().max_curvature == DEFAULT_MAX_CURVATURE == pytest.approx(0.7018, abs=1e-4)
    for bad in (0.0, -0.1, math.nan, math.inf, "0.5", True):
        with pytest.raises(PlannerConfigError) as err:
            PlannerConfig(max_curvature=bad)  # type: ignore[arg-type]
        assert err.value.field == "max_curvature"
