"""The fallback stays in (or returns to) a lane and brakes within the limits, without a solver."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gapplanner.config import PlannerConfig
from gapplanner.fallback import DEFAULT_RAMP_JERK, braking_trajectory
from gapplanner.records import EgoState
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
