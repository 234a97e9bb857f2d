"""ttc / thw as the paper defines them, and the closed-form braking fallback."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gapplanner import EgoState, PlannerConfig, braking_trajectory, ttc_thw
from gapplanner.safety import body_conflicts


def test_ttc_and_thw_when_the_host_follows_a_slower_vehicle() -> None:
    # Bumper gap: 30 - 0 - (5 + 5) / 2 = 25 m; follower (host) 20 m/s, leader 15 m/s.
    ttc, thw = ttc_thw(np.array(0.0), np.array(20.0), 5.0, np.array(30.0), np.array(15.0), 5.0)
    assert float(ttc) == pytest.approx(25.0 / 5.0)
    assert float(thw) == pytest.approx(25.0 / 20.0)


def test_ttc_and_thw_when_the_host_leads_a_faster_vehicle() -> None:
    # The reference is behind: it is the follower, the host the leader.
    ttc, thw = ttc_thw(np.array(0.0), np.array(20.0), 5.0, np.array(-30.0), np.array(26.0), 4.0)
    gap = 30.0 - 4.5
    assert float(ttc) == pytest.approx(gap / 6.0)
    assert float(thw) == pytest.approx(gap / 26.0)


def test_ttc_is_infinite_when_the_follower_is_not_faster_and_thw_when_it_stands() -> None:
    ttc, thw = ttc_thw(np.array(0.0), np.array(0.0), 5.0, np.array(30.0), np.array(3.0), 5.0)
    assert math.isinf(float(ttc)) and math.isinf(float(thw))


def test_overlapping_bodies_have_zero_ttc_and_thw() -> None:
    ttc, thw = ttc_thw(np.array(0.0), np.array(20.0), 5.0, np.array(3.0), np.array(10.0), 5.0)
    assert float(ttc) == 0.0 and float(thw) == 0.0


@pytest.mark.parametrize("speed,accel", [(30.0, 1.5), (12.0, -3.0), (0.5, 0.0), (0.0, 0.0), (25.0, -7.0)])
def test_fallback_is_flagged_and_brakes_within_the_limits(speed: float, accel: float) -> None:
    cfg = PlannerConfig()
    ego = EgoState(s=10.0, d=4.8, speed=speed, accel=accel, lat_speed=0.4)
    traj = braking_trajectory(ego, cfg)
    assert traj.is_fallback
    assert traj.t.shape == (cfg.n_steps + 1,) and traj.jerk.shape == (cfg.n_steps,)
    assert np.all(traj.speed >= 0.0)
    braking = int(np.argmax(traj.accel <= 0.0))  # the ramp may start from a positive accel
    assert np.all(np.diff(traj.speed[braking:]) <= 1e-9)
    assert np.all(traj.accel[1:] >= -cfg.max_decel - 1e-9)
    assert np.all(traj.accel[1:] <= max(accel, 0.0) + 1e-9)
    assert np.all(np.diff(traj.s) >= -1e-9)
    assert np.all(np.abs(traj.lat_accel) <= cfg.max_lat_accel + 1e-9)
    assert abs(traj.lat_speed[-1]) < 1e-9 and abs(traj.d[-1] - 4.8) < 1.0
    # Consistency: positions are the integral of the speeds (trapezoid is exact enough here).
    ds = np.diff(traj.s)
    assert np.all(np.abs(ds - 0.5 * (traj.speed[1:] + traj.speed[:-1]) * cfg.dt) < 0.05)


def test_fallback_from_high_speed_reaches_standstill_if_the_horizon_allows() -> None:
    cfg = PlannerConfig()
    traj = braking_trajectory(EgoState(s=0.0, d=4.8, speed=20.0), cfg)
    assert traj.speed[-1] == 0.0 and traj.accel[-1] == 0.0
    # Stopping distance close to v^2 / (2 a) plus the ramp.
    assert 20.0**2 / (2 * cfg.max_decel) < traj.s[-1] < 20.0**2 / (2 * cfg.max_decel) + 20.0 * 0.5


def test_masked_min_ttc_thw_equals_the_masked_minimum_of_ttc_thw() -> None:
    """The planner's fused form gives exactly the masked minima of :func:`unchecked_ttc_thw`."""
    from gapplanner.safety import unchecked_masked_min_ttc_thw, unchecked_ttc_thw

    rng = np.random.default_rng(3)
    for _ in range(200):
        R, C, N = (int(x) for x in rng.integers(1, 5, size=3))
        host_s = rng.uniform(-30.0, 30.0, size=(1, C, N))
        host_v = rng.choice([0.0, 10.0, 20.0, 30.0], size=(1, C, N))
        ref_s = rng.uniform(-30.0, 30.0, size=(R, C, N))
        ref_v = rng.choice([0.0, 10.0, 20.0], size=(R, C, 1))
        ref_len = rng.choice([4.0, 12.0], size=(R, C, 1))
        mask = rng.uniform(size=(R, C, N)) < 0.6
        ttc, thw = unchecked_ttc_thw(host_s, host_v, 5.0, ref_s, ref_v, ref_len)
        want_ttc = np.where(mask, ttc, np.inf).min(axis=(0, 2))
        want_thw = np.where(mask, thw, np.inf).min(axis=(0, 2))
        got_ttc, got_thw = unchecked_masked_min_ttc_thw(
            host_s, host_v, 5.0, ref_s, ref_v, ref_len, mask, (0, 2)
        )
        np.testing.assert_array_equal(got_ttc, want_ttc)
        np.testing.assert_array_equal(got_thw, want_thw)


