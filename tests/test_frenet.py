"""Frenet <-> Cartesian transforms: analytic cases, finite differences and round trips."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from geometry_cases import circle_arc, clothoid
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from gapplanner import (
    CartesianState,
    EgoState,
    ObjectState,
    Planner,
    PlannerInputError,
    ReferencePath,
    StraightRoad,
    cartesian_to_frenet,
    frenet_to_cartesian,
    trajectory_to_cartesian,
)
from gapplanner.frenet import CARTESIAN_COLUMNS, STOPPED_SPEED, cartesian_to_frenet_arrays

R = 100.0


CIRCLE = ReferencePath.from_polyline(circle_arc(R, 1.5 * math.pi))
RIGHT_CIRCLE = ReferencePath.from_polyline(circle_arc(R, math.pi) * [1.0, -1.0])
CLOTHOID = ReferencePath.from_polyline(clothoid(2e-4, 170.0))  # turns 2.9 rad, radius 29 m at its end
PATHS = {"circle": CIRCLE, "right": RIGHT_CIRCLE, "clothoid": CLOTHOID}
ROAD = StraightRoad()


def one(x: float) -> NDArray[np.float64]:
    return np.array([x])


def test_straight_road_gives_x_s_y_d_and_the_direction_of_motion() -> None:
    t = np.linspace(0.0, 2.0, 11)
    s, s_dot, s_ddot = 5.0 + 20.0 * t + 0.5 * t**2, 20.0 + t, np.ones_like(t)
    d, d_dot, d_ddot = 1.6 + 0.1 * t**3, 0.3 * t**2, 0.6 * t
    out = frenet_to_cartesian(ROAD, t, s, s_dot, s_ddot, d, d_dot, d_ddot)
    assert (out.x == s).all() and (out.y == d).all() and (out.t == t).all()
    np.testing.assert_allclose(out.heading, np.arctan2(d_dot, s_dot), atol=1e-15)
    speed = np.hypot(s_dot, d_dot)
    np.testing.assert_allclose(out.speed, speed, rtol=1e-15)
    np.testing.assert_allclose(out.accel, (s_dot * s_ddot + d_dot * d_ddot) / speed, rtol=1e-13)
    np.testing.assert_allclose(
        out.curvature, (s_dot * d_ddot - d_dot * s_ddot) / speed**3, rtol=1e-12, atol=1e-15
    )
    assert out.as_array().shape == (11, len(CARTESIAN_COLUMNS))


@pytest.mark.parametrize("d", [0.0, 3.2, -4.0, 30.0])
def test_constant_speed_on_a_circle_has_lateral_acceleration_v2_over_r(d: float) -> None:
    v, n = 25.0, 31
    t = np.linspace(0.0, 6.0, n)
    s = 20.0 + v * t
    zeros = np.zeros(n)
    out = frenet_to_cartesian(CIRCLE, t, s, np.full(n, v), zeros, np.full(n, d), zeros, zeros)
    radius = R - d  # the lane line at offset d is a circle of radius R - d
    np.testing.assert_allclose(out.speed, v * radius / R, rtol=1e-6)
    np.testing.assert_allclose(out.curvature, 1.0 / radius, rtol=1e-3)
    np.testing.assert_allclose(out.lateral_accel, (v * radius / R) ** 2 / radius, rtol=1e-3)
    np.testing.assert_allclose(out.accel, 0.0, atol=1e-4)
    np.testing.assert_allclose(np.hypot(out.x, out.y - R), radius, atol=2e-3)
    np.testing.assert_allclose(np.diff(out.heading), v / R * np.diff(t), rtol=1e-4)  # unwrapped


@pytest.mark.parametrize("which", sorted(PATHS))
def test_the_outputs_are_the_derivatives_of_the_positions(which: str) -> None:
    """Finite differences of x(t), y(t) give speed, heading, accel and curvature."""
    path = PATHS[which]
    t = np.linspace(0.0, 6.0, 6001)
    s = 30.0 + 18.0 * t + 0.4 * t**2
    d = 2.0 + 1.5 * np.sin(0.8 * t)
    out = frenet_to_cartesian(
        path, t, s, 18.0 + 0.8 * t, np.full_like(t, 0.8), d, 1.2 * np.cos(0.8 * t), -0.96 * np.sin(0.8 * t)
    )
    dt = t[1] - t[0]
    vx, vy = np.gradient(out.x, dt), np.gradient(out.y, dt)
    inner = slice(5, -5)
    np.testing.assert_allclose(np.hypot(vx, vy)[inner], out.speed[inner], rtol=1e-5)
    np.testing.assert_allclose(
        np.arctan2(vy, vx)[inner], np.angle(np.exp(1j * out.heading))[inner], atol=1e-5
    )
    np.testing.assert_allclose(np.gradient(out.speed, dt)[inner], out.accel[inner], atol=1e-4)
    yaw_rate = np.gradient(out.heading, dt)
    np.testing.assert_allclose((yaw_rate / out.speed)[inner], out.curvature[inner], atol=1e-6)


def float_box(*ranges: tuple[float, float]) -> st.SearchStrategy[tuple[float, ...]]:
    """Tuples of floats whose entry ``i`` lies in ``ranges[i]``."""
    return st.tuples(*(st.floats(lo, hi) for lo, hi in ranges))


frenet_states = float_box((0.05, 0.95), (0.5, 60.0), (-8.0, 8.0), (-20.0, 20.0), (-3.0, 3.0), (-5.0, 5.0))
"""(fraction of the path length, s_dot, s_ddot, d, d_dot, d_ddot) [-, m/s, m/s^2, m, m/s, m/s^2]."""


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(sorted(PATHS)), frenet_states)
def test_frenet_to_cartesian_to_frenet_is_the_identity(which: str, state: tuple[float, ...]) -> None:
    path = PATHS[which]
    fraction, s_dot, s_ddot, d, d_dot, d_ddot = state
    s = fraction * path.length
    c = frenet_to_cartesian(path, one(0.0), one(s), one(s_dot), one(s_ddot), one(d), one(d_dot), one(d_ddot))
    back = cartesian_to_frenet(
        path, CartesianState(c.x[0], c.y[0], c.heading[0], c.speed[0], c.accel[0], c.curvature[0])
    )
    assert back.s == pytest.approx(s, abs=1e-6)
    assert back.d == pytest.approx(d, abs=1e-6)
    assert back.s_dot == pytest.approx(s_dot, abs=1e-6)
    assert back.d_dot == pytest.approx(d_dot, abs=1e-6)
    assert back.s_ddot == pytest.approx(s_ddot, abs=1e-6)
    assert back.d_ddot == pytest.approx(d_ddot, abs=1e-6)


cartesian_offsets = float_box((0.05, 0.95), (-20, 20), (-1.2, 1.2), (0.5, 60), (-8, 8), (-0.05, 0.05))
"""(fraction of the path length, d, heading relative to the path, speed, accel, curvature)
[-, m, rad, m/s, m/s^2, 1/m]."""


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(sorted(PATHS)), cartesian_offsets)
def test_cartesian_to_frenet_to_cartesian_is_the_identity(which: str, state: tuple[float, ...]) -> None:
    path = PATHS[which]
    fraction, d, relative_heading, speed, accel, curvature = state
    s = fraction * path.length
    x, y = path.to_cartesian([s], [d])[0]
    heading = float(path.heading([s])[0]) + relative_heading
    f = cartesian_to_frenet(path, CartesianState(x, y, heading, speed, accel, curvature))
    c = frenet_to_cartesian(
        path, one(0.0), one(f.s), one(f.s_dot), one(f.s_ddot), one(f.d), one(f.d_dot), one(f.d_ddot)
    )
    assert c.x[0] == pytest.approx(x, abs=1e-6) and c.y[0] == pytest.approx(y, abs=1e-6)
    assert math.remainder(c.heading[0] - heading, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
    assert c.speed[0] == pytest.approx(speed, abs=1e-6)
    assert c.accel[0] == pytest.approx(accel, abs=1e-6)
    assert c.curvature[0] == pytest.approx(curvature, abs=1e-6)


def test_a_stopped_vehicle_points_along_the_road() -> None:
    s, d = 50.0, 3.0
    out = frenet_to_cartesian(CIRCLE, one(0.0), one(s), one(0.0), one(1.5), one(d), one(0.0), one(0.0))
    assert out.speed[0] == 0.0 and out.heading[0] == pytest.approx(CIRCLE.heading([s])[0])
    assert out.curvature[0] == pytest.approx(1.0 / (R - d), rel=1e-3)
    assert out.accel[0] == pytest.approx(1.5 * (1.0 - d / R), rel=1e-3)
    crawl = frenet_to_cartesian(
        CIRCLE, one(0.0), one(s), one(STOPPED_SPEED / 10), one(0.0), one(d), one(0.0), one(2.0)
    )
    assert np.isfinite(crawl.as_array()).all()


def test_planned_trajectories_convert_on_the_straight_road() -> None:
    result = Planner().plan(
        EgoState(s=0.0, d=4.8, speed=25.0), [ObjectState("a", s=40.0, speed=20.0, lane=1)]
    )
    trajectory = result.trajectory_to(result.reachable[0].gap.id)
    out = trajectory_to_cartesian(ROAD, trajectory)
    assert (out.x == trajectory.s).all() and (out.y == trajectory.d).all()
    np.testing.assert_allclose(out.heading, np.arctan2(trajectory.lat_speed, trajectory.speed), atol=1e-15)
    with_road = dataclasses.replace(result, road=ROAD)
    np.testing.assert_array_equal(
        with_road.cartesian_to(result.reachable[0].gap.id).as_array(), out.as_array()
    )
    np.testing.assert_array_equal(with_road.cartesian(result.fallback).x, result.fallback.s)
    with pytest.raises(PlannerInputError) as err:
        dataclasses.replace(result, road=None).cartesian(trajectory)  # no road recorded
    assert err.value.field == "road"


def test_points_beyond_the_centre_of_curvature_are_refused() -> None:
    with pytest.raises(PlannerInputError) as err:
        frenet_to_cartesian(CIRCLE, one(0.0), one(50.0), one(10.0), one(0.0), one(R), one(0.0), one(0.0))
    assert err.value.field == "d"
    centre = CartesianState(0.0, R, 0.0, 10.0)
    with pytest.raises(PlannerInputError) as err:
        cartesian_to_frenet(CIRCLE, centre)  # equally far from every point: d = R
    assert err.value.field == "state"


@pytest.mark.parametrize(
    ("call", "field"),
    [
        (
            lambda: frenet_to_cartesian(ROAD, one(0.0), one(1.0), np.ones(2), one(0), one(0), one(0), one(0)),
            "s_dot",
        ),
        (
            lambda: frenet_to_cartesian(
                ROAD, one(0.0), one(math.nan), one(1), one(0), one(0), one(0), one(0)
            ),
            "s",
        ),
        (
            lambda: frenet_to_cartesian(
                ROAD, one(0.0), one(0), one(1), one(0), np.array(["x"]), one(0), one(0)
            ),
            "d",
        ),
        (
            lambda: frenet_to_cartesian(object(), one(0.0), one(0), one(1), one(0), one(0), one(0), one(0)),
            "road",
        ),
        (lambda: cartesian_to_frenet(ROAD, (0.0, 0.0, 0.0, 1.0)), "state"),  # type: ignore[arg-type]
        (lambda: cartesian_to_frenet(ROAD, CartesianState(0.0, 0.0, 0.0, math.inf)), "state.speed"),
        (lambda: cartesian_to_frenet(ROAD, CartesianState(0.0, True, 0.0, 1.0)), "state.y"),
        (lambda: trajectory_to_cartesian(ROAD, "trajectory"), "trajectory"),  # type: ignore[arg-type]
    ],
)
def test_bad_arguments_get_a_typed_error(call: object, field: str) -> None:
    with pytest.raises(PlannerInputError) as err:
        call()  # type: ignore[operator]
    assert err.value.field == field


def test_the_vectorised_inverse_matches_the_scalar_one() -> None:
    s = np.array([30.0, 120.0, 200.0])
    xy = CLOTHOID.to_cartesian(s, np.array([1.0, -2.0, 4.0]))
    heading = CLOTHOID.heading(s) + np.array([0.1, -0.05, 0.0])
    speed, accel, curvature = (
        np.array([20.0, 5.0, 33.0]),
        np.array([1.0, -2.0, 0.0]),
        np.array([0.0, 0.01, -0.002]),
    )
    arrays = cartesian_to_frenet_arrays(CLOTHOID, xy[:, 0], xy[:, 1], heading, speed, accel, curvature)
    for i in range(3):
        state = CartesianState(xy[i, 0], xy[i, 1], heading[i], speed[i], accel[i], curvature[i])
        scalar = cartesian_to_frenet(CLOTHOID, state)
        assert [float(a[i]) for a in arrays] == pytest.approx(
            [scalar.s, scalar.s_dot, scalar.s_ddot, scalar.d, scalar.d_dot, scalar.d_ddot], abs=1e-12
        )
    with pytest.raises(PlannerInputError) as err:
        cartesian_to_frenet_arrays(CLOTHOID, xy[:, 0], xy[:, 1], heading, speed[:2], accel, curvature)
    assert err.value.field == "speed"
    with pytest.raises(PlannerInputError) as err:
        cartesian_to_frenet_arrays(CLOTHOID, xy[:, 0], xy[:, 1] * math.nan, heading, speed, accel, curvature)
    assert err.value.field == "y"
