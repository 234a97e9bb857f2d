"""ReferencePath against analytic curves: circles, a clothoid, straight lines; the projection."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
from geometry_cases import circle_arc, clothoid
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from gapplanner import PlannerInputError, ReferencePath

R = 100.0


CIRCLE = ReferencePath.from_polyline(circle_arc(R, math.pi))
RIGHT_CIRCLE = ReferencePath.from_polyline(circle_arc(R, math.pi) * [1.0, -1.0])
CLOTHOID_RATE = 1e-4
CLOTHOID = ReferencePath.from_polyline(clothoid(CLOTHOID_RATE, 200.0))


def interior(path: ReferencePath, n: int = 500, margin: float = 0.1) -> NDArray[np.float64]:
    """Arc lengths away from the ends (n,) [m]."""
    return np.linspace(margin * path.length, (1.0 - margin) * path.length, n)


def test_a_circle_has_curvature_one_over_r_and_its_length() -> None:
    s = interior(CIRCLE)
    np.testing.assert_allclose(CIRCLE.curvature(s), 1.0 / R, rtol=1e-3)
    np.testing.assert_allclose(RIGHT_CIRCLE.curvature(s), -1.0 / R, rtol=1e-3)
    assert CIRCLE.length == pytest.approx(math.pi * R, rel=1e-6)
    np.testing.assert_allclose(CIRCLE.curvature_rate(s), 0.0, atol=1e-6)
    # Every point lies on the circle, and the heading is s / R.
    xy = CIRCLE.position(s)
    np.testing.assert_allclose(np.hypot(xy[:, 0], xy[:, 1] - R), R, atol=1e-3)
    np.testing.assert_allclose(CIRCLE.heading(s), s / R, atol=1e-5)


def test_heading_derivative_is_the_curvature_and_s_is_arc_length() -> None:
    for path in (CIRCLE, CLOTHOID):
        s = interior(path, 2001)
        h = np.unwrap(path.heading(s))
        mid = 0.5 * (s[1:] + s[:-1])
        np.testing.assert_allclose(np.diff(h) / np.diff(s), path.curvature(mid), atol=1e-6)
        chord = np.hypot(*np.diff(path.position(s), axis=0).T)
        np.testing.assert_allclose(chord, np.diff(s), rtol=1e-5)  # |dr/ds| = 1


def test_a_clothoid_has_a_linear_curvature_and_a_constant_rate() -> None:
    s = interior(CLOTHOID)
    np.testing.assert_allclose(CLOTHOID.curvature(s), CLOTHOID_RATE * s, rtol=1e-3, atol=1e-6)
    np.testing.assert_allclose(CLOTHOID.curvature_rate(s), CLOTHOID_RATE, rtol=1e-2)


def test_a_sine_curve_has_its_analytic_curvature() -> None:
    amplitude, k = 5.0, 2 * math.pi / 200.0
    x = np.linspace(0.0, 400.0, 401)
    path = ReferencePath.from_polyline(np.c_[x, amplitude * np.sin(k * x)])
    xq = np.linspace(40.0, 360.0, 200)
    s, d = path.project(np.c_[xq, amplitude * np.sin(k * xq)])
    np.testing.assert_allclose(d, 0.0, atol=1e-6)
    slope, bend = amplitude * k * np.cos(k * xq), -amplitude * k**2 * np.sin(k * xq)
    np.testing.assert_allclose(path.curvature(s), bend / (1 + slope**2) ** 1.5, atol=1e-6)
    # d kappa / ds = (d kappa / dx) / (ds / dx)
    dbend = -amplitude * k**3 * np.cos(k * xq)
    dkappa_dx = (dbend * (1 + slope**2) - 3 * slope * bend**2) / (1 + slope**2) ** 2.5
    np.testing.assert_allclose(path.curvature_rate(s), dkappa_dx / np.sqrt(1 + slope**2), atol=1e-6)


def test_straight_line_is_exact_everywhere() -> None:
    line = ReferencePath.straight()
    s = np.array([-1e9, -3.7, 0.0, 12.5, 1e9 + 0.25])
    d = np.array([0.0, 1.6, -2.0, 4.8, 9.6])
    xy = line.to_cartesian(s, d)
    assert (xy[:, 0] == s).all() and (xy[:, 1] == d).all()
    assert (line.heading(s) == 0.0).all() and (line.curvature(s) == 0.0).all()
    s2, d2 = line.project(xy)
    assert (s2 == s).all() and (d2 == d).all()
    assert line.is_straight and math.isinf(line.length)
    tilted = ReferencePath.straight(50.0, origin=(10.0, -5.0), heading=math.pi / 3)
    np.testing.assert_allclose(tilted.position([50.0])[0], [10.0 + 25.0, -5.0 + 50.0 * math.sin(math.pi / 3)])
    assert tilted.length == 50.0


def test_a_collinear_polyline_becomes_an_exact_line_and_duplicates_are_dropped() -> None:
    pts = np.array([[0.0, 0.0], [10.0, 10.0], [10.0, 10.0], [30.0, 30.0]])
    path = ReferencePath.from_polyline(pts)
    assert path.is_straight and path.length == pytest.approx(30.0 * math.sqrt(2))
    np.testing.assert_allclose(path.heading([5.0]), math.pi / 4)
    arc = circle_arc(R, 1.0)
    doubled = np.repeat(arc, 2, axis=0)
    a, b = ReferencePath.from_polyline(arc), ReferencePath.from_polyline(doubled)
    np.testing.assert_array_equal(a.knots_xy, b.knots_xy)


def test_knots_are_resampled_at_the_step() -> None:
    path = ReferencePath.from_polyline(circle_arc(R, math.pi / 3, step_deg=10.0), resample_step=2.5)
    assert np.diff(path.knots_s).max() <= 2.5 + 1e-12
    assert path.knots_s[0] == 0.0 and path.knots_s[-1] == pytest.approx(R * math.pi / 3, rel=1e-4)


def test_smoothing_damps_noise_but_keeps_a_circle() -> None:
    rng = np.random.default_rng(0)
    noisy = circle_arc(200.0, math.pi / 2, step_deg=0.3) + rng.normal(0.0, 0.05, (301, 2))
    rough = ReferencePath.from_polyline(noisy)
    smooth = ReferencePath.from_polyline(noisy, smoothing=40.0)
    s = interior(smooth, margin=0.2)
    assert np.abs(rough.curvature(s) * 200.0 - 1.0).max() > 1.0
    assert np.abs(smooth.curvature(s) * 200.0 - 1.0).max() < 0.3


@settings(max_examples=100, deadline=None)
@given(st.floats(0.0, 1.0), st.floats(-0.5, 0.5), st.sampled_from(["circle", "right", "clothoid"]))
def test_projection_inverts_to_cartesian(fraction: float, relative_d: float, which: str) -> None:
    """Unique within half the smallest radius of curvature (1 - kappa d >= 0.5)."""
    path = {"circle": CIRCLE, "right": RIGHT_CIRCLE, "clothoid": CLOTHOID}[which]
    s, d = fraction * path.length, relative_d / path.max_abs_curvature
    s2, d2 = path.project(path.to_cartesian([s], [d]))
    assert s2[0] == pytest.approx(s, abs=1e-6) and d2[0] == pytest.approx(d, abs=1e-6)


@settings(max_examples=50, deadline=None)
@given(st.floats(-200.0, -1e-3) | st.floats(1e-3, 200.0), st.floats(-20.0, 20.0))
def test_beyond_the_ends_the_path_continues_along_its_tangent(beyond: float, d: float) -> None:
    s = beyond if beyond < 0 else CIRCLE.length + beyond
    xy = CIRCLE.to_cartesian([s], [d])
    end = 0.0 if beyond < 0 else CIRCLE.length
    heading = float(CIRCLE.heading([end])[0])
    expected = CIRCLE.position([end])[0] + beyond * np.array([math.cos(heading), math.sin(heading)])
    np.testing.assert_allclose(
        xy[0] - d * np.array([-math.sin(heading), math.cos(heading)]), expected, atol=1e-9
    )
    assert CIRCLE.curvature([s])[0] == 0.0
    s2, d2 = CIRCLE.project(xy)
    assert s2[0] == pytest.approx(s, abs=1e-6) and d2[0] == pytest.approx(d, abs=1e-6)


def test_projection_is_global_on_a_hairpin() -> None:
    # A U-turn of radius 20 m: the two straight legs are 40 m apart.
    arc = circle_arc(20.0, math.pi, step_deg=5.0)
    legs = np.r_[
        np.c_[np.linspace(-100.0, -5.0, 20), np.zeros(20)],
        arc,
        np.c_[np.linspace(-5.0, -100.0, 20), np.full(20, 40.0)],
    ]
    path = ReferencePath.from_polyline(legs)
    s, d = path.project(np.array([[-50.0, 38.0], [-50.0, 2.0]]))
    assert d[0] == pytest.approx(2.0, abs=1e-6)  # the return leg, left of it (it runs to -x)
    assert d[1] == pytest.approx(2.0, abs=1e-6)
    assert s[0] > path.length / 2 > s[1]


def test_shapes_are_kept() -> None:
    s = np.linspace(10.0, 20.0, 12).reshape(3, 4)
    assert CIRCLE.position(s).shape == (3, 4, 2)
    assert CIRCLE.curvature(s).shape == (3, 4)
    ps, pd = CIRCLE.project(CIRCLE.to_cartesian(s, np.ones_like(s)))
    assert ps.shape == pd.shape == (3, 4)
    np.testing.assert_allclose(ps, s, atol=1e-9)


@pytest.mark.parametrize(
    ("xy", "kwargs", "field"),
    [
        ([[0.0, 0.0]], {}, "xy"),
        ([[1.0, 1.0], [1.0, 1.0]], {}, "xy"),
        ([[0.0, 0.0], [math.nan, 1.0], [2.0, 0.0]], {}, "xy"),
        ([[0.0, 0.0], [math.inf, 1.0]], {}, "xy"),
        ([0.0, 1.0, 2.0], {}, "xy"),
        ([["a", "b"], ["c", "d"]], {}, "xy"),
        ([[0.0, 0.0], [1e12, 0.0]], {}, "xy"),
        ([[0.0, 0.0], [1.0, 0.0]], {"resample_step": 0.0}, "resample_step"),
        ([[0.0, 0.0], [1.0, 0.0]], {"resample_step": math.nan}, "resample_step"),
        ([[0.0, 0.0], [1.0, 0.0]], {"smoothing": -1.0}, "smoothing"),
        ([[0.0, 0.0], [1.0, 1.0], [2.0, 0.0]], {"smoothing": 5.0}, "smoothing"),
        ([[0.0, 0.0], [10.0, 0.0], [5.0, 0.0]], {}, "xy"),  # folds back on itself
        (
            [[0.0, 0.0], [1.0, 1.0], [2.0, 0.0], [3.0, 1.0], [4.0, 0.0], [5.0, 1.0], [6.0, 0.0]],
            {},
            "xy",
        ),  # zigzag
    ],
)
def test_bad_polylines_get_a_typed_error(xy: object, kwargs: dict[str, float], field: str) -> None:
    with pytest.raises(PlannerInputError) as err:
        ReferencePath.from_polyline(xy, **kwargs)  # type: ignore[arg-type]
    assert err.value.field == field


@pytest.mark.parametrize(
    ("call", "field"),
    [
        (lambda: ReferencePath.straight(0.0), "length"),
        (lambda: ReferencePath.straight(-1.0), "length"),
        (lambda: ReferencePath.straight(10.0, heading=math.nan), "heading"),
        (lambda: ReferencePath.straight(10.0, origin=(0.0, math.inf)), "origin"),
        (lambda: ReferencePath.straight(10.0, origin=(0.0,)), "origin"),  # type: ignore[arg-type]
        (lambda: ReferencePath(np.array([0.0, 1.0, 1.0]), np.zeros((3, 2))), "knots_s"),
        (lambda: ReferencePath(np.array([1.0, 2.0]), np.zeros((2, 2))), "knots_s"),
        (lambda: ReferencePath(np.array([0.0, 1.0]), np.zeros((3, 2))), "knots_xy"),
        (lambda: ReferencePath(np.array([0.0, 1.0]), np.zeros((2, 2))), "knots_xy"),
        (lambda: CIRCLE.project(np.array([[0.0, math.nan]])), "xy"),
        (lambda: CIRCLE.project(np.array([1.0, 2.0, 3.0])), "xy"),
    ],
)
def test_bad_arguments_get_a_typed_error(call: object, field: str) -> None:
    with pytest.raises(PlannerInputError) as err:
        call()  # type: ignore[operator]
    assert err.value.field == field


def test_a_path_survives_pickling() -> None:
    """Roads travel to worker processes (Ray, multiprocessing) by pickle."""
    copy = pickle.loads(pickle.dumps(CLOTHOID))
    s = interior(CLOTHOID, 7)
    np.testing.assert_array_equal(copy.position(s), CLOTHOID.position(s))
    q = CLOTHOID.to_cartesian(s, np.full(7, 2.5))
    np.testing.assert_array_equal(copy.project(q)[0], CLOTHOID.project(q)[0])