def _numpy_body_conflicts(
    ego_s: np.ndarray,
    ego_d: np.ndarray,
    ego_length: float,
    ego_width: float,
    obj_s: np.ndarray,
    obj_d: np.ndarray,
    obj_length: np.ndarray,
    obj_width: np.ndarray,
    clearance_lon: float,
    clearance_lat: float,
) -> np.ndarray:
    """``body_conflicts`` as written with numpy broadcasting (up to 0c0c0ce)."""
    lon = (
        np.abs(obj_s[None, :, :] - ego_s[:, None, :])
        < (0.5 * (obj_length + ego_length) + clearance_lon)[None, :, None]
    )
    lat = (
        np.abs(obj_d[None, :, :] - ego_d[:, None, :])
        < (0.5 * (obj_width + ego_width) + clearance_lat)[None, :, None]
    )
    return np.asarray(np.logical_or.reduce(lon & lat, axis=2))


@settings(max_examples=150, deadline=None)
@given(
    n_paths=st.integers(1, 4),
    m=st.integers(1, 6),
    n_knots=st.integers(1, 8),
    seed=st.integers(0, 2**32 - 1),
    on_the_edge=st.booleans(),
)
def test_compiled_body_conflicts_equal_the_broadcast_formulation(
    n_paths: int, m: int, n_knots: int, seed: int, on_the_edge: bool
) -> None:
    """The same (C, m) verdicts, boxes touching exactly (``on_the_edge``: offsets equal to the
    reach, which is no conflict) included."""
    rng = np.random.default_rng(seed)
    ego_s = rng.uniform(-10.0, 10.0, (n_paths, n_knots))
    ego_d = rng.uniform(0.0, 9.6, (n_paths, n_knots))
    obj_length, obj_width = rng.uniform(3.0, 12.0, m), rng.uniform(1.0, 2.6, m)
    obj_s = rng.uniform(-15.0, 15.0, (m, n_knots))
    obj_d = rng.uniform(0.0, 9.6, (m, n_knots))
    if on_the_edge:
        reach_s = 0.5 * (obj_length + 5.0) + 1.0
        obj_s = ego_s[0][None, :] + reach_s[:, None] * rng.choice([-1.0, 1.0], (m, n_knots))
        obj_d = ego_d[0][None, :] + rng.uniform(-0.5, 0.5, (m, n_knots))
    args = (ego_s, ego_d, 5.0, 1.8, obj_s, obj_d, obj_length, obj_width, 1.0, 0.2)
    got = body_conflicts(*args)
    assert got.dtype == np.bool_ and got.shape == (n_paths, m)
    np.testing.assert_array_equal(got, _numpy_body_conflicts(*args))
